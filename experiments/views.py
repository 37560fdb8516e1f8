"""Paper Table 3: a trained policy evaluated with one camera black at inference.

    python -m experiments.views --ckpt runs/default/checkpoint.pt --views no_wrist
    python -m experiments.views --ckpt runs/default/checkpoint.pt --views no_third --suites train,val

The policy and its training are unchanged; only what one camera shows is replaced by black pixels
before the model reads it, at every re-planning step.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

import acvla
import sim_tasks

VIEWS = ("both", "no_third", "no_wrist")


class BlankedCamera(acvla.Policy):
    """A Policy that sees one camera black: views = 'no_third' or 'no_wrist' ('both': as is)."""

    def __init__(self, ck: dict, views: str = "both", **kw):
        acvla.check(views in VIEWS, f"--views {views}", f"choose from {', '.join(VIEWS)}")
        super().__init__(ck, **kw)
        self.views = views

    def predict_chunks(self, obs, instructions, noise):
        if self.views != "both":
            camera = self.views.removeprefix("no_")
            obs = [{**o, camera: np.zeros_like(o[camera])} for o in obs]
        return super().predict_chunks(obs, instructions, noise)


def evaluate_views(path: str | Path, views: str, suites, episodes: int, device: str = "cpu",
                   exec_steps: int | None = None, log=print, **extra) -> dict:
    """acvla.evaluate_policy of a checkpoint with one camera black; the view in the results."""
    policy = BlankedCamera(acvla.load_checkpoint(path), views, device=acvla.pick_device(device),
                           exec_steps=exec_steps)
    return acvla.evaluate_policy(policy, suites, episodes, (0,), log, views=views, **extra)


def cmd_views(args) -> int:
    acvla.check(args.episodes >= 1, f"--episodes {args.episodes}", "must be >= 1")
    out = Path(args.out) if args.out else Path(args.ckpt).with_name(f"eval_{args.views}.json")
    acvla.check(out.parent.is_dir(), f"--out {out}", f"the folder {out.parent} does not exist")
    res = evaluate_views(args.ckpt, args.views, sim_tasks.parse_suites(args.suites),
                         args.episodes, args.device, ckpt=str(args.ckpt))
    acvla.print_results(f"{Path(args.ckpt).parent.name} ({args.views})", res, out)
    return 0


def build_parser() -> argparse.ArgumentParser:
    q = argparse.ArgumentParser(prog="python -m experiments.views",
                                description=__doc__.split("\n\n")[0])
    q.add_argument("--ckpt", required=True, help="a checkpoint.pt written by train")
    q.add_argument("--views", default="no_wrist", choices=VIEWS, help="the camera shown black")
    q.add_argument("--suites", default="train,val", help="comma list of suites, or all / train / "
                   "val / ood (ood: the test suites, once per final model)")
    q.add_argument("--episodes", type=int, default=10, help="episodes per task")
    q.add_argument("--device", default="auto", help="auto (cuda -> mps -> cpu), cpu, cuda, ...")
    q.add_argument("--out", default=None, help="results JSON (default eval_VIEWS.json next to "
                   "the checkpoint)")
    return q


def main(argv: list[str] | None = None) -> int:
    return acvla.run(cmd_views, build_parser().parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
