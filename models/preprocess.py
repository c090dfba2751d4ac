"""Camera frame → pixel tiles, as SimLingo does it: crop the bottom, tile into 448² squares, ImageNet-normalise.

For the 1024×512 front camera: cut int(512·4.8/16) = 153 rows (359 kept), resize to 896×448, two tiles.
Other aspect ratios pick the grid the way InternVL's dynamic tiling does (closest aspect ratio).
"""

from __future__ import annotations

import io
from dataclasses import dataclass

import numpy as np
from PIL import Image

from bluevla.clients.protocol import MAX_IMAGE_SIDE

IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], dtype=np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], dtype=np.float32)


@dataclass(frozen=True)
class Tiles:
    pixels: np.ndarray  # (n_tiles, 3, S, S) float32, normalised
    grid: tuple[int, int]  # (cols, rows)
    cropped_size: tuple[int, int]  # (H, W) after the bottom crop


def is_jpeg(image: np.ndarray | bytes | bytearray | memoryview) -> bool:
    return isinstance(image, (bytes, bytearray, memoryview)) and bytes(image[:3]) == b"\xff\xd8\xff"


def jpeg_round_trip(rgb: np.ndarray, quality: int) -> np.ndarray:
    """The frame as a JPEG file of this quality would give it back (4:2:0 chroma, libjpeg, as OpenCV writes)."""
    buffer = io.BytesIO()
    Image.fromarray(rgb).save(buffer, format="JPEG", quality=quality, subsampling="4:2:0")
    return np.asarray(Image.open(io.BytesIO(buffer.getvalue())).convert("RGB"))


def decode_image(image: np.ndarray | bytes | bytearray | memoryview) -> np.ndarray:
    """RGB uint8 (H, W, 3) from JPEG/PNG bytes (size checked from the header, before decoding); an array
    passes through as it is (its dtype and shape were checked at the wire, or by `Frame`)."""
    if isinstance(image, (bytes, bytearray, memoryview)):
        try:
            with Image.open(io.BytesIO(bytes(image))) as img:
                (width, height), encoding = img.size, img.format
                if max(width, height) <= MAX_IMAGE_SIDE and encoding in ("JPEG", "PNG"):
                    return np.asarray(img.convert("RGB"))
        except MemoryError:
            raise
        except Exception as exc:  # OSError, SyntaxError, ValueError (oversized PNG text chunks), bomb errors, …
            raise ValueError(f"image: bytes do not decode as JPEG or PNG ({exc})") from exc
        if max(width, height) > MAX_IMAGE_SIDE:
            raise ValueError(f"image: {width}×{height} is larger than {MAX_IMAGE_SIDE} px")
        raise ValueError(f"image: encoded as {encoding}, expected JPEG or PNG")
    return image


def choose_grid(width: int, height: int, max_tiles: int, tile: int) -> tuple[int, int]:
    """(cols, rows) with cols·rows ≤ max_tiles whose aspect ratio is closest to the image's (InternVL's rule)."""
    aspect = width / height
    grids = sorted(
        {(c, r) for n in range(1, max_tiles + 1) for c in range(1, n + 1) for r in range(1, n + 1)
         if c * r <= max_tiles},
        key=lambda g: g[0] * g[1],
    )
    best, best_diff = (1, 1), float("inf")
    for cols, rows in grids:
        diff = abs(aspect - cols / rows)
        if diff < best_diff:
            best, best_diff = (cols, rows), diff
        elif diff == best_diff and width * height > 0.5 * tile * tile * cols * rows:
            best = (cols, rows)  # same ratio: more tiles when the image has the pixels for them
    return best


def preprocess(
    image: np.ndarray | bytes,
    *,
    tile: int = 448,
    max_tiles: int = 2,
    crop_bottom_fraction: float = 4.8 / 16,
    jpeg_quality: int | None = None,
) -> Tiles:
    """`jpeg_quality`: round-trip a frame that did not arrive as JPEG through JPEG first (SimLingo's agent)."""
    rgb = decode_image(image)
    if jpeg_quality is not None and not is_jpeg(image):
        rgb = jpeg_round_trip(rgb, jpeg_quality)
    height, width = rgb.shape[:2]
    keep = height - int(height * crop_bottom_fraction)
    cropped = rgb[:keep]  # (keep, W, 3)
    cols, rows = choose_grid(width, keep, max_tiles, tile)
    resized = Image.fromarray(cropped).resize((cols * tile, rows * tile), Image.Resampling.BICUBIC)
    x = np.asarray(resized, dtype=np.float32) * (1.0 / 255.0)  # (rows·S, cols·S, 3)
    x = (x - IMAGENET_MEAN) / IMAGENET_STD
    # (rows, S, cols, S, 3) → (rows, cols, 3, S, S): tiles in reading order, left to right then top to bottom
    x = x.reshape(rows, tile, cols, tile, 3).transpose(0, 2, 4, 1, 3).reshape(rows * cols, 3, tile, tile)
    return Tiles(pixels=np.ascontiguousarray(x), grid=(cols, rows), cropped_size=(keep, width))
