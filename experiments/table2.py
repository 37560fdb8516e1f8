"""Table 2 gathered from each model's own evaluation files (the training and validation suites in
_eval.json, the test suites in _test.json), for the tables whose models came from more than one
run folder.

    python -m experiments.table2 v3r   # rephrasing: raw, sub and raw+mask do not rephrase, so
                                       # their models stand (results/v3h); raw+sub and the
                                       # default rephrase
    python -m experiments.table2 v3s   # the subgoal loss: every row trained again with it

writes results/TABLE/ablation.json, .md, .svg. Steps and demos come from the files' training
configs; files that carry none are named in the table as such.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import acvla
import sim_tasks
from experiments.ablate import ablation_claims, format_ablation, summarise_row
from experiments.pictures import picture_ablation

SEEDS = (0, 1)
TABLES = {      # table -> row -> its evaluation files under results/, {} the seed
    "v3r": {"raw": ["v3h/raw_seed{}_eval.json"], "sub": ["v3h/sub_seed{}_eval.json"],
            "raw+sub": ["v3/raw+sub_reph_seed{}_eval.json", "v3/raw+sub_reph_seed{}_test.json"],
            "raw+mask": ["v3h/raw+mask_seed{}_eval.json"],
            "raw+sub+mask": ["v3/rephrase02_seed{}_eval.json", "v3/rephrase02_seed{}_test.json"]},
    "v3s": {row: [f"v3/subgoal_{row}_seed{{}}_eval.json", f"v3/subgoal_{row}_seed{{}}_test.json"]
            for row in ("raw", "sub", "raw+sub", "raw+mask")}
           | {"raw+sub+mask": ["v3/subgoal_epyc_seed{}_eval.json",
                               "v3/subgoal_epyc_seed{}_test.json"]},
}
ROW_CONFIG = {"raw": dict(sub_ratio=0.0, mask_prob=0.0), "sub": dict(sub_ratio=1.0, mask_prob=0.0),
              "raw+sub": dict(mask_prob=0.0), "raw+mask": dict(sub_ratio=0.0), "raw+sub+mask": {}}


def merged(results: Path, paths: list[str], seed: int) -> dict:
    """One model's evaluation files -> one result with every suite (the same episodes)."""
    parts = [json.loads((results / p.format(seed)).read_text()) for p in paths]
    suites = {k: v for r in parts for k, v in r["suites"].items()}
    acvla.check(sorted(suites) == sorted(sim_tasks.SUITES), f"{paths}", "lack a suite")
    acvla.check(len({r["episodes_per_seed"] for r in parts}) == 1, f"{paths}",
                "were evaluated on different numbers of episodes")
    configs = [r.get("train_config") or (r.get("trained") or {}).get("train_config")
               for r in parts]
    return {"suites": suites, "episodes_per_seed": parts[0]["episodes_per_seed"],
            "configs": configs}


def recorded(models: list[dict], key: str) -> str:
    """The value of a training-config key over the models' files, or say that some lack it."""
    values = {str(c[key]) for m in models for c in m["configs"] if c}
    missing = sum(c is None for m in models for c in m["configs"])
    return ", ".join(sorted(values)) + (f" ({missing} files record no training config)"
                                        if missing else "")


def cmd_table2(args) -> int:
    results, name = Path(args.results), args.table
    done = {row: paths for row, paths in TABLES[name].items()
            if all((results / p.format(s)).exists() for p in paths for s in SEEDS)}
    if len(done) < len(TABLES[name]):
        print(f"not measured yet, left out: {', '.join(sorted(TABLES[name].keys() - done))}")
    models = {row: [merged(results, paths, s) for s in SEEDS] for row, paths in done.items()}
    rows = {row: summarise_row(m) for row, m in models.items()}
    every = [m for ms in models.values() for m in ms]
    summary = {"seeds": list(SEEDS), "episodes": every[0]["episodes_per_seed"],
               "steps": recorded(every, "steps"), "demos": recorded(every, "demos"),
               "rows": rows, "row_seeds": {r: list(SEEDS) for r in rows},
               "row_config": {r: ROW_CONFIG[r] for r in rows}, "views": {}, "probe": {},
               "claims": ablation_claims(rows), "made_by": acvla.provenance()}
    out = results / name
    out.mkdir(exist_ok=True)
    acvla.write_atomic(out / "ablation.json", json.dumps(summary, indent=1))
    acvla.write_atomic(out / "ablation.md", format_ablation(summary) + "\n")
    acvla.write_atomic(out / "ablation.svg", picture_ablation(summary))
    print(format_ablation(summary))
    return 0


def build_parser() -> argparse.ArgumentParser:
    q = argparse.ArgumentParser(prog="python -m experiments.table2",
                                description=__doc__.split("\n\n")[0])
    q.add_argument("table", choices=sorted(TABLES), help="which table to gather")
    q.add_argument("--results", default="results", help="the results folder")
    return q


def main(argv: list[str] | None = None) -> int:
    return acvla.run(cmd_table2, build_parser().parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
