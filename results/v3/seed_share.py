"""How much of the spread of In-D and Val over trials on v3 goes with the training seed: a two-way
decomposition (seed + recipe + rest) of the sums of squares over recipes x seeds 0-3, for recipes
whose seed draws the same initial weights (the same vocabulary), from their evaluation files.
From the repository root:
    python results/v3/seed_share.py
"""
import json
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
GROUPS = {  # recipes with one vocabulary each, so seed N starts from the same weights in each
    "the default and the three Long trials (other batches per seed)":
        ["height", "long_full", "long_sub", "long_sub34"],
    "the two rephrasing trials (the same batches per seed)": ["rephrase", "rephrase02"],
}

for group, recipes in GROUPS.items():
    print(group)
    for key in ("in_d", "val"):
        X = np.array([[100 * json.load(open(HERE / f"{r}_seed{n}_eval.json"))[key]
                       for n in range(4)] for r in recipes])                # (recipes, seeds)
        mean = X.mean()
        ss_seed = len(recipes) * ((X.mean(0) - mean) ** 2).sum()
        ss_recipe = X.shape[1] * ((X.mean(1) - mean) ** 2).sum()
        ss = ((X - mean) ** 2).sum()
        print(f"  {key:5s} seed {ss_seed / ss:.2f}  recipe {ss_recipe / ss:.2f}  rest "
              f"{1 - (ss_seed + ss_recipe) / ss:.2f}   per seed " +
              " / ".join(f"{v:.1f}" for v in X.mean(0)))
