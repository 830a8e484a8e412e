"""Experiment: is z -> w (the mapping) what keeps the base from learning heads? The first 40 training
heads, N steps from the shipped base with a constant lr 1e-3 (Adam 0.9, 0.99), batch 4, no pose
swap: arm "mapping" is the usual regression from z (the mapping at 100x, as BaseTrainConfig), arm
"codes" gives each head a free w (initialised from the mapping at the frontal pose, 10x lr) instead.
Prints the training-set PSNR (super-resolved, mean over the 160 views) before and after.
Run: .venv/bin/python scripts/base_codes_experiment.py codes|mapping STEPS  (one core; ~13 min for 100)
"""

import json
import sys
import time

import numpy as np
import torch

torch.set_num_threads(1)
from nfe_engine.camera import Camera  # noqa: E402
from nfe_engine.formats.model_file import load_model  # noqa: E402
from nfe_engine.losses.lpips import LPIPS  # noqa: E402
from nfe_engine.training.base import BaseTrainConfig, base_losses, view_targets  # noqa: E402
from nfe_engine.training.loop import param_groups  # noqa: E402

arm = sys.argv[1]
steps = int(sys.argv[2])
H = 40
d = np.load(
    "out/base_data/heads_1000000_100_v4_s128_y40.npz"
)  # the training cache (nfe train base renders it); d = {k: d[k][:H] for k in d.files}
G, _ = load_model("nfe_engine/weights/default_base.safetensors")
G.train().requires_grad_(True)
lp = LPIPS.pretrained().requires_grad_(False)
cfg = BaseTrainConfig()
frontal = torch.from_numpy(Camera.frontal().label()).float()
num_ws = G.backbone.mapping.num_ws
with torch.no_grad():
    z_all = view_targets(d, np.arange(0, H * 4, 4), 32)["z"]
    w0 = G.backbone.mapping(z_all, frontal.expand(H, -1))[:, 0]
codes = torch.nn.Parameter(w0.clone())
current = {"idx": None}
orig = G.backbone.mapping.forward
if arm == "codes":
    G.backbone.mapping.forward = lambda z, c, *a, **k: codes[current["idx"]].unsqueeze(1).repeat(1, num_ws, 1)
    G.backbone.mapping.requires_grad_(False)
    groups = param_groups(G) + [{"params": [codes], "lr_scale": 10.0}]
else:
    groups = param_groups(G, {"backbone.mapping.fc": 100.0})
opt = torch.optim.Adam(groups, lr=1e-3, betas=(0.9, 0.99))
for g in opt.param_groups:
    g["lr"] = 1e-3 * g.get("lr_scale", 1.0)


@torch.no_grad()
def evaluate():
    G.eval()
    mse = []
    for s in range(0, H * 4, 8):
        idx = np.arange(s, s + 8)
        current["idx"] = torch.from_numpy(idx // 4)
        t = view_targets(d, idx, 32)
        ws = G.backbone.mapping(t["z"], frontal.expand(len(idx), -1))
        img = G(ws, t["camera"], jitter=False)["image"].clamp(-1, 1)
        mse.append(((img - t["rgb"]) / 2).square().mean((1, 2, 3)))
    G.train()
    return float((-10 * torch.log10(torch.cat(mse))).mean())


rng = np.random.default_rng(0)
log = {"arm": arm, "steps": steps, "heads": H, "psnr_before": evaluate()}
t0 = time.time()
for step in range(steps):
    idx = rng.integers(0, H * 4, 4)
    current["idx"] = torch.from_numpy(idx // 4)
    t = view_targets(d, idx, 32)
    loss, terms = base_losses(G, t, lp, cfg, t["camera"], update_w_avg=False)
    opt.zero_grad(set_to_none=True)
    loss.backward()
    opt.step()
    if step % 50 == 49:
        print(arm, step + 1, {k: round(v, 4) for k, v in terms.items()}, round(time.time() - t0), flush=True)
log["psnr_after"] = evaluate()
log["minutes"] = round((time.time() - t0) / 60, 1)
print(json.dumps(log))
open(f"out/base_codes_{arm}_{steps}.json", "w").write(json.dumps(log) + "\n")
