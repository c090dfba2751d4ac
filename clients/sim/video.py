"""Episode videos: the camera frame with the route, the target points, the predicted path and the gate's decision
and commentary drawn on it; written as GIF (Pillow) or MP4 (imageio's ffmpeg plugin, if installed).

Pillow and imageio come with the `sim` extra; they are imported inside the functions.
"""

from __future__ import annotations

import textwrap
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

VIDEO_SUFFIXES = (".gif", ".mp4")
VIDEO_SCALE = 0.5  # frames are written at half the camera size (a 1024×512 frame becomes 512×256)


def check_video_path(path: Path) -> None:
    """Refuse early (before driving) a video path that cannot be written."""
    if path.suffix.lower() not in VIDEO_SUFFIXES:
        raise ValueError(f"--video: expected a .gif or .mp4 path, got {path}")
    if path.suffix.lower() == ".mp4":
        try:
            import imageio_ffmpeg  # noqa: F401
        except ImportError:
            raise ValueError("--video: writing .mp4 needs imageio-ffmpeg (pip install imageio-ffmpeg); "
                             "a .gif path needs nothing more") from None


def annotate(frame: np.ndarray, lines: Sequence[str], to_pixels: Callable[[np.ndarray], np.ndarray] | None = None,
             route_world: np.ndarray | None = None, targets_world: np.ndarray | None = None,
             predicted_world: np.ndarray | None = None, language: bool = False) -> np.ndarray:
    """A copy of `frame` (H, W, 3) uint8 with the overlays. `to_pixels` maps world (k, 2) → pixel (k, 2)."""
    from PIL import Image, ImageDraw

    image = Image.fromarray(frame)
    draw = ImageDraw.Draw(image)
    if to_pixels is not None:
        if route_world is not None and len(route_world) > 1:
            draw.line([tuple(p) for p in to_pixels(route_world).tolist()], fill=(80, 200, 255), width=2)
        if predicted_world is not None and len(predicted_world) > 1:
            draw.line([tuple(p) for p in to_pixels(predicted_world).tolist()],
                      fill=(255, 120, 0) if language else (255, 255, 255), width=3)
        if targets_world is not None:
            for x, y in to_pixels(targets_world).tolist():
                draw.ellipse((x - 5, y - 5, x + 5, y + 5), outline=(255, 40, 40), width=3)
    wrapped = [w for line in lines for w in (textwrap.wrap(line, 110) or [""])][:8]
    if wrapped:
        height = 14 * len(wrapped) + 8
        draw.rectangle((0, 0, frame.shape[1], height), fill=(0, 0, 0))
        for i, line in enumerate(wrapped):
            draw.text((6, 4 + 14 * i), line, fill=(255, 230, 120) if (language and i > 0) else (255, 255, 255))
    return np.asarray(image)


def write_video(path: Path, frames: Sequence[np.ndarray], fps: float) -> None:
    """Write `frames` (each (H, W, 3) uint8) at `fps`, downscaled by VIDEO_SCALE."""
    from PIL import Image

    if not frames:
        raise ValueError(f"--video: no frames to write to {path}")
    h, w = frames[0].shape[:2]
    size = (max(int(w * VIDEO_SCALE), 1), max(int(h * VIDEO_SCALE), 1))
    small = [Image.fromarray(f).resize(size, Image.BILINEAR) for f in frames]
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix.lower() == ".gif":
        small[0].save(path, save_all=True, append_images=small[1:], duration=int(1000 / fps), loop=0)
        return
    import imageio.v2 as imageio

    with imageio.get_writer(path, fps=fps, codec="libx264", macro_block_size=1) as writer:
        for image in small:
            writer.append_data(np.asarray(image))
