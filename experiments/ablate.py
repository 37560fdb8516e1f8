"""Paper Table 2 (and Table 3, Figure 5): every recipe row trained and evaluated alike.

    python -m experiments.ablate --tiny                       # a smoke run of the whole table
    python -m experiments.ablate --seeds 0,1,2,3 --eval-episodes 20 --jobs 2   # Table 2 (resumable)
    python -m experiments.ablate --rows raw,raw+sub+mask --seeds 0,1   # pick rows, add seeds

Every row trains from the same demos for the same steps with the same seeds and is evaluated on
the same episodes; only the recipe differs. Rows of one seed start from the same initial weights
and, where their recipes draw the same samples (the mask pair), the same batches and noise, so
their differences are paired. Finished models are found on disk and reused, so a run that stops
picks up where it was, and --rows / --seeds add work to a table, which holds every finished
seed of its rows. Each model's results are written beside the table as soon as it is evaluated.
"""
from __future__ import annotations

import argparse
import collections
import functools
import json
import math
import multiprocessing
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import torch

import acvla
import sim_tasks
from acvla import TINY, TrainConfig, check, recipe, write_atomic
from experiments.pictures import picture_ablation
from experiments.probe import PROBE_GROUPS, format_probe_row, probe_attention
from experiments.views import evaluate_views

PAPER = dict(recombine=0.0, rephrase=0.0, subgoal=0.0)   # the paper's recipe: no addition of ours
ABLATION_ROWS = {      # Table 2: row -> TrainConfig overrides of the default
    # the paper's recipe (sec. 4): raw / sub = which samples, mask = on every place-phase sample
    "raw": dict(sub_ratio=0.0, mask_prob=0.0, **PAPER),
    "sub": dict(sub_ratio=1.0, mask_prob=0.0, **PAPER),
    "raw+sub": dict(sub_ratio=0.5, mask_prob=0.0, **PAPER),
    "raw+mask": dict(sub_ratio=0.0, mask_prob=1.0, **PAPER),
    "raw+sub+mask": dict(sub_ratio=0.5, mask_prob=1.0, **PAPER),
    "raw+sub+mask_p0.25": dict(sub_ratio=0.5, mask_prob=0.25, **PAPER),
    # our additions, in order, on top of raw+sub+mask at the default's mask probability
    "+recombine": dict(rephrase=0.0, subgoal=0.0),
    "+rephrase": dict(subgoal=0.0),
    "default": {},                                   # + the subgoal loss
    "raw+subgoal": dict(sub_ratio=0.0, mask_prob=0.0, recombine=0.0, rephrase=0.0),
    "default_train_pairs": dict(recombine_pairs="train"),   # no scored string said in training
}
PAIRED = (("raw+sub", "raw+sub+mask"), ("raw", "raw+mask"))  # same weights, batches and noise
T_975 = (12.71, 4.30, 3.18, 2.78, 2.57, 2.45, 2.36, 2.31, 2.26)  # Student t quantiles, df 1..9


def t_interval(values: list[float]) -> tuple[float, float]:
    """95% Student t interval of the mean of >= 2 values (seeds, or paired differences)."""
    n, m = len(values), float(np.mean(values))
    half = (T_975[n - 2] if n - 2 < len(T_975) else 1.96) * float(np.std(values, ddof=1))
    return m - half / n ** 0.5, m + half / n ** 0.5


def interval95(per_seed: list[float], episodes: int) -> tuple[float, float]:
    """95% interval of a success rate. Several seeds: Student t over the seed means (seed-to-seed
    spread is the larger noise). One seed: Wilson score interval over its `episodes` trials."""
    if len(per_seed) >= 2:
        lo, hi = t_interval(per_seed)
        return max(0.0, lo), min(1.0, hi)
    m, z2 = float(per_seed[0]), 1.96 ** 2
    centre = (m + z2 / (2 * episodes)) / (1 + z2 / episodes)
    half = 1.96 * math.sqrt(m * (1 - m) / episodes + z2 / (4 * episodes ** 2)) / (1 + z2 / episodes)
    return max(0.0, centre - half), min(1.0, centre + half)


def trained_and_evaluated(cfg: TrainConfig, episodes: int, views: str = "both",
                          suites=sim_tasks.SUITES, log=print) -> dict:
    """Train cfg (resuming a partial run, reusing a finished one), then evaluate it on
    evaluation seed 0, so that rows are compared on identical episodes; both are reused when
    their recipe() fingerprint, exec_steps, episodes, views and suites match."""
    ckpt = Path(cfg.out) / "checkpoint.pt"
    path = ckpt.with_name("eval.json" if views == "both" else f"eval_{views}.json")
    res = reusable(path, cfg, episodes, views, suites)
    if res:
        log(f"{cfg.out}: reusing {path.name}")
        return res
    ck = acvla.load_checkpoint(ckpt) if ckpt.exists() else None
    if not (ck and ck["step"] >= cfg.steps and recipe(ck["train_config"]) == recipe(cfg)):
        acvla.train(cfg, resume=True, log=log)
    log(f"evaluating {ckpt} ({views}, {episodes} episodes per task) ...")
    res = evaluate_views(ckpt, views, suites, episodes, cfg.device, cfg.exec_steps, log,
                         train_config=asdict(cfg), format=acvla.CKPT_FORMAT)
    write_atomic(path, json.dumps(res, indent=1))
    return res


def reusable(path: Path, cfg: TrainConfig, episodes: int, views: str, suites) -> dict | None:
    """The evaluation stored at path if it is of cfg's recipe on the same episodes, else None."""
    res = json.loads(path.read_text()) if path.exists() else {}
    same = (res.get("format") == acvla.CKPT_FORMAT and recipe(res["train_config"]) == recipe(cfg)
            and (res["exec_steps"], res["episodes_per_seed"], res["views"], sorted(res["suites"]))
            == (cfg.exec_steps, episodes, views, sorted(suites)))
    return res if same else None


def trained_and_evaluated_args(args: tuple) -> dict:
    """trained_and_evaluated(*args), for a process pool's map."""
    return trained_and_evaluated(*args)


def summarise_row(per_seed: list[dict]) -> dict:
    """evaluate() results of one row, one per seed -> means, per-seed values, 95% intervals."""
    out = {}
    for key, suites in (("in_d", sim_tasks.TRAIN_SUITES), ("spatial_ood", ("spatial_ood",)),
                        ("goal_ood", ("goal_ood",)), ("ood", sim_tasks.OOD_SUITES),
                        ("spatial_val", ("spatial_val",)), ("goal_val", ("goal_val",)),
                        ("val", sim_tasks.VAL_SUITES)):
        vals = [float(np.mean([r["suites"][s]["success"] for s in suites])) for r in per_seed]
        n = per_seed[0]["episodes_per_seed"] * sum(len(sim_tasks.TASKS[s]) for s in suites)
        out[key] = {"mean": float(np.mean(vals)), "per_seed": vals, "ci95": interval95(vals, n)}
    scored = sim_tasks.VAL_SUITES + sim_tasks.OOD_SUITES
    out["pairs"] = {t: float(np.mean([r["suites"][s]["per_task"][t] for r in per_seed]))
                    for s in scored for t in per_seed[0]["suites"][s]["per_task"]}
    failures = collections.Counter()                  # failure kind -> episodes, all seeds
    for r in per_seed:
        for s in scored:
            failures.update(r["suites"][s]["failures"])
    out["failures"] = dict(failures.most_common())
    return out


def paired_difference(a: dict, b: dict, seeds_a: list[int], seeds_b: list[int]) -> dict:
    """Row b minus row a over their common seeds, per suite group: the mean difference, each
    seed's, and a Student t interval over the per-seed differences (None with one seed)."""
    common = sorted(set(seeds_a) & set(seeds_b))
    out = {"seeds": common}
    for key in ("in_d", "val", "ood"):
        diffs = [b[key]["per_seed"][seeds_b.index(s)] - a[key]["per_seed"][seeds_a.index(s)]
                 for s in common]
        out[key] = {"mean": float(np.mean(diffs)), "per_seed": diffs,
                    "ci95": t_interval(diffs) if len(diffs) >= 2 else None}
    return out


def ablation_claims(rows: dict[str, dict]) -> list[tuple[str, bool, str]]:
    """The paper's Table 2 claims, checked on the measured rows: (claim, holds, the numbers)."""
    def m(row, key):
        return 100 * rows[row][key]["mean"]

    claims = []
    if {"raw", "raw+sub+mask"} <= rows.keys():
        gain = m("raw+sub+mask", "ood") - m("raw", "ood")
        claims.append(("raw+sub+mask beats raw on OOD by >= 20 points", gain >= 20,
                       f"{m('raw+sub+mask', 'ood'):.1f} vs {m('raw', 'ood'):.1f} ({gain:+.1f})"))
        d_ind = m("raw+sub+mask", "in_d") - m("raw", "in_d")
        claims.append(("raw+sub+mask loses at most 3 In-D points to raw", d_ind >= -3,
                       f"{m('raw+sub+mask', 'in_d'):.1f} vs {m('raw', 'in_d'):.1f} ({d_ind:+.1f})"))
        lo_best, hi_raw = rows["raw+sub+mask"]["ood"]["ci95"][0], rows["raw"]["ood"]["ci95"][1]
        claims.append(("their OOD 95% intervals are apart", lo_best > hi_raw,
                       f"lower {100 * lo_best:.1f} vs upper {100 * hi_raw:.1f}"))
    for a, b in (("raw", "raw+mask"), ("raw", "raw+sub"), ("raw+sub", "raw+sub+mask")):
        if {a, b} <= rows.keys():
            claims.append((f"OOD: {a} < {b}", m(a, "ood") < m(b, "ood"),
                           f"{m(a, 'ood'):.1f} vs {m(b, 'ood'):.1f}"))
    if {"raw", "sub"} <= rows.keys():
        claims.append(("sub-only collapses In-D (>= 10 points below raw)",
                       m("raw", "in_d") - m("sub", "in_d") >= 10,
                       f"{m('sub', 'in_d'):.1f} vs {m('raw', 'in_d'):.1f}"))
        claims.append(("OOD: raw < sub", m("raw", "ood") < m("sub", "ood"),
                       f"{m('raw', 'ood'):.1f} vs {m('sub', 'ood'):.1f}"))
    return claims


def format_ablation(summary: dict) -> str:
    """ablate's summary -> Markdown: Table 2, its claims, paired differences, Table 3, Figure 5."""
    def cell(s, key):           # intervals on the aggregates only
        (lo, hi), m = s[key]["ci95"], f"{100 * s[key]['mean']:.1f}"
        return f"{m} [{100 * lo:.0f}, {100 * hi:.0f}]" if key in ("in_d", "val", "ood") else m

    lines = [f"Table 2 (success %, mean [95% interval]; {summary['episodes']} episodes per task "
             f"and seed; {summary['steps']} steps, demos {summary['demos']})", "",
             "| Row | Raw | Sub | Mask p | Seeds | In-D | Spatial-Val | Goal-Val | Val | "
             "Spatial-OOD | Goal-OOD | OOD mean | per seed In-D / Val / OOD |", "|---" * 13 + "|"]
    for row, s in summary["rows"].items():
        o = {**asdict(TrainConfig()), **summary["row_config"][row]}
        marks = ["x" if o["sub_ratio"] < 1 else "", "x" if o["sub_ratio"] > 0 else "",
                 f"{o['mask_prob']:g}" if o["mask_prob"] else ""]
        per = "; ".join(" / ".join(f"{100 * s[k]['per_seed'][i]:.0f}" for k in ("in_d", "val",
                                                                              "ood"))
                        for i in range(len(s["in_d"]["per_seed"])))
        cells = [cell(s, k) for k in ("in_d", "spatial_val", "goal_val", "val", "spatial_ood",
                                      "goal_ood", "ood")]
        seeds = ",".join(map(str, summary["row_seeds"][row]))
        lines.append(f"| {row} | {' | '.join(marks)} | {seeds} | {' | '.join(cells)} | {per} |")
    if any("pairs" in s for s in summary["rows"].values()):
        lines += ["", "Per pair (success %, mean over seeds; validation and test pairs 0-4) and "
                  "how the episodes of those suites failed", "",
                  "| Row | Spatial-Val | Goal-Val | Spatial-OOD | Goal-OOD | failures |",
                  "|---|---|---|---|---|---|"]
        for row, s in summary["rows"].items():
            by_suite = [" ".join(f"{100 * v:.0f}" for t, v in s["pairs"].items()
                                 if t.split("/")[0] == suite)
                        for suite in sim_tasks.VAL_SUITES + sim_tasks.OOD_SUITES]
            kinds = ", ".join(f"{k} {n}" for k, n in s["failures"].items())
            lines.append(f"| {row} | {' | '.join(by_suite)} | {kinds} |")
    if summary["claims"]:
        lines += ["", "Paper claims, as measured here:", ""]
        lines += [f"- [{'holds' if ok else 'does not hold'}] {c}: {nums}"
                  for c, ok, nums in summary["claims"]]
    if summary.get("paired"):
        lines += ["", "Paired differences (points; same initial weights, batches and noise):", ""]
        for name, d in summary["paired"].items():
            parts = [f"{k} {100 * d[k]['mean']:+.1f}" + (
                f" [{100 * d[k]['ci95'][0]:+.1f}, {100 * d[k]['ci95'][1]:+.1f}]"
                if d[k]["ci95"] else "") for k in ("in_d", "val", "ood")]
            lines.append(f"- {name}, seeds {','.join(map(str, d['seeds']))}: " + ", ".join(parts))
    if summary.get("views"):
        lines += ["", "Table 3 (camera views at inference, success %, mean over seeds)", "",
                  "| Row | Views | Spatial | Goal | Object | Long |", "|---|---|---|---|---|---|"]
        for row, by_view in summary["views"].items():
            for view, suites in by_view.items():
                lines.append(f"| {row} | {view} | " + " | ".join(
                    f"{100 * suites[k]:.1f}" for k in sim_tasks.TRAIN_SUITES) + " |")
    if summary.get("probe"):
        lines += ["", "Figure 5 (right): mean attention weight per token of the action tokens, "
                  "place phase of validation episodes (x 100)", "",
                  "| Row | " + " | ".join(PROBE_GROUPS) + " | place-phase chunks |",
                  "|---|---|---|---|---|---|"]
        lines += [format_probe_row(row, p) for row, p in summary["probe"].items()]
    return "\n".join(lines)


def ablate(base: TrainConfig, rows=tuple(ABLATION_ROWS), seeds=(0,), episodes: int = 10,
           view_rows=("raw",), probe_episodes: int = 5, root="runs/ablation",
           results="results/table2", jobs: int = 1, log=print) -> dict:
    """Train and evaluate every (row, seed) not already on disk, then the view ablation and the
    attention probe; write RESULTS/ablation.json, .md and .svg after every finished piece of
    work, and each model's results as RESULTS/models/ROW_seedN.json."""
    unknown = [r for r in rows if r not in ABLATION_ROWS]
    check(not unknown, f"--rows {','.join(unknown)}", f"choose from {', '.join(ABLATION_ROWS)}")
    root, results = Path(root), Path(results)
    name = "ablation_tiny" if base.tiny else "ablation"
    summary = {"seeds": list(seeds), "episodes": episodes, "steps": base.steps,
               "demos": base.demos, "rows": {}, "row_seeds": {}, "paired": {}, "views": {},
               "row_config": {r: ABLATION_ROWS[r] for r in rows},
               "probe": {}, "claims": [], "made_by": acvla.provenance()}
    t0 = time.time()

    def row_config(row, seed):
        return replace(base, **ABLATION_ROWS[row], seed=seed, out=str(root / row / f"seed{seed}"))

    def save():
        summary["wall_s"] = round(time.time() - t0)
        write_atomic(results / f"{name}.json", json.dumps(summary, indent=1))
        write_atomic(results / f"{name}.md", format_ablation(summary) + "\n")
        write_atomic(results / f"{name}.svg", picture_ablation(summary))

    work = [(seed, row) for seed in seeds for row in rows]
    # a model whose results file is already in RESULTS/models is not trained again, even where
    # its run folder is gone (another machine): the file holds the recipe it was trained with.
    # The summary holds every such model of these rows, of any seed, not only those of --seeds
    on_disk = {(int(p.stem.rsplit("_seed", 1)[1]), r) for r in rows
               for p in (results / "models").glob(f"{r}_seed*.json")}
    stored = {(s, r): reusable(results / "models" / f"{r}_seed{s}.json", row_config(r, s),
                               episodes, "both", sim_tasks.SUITES)
              for s, r in sorted(on_disk | set(work))}
    todo = [w for w in work if stored[w] is None]
    log(f"== ablation: {len(work)} (row, seed) runs, {len(work) - len(todo)} in {results} "
        f"already, {jobs} at a time")
    calls = [(row_config(row, seed), episodes, "both", sim_tasks.SUITES,
              functools.partial(print, f"[{row} seed {seed}]") if jobs > 1 else log)
             for seed, row in todo]
    pool = None
    if jobs > 1:
        # rows side by side in processes of cores / jobs threads each: on a small CPU that gets
        # more samples/s out of it than one run on every core (results/README.md, speed)
        acvla.ensure_demos(base, log)                 # once, before the runs share the folder
        threads = max(1, torch.get_num_threads() // jobs)
        # not multiprocessing.Pool: a killed worker breaks this pool (map raises), never hangs it
        pool = ProcessPoolExecutor(jobs, multiprocessing.get_context("spawn"),
                                   initializer=torch.set_num_threads, initargs=(threads,))
        runs = pool.map(trained_and_evaluated_args, calls)
    else:
        runs = (trained_and_evaluated(*c) for c in calls)
    per_row: dict[str, dict[int, dict]] = {}             # row -> seed -> evaluate() results
    done = [w for w in stored if stored[w]] + todo      # what is on disk first, then training
    try:
        runs = iter(runs)
        for i, (seed, row) in enumerate(done):
            res = stored[seed, row] or next(runs)
            log(f"== ablation {row}, seed {seed} done [{i + 1}/{len(done)}, "
                f"{time.time() - t0:.0f}s so far]")
            if not stored[seed, row]:
                write_atomic(results / "models" / f"{row}_seed{seed}.json",
                             json.dumps(res, indent=1))
            per_row.setdefault(row, {})[seed] = res
            rows_done = [r for r in ABLATION_ROWS if r in per_row]      # in the paper's order
            summary["row_seeds"] = {r: sorted(per_row[r]) for r in rows_done}
            summary["seeds"] = sorted({s for r in rows_done for s in per_row[r]})
            summary["rows"] = {r: summarise_row([per_row[r][s] for s in summary["row_seeds"][r]])
                               for r in rows_done}
            summary["paired"] = {f"{b} - {a}": paired_difference(
                summary["rows"][a], summary["rows"][b], summary["row_seeds"][a],
                summary["row_seeds"][b]) for a, b in PAIRED if {a, b} <= per_row.keys()}
            summary["claims"] = ablation_claims(summary["rows"])
            save()
    finally:       # done, Ctrl-C, a kill or a dead worker: the others end their step, save, stop
        if pool:
            for worker in multiprocessing.active_children():
                worker.terminate()
            pool.shutdown(cancel_futures=True)
    for row in [r for r in view_rows if r in rows]:
        by_view = {"both": [per_row[row][s] for s in seeds]}
        for view in ("no_third", "no_wrist"):
            by_view[view] = [trained_and_evaluated(row_config(row, s), episodes, view,
                                                   sim_tasks.TRAIN_SUITES, log=log) for s in seeds]
        summary["views"][row] = {v: {k: float(np.mean([r["suites"][k]["success"] for r in rs]))
                                     for k in sim_tasks.TRAIN_SUITES} for v, rs in by_view.items()}
        save()
    for row in [r for r in ("raw", "raw+sub+mask") if r in rows and probe_episodes]:
        ckpts = [row_config(row, s).out + "/checkpoint.pt" for s in seeds]
        summary["probe"][row] = probe_attention(ckpts, sim_tasks.VAL_SUITES, probe_episodes,
                                                base.device, base.exec_steps)
        save()
    log(format_ablation(summary))
    log(f"written to {results / name}.json and .md ({time.time() - t0:.0f}s)")
    return summary


def cmd_ablate(args) -> int:
    base = acvla.config_from_args(TrainConfig, args, **(TINY if args.tiny else {}))
    root = args.root or ("runs/ablation_tiny" if args.tiny else "runs/ablation")
    episodes = args.eval_episodes if args.eval_episodes is not None else 2 if args.tiny else 10
    check(episodes >= 1 and args.jobs >= 1, f"--eval-episodes {episodes} --jobs {args.jobs}",
          "both must be >= 1")
    unknown = [r for r in args.view_rows.split(",") if r and r not in ABLATION_ROWS]
    check(not unknown, f"--view-rows {','.join(unknown)}", f"choose from {', '.join(ABLATION_ROWS)}")
    try:
        ablate(base, [r.strip() for r in args.rows.split(",")],
               acvla.parse_ints(args.seeds, "--seeds"), episodes,
               [r for r in args.view_rows.split(",") if r], args.probe_episodes, root,
               args.results or (root if args.tiny else "results/table2"), args.jobs)
    except BrokenProcessPool:      # a --jobs worker was killed (out of memory, kill -9)
        print("error: a worker process died (out of memory?); the others saved their step; run "
              "the same command to resume", file=sys.stderr)
        return 1
    return 0


def build_parser() -> argparse.ArgumentParser:
    q = argparse.ArgumentParser(prog="python -m experiments.ablate",
                                description=__doc__.split("\n\n")[0])
    q.add_argument("--tiny", action="store_true", help="tiny rows, a smoke run of the whole table")
    q.add_argument("--rows", default=",".join(ABLATION_ROWS), help="comma list of rows")
    q.add_argument("--seeds", default="0", help="comma list of training seeds to run")
    q.add_argument("--eval-episodes", "--episodes", type=int, default=None,
                   help="episodes per task and seed (default 10, tiny 2)")
    q.add_argument("--steps", type=int, default=None, help="training steps of every row")
    q.add_argument("--demos", default=None, help="demo folder shared by every row")
    q.add_argument("--device", default=None, help="auto (cuda -> mps -> cpu), cpu, cuda, ...")
    q.add_argument("--view-rows", default="raw", help="rows also evaluated without each camera "
                   "(Table 3); empty for none")
    q.add_argument("--probe-episodes", type=int, default=5,
                   help="validation episodes per task for the attention probe; 0 = skip")
    q.add_argument("--root", default=None, help="run folders (default runs/ablation[_tiny])")
    q.add_argument("--results", default=None, help="where ablation.json/.md/.svg and models/ go "
                   "(default results/table2; --tiny: the root)")
    q.add_argument("--jobs", type=int, default=1, help="rows trained side by side, each on "
                   "cores / jobs threads (2 on a 2-core CPU: results/README.md, speed)")
    return q


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return acvla.run(cmd_ablate, args)


if __name__ == "__main__":
    sys.exit(main())
