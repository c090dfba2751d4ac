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
- lane changes (the exit route's, along parallel lanes): while a car in the lane the route changes to is beside
  the ego or closing in, it holds its lane (also on the last metres of a road edge whose lane goes straight on:
  only a lane that really ends forces the change) and stops, if it must, where the remaining changes still fit
  before its lane ends for the route; once the route has gone on without it, it changes one lane at a time, on a
  diagonal from where it is, never straight at a route two lanes over.

Numpy only: it reads highway-env objects (positions, headings, speeds, lanes) and imports nothing of highway-env.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from bluevla.clients.geometry import world_to_ego
from bluevla.clients.sim.conflicts import Obstacle, find_obstacles
from bluevla.clients.sim.route import LANE_CHANGE_M_PER_M, LanePiece, Route, route_from_pieces

ROUTE_POINTS = 20  # SimLingo's path: 20 points ...
ROUTE_SPACING_M = 1.0  # ... about 1 m apart
SPEED_WPS = 10  # SimLingo's speed waypoints: 10 positions ...
SPEED_DT_S = 0.25  # ... at 0.25 s steps
ROLLOUT_SUBSTEPS = 5  # IDM integration steps per 0.25 s
LANE_CHANGE_PREVIEW_M = 25.0  # route metres ahead in which a lane change waits for a gap
LET_PASS_M_S = 3.0  # while waiting for a gap, the ego drives this much slower than the vehicle in the way
LANE_END_STOP_M = 5.0  # a waiting lane change stops this far before the last point its remaining changes fit from
STRAIGHT_RAD = 0.02  # heading change along a lane below which it is straight
PATH_AHEAD_M = 80.0  # metres of the ego's own lane (held, or one lane over) the expert plans along
LANE_END = "end of the lane"  # the name of that stop, as an obstacle
PATH_BEHIND_M = 30.0  # ... and behind the ego (so traffic behind it projects behind it)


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
    # Two rules added after the shipped `drive` weights were trained (2026-12-18; docs/drive_model.md): a car ahead
    # in the next lane whose lane ends is followed before it merges (conflicts.py), and a car overlapping the ego
    # lengthwise is named "alongside". Off, the expert labels exactly as it did for the shipped weights' data.
    merging_leaders: bool = True
    name_alongside: bool = True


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
        self.terms: dict[str, float] = {}  # the last decision's `decision_terms` (what its commentary rests on)

    def begin(self, env: Any, plan: Any) -> None:
        super().begin(env, plan)
        self._curve_limit = curve_speed_limit(self.route, self.config.lateral_accel)

    def infer(self, obs: dict) -> dict[str, Any]:
        c = self.config
        xy, heading, v = self._pose()
        route, station, limit = self.route, self.station, self._curve_limit
        cruise = self.reference_speed
        held, blocker_speed = self.held_lane(v)
        waits: list[Obstacle] = []
        if held is not None:  # the route's lane change is not safe yet: follow the ego's lane for this decision
            route, station, limit = held, held.project(xy, near=0.0)[0], curve_speed_limit(held, c.lateral_accel)
            cruise = min(cruise, max(blocker_speed - LET_PASS_M_S, 0.0))  # drop behind it to open the gap
            last = self._last_change_point()
            if last is not None:  # wait there rather than be carried past the point of no return
                waits.append(Obstacle(max(last - 0.5 * c.vehicle_length_m, 0.0), 0.0, "leader", LANE_END))
        else:
            over = self._one_lane_over()
            if over is not None:  # behind the route by a lane or more: change one lane, from where the ego is
                route, station = over, PATH_BEHIND_M
                limit = curve_speed_limit(over, c.lateral_accel)
        go = free_speed(route, limit, station + 10.0, cruise, c)
        obstacles = find_obstacles(self.env, route, station, v, go, c) + waits
        distances, why = self.rollout(v, cruise, obstacles, route, station, limit)
        self.terms = decision_terms(v, cruise, obstacles, route, station, limit, c)
        along = ROUTE_SPACING_M * np.arange(1, ROUTE_POINTS + 1)
        path = world_to_ego(np.stack([route.point_at(station + d) for d in along]), xy, heading)  # (20, 2)
        wps = world_to_ego(np.stack([route.point_at(station + d) for d in distances]), xy, heading)  # (10, 2)
        text = commentary(why, v, obstacles, alongside=c.name_alongside)
        if held is not None and (why != "obstacle" or min(obstacles, key=lambda o: o.gap_m).name == LANE_END):
            text = f"Waiting for a gap to change lanes at {v:.0f} m/s."
        return reply(path, wps, text, obs.get("mode", "direct"))

    def held_lane(self, v: float) -> tuple[Route | None, float]:
        """The ego's own lane as a route (from behind the ego on straight lanes), while the route changes lanes
        within LANE_CHANGE_PREVIEW_M and a vehicle in the lane it changes to is beside the ego or closing in (the
        gap too small for the speed difference), and that vehicle's speed (m/s); (None, inf) when the lane change
        may go on, or there is none."""
        ego = self.env.vehicle
        lane = ego.lane
        s_e, _ = lane.local_coordinates(ego.position)
        if lane.length - s_e < LANE_CHANGE_PREVIEW_M and self._straight_on(ego.lane_index) is None:
            return None, np.inf  # the lane ends (it does not go straight on along the route): the change cannot wait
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
                return self._own_lane(float(s_e)), float(other.speed)
        return None, np.inf

    # -- lane changes along parallel lanes (the exit route's): one lane at a time, never carried past the last
    # point from which the remaining ones still fit

    def _straight_on(self, lane_index: tuple) -> tuple | None:
        """The lane index that continues lane `lane_index` straight ahead on one of the route's edges (starting at
        its end, with its heading, itself straight), or None: the lane ends for the route there."""
        network = self.env.road.network
        lane = network.get_lane(lane_index)
        end, heading = lane.position(lane.length, 0.0), lane.heading_at(lane.length)
        for to, lanes in network.graph.get(lane_index[1], {}).items():
            if (lane_index[1], to) not in self.route.edges:
                continue
            for i, nxt in enumerate(lanes):
                if (np.linalg.norm(nxt.position(0.0, 0.0) - end) < 1.0
                        and abs(_wrap(nxt.heading_at(0.0) - heading)) < STRAIGHT_RAD
                        and abs(_wrap(nxt.heading_at(nxt.length) - heading)) < STRAIGHT_RAD):
                    return (lane_index[1], to, i)
        return None

    def _straight_ahead(self) -> tuple[Any, float, float] | None:
        """(lane, s, l) of the ego when its lane runs straight for PATH_AHEAD_M (continuing straight on route edges),
        so positions beside it can be read in its coordinates; None on curves and before junctions."""
        ego = self.env.vehicle
        lane = ego.lane
        s_e, l_e = lane.local_coordinates(ego.position)
        if abs(_wrap(lane.heading_at(lane.length) - lane.heading_at(s_e))) > STRAIGHT_RAD:
            return None
        if lane.length - s_e < PATH_AHEAD_M and self._straight_on(ego.lane_index) is None:
            return None
        return lane, float(s_e), float(l_e)

    def _own_lane(self, s_e: float) -> Route:
        """The ego's lane around `s_e` as a route: PATH_AHEAD_M ahead where it goes straight on (else to its end),
        from PATH_BEHIND_M behind (straight lanes; else from `s_e`), so that traffic behind the ego projects behind
        it (find_obstacles would otherwise clamp it onto the route's first point and follow it as a leader)."""
        ego = self.env.vehicle
        lane = ego.lane
        straight = self._straight_ahead() is not None
        start = s_e - PATH_BEHIND_M if straight else s_e
        end = s_e + PATH_AHEAD_M if straight else min(s_e + PATH_AHEAD_M, lane.length)
        return route_from_pieces([LanePiece(lane, float(start), float(end), tuple(ego.lane_index[:2]))])

    def _one_lane_over(self) -> Route | None:
        """When the ego is a metre or more off the route beside a straight lane (it waited for a gap and the route
        went on): a path from where the ego is into the adjacent lane towards the route, a LANE_CHANGE_M_PER_M
        diagonal, then along the route where it lies within that lane, else along that lane. None otherwise."""
        here = self._straight_ahead()
        if here is None:
            return None
        lane, s_e, l_e = here
        width = _lane_width(lane, s_e)
        along = np.arange(-PATH_BEHIND_M, PATH_AHEAD_M + 1e-9, 1.0)  # (k,) metres from the ego, behind it too
        beside = np.array([lane.local_coordinates(self.route.point_at(self.station + d))[1] for d in along])
        now = int(PATH_BEHIND_M)  # index of the ego's own station
        if abs(beside[now] - l_e) < 1.0:
            return None
        target = np.clip(beside, -width, width)  # the route, as far as it lies within one lane of the ego's
        span = max(LANE_CHANGE_M_PER_M * abs(float(target[min(now + 30, len(target) - 1)]) - l_e), 6.0)
        lateral = l_e + (target - l_e) * np.clip(along / span, 0.0, 1.0)
        points = np.array([lane.position(s_e + d, float(y)) for d, y in zip(along, lateral)])
        stations = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
        return Route(points=points, stations=stations, edges=self.route.edges)

    def _last_change_point(self) -> float | None:
        """Metres ahead of the ego (along its lane) of the last point from which the route's remaining lane changes
        still fit before the ego's lane ends for the route (LANE_CHANGE_M_PER_M diagonals, LANE_END_STOP_M before);
        None when the lane does not end within reach or the route is in it there."""
        ego = self.env.vehicle
        network = self.env.road.network
        index, lane = ego.lane_index, ego.lane
        remaining = lane.length - lane.local_coordinates(ego.position)[0]
        while remaining < 2.0 * PATH_AHEAD_M:
            nxt = self._straight_on(index)
            if nxt is None:
                break
            index, lane = nxt, network.get_lane(nxt)
            remaining += lane.length
        else:
            return None
        end = lane.position(lane.length, 0.0)
        _, off = self.route.project(end, near=self.station, window=(-10.0, remaining + 60.0))
        changes = round(off / _lane_width(lane, lane.length))
        if changes == 0:
            return None
        return float(remaining - changes * LANE_CHANGE_M_PER_M * _lane_width(lane, lane.length) - LANE_END_STOP_M)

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
                interaction = idm_interaction(v, gaps - s, speeds, c)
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


def _wrap(angle: float) -> float:
    return float((angle + np.pi) % (2.0 * np.pi) - np.pi)


def _lane_width(lane: Any, s: float) -> float:
    width = getattr(lane, "width_at", None)
    return float(width(s)) if width is not None else 4.0


def free_speed(route: Route, limit: np.ndarray, station: float, cruise: float, c: ExpertConfig) -> float:
    """m/s allowed at `station`: the cruise speed, and every curve ahead (`limit`, m/s per route point) reachable
    from here at comfortable braking."""
    ahead, reach = curve_reach(route, limit, station, c)
    if not ahead.any():
        return cruise
    return float(min(cruise, reach.min()))


def curve_reach(route: Route, limit: np.ndarray, station: float, c: ExpertConfig) -> tuple[np.ndarray, np.ndarray]:
    """The route points within the curve preview from `station` (bool mask), and the speed (m/s) at which each one's
    curve limit is still reachable from here at comfortable braking."""
    ahead = (route.stations >= station) & (route.stations <= station + c.curve_preview_m)
    return ahead, np.sqrt(limit[ahead] ** 2 + 2.0 * c.comfort_decel * (route.stations[ahead] - station))


def idm_interaction(v: float, gaps: np.ndarray, speeds: np.ndarray, c: ExpertConfig) -> float:
    """The IDM's interaction term at speed `v` behind obstacles at `gaps` (m, bumper to bumper; at least 0.1 m
    counted) moving at `speeds`: (wanted gap / gap) ** 2 of the most constraining one."""
    wanted = c.min_gap_m + np.maximum(
        v * c.time_headway_s + v * (v - speeds) / (2.0 * np.sqrt(c.max_accel * c.comfort_decel)), 0.0)
    return float(np.max((wanted / np.maximum(gaps, 0.1)) ** 2))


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


TERMS = ("gap_m", "obstacle_speed", "curve_m", "curve_limit", "v0", "cruise", "interaction", "free")


def decision_terms(v: float, cruise: float, obstacles: list[Obstacle], route: Route, station: float,
                   limit: np.ndarray, c: ExpertConfig) -> dict[str, float]:
    """What a decision's reason rests on, at its first rollout step (`TERMS`, NaN where there is none): the nearest
    obstacle's gap (m) and speed (m/s); the curve whose limit binds `free_speed` now, its distance (m) and speed
    limit (m/s, at most 40); the free-road speed `v0` and the cruise speed; the IDM's interaction and free-road
    terms (the "obstacle" reason: interaction above free-road, and braking)."""
    v0 = max(free_speed(route, limit, station, cruise, c), 0.5)
    ahead, reach = curve_reach(route, limit, station, c)
    curve_m = curve_limit = float("nan")
    if ahead.any():  # the route point whose curve limit binds now (free_speed's minimum)
        j = int(np.argmin(reach))
        curve_m, curve_limit = float(route.stations[ahead][j] - station), float(min(limit[ahead][j], 40.0))
    gap = speed = float("nan")
    interaction = 0.0
    if obstacles:
        interaction = idm_interaction(v, np.array([o.gap_m for o in obstacles]),
                                      np.array([o.speed for o in obstacles]), c)
        nearest = min(obstacles, key=lambda o: o.gap_m)
        gap, speed = float(nearest.gap_m), float(nearest.speed)
    return {"gap_m": gap, "obstacle_speed": speed, "curve_m": curve_m, "curve_limit": curve_limit, "v0": float(v0),
            "cruise": float(cruise), "interaction": interaction, "free": float(1.0 - (v / v0) ** c.delta)}


def commentary(why: str, v: float, obstacles: list[Obstacle], *, alongside: bool = True) -> str:
    """SimLingo-style commentary from the privileged state: what the ego does and why."""
    if why == "obstacle" and obstacles:
        o = min(obstacles, key=lambda o: o.gap_m)
        if o.kind == "crossing":
            return f"Yielding to the crossing {o.name}, {o.gap_m:.0f} m ahead."
        if alongside and o.gap_m < 0.5:  # it overlaps the ego lengthwise (a ramp or next-lane car), not "-5 m away"
            return f"Slowing down for the {o.name} alongside."
        return f"Slowing down for the {o.name} ahead, {o.gap_m:.0f} m away."
    if why == "curve":
        return f"Slowing down for the bend at {v:.0f} m/s."
    return f"Keeping the lane at {v:.0f} m/s."
