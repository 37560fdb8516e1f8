"""Validation rollouts with the wrist view hidden at inference while the fingers hold (gripper
opening below sim_tasks.HELD_BELOW), as half the place samples were in training: does the place
go better without the wrist view?  From the repository root:
    python results/arrival/held_mask.py CKPT OUT.json
The committed results were made with OMP_NUM_THREADS=1 and re-run identically; with 2 threads
the successes were the same and a few failures changed kind.
"""
import collections
import json
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
import acvla  # noqa: E402
import sim_tasks  # noqa: E402

ckpt, out = sys.argv[1], sys.argv[2]
policy, res = acvla.load_policy(ckpt, "cpu"), {}
predict, sample = policy.predict_chunks, policy.model.sample_actions
held = []                                   # (B,) bool of the chunk being predicted


def predict_chunks(obs, instructions, noise):
    held[:] = [o["gripper"] < sim_tasks.HELD_BELOW for o in obs]
    return predict(obs, instructions, noise)


def sample_actions(third, wrist, state, tokens, noise, mask):
    return sample(third, wrist, state, tokens, noise, torch.tensor(held, device=mask.device))


policy.predict_chunks, policy.model.sample_actions = predict_chunks, sample_actions
for suite in sim_tasks.VAL_SUITES:
    for task in sim_tasks.TASKS[suite]:
        seeds = sim_tasks.eval_episode_seeds(task, 20, 0)
        counts = collections.Counter(o for o, _ in sim_tasks.rollout(policy, task.id, seeds))
        res[task.id] = {"outcomes": dict(counts), "success": counts["success"] / 20}
        print(task.id, dict(counts), flush=True)
for suite in sim_tasks.VAL_SUITES:
    rates = [r["success"] for k, r in res.items() if k.startswith(suite + "/")]
    print(f"{suite} {100 * sum(rates) / len(rates):.1f}%")
Path(out).write_text(json.dumps(res, indent=1))
