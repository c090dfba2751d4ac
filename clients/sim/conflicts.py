"""What the privileged expert (expert.py) slows down for: obstacles along its route, from the true traffic state.

Two kinds, both expressed as an obstacle on the route line (a gap ahead of the ego's front and a speed along the
route), so one IDM handles them:
- **leader**: a vehicle whose centre is within `corridor_m` of the route line ahead of the ego (the ego's corridor:
  its own lane, or the lane its route changes to, or a junction's crossing car now standing on the route);
  its speed along the route is its speed times the cosine between its heading and the route's.
- **crossing**: a vehicle outside the corridor whose predicted path (constant speed along its own lane route, over
  `horizon_s`) comes within `conflict_m` of the ego's if the ego went on now (same time ± `TIME_BUFFER_S`), and
  enters the corridor ahead. A vehicle crossing the route there (heading more than ~45° off the route's) is an
  obstacle standing where its path meets the route line: the ego stops before the conflict zone and waits for a gap.
  A vehicle moving along the route there (a car joining the lane, or in the lane a lane change goes to) is followed
  at its own position and speed. The ego does not yield once it
  cannot stop before the zone any more (it is committed: stopping inside the zone would be worse).
- **merging**: a vehicle ahead in the lane next to the ego's corridor, moving along it, whose lane ends (no lane
  goes on from its end) within `look_ahead_m` plus `horizon_s` of its travel: it will change into the ego's lane
  (merge-v0's ramp car, on the acceleration lane), so it is followed as a leader from then on, not first when it
  is already in the corridor, by which time the ego, faster, has ~1.5 s left and must brake at 5 m/s². Only
  while it moves at `MERGE_MIN_SPEED_M_S` or more: one slowing to a stop at its lane end waits for a gap.

Numpy only; reads highway-env vehicles (position, heading, speed, lane_index, route, lane) and the road network's
`position_heading_along_route`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from bluevla.clients.sim.route import Route

TIME_STEP_S = 0.25  # prediction sampling
TIME_BUFFER_S = 0.75  # the ego and the other vehicle must not be at the same place within this many seconds
MAX_BRAKE = 5.0  # m/s², episode.py's BRAKE_DECEL: a zone closer than the stopping distance is committed to
PARALLEL_COS = 0.7  # cos of the heading difference above which a vehicle moves along the route
NEXT_LANE_M = 4.5  # beyond the corridor, this much more lateral distance is the adjacent lane (4 m lanes)
MERGE_MIN_SPEED_M_S = 8.0  # a car on an ending lane slower than this waits there for a gap: the ego goes on past
# it (followed down to a stop, it would stop the ego beside the lane end for ever: neither would give way)
LANE_JOIN_M = 1.0  # a lane goes on from another's end when it starts this close to it
CROSSING_STANDOFF_M = 3.0  # extra gap kept to a crossing vehicle standing on the route: highway-env's traffic
# stops for a car its path passes close to, and would wait for the ego forever


@dataclass(frozen=True)
class Obstacle:
    gap_m: float  # metres along the route from the ego's front to the obstacle's back (or the zone's edge)
    speed: float  # m/s along the route (>= 0)
    kind: str  # "leader" | "crossing"
    name: str = "car"  # for the commentary


def predict_path(network: Any, vehicle: Any, times: np.ndarray) -> np.ndarray:
    """(T, 2) world positions of `vehicle` at `times` (s), at constant speed along its lane route."""
    lane_index = vehicle.lane_index
    route = list(getattr(vehicle, "route", None) or [])
    if not route or route[0][:2] != lane_index[:2]:
        route = [lane_index, *route]
    # explicit lane ids, kept within each edge: highway-env carries the current id onto the next edges and indexes
    # past the end of one with fewer lanes (roundabout entries)
    graph = network.graph
    route = [(a, b, min(lane_index[2] if i is None else i, len(graph[a][b]) - 1)) for a, b, i in route]
    s0 = float(vehicle.lane.local_coordinates(vehicle.position)[0])
    v = max(float(vehicle.speed), 0.0)
    return np.array([network.position_heading_along_route(route, s0 + v * t, 0.0, lane_index)[0] for t in times])


def _onward(network: Any, lane_index: tuple) -> tuple | None:
    """The lane that starts where lane `lane_index` ends (on one of the next edges), or None."""
    lane = network.get_lane(lane_index)
    end = lane.position(lane.length, 0.0)
    for to, lanes in network.graph.get(lane_index[1], {}).items():
        for i, nxt in enumerate(lanes):
            if np.linalg.norm(nxt.position(0.0, 0.0) - end) < LANE_JOIN_M:
                return (lane_index[1], to, i)
    return None


def metres_to_lane_end(network: Any, lane_index: tuple, s: float, within: float) -> float | None:
    """Metres from `s` on lane `lane_index` to where it ends while a lane beside it goes on and the road narrows (an
    acceleration lane: its traffic must change lanes there), following the lanes that go on from its end, if within
    `within` metres; None otherwise (the lane goes on, or the whole road ends there: the map's edge)."""
    remaining = network.get_lane(lane_index).length - s
    while remaining <= within:
        nxt = _onward(network, lane_index)
        if nxt is None:  # an ending lane: the next edges have fewer lanes and one beside it goes on
            a, b, _ = lane_index
            here, after = len(network.graph[a][b]), [len(lanes) for lanes in network.graph.get(b, {}).values()]
            beside = any(_onward(network, (a, b, i)) is not None for i in range(here))
            return max(remaining, 0.0) if beside and after and max(after) < here else None
        lane_index = nxt
        remaining += network.get_lane(lane_index).length
    return None


def route_heading(route: Route, station: float) -> float:
    d = route.point_at(station + 0.5) - route.point_at(station - 0.5)
    return float(np.arctan2(d[1], d[0]))


def go_profile(v: float, go_speed: float, accel: float, times: np.ndarray) -> np.ndarray:
    """(T,) metres the ego covers by `times` if it goes on: accelerating at `accel` to `go_speed` (or holding v)."""
    top = max(go_speed, v)
    t_acc = (top - v) / max(accel, 1e-6)
    return np.where(times <= t_acc, v * times + 0.5 * accel * times ** 2,
                    v * t_acc + 0.5 * accel * t_acc ** 2 + top * (times - t_acc))


def find_obstacles(env: Any, route: Route, station: float, v: float, go_speed: float, c: Any) -> list[Obstacle]:
    """Obstacles for the ego at `station` m along `route`, driving at `v` m/s and able to go at `go_speed` m/s.
    `c` is an ExpertConfig (corridor_m, look_ahead_m, horizon_s, conflict_m, vehicle_length_m, max_accel,
    merging_leaders)."""
    ego = env.vehicle
    length = c.vehicle_length_m
    times = np.arange(0.0, c.horizon_s + 1e-9, TIME_STEP_S)  # (T,)
    ego_path = np.stack([route.point_at(station + d) for d in go_profile(v, go_speed, c.max_accel, times)])  # (T, 2)
    ahead_s = np.arange(station, station + c.look_ahead_m, 1.0)  # (M,) route stations ahead of the ego
    ahead = np.stack([route.point_at(s) for s in ahead_s])  # (M, 2)
    near_in_time = np.abs(times[:, None] - times[None, :]) <= TIME_BUFFER_S  # (T, T)
    stopping_m = v * v / (2.0 * MAX_BRAKE)
    out: list[Obstacle] = []
    for other in env.road.vehicles:
        if other is ego:
            continue
        position = np.asarray(other.position, dtype=np.float64)
        if np.linalg.norm(position - ego.position) > c.look_ahead_m + 30.0:
            continue
        s_o, lateral = route.project(position, near=station, window=(-length, c.look_ahead_m))
        cos = float(np.cos(float(other.heading) - route_heading(route, s_o)))
        v_along = max(float(other.speed) * cos, 0.0)
        if lateral < c.corridor_m:
            if s_o > station:  # behind or beside the ego in its corridor: it is the one to brake
                standoff = 0.0 if abs(cos) >= PARALLEL_COS else CROSSING_STANDOFF_M
                out.append(Obstacle(s_o - station - length - standoff, v_along, "leader"))
            continue
        if (c.merging_leaders and s_o > station and v_along >= MERGE_MIN_SPEED_M_S
                and lateral < c.corridor_m + NEXT_LANE_M and cos >= PARALLEL_COS and metres_to_lane_end(
                env.road.network, other.lane_index, float(other.lane.local_coordinates(position)[0]),
                c.look_ahead_m + v_along * c.horizon_s) is not None):  # merging: its lane ends, ours goes on
            out.append(Obstacle(s_o - station - length, v_along, "leader"))
            continue
        path = predict_path(env.road.network, other, times)  # (T, 2)
        close = np.linalg.norm(ego_path[:, None, :] - path[None, :, :], axis=-1) < c.conflict_m  # (T, T)
        if not (close & near_in_time).any():
            continue
        to_path = np.linalg.norm(ahead[:, None, :] - path[None, :, :], axis=-1)  # (M, T)
        meets = to_path.min(axis=1) < c.corridor_m  # (M,): its path enters the ego's corridor there
        if not meets.any():  # side by side on parallel lanes, or passing: no shared space
            continue
        k = int(np.argmax(meets))
        j = min(int(np.argmin(to_path[k])), len(path) - 2)
        step = path[j + 1] - path[j]
        its_heading = float(np.arctan2(step[1], step[0])) if np.linalg.norm(step) > 1e-3 else float(other.heading)
        if np.cos(its_heading - route_heading(route, float(ahead_s[k]))) >= PARALLEL_COS:
            # joining the ego's lane, or in the lane the ego's route changes to: follow it unless it is behind
            if s_o > station - length:
                out.append(Obstacle(s_o - station - length, v_along, "leader"))
            continue
        gap = float(ahead_s[k] - station - 0.5 * length - 1.0)
        if gap > stopping_m:  # can still stop before the zone; otherwise committed, clear it
            out.append(Obstacle(gap, 0.0, "crossing"))
    return out
