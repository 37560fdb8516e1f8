"""Paper Figure 5 (right): where the action head looks while the gripper holds an object.

    python -m experiments.probe --ckpt runs/default/checkpoint.pt
    python -m experiments.probe --ckpt runs/raw/checkpoint.pt --ckpt runs/default/checkpoint.pt

For every chunk planned with closed fingers (the mask's state condition), the DiT head's
attention weights are averaged over layers, Euler steps, heads and action queries (the paper
averages DiT maps over layers, sec. 3.3), then over the tokens of each group. The policy runs as
at inference: nothing is masked, so the probe shows what training taught it to read.
"""
from __future__ import annotations

import argparse
import sys

import torch

import acvla
import sim_tasks

PROBE_GROUPS = ("wrist", "third", "text", "state")


class AttentionProbe(acvla.Policy):
    """A Policy that logs, per chunk planned with closed fingers, the head's mean attention
    weight per key token of each group (a masked key has weight exactly 0 and is not counted)."""

    def __init__(self, ck: dict, **kw):
        super().__init__(ck, **kw)
        self.log: list[dict] = []
        for blk in self.model.head:
            blk.record = []

    def predict_chunks(self, obs, instructions, noise):
        actions = super().predict_chunks(obs, instructions, noise)
        w = torch.stack([torch.stack(blk.record) for blk in self.model.head])  # (d,K,B,nh,H,N)
        w = w.mean(dim=(0, 1, 3, 4))                                          # (B, Np+H)
        for blk in self.model.head:
            blk.record.clear()
        groups = acvla.token_groups(self.cfg, self.tokenizer.encode(instructions).shape[1])
        for i, o in enumerate(obs):
            if o["gripper"] < acvla.AlignConfig.opening_threshold:
                self.log.append({g: float(w[i, sl].sum() / max(int((w[i, sl] > 0).sum()), 1))
                                 for g, sl in groups.items()})
        return actions


def probe_attention(ckpts: list[str], suites, episodes: int = 5, device: str = "cpu",
                    exec_steps: int | None = None) -> dict:
    """AttentionProbe's per-token weights over the rollouts of the suites, averaged over
    place-phase chunks and over the checkpoints (seeds) given."""
    sums, chunks = dict.fromkeys(PROBE_GROUPS, 0.0), 0
    for ckpt in ckpts:
        probe = AttentionProbe(acvla.load_checkpoint(ckpt), device=acvla.pick_device(device),
                               exec_steps=exec_steps)
        for task in sim_tasks.all_tasks(suites):
            sim_tasks.rollout(probe, task.id, [20_000_000 + 1000 * task.index + i
                                               for i in range(episodes)])
        for rec in probe.log:
            chunks += 1
            for g in PROBE_GROUPS:
                sums[g] += rec[g]
    return {**{g: v / max(chunks, 1) for g, v in sums.items()}, "chunks": chunks}


def format_probe_row(name: str, p: dict) -> str:
    """One probe_attention() result -> a Markdown table row, weights x 100."""
    return f"| {name} | " + " | ".join(f"{100 * p[g]:.2f}" for g in PROBE_GROUPS) + \
        f" | {p['chunks']} |"


def cmd_probe(args) -> int:
    acvla.check(args.episodes >= 1, f"--episodes {args.episodes}", "must be >= 1")
    print(f"attention per token of the action tokens, place phase, suites {args.suites} (x 100)")
    print("| Checkpoint | " + " | ".join(PROBE_GROUPS) + " | place-phase chunks |")
    print("|---|" + "---|" * (len(PROBE_GROUPS) + 1))
    for ckpt in args.ckpt:
        p = probe_attention([ckpt], sim_tasks.parse_suites(args.suites), args.episodes, args.device)
        print(format_probe_row(ckpt, p))
    return 0


def build_parser() -> argparse.ArgumentParser:
    q = argparse.ArgumentParser(prog="python -m experiments.probe",
                                description=__doc__.split("\n\n")[0])
    q.add_argument("--ckpt", action="append", required=True, help="repeat to compare checkpoints")
    q.add_argument("--suites", default="val", help="comma list of suites, or all / train / val "
                   "/ ood (ood: the test suites, once per final model)")
    q.add_argument("--episodes", type=int, default=5, help="episodes per task")
    q.add_argument("--device", default="cpu", help="cpu, cuda, ...")
    return q


def main(argv: list[str] | None = None) -> int:
    return acvla.run(cmd_probe, build_parser().parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
