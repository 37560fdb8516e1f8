"""Where a validation episode ends when it ends "still held": the held object's distance to the
named receptacle, and whether the nearest receptacle is the named one, one the object is carried
to in training, or another. From the repository root:
    python results/v3/hover.py CKPT OUT.json
"""
import collections
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
import acvla  # noqa: E402
import sim_tasks  # noqa: E402


def outcome_and_where(env):
    """TaskEnv.outcome() plus where the object to move now is against every receptacle."""
    outcome, k = sim_tasks.TaskEnv._outcome(env)
    obj, rec = env.task.steps[min(k, len(env.task.steps) - 1)]
    p = env.object_pos(obj)
    dist = {r: float(np.hypot(*(p[:2] - env.receptacle_pos(r)[:2]))) for r, it in env.items.items()
            if it.kind == "receptacle"}
    return outcome, {"object": obj, "named": rec, "dist": dist, "height": float(p[2])}


sim_tasks.TaskEnv._outcome, sim_tasks.TaskEnv.outcome = sim_tasks.TaskEnv.outcome, outcome_and_where
ckpt, out = sys.argv[1], sys.argv[2]
policy, res = acvla.load_policy(ckpt, "cpu"), {}
trained = collections.defaultdict(set)                # (scene, object) -> receptacles in training
for suite in sim_tasks.TRAIN_SUITES:
    for t in sim_tasks.TASKS[suite]:
        for o, r in t.steps:
            trained[t.scene, o].add(r)
for suite in sim_tasks.VAL_SUITES:
    for task in sim_tasks.TASKS[suite]:
        eps = sim_tasks.rollout(policy, task.id, sim_tasks.eval_episode_seeds(task, 20, 0))
        for outcome, w in eps:
            near = min(w["dist"], key=w["dist"].get)
            w["nearest"] = ("named" if near == w["named"] else "trained for the object"
                            if near in trained[task.scene, w["object"]] else "other")
        res[task.id] = [{"outcome": o, **w} for o, w in eps]
        held = [w for o, w in eps if o == "still held"]
        print(task.id, collections.Counter(o for o, _ in eps).most_common(),
              "still held, nearest:", collections.Counter(w["nearest"] for w in held).most_common(),
              "cm to named:", sorted(round(100 * w["dist"][w["named"]]) for w in held), flush=True)
Path(out).write_text(json.dumps(res, indent=1))
