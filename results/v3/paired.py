"""Per-seed figures of one recipe, or per-seed differences of a trial against its paired
baseline (the same initial weights and batches per seed), with the mean and a Student t 95%
interval over the seeds, from results/v3/<name>_seed<N>_eval.json and, where there are, the
_val_paraphrased.json files (gap = Val told its own phrasing - Val told LIBERO's other).
From the repository root:
    python results/v3/paired.py height                 # the default's seeds
    python results/v3/paired.py rephrase0 rephrase02   # a trial against its paired baseline
"""
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
from acvla import T_975  # noqa: E402  Student t quantiles, df 1..9

HERE = Path(__file__).resolve().parent


def figures(name: str, seed: int) -> dict:
    """In-D, Val and, if told the other phrasing on validation, the gap, in points."""
    ev = json.load(open(HERE / f"{name}_seed{seed}_eval.json"))
    out = {"In-D": 100 * ev["in_d"], "Val": 100 * ev["val"]}
    para = HERE / f"{name}_seed{seed}_val_paraphrased.json"
    if para.exists():
        out["gap"] = out["Val"] - 100 * json.load(open(para))["val"]
    return out


names = sys.argv[1:]
if len(names) not in (1, 2):
    sys.exit("usage: python results/v3/paired.py RECIPE [TRIAL]")
seeds = [n for n in range(10) if all((HERE / f"{r}_seed{n}_eval.json").exists() for r in names)]
if not seeds:
    sys.exit(f"no seed with results/v3/<name>_seed<N>_eval.json for each of {names}")
rows = [[figures(r, n) for r in names] for n in seeds]                  # (seeds, names)
for k in ("In-D", "Val", "gap"):
    if not all(k in f for row in rows for f in row):
        continue
    v = np.array([row[-1][k] - (row[0][k] if len(names) == 2 else 0) for row in rows])
    half = T_975[len(v) - 2] * v.std(ddof=1) / np.sqrt(len(v)) if len(v) > 1 else float("nan")
    what, fmt = (f"{names[1]} - {names[0]}", "+.1f") if len(names) == 2 else (names[0], ".1f")
    print(f"{k:5s} {what}, seeds {seeds}: " + " / ".join(f"{x:{fmt}}" for x in v) +
          f"   mean {v.mean():{fmt}} [{v.mean() - half:{fmt}}, {v.mean() + half:{fmt}}]")
