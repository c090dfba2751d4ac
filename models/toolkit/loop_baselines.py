"""Baselines of the loop that need no gate of their own: the kinematic sweep's thresholds, the complexity gate and
the route-level oracle.

- Kinematic sweep: for each of speed, |acceleration| and |steer| (`bluevla.models.gate_baselines`), the thresholds
  that give the wanted activation ratios (`--sweep-ratios`) on the collection's recorded frames (both modes), by
  `gate_calibrate.threshold_for_ratio`; a threshold met twice is served once.
- Complexity gate (route level, decided before driving), the paper's composite of four parts per episode
  (`ComplexityParts`, read from highway-env's reset with the episode's seed, before the first frame):
  sub-scenarios (the merges and junctions the route passes, where another road joins it, plus its lane
  changes), weather severity (highway-env has no weather: 0, so it never separates episodes), traffic density
  (other vehicles within `COMPLEXITY_RADIUS_M` of the ego) and opposing interactions (those of them on a road the
  route does not use: crossing, merging or oncoming traffic). The score is the sum of the parts standardised over
  the collection episodes (each part's z-score; a part constant there adds 0), so no part's unit dominates. An
  episode scoring at least the threshold gets language on every frame, the others none. The threshold is
  calibrated on the collection episodes' scores to the learned gate's closed-loop language ratio (BLUE's 0.214
  when there is no learned gate). Such an episode is exactly a
  language- or direct-mode run of its route and seed, so its outcome is taken from the evaluation's
  always-language / always-direct runs: no extra driving.
- Route-level oracle: per route, the mode with the better outcome over the evaluation seeds (success rate, then
  driving score; a tie goes to direct, the cheaper), that mode's runs on every seed. It knows the outcomes, so it
  bounds what any route-level gate can reach.
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass, fields
from typing import Any

import numpy as np

from bluevla.models.gate_baselines import KINEMATIC_KINDS, acceleration_magnitude, kinematic_feature
from bluevla.models.toolkit.gate_calibrate import activation_ratio, threshold_for_ratio
from bluevla.models.toolkit.loop_runs import EpisodeStats

COMPLEXITY_RADIUS_M = 50.0  # metres around the ego at the route's start


def sweep_thresholds(columns: dict[str, np.ndarray], ratios: tuple[float, ...],
                     kinds: tuple[str, ...] = KINEMATIC_KINDS) -> dict[str, list[dict[str, float]]]:
    """kind → [{"threshold", "target_ratio", "ratio"}] on the recorded frames' features (module docstring), for
    the kinds asked for (`--sweep-kinds`)."""
    sweep: dict[str, list[dict[str, float]]] = {}
    for kind in kinds:
        values = kinematic_feature(kind, speed=columns["speed"], acceleration=acceleration_magnitude(columns),
                                   steer=columns["steer"])
        values = values[np.isfinite(values)]
        chosen: list[dict[str, float]] = []
        if len(values):
            for ratio in ratios:
                t = threshold_for_ratio(values, ratio)
                if all(c["threshold"] != t for c in chosen):
                    chosen.append({"threshold": t, "target_ratio": ratio, "ratio": activation_ratio(values, t)})
        sweep[kind] = chosen
    return sweep


@dataclass(frozen=True)
class ComplexityParts:
    """The four parts of a route's complexity (module docstring), each in its own unit."""

    sub_scenarios: float  # merges/junctions passed + lane changes
    weather: float  # severity in [0, 1]; highway-env has none
    density: float  # other vehicles within COMPLEXITY_RADIUS_M at the start
    opposing: float  # of those, on roads the route does not use


COMPLEXITY_PARTS: tuple[str, ...] = tuple(f.name for f in fields(ComplexityParts))


def route_events(network: Any, route: Any, step_m: float = 5.0) -> int:
    """Merges and junctions on the route (an edge of it ending at a node that more than one road enters) plus its
    lane changes (the closest lane's id changing within one road along the route's points)."""
    incoming: dict[str, int] = defaultdict(int)
    for ends in network.graph.values():
        for end in ends:
            incoming[end] += 1
    joins = sum(1 for _, end in route.edges if incoming[end] > 1)
    stride = max(int(round(step_m / max(float(np.mean(np.diff(route.stations))), 1e-6))), 1)
    lanes = [network.get_closest_lane_index(np.asarray(p, dtype=np.float64)) for p in route.points[::stride]]
    changes = sum(1 for a, b in zip(lanes, lanes[1:]) if a[:2] == b[:2] and a[2] != b[2])
    return joins + changes


def complexity_parts(scenario_name: str, route: int, seed: int) -> ComplexityParts:
    """The parts of one episode, from highway-env's reset with its seed (no rendering)."""
    from bluevla.clients.sim.runner import CAMERA_HW
    from bluevla.clients.sim.scenarios import env_config, get_scenario, make_env, reset_seed

    scenario = get_scenario(scenario_name)
    env = make_env(scenario, env_config(scenario, route, CAMERA_HW, duration_s=1e6))
    try:
        env.reset(seed=reset_seed(seed, route))
        u = env.unwrapped
        plan = scenario.plan(u, route)
        ego = u.vehicle
        near = [v for v in u.road.vehicles
                if v is not ego and float(np.linalg.norm(v.position - ego.position)) <= COMPLEXITY_RADIUS_M]
        opposing = sum(1 for v in near if tuple(v.lane_index[:2]) not in plan.route.edges)
        return ComplexityParts(sub_scenarios=float(route_events(u.road.network, plan.route)), weather=0.0,
                               density=float(len(near)), opposing=float(opposing))
    finally:
        env.close()


def composite_scores(parts: dict[Any, ComplexityParts], reference: list[Any]) -> dict[Any, float]:
    """key → the sum of its parts' z-scores, each part standardised by its mean and (population) std over the
    `reference` keys (the collection episodes); a part with std 0 there contributes 0."""
    ref = np.array([[getattr(parts[k], name) for name in COMPLEXITY_PARTS] for k in reference], dtype=np.float64)
    mean = ref.mean(axis=0) if len(ref) else np.zeros(len(COMPLEXITY_PARTS))
    std = ref.std(axis=0) if len(ref) else np.zeros(len(COMPLEXITY_PARTS))
    scale = np.where(std > 0, std, np.inf)
    return {k: float(np.sum((np.array([getattr(p, n) for n in COMPLEXITY_PARTS]) - mean) / scale))
            for k, p in parts.items()}


def complexity_threshold(scores: list[float], target_ratio: float) -> float:
    """The score threshold whose share of episodes at or above it is nearest `target_ratio`."""
    return float(threshold_for_ratio(np.asarray(scores, dtype=np.float64), target_ratio))


def _key(stats: EpisodeStats) -> tuple[str, int]:
    return stats.route_id, stats.seed


def complexity_episodes(language: list[EpisodeStats], direct: list[EpisodeStats], scores: dict[tuple[str, int], float],
                        threshold: float) -> list[EpisodeStats]:
    """Per (route, seed): the language run when its score >= threshold, else the direct run."""
    lang = {_key(s): s for s in language}
    return [lang[_key(s)] if scores[_key(s)] >= threshold else s for s in direct if _key(s) in lang]


def oracle_episodes(language: list[EpisodeStats], direct: list[EpisodeStats]) -> tuple[list[EpisodeStats],
                                                                                         dict[str, str]]:
    """(the oracle's episodes, route → chosen mode): per route the better mode over the seeds (module docstring)."""
    by_route: dict[str, dict[str, list[EpisodeStats]]] = defaultdict(lambda: {"language": [], "direct": []})
    for mode, runs in (("language", language), ("direct", direct)):
        for s in runs:
            by_route[s.route_id][mode].append(s)

    def score(runs: list[EpisodeStats]) -> tuple[float, float]:
        return (np.mean([r.success for r in runs]), np.mean([r.driving_score for r in runs])) if runs else (-1, -1)

    chosen, episodes = {}, []
    for route in sorted(by_route):
        runs = by_route[route]
        if not runs["language"] or not runs["direct"]:
            continue
        mode = "language" if score(runs["language"]) > score(runs["direct"]) else "direct"
        chosen[route] = mode
        episodes.extend(sorted(runs[mode], key=lambda r: r.seed))
    return episodes, chosen


__all__ = ["COMPLEXITY_PARTS", "COMPLEXITY_RADIUS_M", "ComplexityParts", "complexity_episodes", "complexity_parts",
           "complexity_threshold", "composite_scores", "route_events",
           "oracle_episodes", "sweep_thresholds"]
