"""The aligner against the simulator's ground truth: how far its cuts fall from the true
sub-task boundaries.

    python -m experiments.align_score --demos data/demos

The benchmark's demos carry a per-step sub-task index (`subtask`) that the expert wrote while it
moved; the aligner never reads it. A boundary is a hit when the aligner's cut is within 2 steps.
"""
from __future__ import annotations

import argparse
import sys

import numpy as np

import acvla
import sim_tasks


def boundary_errors(segments: list[acvla.Segment], truth: np.ndarray) -> np.ndarray | None:
    """|predicted - true| boundary steps against a ground-truth per-step sub-task index (T,),
    or None when the counts differ (then no pairing is meaningful)."""
    truth = np.asarray(truth)
    true_b = np.flatnonzero(truth[1:] != truth[:-1]) + 1
    pred_b = np.array([s.start for s in segments[1:]], dtype=np.int64)
    return np.abs(pred_b - true_b) if len(true_b) == len(pred_b) else None


def score_alignments(alignments: list[acvla.Alignment], truths: list[np.ndarray]) -> dict:
    """Boundary errors of every aligned demo whose sub-task count matches its labels, and the
    hits within +-2 steps, also counted against every true boundary (left-out demos miss)."""
    errs, mismatched, n_true = [], 0, 0
    for al, truth in zip(alignments, truths):
        n_true += int((truth[1:] != truth[:-1]).sum())
        e = boundary_errors(al.segments, truth) if al.ok else None
        mismatched += e is None and al.ok
        errs += [] if e is None else [e]
    e = np.concatenate(errs) if errs else np.zeros(0, np.int64)
    return {"errors": e, "within_2": int((e <= 2).sum()), "true_boundaries": n_true,
            "mismatched": mismatched}


def cmd_score(args) -> int:
    demos = sim_tasks.load_demo_dir(args.demos)
    labelled = [i for i, d in enumerate(demos) if len(d.get("subtask", [])) and
                min(d["subtask"]) >= 0]
    acvla.check(bool(labelled), f"--demos {args.demos}", "holds no demos with sub-task labels "
                "(the simulator's demos have them)")
    subtasks = acvla.decompose_demos(demos, acvla.RuleDecomposer())
    alignments, fit = acvla.align_demos(demos, subtasks, acvla.AlignConfig())   # eps of them all
    r = score_alignments([alignments[i] for i in labelled],
                         [np.asarray(demos[i]["subtask"]) for i in labelled])
    e, within = r["errors"], r["within_2"]
    print(f"{fit}\nscore against the simulator's sub-task labels ({len(labelled)} demos):")
    if len(e):
        print(f"  mean boundary error {e.mean():.2f} steps, max {int(e.max())}; within +-2 "
              f"steps: {within} / {len(e)} = {100 * within / len(e):.1f}% of the aligned "
              f"demos' boundaries")
    print(f"  counting left-out and miscounted demos as misses: {within} / "
          f"{r['true_boundaries']} = {100 * within / max(r['true_boundaries'], 1):.1f}% "
          f"({r['mismatched']} aligned demo(s) with another sub-task count than the labels)")
    return 0


def build_parser() -> argparse.ArgumentParser:
    q = argparse.ArgumentParser(prog="python -m experiments.align_score",
                                description=__doc__.split("\n\n")[0])
    q.add_argument("--demos", default="data/demos", help="a demo folder of sim_tasks.py")
    return q


def main(argv: list[str] | None = None) -> int:
    return acvla.run(cmd_score, build_parser().parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
