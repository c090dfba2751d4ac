"""Deterministic synthetic camera frames: a road with lane markings and a few vehicles, for calibration,
warm-up and benchmarks (the same seed gives the same frames, so strategies are compared on equal input)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class SyntheticFrame:
    image: np.ndarray  # (512, 1024, 3) uint8 RGB
    speed: float  # m/s
    target_points: np.ndarray  # (2, 2) float32, ego frame metres


def road_image(rng: np.random.Generator, height: int = 512, width: int = 1024) -> np.ndarray:
    img = np.empty((height, width, 3), dtype=np.uint8)
    horizon = int(height * rng.uniform(0.35, 0.5))
    img[:horizon] = rng.integers(90, 200, size=3)  # sky
    img[horizon:] = rng.integers(40, 90, size=3)  # ground
    rows = np.arange(horizon, height)
    t = (rows - horizon) / max(1, height - horizon)  # 0 at the horizon, 1 at the bottom
    centre = width / 2 + rng.uniform(-80, 80) * (1 - t)
    half = 20 + t * width * 0.45
    cols = np.arange(width)
    road = np.abs(cols[None, :] - centre[:, None]) < half[:, None]
    img[horizon:][road] = (95, 95, 100)
    for lane in (-1 / 3, 1 / 3):  # dashed lane markings
        x = (centre + lane * half).astype(int)
        dashed = (rows // 12) % 2 == 0
        for r, c, on in zip(rows, x, dashed):
            if on and 0 <= c < width - 3:
                img[r, c : c + 3] = 230
    for _ in range(int(rng.integers(0, 4))):  # vehicles as boxes
        r = int(rng.integers(horizon + 10, height - 40))
        s = 10 + (r - horizon) // 3
        c = int(rng.integers(0, width - s))
        img[r : r + s // 2, c : c + s] = rng.integers(0, 255, size=3)
    img += rng.integers(0, 8, size=img.shape, dtype=np.uint8)  # sensor noise
    return img


def synthetic_frames(n: int, seed: int = 0) -> list[SyntheticFrame]:
    rng = np.random.default_rng(seed)
    frames = []
    for _ in range(n):
        speed = float(rng.uniform(0.0, 15.0))
        lateral = float(rng.uniform(-3.0, 3.0))
        tp = np.array([[rng.uniform(5, 15), lateral / 2], [rng.uniform(20, 35), lateral]], dtype=np.float32)
        frames.append(SyntheticFrame(road_image(rng), speed, tp))
    return frames
