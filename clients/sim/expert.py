"""Privileged drivers for `bluevla sim`: a planner on the true state, and a constant-speed lane keeper (baseline).

Both drive through the sim's own episode loop (episode.py: its controller, control mapping and outcome rules); only
the model call is replaced. They answer with the service's reply shape (`route` [20, 2], `speed_wps` [10, 2], ego
frame, metres, x forward, y left; `text`, `gate_prob`, `language`, `mode`), so their decisions can also be
recorded as SimLingo-style targets. `begin(env, plan)` hands them the unwrapped highway-env environment and the
route after each reset (episode.py's `on_start`); `infer(obs)` reads the true state from it.

The expert's targets:
- `route`: the route centreline 1..20 m ahead of the ego's projection onto it (back to the centreline from
  wherever the ego is).
- `speed_wps`: an IDM rollout (10 × 0.25 s) along the centreline behind the nearest obstacle: a vehicle ahead in
  the ego's corridor (within `corridor_m` of the route line), or a vehicle whose predicted path (constant speed along
  its own lane route) would meet the ego's if the ego went on (conflicts.py) — crossing traffic at junctions and
  roundabouts, cars beside a lane change — and a curve speed limit, so the rollout brakes in time for bends.

Numpy only: it reads highway-env objects (positions, headings, speeds, lanes) and imports nothing of highway-env.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from bluevla.clients.geometry import world_to_ego
from bluevla.clients.sim.conflicts import Obstacle, find_obstacles
from bluevla.clients.sim.route import LanePiece, Route, route_from_pieces

ROUTE_POINTS = 20  # SimLingo's path: 20 points ...
ROUTE_SPACING_M = 1.0  # ... about 1 m apart
SPEED_WPS = 10  # SimLingo's speed waypoints: 10 positions ...
SPEED_DT_S = 0.25  # ... at 0.25 s steps
ROLLOUT_SUBSTEPS = 5  # IDM integration steps per 0.25 s
LANE_CHANGE_PREVIEW_M = 25.0  # route metres ahead in which a lane change waits for a gap
LET_PASS_M_S = 3.0  # while waiting for a gap, the ego drives this much slower than the vehicle in the way


@dataclass(frozen=True)
class ExpertConfig:
    max_accel: float = 2.0  # m/s², IDM a
    comfort_decel: float = 3.0  # m/s², IDM b
    time_headway_s: float = 1.2  # IDM T
    min_gap_m: float = 3.0  # IDM s0, bumper to bumper
    delta: float = 4.0  # IDM acceleration exponent
    lateral_accel: float = 2.5  # m/s²: curve speed limit sqrt(a / curvature)
    curve_preview_m: float = 60.0  # route metres ahead whose curvature limits the speed now
    corridor_m: float = 2.3  # a vehicle this close (centre) to the route line is in the ego's corridor
    look_ahead_m: float = 60.0  # obstacles further ahead along the route are ignored
    horizon_s: float = 4.0  # conflict prediction horizon
    conflict_m: float = 3.5  # centres this close at the same predicted time would collide (< lane spacing 4 m)
    vehicle_length_m: float = 5.0  # highway-env's vehicles


def reply(route: np.ndarray, speed_wps: np.ndarray, text: str, mode: str) -> dict[str, Any]:
    """The service's reply shape (clients/protocol.py) for a local driver: never language, no gate."""
    return {"route": route.astype(np.float32), "speed_wps": speed_wps.astype(np.float32), "text": text,
            "gate_prob": 0.0, "language": False, "mode": mode}


class _RouteDriver:
    """State shared by both drivers: the env, the route, and the ego's station along it."""

    def __init__(self) -> None:
        self.env: Any = None
        self.route: Route | None = None
        self.reference_speed = 0.0
        self.station = 0.0

    def begin(self, env: Any, plan: Any) -> None:
        """After each reset: the unwrapped env and the episode's RoutePlan."""
        self.env, self.route, self.reference_speed = env, plan.route, float(plan.reference_speed)
        self.station = self.route.project(env.vehicle.position, near=0.0)[0]

    def _pose(self) -> tuple[np.ndarray, float, float]:
        ego = self.env.vehicle
        xy = np.asarray(ego.position, dtype=np.float64)
        self.station = self.route.project(xy, near=self.station)[0]
        return xy, float(ego.heading), max(float(ego.speed), 0.0)

    def _along(self, distances: np.ndarray, xy: np.ndarray, heading: float) -> np.ndarray:
        """(k,) metres along the route from the ego's station → (k, 2) ego-frame points on the centreline."""
        world = np.stack([self.route.point_at(self.station + d) for d in distances])
        return world_to_ego(world, xy, heading)

    def _path(self, xy: np.ndarray, heading: float) -> np.ndarray:
        return self._along(ROUTE_SPACING_M * np.arange(1, ROUTE_POINTS + 1), xy, heading)  # (20, 2)


class LaneKeeper(_RouteDriver):
    """Baseline: the route centreline at a constant speed (`speed` m/s; None: the scenario's reference speed),
    blind to traffic."""

    def __init__(self, speed: float | None = None) -> None:
        super().__init__()
        self.speed = speed

    def infer(self, obs: dict) -> dict[str, Any]:
        xy, heading, _ = self._pose()
        v = self.reference_speed if self.speed is None else float(self.speed)
        wps = self._along(v * SPEED_DT_S * np.arange(1, SPEED_WPS + 1), xy, heading)
        return reply(self._path(xy, heading), wps, f"Keeping the lane at {v:.0f} m/s.", obs.get("mode", "direct"))


class Expert(_RouteDriver):
    """The privileged planner of the module docstring."""

    def __init__(self, config: ExpertConfig | None = None) -> None:
        super().__init__()
        self.config = config or ExpertConfig()
        self._curve_limit: np.ndarray | None = None  # (n,) m/s per route point

    def begin(self, env: Any, plan: Any) -> None:
        super().begin(env, plan)
        self._curve_limit = curve_speed_limit(self.route, self.config.lateral_accel)

    def infer(self, obs: dict) -> dict[str, Any]:
        c = self.config
        xy, heading, v = self._pose()
        route, station, limit = self.route, self.station, self._curve_limit
        cruise = self.reference_speed
        held, blocker_speed = self.held_lane(v)
        if held is not None:  # the route's lane change is not safe yet: follow the ego's lane for this decision
            route, station, limit = held, held.project(xy, near=0.0)[0], curve_speed_limit(held, c.lateral_accel)
            cruise = min(cruise, max(blocker_speed - LET_PASS_M_S, 0.0))  # drop behind it to open the gap
        go = free_speed(route, limit, station + 10.0, cruise, c)
        obstacles = find_obstacles(self.env, route, station, v, go, c)
        distances, why = self.rollout(v, cruise, obstacles, route, station, limit)
        along = ROUTE_SPACING_M * np.arange(1, ROUTE_POINTS + 1)
        path = world_to_ego(np.stack([route.point_at(station + d) for d in along]), xy, heading)  # (20, 2)
        wps = world_to_ego(np.stack([route.point_at(station + d) for d in distances]), xy, heading)  # (10, 2)
        text = commentary(why, v, obstacles)
        if held is not None and why != "obstacle":
            text = f"Waiting for a gap to change lanes at {v:.0f} m/s."
        return reply(path, wps, text, obs.get("mode", "direct"))

    def held_lane(self, v: float) -> tuple[Route | None, float]:
        """The ego's own lane ahead as a route, while the route changes lanes within LANE_CHANGE_PREVIEW_M and a
        vehicle in the lane it changes to is beside the ego or closing in (the gap too small for the speed
        difference), and that vehicle's speed (m/s); (None, inf) when the lane change may go on, or there is none."""
        ego = self.env.vehicle
        lane = ego.lane
        s_e, _ = lane.local_coordinates(ego.position)
        if lane.length - s_e < LANE_CHANGE_PREVIEW_M:  # the lane ends: the change cannot wait
            return None, np.inf
        offsets = np.array([lane.local_coordinates(self.route.point_at(self.station + d))[1]
                            for d in np.linspace(3.0, LANE_CHANGE_PREVIEW_M, 6)])  # m beside the ego's lane
        side = float(offsets[np.argmax(np.abs(offsets))])
        if abs(side) < 1.0:
            return None, np.inf
        for other in self.env.road.vehicles:
            if other is ego:
                continue
            s_o, l_o = lane.local_coordinates(other.position)
            if not (np.sign(l_o) == np.sign(side) and 2.0 < abs(l_o) < 6.0):  # not in the adjacent lane there
                continue
            closing = float(other.speed) - v  # m/s, > 0: it comes up from behind
            rear = self.config.vehicle_length_m + 3.0 + 2.5 * max(closing, 0.0)
            front = self.config.vehicle_length_m + 3.0 + 2.5 * max(-closing, 0.0)
            if -rear < s_o - s_e < front:
                piece = LanePiece(lane, float(s_e), float(min(s_e + 80.0, lane.length)), tuple(ego.lane_index[:2]))
                return route_from_pieces([piece]), float(other.speed)
        return None, np.inf

    def rollout(self, v: float, cruise: float, obstacles: list[Obstacle], route: Route, station: float,
                limit: np.ndarray) -> tuple[np.ndarray, str]:
        """IDM from speed `v` behind the obstacles (each moving on at its own speed) → (10,) metres along the route
        at 0.25 s steps, and what limited the speed at the start ("obstacle", "curve" or "cruise")."""
        c = self.config
        dt = SPEED_DT_S / ROLLOUT_SUBSTEPS
        s, out, why = 0.0, [], None
        gaps = np.array([o.gap_m for o in obstacles]) if obstacles else np.zeros(0)
        speeds = np.array([o.speed for o in obstacles]) if obstacles else np.zeros(0)
        for step in range(SPEED_WPS * ROLLOUT_SUBSTEPS):
            v0 = max(free_speed(route, limit, station + s, cruise, c), 0.5)
            free = 1.0 - (v / v0) ** c.delta
            interaction = 0.0
            if len(gaps):
                gap = np.maximum(gaps - s, 0.1)  # bumper to bumper, metres
                wanted = c.min_gap_m + np.maximum(
                    v * c.time_headway_s + v * (v - speeds) / (2.0 * np.sqrt(c.max_accel * c.comfort_decel)), 0.0)
                interaction = float(np.max((wanted / gap) ** 2))
            accel = c.max_accel * (free - interaction)
            if why is None:
                why = "obstacle" if interaction > max(free, 0.0) and accel < 0.0 else (
                    "curve" if v0 < cruise - 0.5 else "cruise")
            v = max(v + max(accel, -8.0) * dt, 0.0)
            s += v * dt
            gaps = gaps + speeds * dt
            if (step + 1) % ROLLOUT_SUBSTEPS == 0:
                out.append(s)
        return np.asarray(out), why or "cruise"


def free_speed(route: Route, limit: np.ndarray, station: float, cruise: float, c: ExpertConfig) -> float:
    """m/s allowed at `station`: the cruise speed, and every curve ahead (`limit`, m/s per route point) reachable
    from here at comfortable braking."""
    ahead = (route.stations >= station) & (route.stations <= station + c.curve_preview_m)
    if not ahead.any():
        return cruise
    reach = np.sqrt(limit[ahead] ** 2 + 2.0 * c.comfort_decel * (route.stations[ahead] - station))
    return float(min(cruise, reach.min()))


def curve_speed_limit(route: Route, lateral_accel: float) -> np.ndarray:
    """(n,) m/s: sqrt(lateral_accel / curvature) at each route point, curvature from the heading change over ±2 m."""
    d = np.gradient(route.points, axis=0)  # (n, 2)
    heading = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    k = 2  # points each side (1 m apart)
    dh = np.abs(heading[np.minimum(np.arange(len(heading)) + k, len(heading) - 1)]
                - heading[np.maximum(np.arange(len(heading)) - k, 0)])
    ds = np.maximum(route.stations[np.minimum(np.arange(len(heading)) + k, len(heading) - 1)]
                    - route.stations[np.maximum(np.arange(len(heading)) - k, 0)], 1e-6)
    curvature = dh / ds  # 1/m
    return np.sqrt(lateral_accel / np.maximum(curvature, 1e-4))


def commentary(why: str, v: float, obstacles: list[Obstacle]) -> str:
    """SimLingo-style commentary from the privileged state: what the ego does and why."""
    if why == "obstacle" and obstacles:
        o = min(obstacles, key=lambda o: o.gap_m)
        if o.kind == "crossing":
            return f"Yielding to the crossing {o.name}, {o.gap_m:.0f} m ahead."
        return f"Slowing down for the {o.name} ahead, {o.gap_m:.0f} m away."
    if why == "curve":
        return f"Slowing down for the bend at {v:.0f} m/s."
    return f"Keeping the lane at {v:.0f} m/s."
