"""Per-seed figures of one recipe, or per-seed differences of a trial against its paired
baseline (the same initial weights and batches per seed), with the mean and a Student t 95%
interval over the seeds, from FOLDER/<name>_seed<N>_eval.json and, where there are, the
_val_paraphrased.json files (gap = Val told its own phrasing - Val told LIBERO's other).

    python -m experiments.paired height                 # the default's seeds (results/v3)
    python -m experiments.paired rephrase0 rephrase02   # a trial against its paired baseline
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

import acvla
from experiments.ablate import t_interval


def figures(folder: Path, name: str, seed: int) -> dict:
    """In-D, Val and, if told the other phrasing on validation, the gap, in points."""
    ev = json.loads((folder / f"{name}_seed{seed}_eval.json").read_text())
    out = {"In-D": 100 * ev["in_d"], "Val": 100 * ev["val"]}
    para = folder / f"{name}_seed{seed}_val_paraphrased.json"
    if para.exists():
        out["gap"] = out["Val"] - 100 * json.loads(para.read_text())["val"]
    return out


def cmd_paired(args) -> int:
    folder, names = Path(args.folder), args.names
    acvla.check(len(names) in (1, 2), " ".join(names), "give a recipe, or a baseline and a trial")
    seeds = [n for n in range(10)
             if all((folder / f"{r}_seed{n}_eval.json").exists() for r in names)]
    acvla.check(bool(seeds), " ".join(names), f"no seed has {folder}/<name>_seed<N>_eval.json "
                f"for each")
    rows = [[figures(folder, r, n) for r in names] for n in seeds]          # (seeds, names)
    for k in ("In-D", "Val", "gap"):
        if not all(k in f for row in rows for f in row):
            continue
        v = [row[-1][k] - (row[0][k] if len(names) == 2 else 0) for row in rows]
        lo, hi = t_interval(v) if len(v) > 1 else (float("nan"), float("nan"))
        what, fmt = (f"{names[1]} - {names[0]}", "+.1f") if len(names) == 2 else (names[0], ".1f")
        print(f"{k:5s} {what}, seeds {seeds}: " + " / ".join(f"{x:{fmt}}" for x in v) +
              f"   mean {np.mean(v):{fmt}} [{lo:{fmt}}, {hi:{fmt}}]")
    return 0


def build_parser() -> argparse.ArgumentParser:
    q = argparse.ArgumentParser(prog="python -m experiments.paired",
                                description=__doc__.split("\n\n")[0])
    q.add_argument("names", nargs="+", help="a recipe name, or a baseline and a trial")
    q.add_argument("--folder", default="results/v3", help="where the _seedN_eval.json files are")
    return q


def main(argv: list[str] | None = None) -> int:
    return acvla.run(cmd_paired, build_parser().parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
