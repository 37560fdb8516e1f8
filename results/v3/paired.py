"""Per-seed differences of a trial against its paired baseline (the same initial weights and
batches per seed), from their evaluation files results/v3/<name>_seed<N>_eval.json and, where
both have them, _val_paraphrased.json (gap = Val told its own phrasing - told LIBERO's other).
From the repository root:
    python results/v3/paired.py rephrase0 rephrase02
"""
import json
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent


def figures(name: str, seed: int) -> dict:
    """In-D, Val and, if told the other phrasing on validation, the gap, in points."""
    ev = json.load(open(HERE / f"{name}_seed{seed}_eval.json"))
    out = {"In-D": 100 * ev["in_d"], "Val": 100 * ev["val"]}
    para = HERE / f"{name}_seed{seed}_val_paraphrased.json"
    if para.exists():
        out["gap"] = out["Val"] - 100 * json.load(open(para))["val"]
    return out


base, trial = sys.argv[1], sys.argv[2]
seeds = [n for n in range(4) if (HERE / f"{trial}_seed{n}_eval.json").exists()
         and (HERE / f"{base}_seed{n}_eval.json").exists()]
rows = {n: (figures(base, n), figures(trial, n)) for n in seeds}
keys = [k for k in ("In-D", "Val", "gap") if all(k in b and k in t for b, t in rows.values())]
for k in keys:
    d = np.array([t[k] - b[k] for b, t in rows.values()])
    print(f"{k:5s} {trial} - {base}, seeds {seeds}: " + " / ".join(f"{v:+.1f}" for v in d) +
          f"   mean {d.mean():+.1f}   ({base} {np.mean([b[k] for b, _ in rows.values()]):.1f},"
          f" {trial} {np.mean([t[k] for _, t in rows.values()]):.1f})")
