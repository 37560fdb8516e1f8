"""Where Long's two objects end, against the basket's centre (cm), in every Long episode of the
evaluation (20 per task, evaluation seed 0, the same episodes as eval's), and a count of the
outcomes by where the first object rests: at its side of the basket (y < -1.5 cm; the expert
puts it at -2.5) or near the centre. From the repository root:
    python results/v3/long_where.py CKPT OUT.json
"""
import collections
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
import acvla  # noqa: E402
import sim_tasks  # noqa: E402


def outcome_and_where(env):
    """TaskEnv.outcome() plus each object's position against the basket's centre (cm)."""
    outcome, k = sim_tasks.TaskEnv._outcome(env)
    basket = env.receptacle_pos(env.task.steps[0][1])
    where = {o: [round(100 * float(v), 1) for v in env.object_pos(o) - basket]
             for o, _ in env.task.steps}
    return outcome, k, where


def kind(outcome: str, k: int, where: dict) -> str:
    """One episode -> 'outcome, where the first object rests[, where the second does]'."""
    if k == 0:
        return f"{outcome} (first object)"
    (_, first), (_, second) = where.items()
    side = "first at its side" if first[1] < -1.5 else "first near the centre"
    if outcome != "dropped":
        return f"{outcome}, {side}"
    rests = ("on the first object" if second[2] > 6 else
             "against the wall" if max(abs(second[0]), abs(second[1])) > 3.6 else "tilted")
    return f"{outcome}, {side}, second {rests}"


if __name__ == "__main__":
    sim_tasks.TaskEnv._outcome, sim_tasks.TaskEnv.outcome = (sim_tasks.TaskEnv.outcome,
                                                              outcome_and_where)
    policy, res = acvla.load_policy(sys.argv[1], "cpu"), {}
    for task in sim_tasks.TASKS["long"]:
        res[task.id] = sim_tasks.rollout(policy, task.id, sim_tasks.eval_episode_seeds(task, 20, 0))
    counts = collections.Counter(kind(*e) for eps in res.values() for e in eps)
    for what, n in counts.most_common():
        print(f"{n:3d}  {what}")
    Path(sys.argv[2]).write_text(json.dumps(res, indent=1))
