"""Builders of small leaderboard result files and run manifests for the outcome/analysis/label tests."""

from __future__ import annotations

import json
from pathlib import Path

INFRACTION_KINDS = (
    "collisions_layout", "collisions_pedestrian", "collisions_vehicle", "red_light", "stop_infraction",
    "outside_route_lanes", "min_speed_infractions", "yield_emergency_vehicle_infractions", "scenario_timeouts",
    "route_dev", "vehicle_blocked", "route_timeout",
)


def record(route_id: str, *, success: bool = True, scenario: str = "Accident_1", status: str | None = None,
           infractions: dict | None = None, score_route: float = 100.0, score_penalty: float | None = None,
           score_composed: float | None = None) -> dict:
    """One record in the leaderboard's shape; a failure gets a located vehicle collision unless told otherwise."""
    lists = {kind: [] for kind in INFRACTION_KINDS}
    if infractions is not None:
        lists.update(infractions)
    elif not success:
        lists["collisions_vehicle"] = ["Agent collided against object with type=vehicle.audi.a2 and id=7 "
                                       "at (x=10.0, y=-2.5, z=0.1) at time=3.0s [CARLA Frame: 1, Agent Step: 2]"]
    penalty = score_penalty if score_penalty is not None else (1.0 if success else 0.6)
    return {
        "route_id": route_id,
        "scenario_name": scenario,
        "status": status or "Completed",
        "infractions": lists,
        "scores": {"score_route": score_route, "score_penalty": penalty,
                   "score_composed": score_composed if score_composed is not None else score_route * penalty},
        "meta": {"route_length": 100.0, "duration_game": 10.0, "duration_system": 20.0},
        "town_name": "Town12",
    }


def write_results(path: Path, records: list[dict], **top_level) -> Path:
    """A merged result file; top-level values (driving score, success rate, eval num) only when given."""
    data = {"_checkpoint": {"records": records}}
    data.update({key.replace("_", " "): value for key, value in top_level.items()})
    path.write_text(json.dumps(data))
    return path


def write_manifest(path: Path, runs: list[dict]) -> Path:
    path.write_text(json.dumps({"runs": runs}))
    return path


def seed_outcomes(tmp: Path, mode: str, seed: int, successes: dict[str, bool], rep: int = 0) -> dict:
    """Write one run's result file (route key → success) and return its manifest entry."""
    name = f"{mode}_{seed}.json"
    records = [record(f"RouteScenario_{key}_rep{rep}", success=ok) for key, ok in successes.items()]
    write_results(tmp / name, records)
    return {"mode": mode, "seed": seed, "results": name, "features": None}


def write_junctions(path: Path, routes: dict[str, tuple[int, int | None]], **extra) -> Path:
    """A junctions file (route key → (waypoints, first_junction)) in the analyzer's format."""
    data = {"format": "bluevla.route_junctions/1", **extra,
            "routes": {key: {"waypoints": n, "first_junction": first} for key, (n, first) in routes.items()}}
    path.write_text(json.dumps(data))
    return path
