"""Validation rollouts with the wrist view hidden at inference while the fingers hold (gripper
opening below sim_tasks.HELD_BELOW), as the masked place samples were in training: does the
place go better without the wrist view?  From the repository root:
    python results/arrival/held_mask.py CKPT OUT.json
The committed results were made with OMP_NUM_THREADS=1 and re-run identically; with 2 threads
the successes were the same and a few failures changed kind.
"""
import json
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
import acvla  # noqa: E402
import sim_tasks  # noqa: E402

ckpt, out = sys.argv[1], sys.argv[2]
policy = acvla.load_policy(ckpt, "cpu")
predict, sample = policy.predict_chunks, policy.model.sample_actions
held = []                                   # (B,) bool of the chunk being predicted


def predict_chunks(obs, instructions, noise):
    held[:] = [o["gripper"] < sim_tasks.HELD_BELOW for o in obs]
    return predict(obs, instructions, noise)


def sample_actions(third, wrist, state, tokens, noise, mask):
    return sample(third, wrist, state, tokens, noise, torch.tensor(held, device=mask.device))


policy.predict_chunks, policy.model.sample_actions = predict_chunks, sample_actions
res = sim_tasks.evaluate(policy, sim_tasks.VAL_SUITES, 20)
Path(out).write_text(json.dumps(res, indent=1))
