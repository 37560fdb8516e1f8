"""Does a training's own loss tell how its policy will do? The mean training loss over steps
1000-3000 and 10000-12000 of each default-like run on v3 against its In-D and Val, pooled and
within recipe (each recipe's mean taken out), with the In-D points per 0.01 of loss.
The losses are every run's train_log.jsonl (the mean loss of each 100 steps), kept in
results/v3/train_losses.json. From the repository root:
    python results/v3/loss_reading.py                  # the reading
    python results/v3/loss_reading.py collect OUT.json # gather the logs of runs/ (see RUNS)
"""
import json
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
# recipe (the name of its results/v3/<recipe>_seed<N>_eval.json) -> run folder per seed
RUNS = {"height": {0: "runs/ema/seed0", 1: "runs/ema/seed1", 2: "runs/v3h/raw+sub+mask/seed2",
                   3: "runs/v3h/raw+sub+mask/seed3", 4: "runs/default45/seed4",
                   5: "runs/default45/seed5", 6: "runs/default45/seed6"},
        **{name: {n: f"runs/{folder}/seed{n}" for n in range(7)} for name, folder in [
            ("rephrase0", "reph0"), ("rephrase02", "rephrase02"), ("rephrase", "rephrase"),
            ("rephrase02p", "reph02p"), ("long_full", "long_full"), ("long_sub", "long_sub"),
            ("long_sub34", "long_sub34"), ("lr6e-4", "lr6e4")]}}
SPANS = ((1000, 3000), (10000, 12000))


def collect(out: Path) -> None:
    """Every run of RUNS with a finished 12000-step log -> {recipe: {seed: [loss per 100]}}."""
    if out.exists():
        sys.exit(f"{out}: exists; give a new file")
    got = {}
    for name, seeds in RUNS.items():
        for n, folder in seeds.items():
            log = Path(folder) / "train_log.jsonl"
            rows = [json.loads(x) for x in open(log)] if log.exists() else []
            if rows and rows[-1]["step"] == 12000:
                got.setdefault(name, {})[str(n)] = [round(r["loss"], 6) for r in rows]
    out.write_text(json.dumps(got))
    print(f"{out}: {sum(map(len, got.values()))} runs")


def reading() -> None:
    losses = json.load(open(HERE / "train_losses.json"))
    recipes, seeds_of, x, y = [], [], [], []  # x (runs, spans) mean loss, y (runs, 2) In-D, Val
    for name, seeds in losses.items():
        for n, curve in seeds.items():
            ev = HERE / f"{name}_seed{n}_eval.json"
            if not ev.exists():
                continue
            ev = json.load(open(ev))
            steps = 100 * np.arange(1, len(curve) + 1)
            x.append([np.mean(np.array(curve)[(steps > a) & (steps <= b)]) for a, b in SPANS])
            y.append([100 * ev["in_d"], 100 * ev["val"]])
            recipes.append(name)
            seeds_of.append(n)
    x, y = np.array(x), np.array(y)
    within_x, within_y = x.copy(), y.copy()
    for name in set(recipes):
        i = [j for j, r in enumerate(recipes) if r == name]
        within_x[i] -= x[i].mean(0)
        within_y[i] -= y[i].mean(0)
    print("recipe       seed  loss 1000-3000  loss 10000-12000   In-D    Val")
    for name, n, (lo, hi), (d, v) in zip(recipes, seeds_of, x, y):
        print(f"{name:12s} {n:>4s}  {lo:14.4f}  {hi:16.4f}  {d:5.1f}  {v:5.1f}")
    print(f"{len(x)} trainings of {len(set(recipes))} recipes")
    for label, a, b in (("pooled", x, y), ("within recipe", within_x, within_y)):
        for s, (lo, hi) in enumerate(SPANS):
            r = [np.corrcoef(a[:, s], b[:, k])[0, 1] for k in range(2)]
            slope = np.polyfit(a[:, s], b[:, 0], 1)[0] * 0.01
            print(f"{label:13s} loss over steps {lo}-{hi}: r with In-D {r[0]:+.2f}, with Val "
                  f"{r[1]:+.2f}; In-D {slope:+.1f} points per 0.01 of loss")


if __name__ == "__main__":
    if sys.argv[1:2] == ["collect"] and len(sys.argv) == 3:
        collect(Path(sys.argv[2]))
    elif len(sys.argv) == 1:
        reading()
    else:
        sys.exit("usage: python results/v3/loss_reading.py [collect OUT.json]")
