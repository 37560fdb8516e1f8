"""Validation rollouts told the place sub-instruction ("place it in the bowl") instead of the full
instruction once the fingers have been closed for 3 steps: does the place follow target-only
words better than the full instruction?  From the repository root:
    python results/arrival/subtask_told.py CKPT OUT.json
"""
import collections
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
import acvla  # noqa: E402
import sim_tasks  # noqa: E402

ckpt, out = sys.argv[1], sys.argv[2]
policy, decomposer, res = acvla.load_policy(ckpt, "cpu"), acvla.RuleDecomposer(), {}
for suite in sim_tasks.VAL_SUITES:
    for task in sim_tasks.TASKS[suite]:
        place = decomposer.decompose(task.instruction)[1]
        seeds = sim_tasks.eval_episode_seeds(task, 20, 0)
        counts = collections.Counter(o for o, _ in sim_tasks.rollout(
            policy, task.id, seeds, place_instruction=place, swap_after=3))
        res[task.id] = {"told": place, "outcomes": dict(counts), "success": counts["success"] / 20}
        print(task.id, place, dict(counts), flush=True)
for suite in sim_tasks.VAL_SUITES:
    rates = [r["success"] for k, r in res.items() if k.startswith(suite + "/")]
    print(f"{suite} {100 * sum(rates) / len(rates):.1f}%")
Path(out).write_text(json.dumps(res, indent=1))
