"""Critical regions of one route: where on a spatial grid the language and direct runs behave differently.

Five channels per grid cell, each |language − direct|:
- speed, acceleration: mean over the mode's frames in the cell (m/s, m/s²);
- heading: angle (rad, 0..π) between the modes' circular-mean yaw in the cell;
  (these three only where both modes have frames in the cell, else 0)
- trajectory spread: fraction of the mode's runs whose track visits the cell (the trajectories part ways);
- infraction kernel: per run of the mode, the sum of Gaussian kernels (σ = infraction_sigma_m) around its
  located infractions, averaged over the mode's result records for the route.
Each channel is divided by its maximum over the grid (an all-zero channel stays zero); the score is the weighted
sum divided by the sum of the weights, so it lies in [0, 1]. Cells with score >= region_threshold form
8-connected regions; the `max_regions` with the highest peak score are kept and grown by `dilate_cells`.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

CHANNELS: tuple[str, ...] = ("speed", "acceleration", "heading", "spread", "infraction")


@dataclass(frozen=True)
class Track:
    """The frames of one run on one route (world frame; NaN positions are ignored)."""

    mode: str  # "language" | "direct" (other modes are ignored here)
    x: np.ndarray  # (T,) metres
    y: np.ndarray  # (T,) metres
    yaw: np.ndarray  # (T,) radians
    speed: np.ndarray  # (T,) m/s
    acceleration: np.ndarray  # (T,) m/s²


@dataclass(frozen=True)
class CriticalRegions:
    origin: tuple[float, float]  # world (x, y) of cell (0, 0)'s lower corner, metres
    cell_size: float  # metres
    channels: dict[str, np.ndarray]  # name → (nx, ny) normalised to [0, 1]
    score: np.ndarray  # (nx, ny) weighted score in [0, 1]
    mask: np.ndarray  # (nx, ny) bool, critical cells after region selection and dilation
    peaks: tuple[float, ...]  # peak score of each kept region, highest first

    def cell_of(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(ix, iy, inside) for world points; `inside` is False off the grid or for NaN positions."""
        x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
        finite = np.isfinite(x) & np.isfinite(y)
        ix = np.floor((np.where(finite, x, 0.0) - self.origin[0]) / self.cell_size).astype(np.int64)
        iy = np.floor((np.where(finite, y, 0.0) - self.origin[1]) / self.cell_size).astype(np.int64)
        nx, ny = self.mask.shape
        inside = finite & (ix >= 0) & (ix < nx) & (iy >= 0) & (iy < ny)
        return np.clip(ix, 0, nx - 1), np.clip(iy, 0, ny - 1), inside

    def contains(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """(N,) bool: the points lie in a critical cell."""
        ix, iy, inside = self.cell_of(x, y)
        return inside & self.mask[ix, iy]


def _grid(tracks: list[Track], cell_size: float, max_cells: int) -> tuple[tuple[float, float], float, tuple[int, int]]:
    xs = np.concatenate([t.x for t in tracks] or [np.zeros(0)])
    ys = np.concatenate([t.y for t in tracks] or [np.zeros(0)])
    ok = np.isfinite(xs) & np.isfinite(ys)
    if not ok.any():
        return (0.0, 0.0), cell_size, (1, 1)
    x0, y0 = math.floor(xs[ok].min() / cell_size) * cell_size, math.floor(ys[ok].min() / cell_size) * cell_size
    extent = max(xs[ok].max() - x0, ys[ok].max() - y0)
    cell = max(cell_size, extent / (max_cells - 1))  # huge extents get coarser cells, never > max_cells per axis
    nx = int((xs[ok].max() - x0) // cell) + 1
    ny = int((ys[ok].max() - y0) // cell) + 1
    return (x0, y0), cell, (nx, ny)


def _regions(score: np.ndarray, threshold: float) -> list[tuple[float, list[tuple[int, int]]]]:
    """8-connected components of score >= threshold as (peak, cells), highest peak first."""
    above = score >= threshold
    seen = np.zeros_like(above)
    found = []
    for start in zip(*np.nonzero(above)):
        if seen[start]:
            continue
        seen[start] = True
        queue, cells = deque([start]), []
        while queue:
            i, j = queue.popleft()
            cells.append((i, j))
            for di in (-1, 0, 1):
                for dj in (-1, 0, 1):
                    a, b = i + di, j + dj
                    if 0 <= a < score.shape[0] and 0 <= b < score.shape[1] and above[a, b] and not seen[a, b]:
                        seen[a, b] = True
                        queue.append((a, b))
        found.append((float(max(score[c] for c in cells)), cells))
    found.sort(key=lambda item: (-item[0], -len(item[1])))
    return found


def _dilate(mask: np.ndarray, cells: int) -> np.ndarray:
    grown = mask.copy()
    for _ in range(cells):
        padded = np.pad(grown, 1)
        grown = np.zeros_like(grown)
        for di in (0, 1, 2):
            for dj in (0, 1, 2):
                grown |= padded[di : di + mask.shape[0], dj : dj + mask.shape[1]]
    return grown


def find_critical_regions(
    tracks: list[Track],
    infractions: dict[str, list[np.ndarray]],
    cfg,  # bluevla.models.toolkit.labels.LabelConfig
) -> CriticalRegions:
    """Grid, channels, score and kept regions of one route.

    tracks: one per (run, route) with recorded frames; infractions: mode → one (k, 2) array of world (x, y)
    infraction locations per result record of that mode on this route (empty arrays for clean records).
    """
    tracks = [t for t in tracks if t.mode in ("language", "direct")]
    origin, cell, (nx, ny) = _grid(tracks, cfg.cell_size_m, cfg.max_cells_per_axis)
    shape = (nx, ny)
    sums = ("n", "speed", "acc", "cos", "sin", "visits")  # per cell: frames, sums of values, runs visiting
    stats = {m: {k: np.zeros(shape) for k in sums} for m in ("language", "direct")}
    runs = {"language": 0, "direct": 0}
    probe = CriticalRegions(origin, cell, {}, np.zeros(shape), np.zeros(shape, bool), ())
    for track in tracks:
        s = stats[track.mode]
        runs[track.mode] += 1
        ix, iy, inside = probe.cell_of(track.x, track.y)
        ix, iy = ix[inside], iy[inside]
        np.add.at(s["n"], (ix, iy), 1.0)
        np.add.at(s["speed"], (ix, iy), np.nan_to_num(track.speed[inside]))
        np.add.at(s["acc"], (ix, iy), np.nan_to_num(track.acceleration[inside]))
        np.add.at(s["cos"], (ix, iy), np.cos(np.nan_to_num(track.yaw[inside])))
        np.add.at(s["sin"], (ix, iy), np.sin(np.nan_to_num(track.yaw[inside])))
        visited = np.zeros(shape, bool)
        visited[ix, iy] = True
        s["visits"] += visited
    lang, direct = stats["language"], stats["direct"]
    both = (lang["n"] > 0) & (direct["n"] > 0)
    safe_l, safe_d = np.maximum(lang["n"], 1.0), np.maximum(direct["n"], 1.0)
    raw = {
        "speed": np.where(both, np.abs(lang["speed"] / safe_l - direct["speed"] / safe_d), 0.0),
        "acceleration": np.where(both, np.abs(lang["acc"] / safe_l - direct["acc"] / safe_d), 0.0),
        "heading": np.where(
            both,
            np.abs(np.arctan2(lang["sin"] * direct["cos"] - lang["cos"] * direct["sin"],
                              lang["cos"] * direct["cos"] + lang["sin"] * direct["sin"])),
            0.0,
        ),
        "spread": np.abs(lang["visits"] / max(runs["language"], 1) - direct["visits"] / max(runs["direct"], 1))
        if runs["language"] and runs["direct"]
        else np.zeros(shape),
    }
    cx = origin[0] + (np.arange(nx) + 0.5) * cell
    cy = origin[1] + (np.arange(ny) + 0.5) * cell
    kernel = {}
    for mode in ("language", "direct"):
        density = np.zeros(shape)
        for locations in infractions.get(mode, []):
            for px, py in np.asarray(locations, dtype=np.float64).reshape(-1, 2):
                d2 = (cx[:, None] - px) ** 2 + (cy[None, :] - py) ** 2
                density += np.exp(-d2 / (2.0 * cfg.infraction_sigma_m**2))
        kernel[mode] = density / max(len(infractions.get(mode, [])), 1)
    raw["infraction"] = np.abs(kernel["language"] - kernel["direct"])
    weights = cfg.channel_weights
    channels = {name: raw[name] / raw[name].max() if raw[name].max() > 0 else raw[name] for name in CHANNELS}
    score = sum(weights[name] * channels[name] for name in CHANNELS) / sum(weights.values())
    kept = _regions(score, cfg.region_threshold)[: cfg.max_regions]
    mask = np.zeros(shape, bool)
    for _peak, cells in kept:
        for c in cells:
            mask[c] = True
    mask = _dilate(mask, cfg.dilate_cells)
    return CriticalRegions(origin, cell, channels, score, mask, tuple(peak for peak, _ in kept))


__all__ = ["CHANNELS", "CriticalRegions", "Track", "find_critical_regions"]
