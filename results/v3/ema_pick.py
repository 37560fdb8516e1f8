"""Write a copy of a checkpoint trained with results/v3/ema_extra.patch whose EMA is the one of
another decay, so that `python acvla.py eval --ckpt OUT.pt` evaluates it. From the repository root:
    python results/v3/ema_pick.py runs/ema/seed0/checkpoint.pt 0.9995 runs/ema/seed0/ema0.9995.pt
"""
import sys
from pathlib import Path

import torch

if len(sys.argv) != 4:
    sys.exit("usage: python results/v3/ema_pick.py CKPT DECAY OUT.pt")
src, decay, dst = sys.argv[1], sys.argv[2], sys.argv[3]
if Path(dst).exists():
    sys.exit(f"{dst} exists: not overwritten")
ck = torch.load(src, map_location="cpu", weights_only=True)
if decay not in ck.get("ema_extra", {}):
    sys.exit(f"{src}: no EMA of decay {decay} (has {sorted(ck.get('ema_extra', {}))})")
ck["ema"] = ck.pop("ema_extra")[decay]
ck["train_config"]["ema"] = float(decay)
torch.save(ck, dst)
print(f"{dst}: the EMA of decay {decay} from {src} (step {ck['step']})")
