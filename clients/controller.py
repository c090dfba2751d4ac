"""SimLingo's PID controller: predicted `route` and `speed_wps` (ego frame) → steer, throttle, brake.

Logic and gains follow SimLingo's CARLA agent (docs/design.md, "Control"). Inputs are in the protocol's ego
frame: metres, x forward, **y left**. Outputs use CARLA's `VehicleControl` convention:

- `steer` in [-1, 1], **positive = turn right** (CARLA), so a route bending left (y > 0) gives steer < 0.
  highway-env's continuous steering is positive-right too (its y axis points down the frame), so `bluevla sim`
  applies it unchanged; a simulator whose steering is positive-left negates it.
- `throttle` in [0, 1]; 0 whenever `brake` is set.
- `brake` a bool (CARLA takes it as 0.0 / 1.0).

The controller keeps PID state (error windows), so one instance serves one vehicle; `reset()` between episodes.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class ControllerConfig:
    """SimLingo's control constants (CARLA agent at 20 Hz)."""

    brake_speed: float = 0.4  # m/s: below this desired speed, brake
    brake_ratio: float = 1.1  # brake when speed / desired speed exceeds this
    clip_delta: float = 1.0  # m/s: the throttle PID sees clip(desired - speed, 0, clip_delta)
    clip_throttle: float = 1.0  # throttle upper bound
    speed_kp: float = 1.75
    speed_ki: float = 1.0
    speed_kd: float = 2.0
    speed_window: int = 20  # error samples the integral averages over
    turn_kp: float = 3.1184
    turn_ki: float = 0.6406
    turn_kd: float = 1.3783
    turn_window: int = 6
    route_spacing: float = 0.1  # m between resampled route points
    lookahead_scale: float = 0.9755  # lookahead index per km/h
    lookahead_offset: float = 1.9153  # lookahead index at standstill (before clipping)
    lookahead_min: int = 24  # resampled-point index bounds: 2.4 m ... 10.5 m ahead of the ego
    lookahead_max: int = 105


@dataclass(frozen=True)
class Control:
    """One control command (CARLA convention: steer positive = right)."""

    steer: float  # [-1, 1]
    throttle: float  # [0, 1]
    brake: bool
    desired_speed: float  # m/s, from the speed waypoints
    lookahead_index: int  # index into the 0.1 m resampled route
    heading_error_deg: float  # angle to the lookahead point, positive = target to the right


class PID:
    """A windowed PID (SimLingo/TransFuser style): integral = mean of the last `window` errors,
    derivative = difference of the last two errors (per step, not per second)."""

    def __init__(self, kp: float, ki: float, kd: float, window: int) -> None:
        self.kp, self.ki, self.kd = kp, ki, kd
        self._errors: deque[float] = deque([0.0] * window, maxlen=window)

    def step(self, error: float) -> float:
        self._errors.append(float(error))
        integral = float(np.mean(self._errors))
        derivative = self._errors[-1] - self._errors[-2] if len(self._errors) >= 2 else 0.0
        return self.kp * error + self.ki * integral + self.kd * derivative

    def reset(self) -> None:
        window = self._errors.maxlen or 1
        self._errors = deque([0.0] * window, maxlen=window)


def desired_speed(speed_wps: np.ndarray) -> float:
    """m/s: twice the distance between speed waypoints 0 and 2 (0.25 s and 0.75 s: 0.5 s apart)."""
    wps = _check_points(speed_wps, "speed_wps", min_len=3)
    return 2.0 * float(np.linalg.norm(wps[0] - wps[2]))


def resample_route(route: np.ndarray, spacing: float = 0.1) -> np.ndarray:
    """(M, 2): the polyline origin → route[0] → … → route[-1] resampled every `spacing` metres.

    Index i of the result lies i·spacing metres along the path from the ego (the origin), so the lookahead
    index maps to a distance. A degenerate route (all points at the origin) returns just the origin.
    """
    points = _check_points(route, "route", min_len=1)
    path = np.concatenate([np.zeros((1, 2)), points.astype(np.float64)])  # (N+1, 2), from the ego
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)  # (N,)
    arclen = np.concatenate([[0.0], np.cumsum(seg)])  # (N+1,)
    if arclen[-1] <= 1e-9:
        return np.zeros((1, 2))
    keep = np.concatenate([[True], seg > 1e-9])  # drop repeated points so arclen strictly increases
    path, arclen = path[keep], arclen[keep]
    stations = np.arange(0.0, arclen[-1] + 1e-9, spacing)  # (M,)
    return np.stack([np.interp(stations, arclen, path[:, 0]), np.interp(stations, arclen, path[:, 1])], axis=1)


class PIDController:
    """route [20, 2] + speed_wps [10, 2] + current speed → `Control`. State: two PID windows."""

    def __init__(self, config: ControllerConfig | None = None) -> None:
        self.config = config or ControllerConfig()
        c = self.config
        self._speed_pid = PID(c.speed_kp, c.speed_ki, c.speed_kd, c.speed_window)
        self._turn_pid = PID(c.turn_kp, c.turn_ki, c.turn_kd, c.turn_window)

    def reset(self) -> None:
        self._speed_pid.reset()
        self._turn_pid.reset()

    def control(self, route: np.ndarray, speed_wps: np.ndarray, speed: float) -> Control:
        """One step. `speed` is the ego's current speed in m/s (>= 0)."""
        if not np.isfinite(speed) or speed < 0:
            raise ValueError(f"speed: must be a finite number >= 0 m/s, got {speed!r}")
        c = self.config
        target = desired_speed(speed_wps)
        brake = target < c.brake_speed or (speed / target) > c.brake_ratio
        delta = float(np.clip(target - speed, 0.0, c.clip_delta))
        throttle = float(np.clip(self._speed_pid.step(delta), 0.0, c.clip_throttle))
        if brake:
            throttle = 0.0

        dense = resample_route(route, c.route_spacing)  # (M, 2), y left
        index = int(np.clip(c.lookahead_scale * speed * 3.6 + c.lookahead_offset, c.lookahead_min, c.lookahead_max))
        index = min(index, len(dense) - 1)
        x, y_left = dense[index]
        # Heading error towards the lookahead point, positive to the right (CARLA steer sign).
        angle_deg = float(np.degrees(np.arctan2(-y_left, x))) if (x, y_left) != (0.0, 0.0) else 0.0
        steer = float(np.clip(self._turn_pid.step(angle_deg / 90.0), -1.0, 1.0))
        return Control(steer, throttle, bool(brake), target, index, angle_deg)


def _check_points(value: np.ndarray, name: str, min_len: int) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 2 or arr.shape[0] < min_len:
        raise ValueError(f"{name}: expected shape (N>={min_len}, 2), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: contains NaN or inf")
    return arr
