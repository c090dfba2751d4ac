"""Frames for the load test: from a directory, synthesised, or rendered by highway-env (when installed).

Each source gives the same thing: a short list of `LoadFrame`s that the load test cycles through, so every pass
(gate, language, direct) sends exactly the same sequence.
"""

from __future__ import annotations

import importlib.util
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bluevla.clients import synthetic
from bluevla.clients.geometry import world_to_ego
from bluevla.clients.protocol import encode_png

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
SOURCES = ("auto", "sim", "synthetic")


@dataclass(frozen=True)
class LoadFrame:
    image: np.ndarray | bytes  # uint8 (H, W, 3) RGB, or JPEG/PNG bytes sent as they are
    speed: float  # m/s
    target_points: np.ndarray  # (2, 2) float32, ego frame metres, x forward, y left


def frames_from_dir(directory: str | Path, limit: int | None = None) -> list[LoadFrame]:
    """*.png / *.jpg (sent as encoded bytes) and *.npy (uint8 H×W×3) in name order. A sidecar `NAME.json` with
    `speed` and `target_points` sets those; otherwise 5 m/s and targets 10 m and 30 m straight ahead."""
    root = Path(directory)
    if not root.is_dir():
        raise FileNotFoundError(f"--frames-dir: {root} is not a directory")
    files = sorted(p for p in root.iterdir() if p.suffix.lower() in (*IMAGE_SUFFIXES, ".npy"))
    if not files:
        raise FileNotFoundError(f"--frames-dir: no .png/.jpg/.npy frames in {root}")
    frames = []
    for path in files[:limit]:
        if path.suffix.lower() == ".npy":
            image = np.load(path, allow_pickle=False)
            if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
                raise ValueError(f"{path}: expected a uint8 (H, W, 3) RGB array, got {image.dtype} {image.shape}")
        else:
            image = path.read_bytes()
        speed, targets = 5.0, np.array([[10.0, 0.0], [30.0, 0.0]])
        sidecar = path.with_suffix(".json")
        if sidecar.is_file():
            try:
                meta = json.loads(sidecar.read_text())
                speed, targets = float(meta.get("speed", speed)), np.asarray(meta.get("target_points", targets), float)
            except (ValueError, TypeError) as exc:
                raise ValueError(f"{sidecar}: not a JSON object with speed and target_points ({exc})") from exc
            if targets.shape != (2, 2):
                raise ValueError(f"{sidecar}: target_points must be (2, 2), got {targets.shape}")
        frames.append(LoadFrame(image, speed, targets.astype(np.float32)))
    return frames


def synthetic_frames(count: int, image_size: tuple[int, int], seed: int = 0) -> list[LoadFrame]:
    """`count` road-like frames of `image_size` (H, W) from `bluevla.clients.synthetic`, as load-test frames."""
    return [LoadFrame(f.image, f.speed, f.target_points) for f in synthetic.synthetic_frames(count, seed, image_size)]


def sim_available() -> bool:
    return importlib.util.find_spec("highway_env") is not None and importlib.util.find_spec("gymnasium") is not None


def sim_frames(count: int, image_size: tuple[int, int], seed: int = 0) -> list[LoadFrame]:
    """`count` consecutive frames of highway-env's highway-v0 (ego-centred render, offscreen), the ego keeping
    its lane; target points 10 m and 30 m ahead on the ego's lane, in the ego frame."""
    import gymnasium
    import highway_env  # noqa: F401 - registers the environments

    height, width = image_size
    env = gymnasium.make("highway-v0", render_mode="rgb_array", config={
        "offscreen_rendering": True, "screen_width": width, "screen_height": height, "duration": 10 * count})
    try:
        env.reset(seed=seed)
        frames = []
        for _ in range(count):
            env.step(1)  # IDLE in the default meta-action space
            vehicle = env.unwrapped.vehicle
            lane = vehicle.lane
            s, _ = lane.local_coordinates(vehicle.position)
            ahead = np.stack([lane.position(s + 10.0, 0.0), lane.position(s + 30.0, 0.0)])
            targets = world_to_ego(ahead, np.asarray(vehicle.position), float(vehicle.heading)).astype(np.float32)
            frames.append(LoadFrame(np.ascontiguousarray(env.render(), np.uint8), float(vehicle.speed), targets))
        return frames
    finally:
        env.close()


def load_frames(
    *, frames_dir: str | None, source: str, count: int, image_size: tuple[int, int], seed: int
) -> tuple[list[LoadFrame], str]:
    """The frames and a label naming where they came from."""
    if frames_dir:
        return frames_from_dir(frames_dir, limit=count), f"dir:{frames_dir}"
    if source not in SOURCES:
        raise ValueError(f"--source: expected one of {'|'.join(SOURCES)}, got {source!r}")
    if source == "sim" and not sim_available():
        raise ValueError("--source sim: highway-env is not installed (pip install 'bluevla[sim]')")
    if source == "sim" or (source == "auto" and sim_available()):
        return sim_frames(count, image_size, seed), "sim:highway-v0"
    return synthetic_frames(count, image_size, seed), "synthetic"


def as_png(frames: list[LoadFrame]) -> list[LoadFrame]:
    """Arrays → PNG bytes once, up front, so JSON requests do not pay encoding inside the measured latency."""
    return [f if isinstance(f.image, bytes) else LoadFrame(encode_png(f.image), f.speed, f.target_points)
            for f in frames]
