"""highway-env scenarios for `bluevla sim`: which environment, its config per episode, and the route the ego drives.

An episode index picks a route (a lane sequence, a destination, a start lane); the run seed picks the traffic.
So `(scenario, episode)` names the same route in every mode and seed: `RouteScenario_<scenario>_<episode>`.

The environments are highway-env's, built by envs.py: one env step per physics tick, intersection spawning on the
simulated clock, traffic wrecks towed, and merge/roundabout made to accept continuous actions.
Left out: `two-way-v0` and `u-turn-v0` (their scene code needs the discrete-action vehicle's `target_speeds`),
`lane-keeping-v0` (no `render_mode`), `parking-v0` (a goal-conditioned parking lot without lanes to route on).

highway-env is the `sim` extra: it is imported inside the functions that need it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from bluevla.clients.sim.route import LANE_CHANGE_M_PER_M, LanePiece, Route, route_from_pieces, truncated

POLICY_HZ = 5  # decisions per simulated second (SimLingo runs 20 Hz; each decision here costs a model call)
SIMULATION_HZ = 15  # highway-env's default physics rate


@dataclass(frozen=True)
class RoutePlan:
    route: Route
    scenario_type: str  # e.g. "NonSignalizedJunctionLeftTurn"; the record's scenario_name is f"{type}_{episode}"
    reference_speed: float  # m/s the route is meant to be driven at (sets the time limit)


@dataclass(frozen=True)
class Scenario:
    name: str  # CLI name
    env_id: str  # highway-env environment id
    description: str
    config: dict[str, Any] = field(default_factory=dict)  # env config on top of the env's defaults
    episode_config: Callable[[int], dict[str, Any]] = lambda episode: {}
    plan: Callable[[Any, int], RoutePlan] | None = None  # (unwrapped env after reset, episode) → route
    patch_rewards: bool = False  # merge/roundabout: see envs.py


# ---------------------------------------------------------------- lane sequences


def _lanes(network: Any, edge: tuple[str, str]) -> list[Any]:
    return list(network.graph[edge[0]][edge[1]])


def plan_lane_ids(network: Any, edges: list[tuple[str, str]], first_lane: int | None) -> list[int]:
    """One lane id per edge, chosen so consecutive lanes meet: the sequence minimising the sum of squared gaps
    between a lane's end and the next lane's start (squared, so several small lane changes beat one big jump).
    `first_lane` pins the first edge (the ego's start lane)."""
    costs: list[np.ndarray] = []  # per edge: best cost to reach each of its lanes
    back: list[np.ndarray] = []
    first = _lanes(network, edges[0])
    cost0 = np.zeros(len(first))
    if first_lane is not None:
        cost0 = np.full(len(first), np.inf)
        cost0[min(first_lane, len(first) - 1)] = 0.0
    costs.append(cost0)
    for prev_edge, edge in zip(edges, edges[1:]):
        prev, cur = _lanes(network, prev_edge), _lanes(network, edge)
        ends = np.array([lane.position(lane.length, 0.0) for lane in prev])  # (p, 2)
        starts = np.array([lane.position(0.0, 0.0) for lane in cur])  # (c, 2)
        gap2 = ((ends[:, None, :] - starts[None, :, :]) ** 2).sum(-1)  # (p, c)
        total = costs[-1][:, None] + gap2
        back.append(np.argmin(total, axis=0))
        costs.append(total.min(axis=0))
    ids = [int(np.argmin(costs[-1]))]
    for pointers in reversed(back):
        ids.append(int(pointers[ids[-1]]))
    return ids[::-1]


def pieces_along(network: Any, edges: list[tuple[str, str]], first_lane: int | None, start: float,
                 end: float | None = None) -> list[LanePiece]:
    """Lane pieces over `edges`: from `start` m on the first edge's lane to `end` m on the last (None: its end)."""
    ids = plan_lane_ids(network, edges, first_lane)
    pieces = []
    for i, (edge, lane_id) in enumerate(zip(edges, ids)):
        lane = network.get_lane((edge[0], edge[1], lane_id))
        lo = start if i == 0 else 0.0
        hi = end if (i == len(edges) - 1 and end is not None) else lane.length
        pieces.append(LanePiece(lane, float(lo), float(min(hi, lane.length)), edge))
    return pieces


def _path_edges(network: Any, start_node: str, goal_node: str) -> list[tuple[str, str]]:
    nodes = network.shortest_path(start_node, goal_node)
    if len(nodes) < 2:
        raise ValueError(f"route: no road from {start_node!r} to {goal_node!r}")
    return list(zip(nodes, nodes[1:]))


def _ego_start(env: Any) -> tuple[tuple[str, str], int, float]:
    ego = env.vehicle
    lane_from, lane_to, lane_id = ego.lane_index
    s, _ = ego.lane.local_coordinates(ego.position)
    return (lane_from, lane_to), int(lane_id), float(s)


# ---------------------------------------------------------------- per-scenario routes

HIGHWAY_ROUTE_M = 300.0
EXIT_LANE_M = 60.0  # metres of the exit ramp the route includes
EXIT_LEAD_M = 20.0  # metres in the start lane before the exit route's first lane change begins
EXIT_TAIL_M = 20.0  # metres in the exit lane before the ramp
INTERSECTION_EXIT_M = 25.0  # highway-env's "arrived" distance on the outgoing lane
ROUNDABOUT_EXIT_M = 30.0
MERGE_GOAL_X = 365.0  # merge-v0 ends the episode at x > 370
RACETRACK_ROUTE_M = 300.0


def _plan_highway(env: Any, episode: int) -> RoutePlan:
    edge, lane_id, s = _ego_start(env)
    pieces = [LanePiece(env.road.network.get_lane((*edge, lane_id)), s, s + HIGHWAY_ROUTE_M, edge)]
    return RoutePlan(route_from_pieces(pieces), "HighwayCruise", 25.0)


def spread_lane_changes(network: Any, edges: list[tuple[str, str]], first_lane: int, last_lane: int, start: float,
                        lead_m: float, tail_m: float) -> list[LanePiece]:
    """Lane pieces over consecutive straight edges of one road whose lane k continues lane k (a motorway), from
    `start` m on the first edge's `first_lane` to the end of the last edge's `last_lane`, changing one lane at a
    time: the lane changes end at evenly spaced points from `lead_m` + one change past the start to `tail_m` before
    the end (each a LANE_CHANGE_M_PER_M diagonal of route.py), never before the edge where the new lane begins."""
    lane_width = float(np.linalg.norm(network.get_lane((*edges[0], 0)).position(0.0, 0.0)
                                      - network.get_lane((*edges[0], min(1, len(_lanes(network, edges[0])) - 1)))
                                      .position(0.0, 0.0))) or 4.0
    change_m = LANE_CHANGE_M_PER_M * lane_width
    bounds = np.concatenate([[0.0], np.cumsum([network.get_lane((*e, 0)).length for e in edges])])  # (E + 1,)
    step = 1 if last_lane >= first_lane else -1
    targets = list(range(first_lane + step, last_lane + step, step))  # the lane each change goes to
    ends = np.linspace(start + lead_m + change_m, bounds[-1] - tail_m, len(targets)) if targets else np.zeros(0)
    previous = start + lead_m
    for k, lane_id in enumerate(targets):  # a change ends no earlier than its lane exists one change long
        first_edge = next(i for i, e in enumerate(edges) if lane_id < len(_lanes(network, e)))
        ends[k] = max(ends[k], bounds[first_edge] + change_m, previous + change_m)
        previous = ends[k]
    if len(ends) and ends[-1] > bounds[-1] + 1e-6:
        raise ValueError(f"route: {len(ends)} lane changes do not fit between {start:.0f} m and {bounds[-1]:.0f} m")
    pieces, lane_id, k = [], first_lane, 0
    for i, edge in enumerate(edges):
        pos = max(start, bounds[i])
        while k < len(ends) and ends[k] <= bounds[i + 1]:
            pieces.append(LanePiece(network.get_lane((*edge, lane_id)), pos - bounds[i], ends[k] - bounds[i], edge))
            lane_id, pos, k = targets[k], ends[k], k + 1
        pieces.append(LanePiece(network.get_lane((*edge, lane_id)), pos - bounds[i], bounds[i + 1] - bounds[i], edge))
    return pieces


def _plan_exit(env: Any, episode: int) -> RoutePlan:
    """The motorway to the exit lane one lane at a time, lane changes evenly spread from the start to the ramp (so
    each can wait for a gap), then EXIT_LANE_M of the ramp."""
    edge, lane_id, s = _ego_start(env)
    network = env.road.network
    edges = [edge] + _path_edges(network, edge[1], "exit")
    ramp_lane = network.get_lane((*edges[-1], 0))
    ends = [lane.position(lane.length, 0.0) for lane in _lanes(network, edges[-2])]
    exit_lane = int(np.argmin([np.linalg.norm(e - ramp_lane.position(0.0, 0.0)) for e in ends]))  # meets the ramp
    pieces = spread_lane_changes(network, edges[:-1], lane_id, exit_lane, s, EXIT_LEAD_M, EXIT_TAIL_M)
    ramp = LanePiece(ramp_lane, 0.0, EXIT_LANE_M, edges[-1])
    return RoutePlan(route_from_pieces([*pieces, ramp]), "HighwayExit", 20.0)


# Scenario types take Bench2Drive's names where the highway-env scene is that scenario (so `analyze results`
# scores them in its ability lists): HighwayExit, HighwayCutIn (merge-v0's on-ramp traffic cutting in),
# NonSignalizedJunctionLeftTurn / RightTurn. The others have no Bench2Drive counterpart and keep their own names.
INTERSECTION_TURNS = {"o1": "NonSignalizedJunctionLeftTurn", "o2": "NonSignalizedJunctionStraight",
                      "o3": "NonSignalizedJunctionRightTurn"}


def _intersection_destination(episode: int) -> str:
    return ("o1", "o2", "o3")[episode % 3]


def _plan_intersection(env: Any, episode: int) -> RoutePlan:
    edge, lane_id, s = _ego_start(env)
    network = env.road.network
    destination = _intersection_destination(episode)
    edges = [edge] + _path_edges(network, edge[1], destination)
    pieces = pieces_along(network, edges, lane_id, s, INTERSECTION_EXIT_M)
    return RoutePlan(route_from_pieces(pieces), INTERSECTION_TURNS[destination], 9.0)


ROUNDABOUT_EXITS = (("exs", "exr", "RoundaboutFirstExit"), ("nxs", "nxr", "RoundaboutSecondExit"),
                    ("wxs", "wxr", "RoundaboutThirdExit"))


def _plan_roundabout(env: Any, episode: int) -> RoutePlan:
    edge, lane_id, s = _ego_start(env)
    network = env.road.network
    _, goal, kind = ROUNDABOUT_EXITS[episode % len(ROUNDABOUT_EXITS)]
    edges = [edge] + _path_edges(network, edge[1], goal)
    return RoutePlan(route_from_pieces(pieces_along(network, edges, lane_id, s, ROUNDABOUT_EXIT_M)), kind, 8.0)


def _plan_merge(env: Any, episode: int) -> RoutePlan:
    edge, lane_id, s = _ego_start(env)
    network = env.road.network
    edges = [edge] + _path_edges(network, edge[1], "d")
    last = network.get_lane((*edges[-1], 0))
    end = float(last.local_coordinates(np.array([MERGE_GOAL_X, 0.0]))[0])
    return RoutePlan(route_from_pieces(pieces_along(network, edges, lane_id, s, end)), "HighwayCutIn", 25.0)


def _plan_racetrack(env: Any, episode: int) -> RoutePlan:
    edge, lane_id, s = _ego_start(env)
    network = env.road.network
    edges = [edge]
    while True:  # a loop: follow the only successor until the sampled route is long enough, then cut it exactly
        route = route_from_pieces(pieces_along(network, edges, lane_id, s))
        if route.length >= RACETRACK_ROUTE_M:
            return RoutePlan(truncated(route, RACETRACK_ROUTE_M), "RacetrackLap", 10.0)
        edges.append((edges[-1][1], next(iter(network.graph[edges[-1][1]]))))


SCENARIOS: dict[str, Scenario] = {
    s.name: s
    for s in (
        Scenario("highway", "highway-v0", "4-lane motorway in traffic; episode picks the start lane, 300 m",
                 {"lanes_count": 4, "vehicles_count": 30},
                 episode_config=lambda e: {"initial_lane_id": e % 4}, plan=_plan_highway),
        Scenario("exit", "exit-v0", "motorway exit: cross to the rightmost lane and take the ramp",
                 # traffic sees vehicles across the motorway's edge joins (x = 400 m, 500 m): highway-env's own
                 # default is blind there, and rear-ends a car a few metres past a join at full speed
                 {"vehicles_count": 20, "neighbour_vehicles_connected_lanes": True}, plan=_plan_exit),
        Scenario("intersection", "intersection-v0", "unsignalised crossing; episode picks left / straight / right",
                 {"offroad_terminal": False},
                 episode_config=lambda e: {"destination": _intersection_destination(e)}, plan=_plan_intersection),
        Scenario("roundabout", "roundabout-v0", "roundabout; episode picks the first / second / third exit",
                 {}, plan=_plan_roundabout, patch_rewards=True),
        Scenario("merge", "merge-v0", "motorway with vehicles merging in from a ramp", {},
                 plan=_plan_merge, patch_rewards=True),
        Scenario("racetrack", "racetrack-v0", "winding two-lane track, 300 m of it",
                 {"terminate_off_road": False, "other_vehicles": 2}, plan=_plan_racetrack),
    )
}


def get_scenario(name: str) -> Scenario:
    if name not in SCENARIOS:
        raise ValueError(f"--scenario: unknown scenario {name!r}; choose one of {', '.join(SCENARIOS)}")
    return SCENARIOS[name]


def route_id(scenario: str, episode: int) -> str:
    """The same id for the same route in every mode and seed (the gate toolkit matches on it)."""
    return f"RouteScenario_{scenario}_{episode}"


def reset_seed(seed: int, episode: int) -> int:
    """The env's reset seed: traffic differs per run seed and per episode, routes do not depend on it."""
    return int(seed) * 1000 + int(episode)


def env_config(scenario: Scenario, episode: int, camera_hw: tuple[int, int], duration_s: float,
               camera_view: str = "world") -> dict[str, Any]:
    """The full config for one episode: continuous control, offscreen ego-centred rendering for the camera (its
    size and view: clients/sim/camera.py)."""
    from bluevla.clients.sim.camera import Camera

    config = {
        "action": {"type": "ContinuousAction", "longitudinal": True, "lateral": True},
        "offscreen_rendering": True,  # never SDL_VIDEODRIVER=dummy: highway-env then draws black frames
        "simulation_frequency": SIMULATION_HZ,
        # One env.step per physics tick, so the controller acts every tick on the latest prediction (episode.py):
        # highway-env would otherwise hold one action for simulation/policy ticks. The model is still asked at
        # POLICY_HZ, and frames are rendered only then (with one tick per step highway-env renders nothing itself).
        "policy_frequency": SIMULATION_HZ,
        "duration": float(duration_s),
        "real_time_rendering": False,
    }
    config.update(scenario.config)
    config.update(scenario.episode_config(episode))
    config.update(Camera(camera_hw, camera_view).env_config())  # the view's scale overrides the scenario's
    return config


def make_env(scenario: Scenario, config: dict[str, Any]) -> Any:
    """A highway-env environment rendering RGB arrays, one step per physics tick (envs.py). Raises RuntimeError if
    the `sim` extra is missing."""
    from bluevla.clients.sim.envs import make_env as make

    return make(scenario.env_id, config, patch_rewards=scenario.patch_rewards)
