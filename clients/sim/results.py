"""Leaderboard result files for simulated runs: CARLA/Bench2Drive's merged format, and the gate toolkit's manifest.

A record per route: `route_id`, `scenario_name`, `status`, `infractions` (every kind the leaderboard lists, each a
list of messages; located ones end in `(x=…, y=…, z=…)`), `scores` (`score_route` = route completion %,
`score_penalty` = product of the leaderboard's per-infraction coefficients, `score_composed` = their product) and
`meta` (`route_length` m, `duration_game` s, `duration_system` s). Top level: `driving score` (mean composed score),
`success rate` (fraction of routes that succeed by Bench2Drive's rule, `bluevla.clients.leaderboard`) and
`eval num`. Penalty coefficients are the leaderboard 2.0 ones (checked against the released Bench2Drive file:
vehicle 0.6, layout 0.65, red light 0.7, stop 0.8, scenario timeout 0.7, yield 0.7; outside-route-lanes
1 − percent/100; min speed not penalised by Bench2Drive).
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from bluevla.clients.leaderboard import is_success

INFRACTION_KINDS: tuple[str, ...] = (
    "collisions_layout", "collisions_pedestrian", "collisions_vehicle", "red_light", "stop_infraction",
    "outside_route_lanes", "min_speed_infractions", "yield_emergency_vehicle_infractions", "scenario_timeouts",
    "route_dev", "vehicle_blocked", "route_timeout",
)
PENALTY: dict[str, float] = {
    "collisions_pedestrian": 0.5,
    "collisions_vehicle": 0.6,
    "collisions_layout": 0.65,
    "red_light": 0.7,
    "stop_infraction": 0.8,
    "scenario_timeouts": 0.7,
    "yield_emergency_vehicle_infractions": 0.7,
}

# Statuses a simulated route can end with (module docstring of clients/sim/rules.py says when).
STATUS_COMPLETED = "Completed"
STATUS_COLLISION = "Failed - Collision"
STATUS_DEVIATED = "Failed - Agent deviated from the route"
STATUS_BLOCKED = "Failed - Agent got blocked"
STATUS_TIMEOUT = "Failed - Agent timed out"
STATUS_AGENT_CRASHED = "Failed - Agent crashed"  # the agent (here: the service call) raised


def location(x: float, y: float, z: float = 0.0) -> str:
    """The leaderboard's location text, e.g. `(x=12.3, y=-4.0, z=0.0)` (world metres, rounded to mm)."""
    return f"(x={round(float(x), 3)}, y={round(float(y), 3)}, z={round(float(z), 3)})"


@dataclass(frozen=True)
class RouteResult:
    """How one route ended; `record()` turns it into a leaderboard record."""

    route_id: str
    scenario_name: str
    town_name: str  # here the highway-env environment id
    status: str
    completion: float  # percent of the route driven, 0..100
    route_length: float  # metres
    duration_game: float  # simulated seconds
    duration_system: float  # wall-clock seconds
    outside_lanes_percent: float = 0.0  # of the completed route, for the outside_route_lanes penalty
    infractions: dict[str, list[str]] = field(default_factory=dict)  # kind → messages
    seed: int = 0
    extra_meta: dict[str, Any] = field(default_factory=dict)  # steps, end reason, ... (beyond the leaderboard's)

    @property
    def penalty(self) -> float:
        value = 1.0
        for kind, messages in self.infractions.items():
            value *= PENALTY.get(kind, 1.0) ** len(messages)
        if self.infractions.get("outside_route_lanes"):
            value *= 1.0 - min(max(self.outside_lanes_percent, 0.0), 100.0) / 100.0
        return value

    def record(self) -> dict[str, Any]:
        infractions = {kind: list(self.infractions.get(kind, [])) for kind in INFRACTION_KINDS}
        unknown = set(self.infractions) - set(INFRACTION_KINDS)
        if unknown:
            raise ValueError(f"infractions: unknown kinds {sorted(unknown)}")
        penalty = self.penalty
        completion = round(min(max(self.completion, 0.0), 100.0), 2)
        return {
            "route_id": self.route_id,
            "scenario_name": self.scenario_name,
            "weather_id": "0",
            "save_name": f"{self.route_id}_{self.town_name}_{self.scenario_name}_seed{self.seed}",
            "status": self.status,
            "num_infractions": sum(len(v) for v in infractions.values()),
            "infractions": infractions,
            "scores": {
                "score_route": completion,
                "score_penalty": round(penalty, 6),
                "score_composed": round(completion * penalty, 6),
            },
            "meta": {
                "route_length": round(self.route_length, 3),
                "duration_game": round(self.duration_game, 3),
                "duration_system": round(self.duration_system, 3),
                **self.extra_meta,
            },
            "town_name": self.town_name,
        }


def results_document(records: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """The merged file: records plus the totals the Bench2Drive merge script writes."""
    n = len(records)
    driving = sum(r["scores"]["score_composed"] for r in records) / n if n else 0.0
    success = sum(is_success(r["status"], r["infractions"]) for r in records) / n if n else 0.0
    return {"_checkpoint": {"records": list(records)}, "driving score": driving, "success rate": success,
            "eval num": n}


def write_json(path: Path, data: Any) -> None:
    """Write via a temporary file and rename, so a reader never sees half a file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(data, indent=2))
    os.replace(tmp, path)


def manifest_entry(mode: str, seed: int, results: Path, features: Path | None, base: Path) -> dict[str, Any]:
    """One run of the gate toolkit's manifest; paths relative to the manifest's folder `base`."""
    rel = lambda p: os.path.relpath(Path(p).resolve(), Path(base).resolve())  # noqa: E731
    return {"mode": mode, "seed": int(seed), "results": rel(results),
            "features": None if features is None else rel(features)}


def update_manifest(path: Path, entry: dict[str, Any]) -> dict[str, Any]:
    """Add a run to the manifest at `path` (created if missing), replacing a run with the same results file."""
    runs: list[dict[str, Any]] = []
    if path.is_file():
        try:
            data = json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise ValueError(f"{path}: existing manifest is not valid JSON ({exc})") from exc
        runs = [r for r in data.get("runs", []) if r.get("results") != entry["results"]]
    runs.append(entry)
    manifest = {"runs": runs}
    write_json(path, manifest)
    return manifest
