"""Write a copy of a checkpoint trained with results/v3/ema_extra.patch whose EMA is the one of
another decay, so that `python acvla.py eval --ckpt OUT.pt` evaluates it. From the repository root:
    python results/v3/ema_pick.py runs/ema/seed0/checkpoint.pt 0.9995 runs/ema/seed0/ema0.9995.pt
"""
import sys

import torch

src, decay, dst = sys.argv[1], sys.argv[2], sys.argv[3]
ck = torch.load(src, map_location="cpu", weights_only=True)
ck["ema"] = ck.pop("ema_extra")[decay]
ck["train_config"]["ema"] = float(decay)
torch.save(ck, dst)
print(f"{dst}: the EMA of decay {decay} from {src} (step {ck['step']})")
