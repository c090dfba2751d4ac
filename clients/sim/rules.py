"""How a simulated route ends and which infractions it collects: the leaderboard's criteria mapped onto highway-env.

highway-env event → leaderboard record:
- ego `crashed` (highway-env then ends the episode) → `collisions_vehicle` (or `collisions_layout` when the other
  party is a static object), message with the location; status `Failed - Collision` (CARLA would keep driving;
  highway-env cannot).
- off the road, or on a lane of a road the route does not use (more than 1 m from the route's centre line) → the
  route progress made meanwhile, as a percentage of the route completed, in `outside_route_lanes` (penalty
  1 − percent/100), as the leaderboard's `OutsideRouteLanesTest` counts it.
- more than `route_deviation_m` (30 m, the leaderboard's `InRouteTest`) from the route → `route_dev`, status
  `Failed - Agent deviated from the route`.
- slower than 0.1 m/s (the leaderboard's `ActorBlockedTest` speed) for `blocked_s` (20 s; see below) →
  `vehicle_blocked`, status `Failed - Agent got blocked`.
- the route's time limit, or `--max-steps`, reached first → `route_timeout` ("Route timeout."), status
  `Failed - Agent timed out`.
- within `goal_tolerance_m` of the route's end → status `Completed`.
- the service call fails → status `Failed - Agent crashed` (the agent raised).

Route completion is the furthest point of the route reached, in percent (`score_route`).

The blocked rule, in the leaderboard's spirit: it ends a route whose agent has stopped for good, never a wait that
traffic asks for. The leaderboard's 180 s outlasts every route here (their time limits are 25–70 s), so it would
never fire; 10 s ended normal waits at the intersection (a gap in crossing traffic can take that long). 20 s is
several times the privileged expert's longest wait at the intersection (3 s over 30 held-out routes,
docs/simulator.md), and shorter than the time limits of the longer routes (racetrack, roundabout), where it still
ends a stuck agent early. Like the leaderboard's, it counts
standing still, not the reason: an agent behind a wreck is blocked too (envs.py tows wrecks after 2 s).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from bluevla.clients.sim.results import (
    STATUS_BLOCKED,
    STATUS_COLLISION,
    STATUS_COMPLETED,
    STATUS_DEVIATED,
    STATUS_TIMEOUT,
    location,
)
from bluevla.clients.sim.route import Route, RouteProgress


@dataclass(frozen=True)
class Rules:
    route_deviation_m: float = 30.0  # leaderboard InRouteTest offroad_max
    blocked_speed: float = 0.1  # m/s
    blocked_s: float = 20.0  # simulated seconds below blocked_speed before the route is given up
    goal_tolerance_m: float = 2.0  # the route counts as driven when its end is this close
    centre_m: float = 1.0  # closer than this to the route line is in a route lane
    on_route_m: float = 2.5  # on the road and closer than this to the route line is in a route lane


@dataclass(frozen=True)
class EgoSample:
    """What the monitor reads from the simulator after one step."""

    time: float  # simulated seconds since the start
    step: int  # agent step (one model call each)
    xy: np.ndarray  # (2,) world metres
    speed: float  # m/s
    crashed: bool
    on_road: bool  # highway-env's `on_road`: inside its current lane
    edge: tuple[str, str]  # road edge of the current lane
    collided_with: tuple[str, str, int] | None = None  # (kind "vehicle" | "layout", type name, id) when crashed


@dataclass
class RouteMonitor:
    """Per-episode state: progress, infractions, the reason the route ended (None while it runs)."""

    route: Route
    time_limit_s: float
    rules: Rules = field(default_factory=Rules)
    infractions: dict[str, list[str]] = field(default_factory=dict)
    outside_m: float = 0.0  # route metres progressed while outside the route lanes
    status: str | None = None
    end_reason: str | None = None
    progress: RouteProgress = field(init=False)
    _slow_since: float | None = None

    def __post_init__(self) -> None:
        self.progress = RouteProgress(self.route)

    def start(self, xy: np.ndarray) -> None:
        self.progress.update(xy)

    def _add(self, kind: str, message: str) -> None:
        self.infractions.setdefault(kind, []).append(message)

    def update(self, s: EgoSample) -> str | None:
        """Account one step; returns the final status when this step ends the route."""
        xy = np.asarray(s.xy, dtype=np.float64)
        reached = self.progress.best_station
        self.progress.update(xy)
        progressed = self.progress.best_station - reached  # route metres gained this step
        near = self.progress.distance
        # The route line is a lane centre line (joined straight where highway-env's lanes do not meet), so
        # being within `centre_m` of it is in a route lane whatever highway-env's own lane test says.
        on_route_lane = near < self.rules.centre_m or (
            s.on_road and (s.edge in self.route.edges or near < self.rules.on_route_m))
        if not on_route_lane:  # as the leaderboard counts it: route progress made while outside the route lanes
            self.outside_m += progressed
        where = location(xy[0], xy[1])
        if s.crashed:
            kind, type_name, other_id = s.collided_with or ("vehicle", "vehicle.unknown", -1)
            self._add("collisions_layout" if kind == "layout" else "collisions_vehicle",
                      f"Agent collided against object with type={type_name} and id={other_id} at {where} "
                      f"at time={s.time:.3f}s [Agent Step: {s.step}]")
            return self._end(STATUS_COLLISION, "collision")
        if self.progress.best_station >= self.route.length - self.rules.goal_tolerance_m:
            return self._end(STATUS_COMPLETED, "route_completed")
        if self.progress.distance > self.rules.route_deviation_m:
            self._add("route_dev", f"Agent deviated from the route at {where}")
            return self._end(STATUS_DEVIATED, "route_deviation")
        if s.speed < self.rules.blocked_speed:
            self._slow_since = s.time if self._slow_since is None else self._slow_since
            if s.time - self._slow_since >= self.rules.blocked_s:
                self._add("vehicle_blocked", f"Agent got blocked at {where}")
                return self._end(STATUS_BLOCKED, "blocked")
        else:
            self._slow_since = None
        if s.time >= self.time_limit_s - 1e-9:
            return self.timeout("time_limit")
        return None

    def timeout(self, reason: str) -> str:
        """End the route for lack of time (the route's limit, or the user's --max-steps)."""
        self._add("route_timeout", "Route timeout.")
        return self._end(STATUS_TIMEOUT, reason)

    def _end(self, status: str, reason: str) -> str:
        if self.outside_m > 0.0:
            self._add("outside_route_lanes",
                      f"Agent went outside its route lanes for about {round(self.outside_m, 3)} meters "
                      f"({round(self.outside_percent, 2)}% of the completed route)")
        self.status, self.end_reason = status, reason
        return status

    @property
    def outside_percent(self) -> float:
        return 100.0 * self.outside_m / max(self.progress.best_station, 1e-9)
