"""Does encoding the frame as two separate 192x192 tiles hide the gap to the car ahead?

Usage: python reports/measure_tile_gap.py TRAIN_DIR VAL_DIR reports/tile_gap.json [STEPS] (venv's python, repo root;
TRAIN_DIR / VAL_DIR: shards with the expert's decision terms, e.g. the recipe's data/ and val/; ~20 min for 600
steps on 2 cores, ~10 GB of memory for the training shards).

Two small ViTs of the drive preset's vision shape (read from the preset: patch 16, 2 layers x 192, 3 heads, FFN 768)
learn to regress the gap to the nearest car within 60 m (terms' gap_m) from the frame alone: `per_tile` lets a patch
attend only inside its own 192x192 tile, as the preset encodes each tile separately (the ego sits in the left tile
on highway, merge and exit, on the boundary on racetrack); `whole_frame` lets it attend over the 384x192 frame. Same
parameters, data, seed and steps; head: per-token Linear 192 -> 32, flattened, MLP -> gap / 20, L1 loss. Held-out
mean error per scenario against the training median's. docs/drive_model.md quotes the result.
"""
import json
import sys
import time

import numpy as np
import torch
from torch import nn

from bluevla.clients.sim.expert import TERMS
from bluevla.models.config import preset
from bluevla.models.toolkit.drive_data import load_shards
from bluevla.models.toolkit.drive_train import AUX_PRESENT_M

BATCH = 32
DRIVE = preset("drive")  # the vision shape and camera size the towers copy


def frames(data_dir: str, n_max: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Frames with a car within AUX_PRESENT_M (at most n_max, drawn at random), their gaps and scenarios."""
    a = load_shards(data_dir, "world")
    gap = a["terms"][:, TERMS.index("gap_m")]
    keep = np.nonzero(np.isfinite(gap) & (gap < AUX_PRESENT_M))[0]
    if len(keep) > n_max:
        keep = np.sort(np.random.choice(keep, n_max, replace=False))
    return a["images"][keep], gap[keep].astype(np.float32), a["scenario"][keep]


def to_tensor(x: np.ndarray) -> torch.Tensor:
    """(n, H, W, 3) uint8 -> (n, 3, H, W) in [-1, 1]."""
    return torch.from_numpy(x).permute(0, 3, 1, 2).float().div(127.5).sub(1.0)


class GapViT(nn.Module):
    def __init__(self, per_tile: bool) -> None:
        super().__init__()
        v, (h, w) = DRIVE.vision, DRIVE.camera_size
        p, d = v.patch_size, v.hidden_size
        self.embed = nn.Conv2d(3, d, p, p)
        n, cols = (h // p) * (w // p), w // p
        self.pos = nn.Parameter(torch.randn(1, n, d) * 0.02)
        self.layers = nn.ModuleList([nn.TransformerEncoderLayer(d, v.num_heads, v.intermediate_size, 0.0,
                                                                activation="gelu", batch_first=True, norm_first=True)
                                     for _ in range(v.num_layers)])
        tile = (torch.arange(n) % cols >= cols // 2).long()  # 0: left tile, 1: right tile
        blocked = tile[:, None] != tile[None, :] if per_tile else torch.zeros(n, n, dtype=torch.bool)
        self.register_buffer("mask", blocked)
        self.proj = nn.Linear(d, 32)
        self.head = nn.Sequential(nn.Linear(n * 32, 256), nn.GELU(), nn.Linear(256, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        t = self.embed(x).flatten(2).transpose(1, 2) + self.pos
        for layer in self.layers:
            t = layer(t, src_mask=self.mask)
        return self.head(self.proj(t).flatten(1)).squeeze(1)


def fit(per_tile: bool, xt, yt, xv, yv, sv, steps: int) -> dict:
    torch.manual_seed(0)
    net = GapViT(per_tile)
    opt = torch.optim.AdamW(net.parameters(), 5e-4, weight_decay=0.01)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, 5e-4, total_steps=steps, pct_start=0.05)
    rng = np.random.default_rng(0)
    t0 = time.time()
    for s in range(steps):
        i = rng.choice(len(xt), BATCH, replace=False)
        loss = nn.functional.l1_loss(net(to_tensor(xt[i])), torch.from_numpy(yt[i]) / 20)
        opt.zero_grad()
        loss.backward()
        nn.utils.clip_grad_norm_(net.parameters(), 1.0)
        opt.step()
        sched.step()
        if s % 100 == 0:
            print("per_tile" if per_tile else "whole_frame", s, round(loss.item() * 20, 2), flush=True,
                  file=sys.stderr)
    net.eval()
    xv_t = to_tensor(xv)
    with torch.no_grad():
        pred = torch.cat([net(xv_t[k:k + 128]) for k in range(0, len(xv_t), 128)]).numpy() * 20
    err = np.abs(pred - yv)
    return {"mae_m": float(err.mean()), "within_5m": float((err < 5).mean()), "minutes": (time.time() - t0) / 60,
            "by_scenario": {str(sc): float(err[sv == sc].mean()) for sc in np.unique(sv)}}


def main() -> None:
    train_dir, val_dir, out = sys.argv[1:4]
    steps = int(sys.argv[4]) if len(sys.argv) > 4 else 600
    torch.manual_seed(0)
    np.random.seed(0)
    xt, yt, _ = frames(train_dir, 8000)
    xv, yv, sv = frames(val_dir, 3000)
    res = {"train_frames": len(xt), "val_frames": len(xv), "steps": steps, "batch": BATCH,
           "median_baseline_mae_m": float(np.abs(yv - np.median(yt)).mean()),
           "median_baseline_by_scenario": {str(sc): float(np.abs(yv[sv == sc] - np.median(yt)).mean())
                                           for sc in np.unique(sv)}}
    for name, per_tile in (("per_tile", True), ("whole_frame", False)):
        res[name] = fit(per_tile, xt, yt, xv, yv, sv, steps)
        print(name, res[name], flush=True, file=sys.stderr)
    with open(out, "w") as f:
        json.dump(res, f, indent=1)
        f.write("\n")


if __name__ == "__main__":
    main()
