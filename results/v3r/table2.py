"""Table 2 with the default's rephrasing, gathered from each model's own evaluation files: raw,
sub and raw+mask do not rephrase, so their runs stand (results/v3h); raw+sub and the default
rephrase (results/v3: raw+sub_reph_seed<N>_*.json, rephrase02_seed<N>_*.json, the training and
validation suites in _eval.json, the test suites in _test.json). From the repository root:
    python results/v3r/table2.py        # -> results/v3r/ablation.json, .md, .svg
"""
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))
import acvla  # noqa: E402

SEEDS = (0, 1)
FILES = {"raw": ["v3h/raw_seed{}_eval.json"], "sub": ["v3h/sub_seed{}_eval.json"],
         "raw+sub": ["v3/raw+sub_reph_seed{}_eval.json", "v3/raw+sub_reph_seed{}_test.json"],
         "raw+mask": ["v3h/raw+mask_seed{}_eval.json"],
         "raw+sub+mask": ["v3/rephrase02_seed{}_eval.json", "v3/rephrase02_seed{}_test.json"]}


def merged(paths: list[str], seed: int) -> dict:
    """One model's evaluation files -> one result with every suite (the same episodes)."""
    parts = [json.loads((ROOT / "results" / p.format(seed)).read_text()) for p in paths]
    suites = {k: v for r in parts for k, v in r["suites"].items()}
    assert sorted(suites) == sorted(acvla.sim_tasks.SUITES), f"{paths} lack a suite"
    assert {r["episodes_per_seed"] for r in parts} == {20}
    return {"suites": suites, "episodes_per_seed": 20}


rows = {row: acvla.summarise_row([merged(paths, s) for s in SEEDS]) for row, paths in FILES.items()}
summary = {"seeds": list(SEEDS), "episodes": 20, "steps": 12000, "demos": "data/demos",
           "rows": rows, "views": {}, "probe": {}, "claims": acvla.ablation_claims(rows)}
out = ROOT / "results" / "v3r"
acvla.write_atomic(out / "ablation.json", json.dumps(summary, indent=1))
acvla.write_atomic(out / "ablation.md", acvla.format_ablation(summary) + "\n")
acvla.write_atomic(out / "ablation.svg", acvla.picture_ablation(summary))
print(acvla.format_ablation(summary))
