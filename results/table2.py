"""Table 2 gathered from each model's own evaluation files (the training and validation suites in
_eval.json, the test suites in _test.json), for the tables whose runs came from more than one
place. From the repository root:
    python results/table2.py v3r   # rephrasing: raw, sub and raw+mask do not rephrase, so their
                                   # runs stand (results/v3h); raw+sub and the default rephrase
    python results/table2.py v3s   # the subgoal loss: every row trained again with it
writes results/TABLE/ablation.json, .md, .svg.
"""
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
import acvla  # noqa: E402

SEEDS = (0, 1)
TABLES = {
    "v3r": {"raw": ["v3h/raw_seed{}_eval.json"], "sub": ["v3h/sub_seed{}_eval.json"],
            "raw+sub": ["v3/raw+sub_reph_seed{}_eval.json", "v3/raw+sub_reph_seed{}_test.json"],
            "raw+mask": ["v3h/raw+mask_seed{}_eval.json"],
            "raw+sub+mask": ["v3/rephrase02_seed{}_eval.json", "v3/rephrase02_seed{}_test.json"]},
    "v3s": {row: [f"v3/subgoal_{row}_seed{{}}_eval.json", f"v3/subgoal_{row}_seed{{}}_test.json"]
            for row in ("raw", "sub", "raw+sub", "raw+mask")}
           | {"raw+sub+mask": ["v3/subgoal_epyc_seed{}_eval.json", "v3/subgoal_epyc_seed{}_test.json"]},
}


def merged(paths: list[str], seed: int) -> dict:
    """One model's evaluation files -> one result with every suite (the same episodes)."""
    parts = [json.loads((ROOT / "results" / p.format(seed)).read_text()) for p in paths]
    suites = {k: v for r in parts for k, v in r["suites"].items()}
    assert sorted(suites) == sorted(acvla.sim_tasks.SUITES), f"{paths} lack a suite"
    assert {r["episodes_per_seed"] for r in parts} == {20}
    return {"suites": suites, "episodes_per_seed": 20}


if __name__ == "__main__":
    if len(sys.argv) != 2 or sys.argv[1] not in TABLES:
        sys.exit(f"usage: python results/table2.py {{{','.join(TABLES)}}}")
    name = sys.argv[1]
    done = {row: paths for row, paths in TABLES[name].items()
            if all((ROOT / "results" / p.format(s)).exists() for p in paths for s in SEEDS)}
    if len(done) < len(TABLES[name]):
        print(f"not measured yet, left out: {', '.join(sorted(TABLES[name].keys() - done.keys()))}")
    rows = {row: acvla.summarise_row([merged(paths, s) for s in SEEDS]) for row, paths in done.items()}
    summary = {"seeds": list(SEEDS), "episodes": 20, "steps": 12000, "demos": "data/demos",
               "rows": rows, "views": {}, "probe": {}, "claims": acvla.ablation_claims(rows)}
    out = ROOT / "results" / name
    out.mkdir(exist_ok=True)
    acvla.write_atomic(out / "ablation.json", json.dumps(summary, indent=1))
    acvla.write_atomic(out / "ablation.md", acvla.format_ablation(summary) + "\n")
    acvla.write_atomic(out / "ablation.svg", acvla.picture_ablation(summary))
    print(acvla.format_ablation(summary))
