"""World ↔ ego frame for 2-D points: the one place the clients turn map positions into target points and back.

Ego frame (the protocol's): metres, origin at the ego, x forward, **y left**.

World frame: metres, **y down** (highway-env's rendered frame, CARLA's left-handed x east / y south), heading in
radians from +x towards +y. That is clockwise seen from above, so the ego's forward axis is (cos h, sin h) and its
left is (sin h, −cos h): the ego frame is the world frame mirrored, not only rotated. Both simulators share this
convention, so one pair of functions serves both.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


def world_to_ego(points: np.ndarray, ego_xy: Sequence[float] | np.ndarray, heading: float) -> np.ndarray:
    """World points (..., 2) → ego frame (..., 2) float64, for an ego at `ego_xy` (world m) facing `heading` (rad)."""
    d = np.asarray(points, dtype=np.float64) - np.asarray(ego_xy, dtype=np.float64)  # (..., 2)
    c, s = np.cos(heading), np.sin(heading)
    forward = d[..., 0] * c + d[..., 1] * s  # along (cos h, sin h)
    left = d[..., 0] * s - d[..., 1] * c  # along (sin h, −cos h)
    return np.stack([forward, left], axis=-1)


def ego_to_world(points: np.ndarray, ego_xy: Sequence[float] | np.ndarray, heading: float) -> np.ndarray:
    """Ego frame points (..., 2) → world (..., 2) float64; the inverse of `world_to_ego`."""
    p = np.asarray(points, dtype=np.float64)  # (..., 2): forward, left
    origin = np.asarray(ego_xy, dtype=np.float64)
    c, s = np.cos(heading), np.sin(heading)
    x = origin[0] + p[..., 0] * c + p[..., 1] * s
    y = origin[1] + p[..., 0] * s - p[..., 1] * c
    return np.stack([x, y], axis=-1)
