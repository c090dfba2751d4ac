"""Baselines of the loop that need no gate of their own: the kinematic sweep's thresholds, the complexity gate and
the route-level oracle.

- Kinematic sweep: for each of speed, |acceleration| and |steer| (`bluevla.models.gate_baselines`), the thresholds
  that give the wanted activation ratios (`--sweep-ratios`) on the collection's recorded frames (both modes), by
  `gate_calibrate.threshold_for_ratio`; a threshold met twice is served once.
- Complexity gate (route level, decided before driving): the score of an episode is the number of other
  vehicles within `COMPLEXITY_RADIUS_M` of the ego when the route starts (highway-env's reset with the
  episode's seed: the traffic density the ego starts in); an episode scoring at least the threshold gets language
  on every frame, the others none. The threshold is calibrated on the collection episodes' scores to the learned
  gate's closed-loop language ratio (BLUE's 0.214 when there is no learned gate). Such an episode is exactly a
  language- or direct-mode run of its route and seed, so its outcome is taken from the evaluation's
  always-language / always-direct runs: no extra driving.
- Route-level oracle: per route, the mode with the better outcome over the evaluation seeds (success rate, then
  driving score; a tie goes to direct, the cheaper), that mode's runs on every seed. It knows the outcomes, so it
  bounds what any route-level gate can reach.
"""

from __future__ import annotations

import math
from collections import defaultdict

import numpy as np

from bluevla.models.gate_baselines import KINEMATIC_KINDS, acceleration_magnitude, kinematic_feature
from bluevla.models.toolkit.gate_calibrate import activation_ratio, threshold_for_ratio
from bluevla.models.toolkit.loop_runs import EpisodeStats

COMPLEXITY_RADIUS_M = 50.0  # metres around the ego at the route's start


def sweep_thresholds(columns: dict[str, np.ndarray], ratios: tuple[float, ...]) -> dict[str, list[dict[str, float]]]:
    """kind → [{"threshold", "target_ratio", "ratio"}] on the recorded frames' features (module docstring)."""
    sweep: dict[str, list[dict[str, float]]] = {}
    for kind in KINEMATIC_KINDS:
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


def complexity_score(scenario_name: str, route: int, seed: int) -> int:
    """Other vehicles within COMPLEXITY_RADIUS_M of the ego after the episode's reset (no rendering)."""
    from bluevla.clients.sim.runner import CAMERA_HW
    from bluevla.clients.sim.scenarios import env_config, get_scenario, make_env, reset_seed

    scenario = get_scenario(scenario_name)
    env = make_env(scenario, env_config(scenario, route, CAMERA_HW, duration_s=1e6))
    try:
        env.reset(seed=reset_seed(seed, route))
        u = env.unwrapped
        ego = u.vehicle
        return sum(1 for v in u.road.vehicles
                   if v is not ego and float(np.linalg.norm(v.position - ego.position)) <= COMPLEXITY_RADIUS_M)
    finally:
        env.close()


def complexity_threshold(scores: list[int], target_ratio: float) -> int:
    """The whole-number score threshold whose share of episodes at or above it is nearest `target_ratio` (scores
    are counts, so rounding the calibrated threshold up changes no decision)."""
    return math.ceil(threshold_for_ratio(np.asarray(scores, dtype=np.float64), target_ratio))


def _key(stats: EpisodeStats) -> tuple[str, int]:
    return stats.route_id, stats.seed


def complexity_episodes(language: list[EpisodeStats], direct: list[EpisodeStats], scores: dict[tuple[str, int], int],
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


__all__ = ["COMPLEXITY_RADIUS_M", "complexity_episodes", "complexity_score", "complexity_threshold",
           "oracle_episodes", "sweep_thresholds"]
