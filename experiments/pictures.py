"""README's figures as SVG (text), camera frames embedded as PNG.

    python -m experiments.pictures                                   # assets/scenes.svg
    python -m experiments.pictures --ablation results/table2/ablation.json \
        --ckpt runs/table2/default/seed0/checkpoint.pt               # + ablation.svg, filmstrip.svg

A demo's timeline is the ASCII one `python acvla.py align` prints.
"""
from __future__ import annotations

import argparse
import base64
import html
import json
import sys
from pathlib import Path

import numpy as np

import acvla
import sim_tasks

PHASE_COLOURS = {"pick": "#4c78a8", "place": "#e45756", "release": "#f2a541", "other": "#9d9d9d",
                 "open": "#4c78a8", "closed": "#e45756", "gripper": "#555555"}


def svg_document(width: int, height: int, body: list[str]) -> str:
    """An SVG page of width x height px on white, 11 px sans-serif text."""
    return (f'<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height}" '
            f'viewBox="0 0 {width} {height}" font-family="sans-serif" font-size="11">\n'
            f'<rect width="{width}" height="{height}" fill="white"/>\n' + "\n".join(body)
            + "\n</svg>\n")


def svg_text(x: float, y: float, text: str, **style) -> str:
    attrs = "".join(f' {k.replace("_", "-")}="{v}"' for k, v in style.items())
    return f'<text x="{x:.1f}" y="{y:.1f}"{attrs}>{html.escape(str(text))}</text>'


def svg_rect(x: float, y: float, w: float, h: float, fill: str, **style) -> str:
    attrs = "".join(f' {k.replace("_", "-")}="{v}"' for k, v in style.items())
    return f'<rect x="{x:.1f}" y="{y:.1f}" width="{w:.1f}" height="{h:.1f}" fill="{fill}"{attrs}/>'


def svg_image(x: float, y: float, size: float, image: np.ndarray) -> str:
    """An (S, S, 3) uint8 frame drawn size x size px, its pixels kept sharp."""
    data = base64.b64encode(sim_tasks.png_bytes(image)).decode()
    return (f'<image x="{x}" y="{y}" width="{size}" height="{size}" '
            f'href="data:image/png;base64,{data}" style="image-rendering:pixelated"/>')


def picture_scenes(image_size: int = 128, size: int = 128) -> str:
    """Every suite's scene at the start of its first task's first evaluation episode, from both
    cameras, with the task's instruction."""
    body = [svg_text(8, 14, "third-person camera", font_weight="bold"),
            svg_text(size + 16, 14, "wrist camera", font_weight="bold")]
    for row, suite in enumerate(sim_tasks.SUITES):
        task, y = sim_tasks.TASKS[suite][0], 22 + row * (size + 8)
        env = sim_tasks.TaskEnv(task, image_size)
        obs = env.reset(sim_tasks.eval_episode_seeds(task, 1)[0])
        env.close()
        body += [svg_image(8, y, size, obs["third"]), svg_image(size + 16, y, size, obs["wrist"]),
                 svg_text(2 * size + 28, y + 16, f"suite {suite}", font_weight="bold"),
                 svg_text(2 * size + 28, y + 32, f'"{task.instruction}"')]
    return svg_document(2 * size + 470, 30 + len(sim_tasks.SUITES) * (size + 8), body)


def picture_ablation(summary: dict) -> str:
    """Table 2 as grouped bars: success % per row and suite group, whiskers the 95% intervals."""
    rows, bw, gap, x0 = list(summary["rows"].items()), 18, 30, 50
    groups = [g for g in (("in_d", "In-D", "#4c78a8"), ("val", "Val", "#b279a2"),
                          ("spatial_ood", "Spatial-OOD", "#f2a541"), ("goal_ood", "Goal-OOD",
                          "#e45756"), ("ood", "OOD mean", "#54a24b")) if g[0] in rows[0][1]]
    width = x0 + len(rows) * (len(groups) * bw + gap) + 10

    def sy(p):                                 # a success rate in [0, 1] -> y
        return 240 - 190 * p

    body = [svg_text(x0, 16, f"Table 2: success % ({summary['episodes']} episodes per task and "
                     f"seed; each row's seeds under its name)", font_weight="bold")]
    body += [svg_rect(x0 + i * 90, 24, 10, 10, c) for i, (_, _, c) in enumerate(groups)]
    body += [svg_text(x0 + i * 90 + 14, 33, n) for i, (_, n, _) in enumerate(groups)]
    for p in (0, 0.25, 0.5, 0.75, 1):
        body += [f'<line x1="{x0}" x2="{width - 10}" y1="{sy(p)}" y2="{sy(p)}" stroke="#ddd"/>',
                 svg_text(x0 - 6, sy(p) + 4, f"{100 * p:.0f}", text_anchor="end")]
    for i, (row, s) in enumerate(rows):
        xr = x0 + gap / 2 + i * (len(groups) * bw + gap)
        for j, (key, _, colour) in enumerate(groups):
            m, (lo, hi), x = s[key]["mean"], s[key]["ci95"], xr + j * bw + bw / 2 - 1
            whisker = f'<line x1="{x}" x2="{x}" y1="{sy(lo):.1f}" y2="{sy(hi):.1f}" stroke="#000"/>'
            body += [svg_rect(xr + j * bw, sy(m), bw - 2, sy(0) - sy(m), colour), whisker]
        # older summaries (before rows could differ in seeds) hold only "seeds"
        seeds = ",".join(map(str, summary.get("row_seeds", {}).get(row, summary["seeds"])))
        xc = xr + len(groups) * bw / 2
        body += [svg_text(xc, 256, row, text_anchor="middle"),
                 svg_text(xc, 269, f"seeds {seeds}", text_anchor="middle")]
    body.append(svg_text(x0, 287, "whiskers: 95% intervals (Wilson, or Student t over seeds)"))
    return svg_document(max(width, x0 + 90 * len(groups) + 30), 295, body)   # room for the legend


def record_rollout(policy: acvla.Policy, task_id: str, seed: int, after: int = 8) -> tuple[dict, str]:
    """One episode of a policy in the demo format (frames, ee_pose, gripper, actions,
    meta.instruction), so the aligner can cut it, and TaskEnv.outcome()'s name. It runs `after`
    steps past the episode's end: a success ends at the release, which the debounce would drop."""
    env = sim_tasks.TaskEnv(task_id, policy.image_size)
    obs, keys, t_end = env.reset(seed), ("third", "wrist", "ee_pose", "gripper"), None
    policy.reset([seed])
    rec: dict[str, list] = {k: [] for k in (*keys, "actions")}
    while t_end is None or len(rec["actions"]) < t_end + after:
        action = policy.act(obs, env.task.instruction)
        for k in keys:
            rec[k].append(obs[k])
        rec["actions"].append(action)
        obs, _, done = env.step(action)
        if done and t_end is None:
            t_end, outcome = len(rec["actions"]), env.outcome()[0]
    env.close()
    return {**{k: np.stack(v) for k, v in rec.items()},
            "meta": {"instruction": env.task.instruction}}, outcome


def picture_filmstrip(episodes: list[tuple[str, dict, str]], eps: float, frames: int = 8,
                      size: int = 80) -> str:
    """Rollouts (title, record_rollout's demo, outcome) as rows of evenly spaced frames, the
    third-person view above the wrist view, each with its step and the aligner's phase of the
    rollout; a red frame marks the place phase, whose wrist view training hides (sec. 3.3)."""
    body, row_h = [], 2 * size + 58
    for r, (title, demo, outcome) in enumerate(episodes):
        instruction, y = demo["meta"]["instruction"], 8 + r * row_h
        al = acvla.align_demo(demo, acvla.RuleDecomposer().decompose(instruction), eps, acvla.AlignConfig())
        closed = acvla.gripper_closed(demo, acvla.AlignConfig())
        body += [svg_text(8, y + 10, f"{title} -> {outcome}", font_weight="bold"),
                 svg_text(8, y + 24, f'"{instruction}"' + ("" if al.ok else
                          "  (left out by the aligner; the labels show the gripper)"))]
        for i, t in enumerate(np.linspace(0, len(closed) - 1, frames).round().astype(int)):
            x = 8 + i * (size + 6)
            phase = acvla.STEP_PHASES[al.phase[t]] if al.ok else ("closed" if closed[t] else "open")
            body += [svg_image(x, y + 30, size, demo["third"][t]),
                     svg_image(x, y + 32 + size, size, demo["wrist"][t]),
                     svg_text(x, y + 44 + 2 * size, f"t={t} {phase}", fill=PHASE_COLOURS[phase])]
            if phase == "place":
                body.append(svg_rect(x + 1.5, y + 33.5 + size, size - 3, size - 3, "none",
                                     stroke="#e45756", stroke_width=3))
    body += [svg_text(8, 10 + len(episodes) * row_h, "top: third-person view, bottom: wrist "
                      "view; red frame: the place phase, whose wrist view is hidden in training"),
             svg_text(8, 24 + len(episodes) * row_h, "(at inference the policy always sees it); "
                      "phase: the aligner's cut of the rollout itself (eps of the training demos)")]
    return svg_document(8 + frames * (size + 6), 32 + len(episodes) * row_h, body)


def cmd_pictures(args) -> int:
    out, written = Path(args.out), []

    def save(name, svg_text_):
        acvla.write_atomic(out / name, svg_text_)
        written.append(str(out / name))

    save("scenes.svg", picture_scenes(args.image_size))
    if args.ablation:
        save("ablation.svg", picture_ablation(json.loads(Path(args.ablation).read_text())))
    if args.ckpt:
        demos = sim_tasks.load_demo_dir(args.demos)
        subtasks = acvla.decompose_demos(demos, acvla.RuleDecomposer())
        fit = acvla.align_demos(demos, subtasks, acvla.AlignConfig())[1]   # eps of the phases
        policy, strip = acvla.load_policy(args.ckpt, acvla.pick_device(args.device)), []
        for task_id, want_success in ((args.ind_task, True), (args.ood_task, False)):
            task = sim_tasks.get_task(task_id)
            for seed in sim_tasks.eval_episode_seeds(task, args.tries):
                demo, outcome = record_rollout(policy, task_id, seed)
                if outcome == "success" or not want_success:
                    break
            strip.append((f"{task.suite} (episode seed {seed})", demo, outcome))
        save("filmstrip.svg", picture_filmstrip(strip, fit.eps))
    print("wrote " + ", ".join(written))
    return 0


def build_parser() -> argparse.ArgumentParser:
    q = argparse.ArgumentParser(prog="python -m experiments.pictures",
                                description=__doc__.split("\n\n")[0])
    q.add_argument("--out", default="assets", help="folder of the .svg files")
    q.add_argument("--image-size", type=int, default=128, help="px of the scene renders")
    q.add_argument("--ablation", default=None, help="an ablation.json to draw as bars")
    q.add_argument("--ckpt", default=None, help="a checkpoint whose rollouts make the filmstrip")
    q.add_argument("--demos", default="data/demos", help="demos whose eps cuts the filmstrip's "
                   "rollouts into phases")
    q.add_argument("--ind-task", default="spatial/0", help="In-D task of the filmstrip")
    q.add_argument("--ood-task", default="goal_val/0", help="out-of-distribution task of the "
                   "filmstrip (a validation task: the test suites are for final figures only)")
    q.add_argument("--tries", type=int, default=10, help="In-D episodes tried for a success")
    q.add_argument("--device", default="cpu", help="cpu, cuda, ...")
    return q


def main(argv: list[str] | None = None) -> int:
    return acvla.run(cmd_pictures, build_parser().parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
