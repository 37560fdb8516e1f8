"""Does the place follow the words? Rollouts told, once the object is held, the instruction a
training task uses for the same receptacle.

    python -m experiments.swap --ckpt runs/default/checkpoint.pt --suites val

Every task is rolled out twice on the same episodes: told its own instruction throughout, and
told the swapped-in one once the fingers have been closed for --after steps. A policy that reads
the place from the words succeeds far less often swapped than its own.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import acvla
import sim_tasks


def trained_place_instruction(task: sim_tasks.Task) -> str:
    """The instruction of the first training task of the same scene that places in this
    one-step task's receptacle: words a policy was trained to follow for this place."""
    if len(task.steps) != 1:
        raise ValueError(f"{task.id}: the instruction swap needs a one pick-and-place task")
    for t in sim_tasks.all_tasks(sim_tasks.TRAIN_SUITES):
        if t.scene == task.scene and len(t.steps) == 1 and t.steps[0][1] == task.steps[0][1]:
            return t.instruction
    raise ValueError(f"{task.id}: no training task of scene '{task.scene}' places in "
                     f"{task.steps[0][1]}")


def swap_test(policy: acvla.Policy, suites=sim_tasks.VAL_SUITES, episodes: int = 10,
              swap_after: int = 10, log=print) -> dict:
    """Every task rolled out told its own instruction and told the swapped-in one once the
    object is held, on the same episodes. -> {task id: outcome counts of both}."""
    out = {}
    for task in sim_tasks.all_tasks(suites):
        seeds = sim_tasks.eval_episode_seeds(task, episodes)
        swapped_in, counts = trained_place_instruction(task), {}
        for name, place in (("own", None), ("swapped", swapped_in)):
            outcomes = [o for o, _ in sim_tasks.rollout(policy, task.id, seeds,
                                                        swap_after=swap_after,
                                                        place_instruction=place)]
            counts[name] = {o: outcomes.count(o) for o in sorted(set(outcomes))}
        out[task.id] = {"instruction": task.instruction, "swapped_in": swapped_in, **counts}
        own, sw = (counts[k].get("success", 0) for k in ("own", "swapped"))
        log(f"  {task.id:14s} success {own}/{episodes} own, {sw}/{episodes} swapped   "
            f"own: {counts['own']}   swapped: {counts['swapped']}\n"
            f"  {'':14s} own \"{task.instruction}\" -> swapped in \"{swapped_in}\"")
    return out


def cmd_swap(args) -> int:
    acvla.check(args.after >= 1 and args.episodes >= 1, f"--after {args.after} --episodes "
                f"{args.episodes}", "both must be >= 1")
    policy = acvla.load_policy(args.ckpt, acvla.pick_device(args.device),
                               exec_steps=args.exec_steps)
    print(f"instruction swap after {args.after} closed steps, {args.episodes} episodes per task")
    res = swap_test(policy, sim_tasks.parse_suites(args.suites), args.episodes, args.after)
    if args.out:
        acvla.write_atomic(Path(args.out), json.dumps(
            {"ckpt": str(args.ckpt), "episodes": args.episodes, "swap_after": args.after,
             "tasks": res, "made_by": acvla.provenance()}, indent=1))
    return 0


def build_parser() -> argparse.ArgumentParser:
    q = argparse.ArgumentParser(prog="python -m experiments.swap",
                                description=__doc__.split("\n\n")[0])
    q.add_argument("--ckpt", required=True, help="a checkpoint.pt written by train")
    q.add_argument("--suites", default="val", help="comma list of one-object suites, or val / ood")
    q.add_argument("--episodes", type=int, default=10, help="episodes per task")
    q.add_argument("--after", type=int, default=10, help="swap once the fingers have been closed "
                   "this many steps (so the grasp has settled)")
    q.add_argument("--exec-steps", type=int, default=None, help="actions run per chunk")
    q.add_argument("--out", default=None, help="write the outcome counts as JSON")
    q.add_argument("--device", default="cpu", help="cpu, cuda, ...")
    return q


def main(argv: list[str] | None = None) -> int:
    return acvla.run(cmd_swap, build_parser().parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
