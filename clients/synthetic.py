"""Deterministic synthetic front-camera frames: a road, a dashed centre line and a few vehicles, with speeds and
target points. The one synthesiser: the load test sends these frames, and the models use them for the default
gate's calibration and bench-model (the same seed gives the same frames, so runs and
strategies are compared on equal input).

Pure numpy. Pictures and kinematics draw from separate generators, so speeds and target points of a seed are the
same at every image size.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

CAMERA_HW = (512, 1024)  # (H, W) SimLingo's front camera


@dataclass(frozen=True)
class SyntheticFrame:
    image: np.ndarray  # (H, W, 3) uint8 RGB
    speed: float  # m/s, in [0, 15)
    target_points: np.ndarray  # (2, 2) float32, ego frame metres, x forward, y left


def road_image(rng: np.random.Generator, height: int, width: int) -> np.ndarray:
    """(height, width, 3) uint8: random sky and ground colours and horizon, a road narrowing to the horizon and
    bending left or right, a dashed centre line, 0–3 vehicles as boxes (bigger when nearer), sensor noise."""
    rows = np.arange(height)[:, None]  # (H, 1)
    cols = np.arange(width)[None, :]  # (1, W)
    horizon = int(height * rng.uniform(0.3, 0.55))  # row
    image = np.empty((height, width, 3), np.uint8)
    image[:horizon] = rng.integers(80, 220, size=3)  # sky
    image[horizon:] = rng.integers(30, 110, size=3)  # ground
    depth = np.clip((rows - horizon) / max(height - horizon, 1), 0.0, 1.0)  # (H, 1): 0 at the horizon, 1 at the bottom
    centre = width / 2 + rng.uniform(-0.1, 0.1) * width * (1 - depth) ** 2  # (H, 1) column of the road's centre
    half = 0.02 * width + 0.45 * width * depth  # (H, 1) half-width in pixels
    road = (np.abs(cols - centre) < half) & (rows >= horizon)  # (H, W)
    image[road] = rng.integers(80, 120)
    dashes = road & (np.abs(cols - centre) < 2 + 0.004 * width) & ((rows // 12) % 2 == 0)  # 12-row dashes
    image[dashes] = 235
    for _ in range(int(rng.integers(0, 4))):  # vehicles ahead
        top = int(rng.integers(horizon + 5, max(horizon + 6, height - height // 10)))
        size = 8 + (top - horizon) // 3
        left = int(rng.integers(0, max(1, width - size)))
        image[top:top + size // 2, left:left + size] = rng.integers(0, 256, size=3)
    noise = rng.integers(0, 10, size=image.shape)
    return np.clip(image.astype(np.int16) + noise, 0, 255).astype(np.uint8)


def synthetic_frames(count: int, seed: int = 0, image_size: tuple[int, int] = CAMERA_HW) -> list[SyntheticFrame]:
    """`count` frames of `image_size` (H, W): speeds in [0, 15) m/s, target points 5–15 m and 20–35 m ahead with
    a lateral offset of up to ±3 m (half of it at the first point), so the gate sees varied inputs."""
    height, width = image_size
    pictures = np.random.default_rng(seed)
    kinematics = np.random.default_rng([seed, 1])
    frames = []
    for _ in range(count):
        image = road_image(pictures, height, width)
        speed = float(kinematics.uniform(0.0, 15.0))
        lateral = float(kinematics.uniform(-3.0, 3.0))
        targets = np.array([[kinematics.uniform(5.0, 15.0), lateral / 2], [kinematics.uniform(20.0, 35.0), lateral]],
                           np.float32)
        frames.append(SyntheticFrame(image, speed, targets))
    return frames
