"""Closed-loop outcomes: CARLA/Bench2Drive leaderboard result files and the run manifest that lists them.

A result file is the leaderboard's JSON: `_checkpoint.records[]`, one record per route run, each with `route_id`,
`scenario_name`, `status`, `infractions` (kind → list of messages), `scores` (`score_route`, `score_penalty`,
`score_composed`) and `meta`; Bench2Drive's merged files add top-level `driving score`, `success rate` (a fraction)
and `eval num`. Located infraction messages carry `(x=…, y=…, z=…)` in CARLA world metres.

Route ids are matched across files, seeds and feature recordings by their *route key* (`route_key`):
`RouteScenario_4937_rep0` → `"4937"`, the id the Bench2Drive route XMLs use (`<route id="4937">`); any other id
loses only a trailing `_repN`. Reports keep the spelling the result files use.

The manifest is `{"runs": [{"mode": "language" | "direct" | "gate", "seed": 0, "results": "PATH.json",
"features": "DIR" | null}, …]}` with paths relative to the manifest's folder.
"""

from __future__ import annotations

import json
import math
import re
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from bluevla.clients.leaderboard import is_success
from bluevla.clients.protocol import MODES, Mode

_ROUTE_SCENARIO = re.compile(r"^RouteScenario_(\d+)(?:_rep\d+)?$")
_REPETITION = re.compile(r"_rep\d+$")
_NUMBER = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"
_LOCATION = re.compile(rf"\(x=({_NUMBER}),\s*y=({_NUMBER}),\s*z=({_NUMBER})\)")


def route_key(route_id: str) -> str:
    """The id that identifies a route across runs and seeds (see the module docstring)."""
    text = str(route_id).strip()
    match = _ROUTE_SCENARIO.match(text)
    return match.group(1) if match else _REPETITION.sub("", text)


def parse_location(message: str) -> tuple[float, float, float] | None:
    """(x, y, z) world metres from a leaderboard infraction message, or None when it names no location."""
    match = _LOCATION.search(message)
    return None if match is None else (float(match.group(1)), float(match.group(2)), float(match.group(3)))


@dataclass(frozen=True)
class InfractionLocation:
    kind: str  # infraction list name, e.g. "collisions_vehicle"
    x: float  # CARLA world metres
    y: float
    z: float


@dataclass(frozen=True)
class RouteOutcome:
    """One record of a result file."""

    route_id: str  # as the file spells it, e.g. "RouteScenario_4937_rep0"
    route_key: str  # route_key(route_id), e.g. "4937"
    scenario_name: str  # e.g. "SignalizedJunctionRightTurn_1" ("" when absent)
    status: str
    infractions: dict[str, tuple[str, ...]]  # kind → messages
    score_route: float  # route completion, percent 0..100
    score_penalty: float  # infraction multiplier, 0..1
    score_composed: float  # driving score of this route, 0..100
    town: str = ""

    @property
    def success(self) -> bool:
        return is_success(self.status, self.infractions)

    @property
    def scenario_type(self) -> str:
        """scenario_name without its trailing instance number: the route XML's scenario `type`."""
        return re.sub(r"_\d+$", "", self.scenario_name)

    @property
    def infraction_locations(self) -> tuple[InfractionLocation, ...]:
        found = []
        for kind, messages in self.infractions.items():
            for message in messages:
                xyz = parse_location(message)
                if xyz is not None:
                    found.append(InfractionLocation(kind, *xyz))
        return tuple(found)


@dataclass(frozen=True)
class ResultFile:
    path: Path
    records: tuple[RouteOutcome, ...]
    recorded_driving_score: float | None  # top-level "driving score" (0..100) if the file has one
    recorded_success_rate: float | None  # top-level "success rate", a fraction 0..1, if present
    recorded_eval_num: int | None  # top-level "eval num" if present


def _field_error(path: Path, where: str, problem: str) -> ValueError:
    return ValueError(f"{path}: {where}: {problem}")


def _number(path: Path, where: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise _field_error(path, where, f"expected a finite number, got {value!r}")
    return float(value)


def _record(path: Path, where: str, raw: Any) -> RouteOutcome:
    if not isinstance(raw, dict):
        raise _field_error(path, where, f"expected an object, got {type(raw).__name__}")
    for name in ("route_id", "status"):
        if not isinstance(raw.get(name), str) or not raw[name]:
            raise _field_error(path, f"{where}.{name}", f"expected a non-empty string, got {raw.get(name)!r}")
    infractions_raw = raw.get("infractions")
    if not isinstance(infractions_raw, dict):
        raise _field_error(path, f"{where}.infractions", f"expected an object of lists, got {infractions_raw!r}")
    infractions: dict[str, tuple[str, ...]] = {}
    for kind, messages in infractions_raw.items():
        if not isinstance(messages, list) or not all(isinstance(m, str) for m in messages):
            raise _field_error(path, f"{where}.infractions.{kind}", "expected a list of message strings")
        infractions[kind] = tuple(messages)
    scores = raw.get("scores")
    if not isinstance(scores, dict):
        raise _field_error(path, f"{where}.scores", f"expected an object, got {scores!r}")
    values = {
        name: _number(path, f"{where}.scores.{name}", scores.get(name))
        for name in ("score_route", "score_penalty", "score_composed")
    }
    scenario = raw.get("scenario_name", "")
    return RouteOutcome(
        route_id=raw["route_id"],
        route_key=route_key(raw["route_id"]),
        scenario_name=scenario if isinstance(scenario, str) else "",
        status=raw["status"],
        infractions=infractions,
        town=str(raw.get("town_name", "") or ""),
        **values,
    )


def read_json(path: Path, *, missing: str) -> Any:
    """The parsed JSON of `path`; FileNotFoundError `{missing}{path}` or ValueError naming the file."""
    if not path.is_file():
        raise FileNotFoundError(f"{missing}{path}")
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"{path}: not valid JSON ({exc})") from exc


def load_results(path: str | Path) -> ResultFile:
    """Parse one leaderboard result file; errors name the file and the offending field."""
    path = Path(path)
    data = read_json(path, missing="result file not found: ")
    if not isinstance(data, dict) or not isinstance(data.get("_checkpoint"), dict):
        raise _field_error(path, "_checkpoint", "missing (not a leaderboard result file)")
    records_raw = data["_checkpoint"].get("records")
    if not isinstance(records_raw, list):
        raise _field_error(path, "_checkpoint.records", f"expected a list, got {type(records_raw).__name__}")
    records = tuple(_record(path, f"_checkpoint.records[{i}]", raw) for i, raw in enumerate(records_raw))

    def optional(name: str) -> float | None:
        return None if data.get(name) is None else _number(path, name, data[name])

    driving = optional("driving score")
    if driving is None:  # an unmerged leaderboard checkpoint keeps its mean in global_record
        mean = (data["_checkpoint"].get("global_record") or {}).get("scores_mean") or {}
        if isinstance(mean, dict) and mean.get("score_composed") is not None:
            driving = _number(path, "_checkpoint.global_record.scores_mean.score_composed", mean["score_composed"])
    eval_num = optional("eval num")
    return ResultFile(
        path=path,
        records=records,
        recorded_driving_score=driving,
        recorded_success_rate=optional("success rate"),
        recorded_eval_num=None if eval_num is None else int(eval_num),
    )


def load_route_scenarios(directory: str | Path) -> dict[str, str]:
    """route key → scenario type of its first scenario, from every Bench2Drive route XML in `directory`."""
    directory = Path(directory)
    if not directory.is_dir():
        raise FileNotFoundError(f"--routes: route directory not found: {directory}")
    scenarios: dict[str, str] = {}
    for xml_path in sorted(directory.glob("*.xml")):
        try:
            root = ET.parse(xml_path).getroot()
        except ET.ParseError as exc:
            raise ValueError(f"{xml_path}: not valid XML ({exc})") from exc
        for route in root.iter("route"):
            if route.get("id") is None:
                raise ValueError(f"{xml_path}: a <route> has no id attribute")
            scenario = route.find("scenarios/scenario")
            scenarios[route_key(route.get("id"))] = "" if scenario is None else scenario.get("type", "")
    if not scenarios:
        raise ValueError(f"--routes: no <route> elements in any *.xml under {directory}")
    return scenarios


JUNCTIONS_FORMAT = "bluevla.route_junctions/1"


@dataclass(frozen=True)
class RouteJunction:
    """Where a route first enters a junction, on the waypoint trace Bench2Drive's ability script builds: CARLA's
    GlobalRoutePlanner at 1 m between consecutive `<position>`s of the route XML, traces concatenated."""

    waypoints: int  # length of the traced route
    first_junction: int | None  # 1-based position of its first `is_junction` waypoint; None when it has none
    town: str = ""


def load_route_junctions(path: str | Path) -> dict[str, RouteJunction]:
    """route key → RouteJunction from a junctions file (`python -m bluevla.clients.carla_agent junctions` writes
    one; format in docs/toolkit.md): `{"format": "bluevla.route_junctions/1", "routes": {"4937": {"waypoints": 311,
    "first_junction": 57, "town": "Town12"}, …}}`. Errors name the file and the route."""
    path = Path(path)
    data = read_json(path, missing="--junctions: file not found: ")
    if not isinstance(data, dict) or data.get("format") != JUNCTIONS_FORMAT:
        found = data.get("format") if isinstance(data, dict) else type(data).__name__
        raise _field_error(path, "format", f"expected {JUNCTIONS_FORMAT!r}, got {found!r}")
    routes = data.get("routes")
    if not isinstance(routes, dict) or not routes:
        raise _field_error(path, "routes", "expected a non-empty object route id -> {waypoints, first_junction}")
    junctions: dict[str, RouteJunction] = {}
    for key, entry in routes.items():
        where = f"routes.{key}"
        if not isinstance(entry, dict):
            raise _field_error(path, where, f"expected an object, got {entry!r}")
        count, first = entry.get("waypoints"), entry.get("first_junction")
        if isinstance(count, bool) or not isinstance(count, int) or count < 1:
            raise _field_error(path, f"{where}.waypoints", f"expected a positive integer, got {count!r}")
        if first is not None and (isinstance(first, bool) or not isinstance(first, int) or not 1 <= first <= count):
            raise _field_error(path, f"{where}.first_junction", f"expected null or an integer in 1..{count}, "
                               f"got {first!r}")
        junctions[route_key(key)] = RouteJunction(count, first, str(entry.get("town", "") or ""))
    return junctions


@dataclass(frozen=True)
class Run:
    """One closed-loop run listed in a manifest."""

    mode: Mode  # language | direct | gate
    seed: int
    results: Path  # leaderboard result file (resolved against the manifest's folder)
    features: Path | None  # recorded feature directory, or None


def load_manifest(path: str | Path) -> list[Run]:
    """Parse and check a run manifest; result files and feature folders must exist."""
    path = Path(path)
    data = read_json(path, missing="manifest not found: ")
    if not isinstance(data, dict) or not isinstance(data.get("runs"), list) or not data["runs"]:
        raise _field_error(path, "runs", "expected a non-empty list of runs")
    base = path.parent
    runs = []
    for i, raw in enumerate(data["runs"]):
        where = f"runs[{i}]"
        if not isinstance(raw, dict):
            raise _field_error(path, where, "expected an object")
        if raw.get("mode") not in MODES:
            raise _field_error(path, f"{where}.mode", f"expected one of {list(MODES)}, got {raw.get('mode')!r}")
        seed = raw.get("seed")
        if isinstance(seed, bool) or not isinstance(seed, int):
            raise _field_error(path, f"{where}.seed", f"expected an integer, got {seed!r}")
        if not isinstance(raw.get("results"), str) or not raw["results"]:
            raise _field_error(path, f"{where}.results", f"expected a path string, got {raw.get('results')!r}")
        results = base / raw["results"]
        if not results.is_file():
            raise FileNotFoundError(f"{path}: {where}.results: file not found: {results}")
        features_raw = raw.get("features")
        features = None
        if features_raw is not None:
            if not isinstance(features_raw, str) or not features_raw:
                raise _field_error(path, f"{where}.features", f"expected a folder path or null, got {features_raw!r}")
            features = base / features_raw
            if not features.is_dir():
                raise FileNotFoundError(f"{path}: {where}.features: folder not found: {features}")
        runs.append(Run(mode=raw["mode"], seed=seed, results=results, features=features))
    return runs


__all__ = [
    "InfractionLocation",
    "ResultFile",
    "RouteOutcome",
    "JUNCTIONS_FORMAT",
    "RouteJunction",
    "Run",
    "load_manifest",
    "load_route_junctions",
    "load_results",
    "load_route_scenarios",
    "parse_location",
    "route_key",
]
