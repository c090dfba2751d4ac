"""Bench2Drive metrics of closed-loop result files: per file and mean ± std over files.

Headline definitions (Bench2Drive's tools/merge_route_json.py, which writes the files' own `driving score`,
`success rate` and `eval num`):
- success: status Completed or Perfect and no infraction other than min_speed_infractions.
- driving score, success rate (percent), route completion: means over the records present in the file. A route
  missing from the file is listed and left out, as the merge does; the `*_expected` variants divide by the
  expected routes instead (missing = 0), labelled as such.
- infraction score: mean `score_penalty` over the records present.
- over several files: the mean of the per-file headlines and their population standard deviation (ddof 0, numpy's
  default); the sample standard deviation (ddof 1) is reported beside it.

Abilities follow Bench2Drive's tools/ability_benchmark.py (`ability_script` picks its version, see ABILITY_SCRIPTS):
per expected route present in the file (its first record), the route XML's first scenario type (the record's
scenario_name without `_N` when no route files are given) puts its success into every ability whose list holds the
type; mean = sum of the five / 5. Traffic_Signs adds a junction check per route, passed when score_route / 100 >
(first_junction + 8) / waypoints and the route has no stop_infraction and no red_light. Version 0.0.3 counts that
check as a second entry beside the success (value = (successes + passes) / (2 · routes)); version 0.0.4 runs it on
failed routes only and counts a pass as a success (value = (successes + passes among failures) / routes). The
junction positions need CARLA's map: they come from a junctions file (`load_route_junctions`); without one
Traffic_Signs is scored by success alone and the report says so.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

from bluevla.models.toolkit.outcomes import (
    ResultFile,
    RouteJunction,
    RouteOutcome,
    load_results,
    load_route_junctions,
    load_route_scenarios,
)

ABILITY_NAMES: tuple[str, ...] = ("Overtaking", "Merging", "Emergency_Brake", "Give_Way", "Traffic_Signs")
METRICS: tuple[str, ...] = ("driving_score", "success_rate", "route_completion", "infraction_score")
STD_DDOF = 0  # population standard deviation over files, the headline; ddof 1 is reported as std_sample

# Bench2Drive's ability script, by version. The embedded lists (bench2drive_abilities.json) are those of the
# script before v0.0.3 (commit 2dafce5, 2024-07); v0.0.3 (c644989, 2024-10) corrected four spellings to the route
# files' names; v0.0.4 (7ec25d1, 2026-08) kept those lists and changed the Traffic_Signs rule.
ABILITY_SCRIPTS: tuple[str, ...] = ("0.0.3", "0.0.4", "pre-0.0.3")
DEFAULT_ABILITY_SCRIPT = "0.0.3"
V003_SPELLINGS = {
    "MergeIntoSlowTraffic": "MergerIntoSlowTraffic",
    "ParkingCrossingPedestrain": "ParkingCrossingPedestrian",
    "VehicleOpenDoorTwoWays": "VehicleOpensDoorTwoWays",
    "VanillaNonSignalizedTurnEncouterStopsign": "VanillaNonSignalizedTurnEncounterStopsign",
}
JUNCTION_MARGIN = 8  # waypoints past the first junction waypoint ("to ensure the ego pass the trigger volume")
SIGN_INFRACTIONS = ("stop_infraction", "red_light")


def load_abilities(script: str = "pre-0.0.3") -> dict[str, tuple[str, ...]]:
    """Bench2Drive's five ability → scenario-type lists of that script version (embedded: pre-0.0.3 verbatim)."""
    if script not in ABILITY_SCRIPTS:
        raise ValueError(f"--ability-script: expected one of {', '.join(ABILITY_SCRIPTS)}, got {script!r}")
    text = resources.files("bluevla.models.toolkit").joinpath("bench2drive_abilities.json").read_text()
    lists = {name: tuple(types) for name, types in json.loads(text)["abilities"].items()}
    if script == "pre-0.0.3":
        return lists
    return {name: tuple(V003_SPELLINGS.get(t, t) for t in types) for name, types in lists.items()}


def _sort_keys(keys: set[str] | list[str]) -> list[str]:
    """Numeric route keys in numeric order, others after them in text order."""
    return sorted(keys, key=lambda k: (0, int(k), "") if k.isdigit() else (1, 0, k))


def _close(a: float, b: float) -> bool:
    return abs(a - b) <= 1e-6 * max(1.0, abs(a), abs(b))


def _ratio(total: float, count: int) -> float | None:
    return total / count if count else None


@dataclass(frozen=True)
class _Totals:
    composed: float  # sum of score_composed
    route: float  # sum of score_route
    penalty: float  # sum of score_penalty
    successes: int
    records: int


# ------------------------------------------------------------------------------------------------ abilities


def junction_passed(record: RouteOutcome, junction: RouteJunction) -> bool:
    """Bench2Drive's Traffic_Signs junction check of one record (see the module docstring)."""
    if junction.first_junction is None:
        raise ValueError(f"route {record.route_key}: no junction waypoint on its trace; Bench2Drive's ability "
                         "script stops here ('This route does not contain any junction-waypoint!')")
    needed = (junction.first_junction + JUNCTION_MARGIN) / junction.waypoints
    signs_kept = not any(record.infractions.get(kind) for kind in SIGN_INFRACTIONS)
    return record.score_route / 100.0 > needed and signs_kept


def _traffic_signs(records: list[RouteOutcome], script: str,
                   junctions: dict[str, RouteJunction] | None) -> dict[str, Any]:
    """Traffic_Signs over its routes' records: value (percent), counts, and the rule that gave it."""
    successes = sum(r.success for r in records)
    entry: dict[str, Any] = {"routes": len(records), "success": successes}
    if junctions is None:
        entry.update(value=_ratio(100.0 * successes, len(records)), rule="success only")
        return entry
    checked = records if script != "0.0.4" else [r for r in records if not r.success]
    lacking = _sort_keys({r.route_key for r in checked} - set(junctions))
    if lacking:
        raise ValueError(f"--junctions: no junction entry for Traffic_Signs route(s) {' '.join(lacking)}")
    passed = sum(junction_passed(r, junctions[r.route_key]) for r in checked)
    if script == "0.0.4":
        entry.update(value=_ratio(100.0 * (successes + passed), len(records)), junction_pass=passed,
                     rule="Bench2Drive 0.0.4: success, or junction check on failed routes")
    else:
        entry.update(value=_ratio(100.0 * (successes + passed), 2 * len(records)), junction_pass=passed,
                     rule=f"Bench2Drive {script}: success and junction check, one entry each")
    return entry


def ability_scores(records: list[RouteOutcome], scenario_types: dict[str, str] | None,
                   abilities: dict[str, tuple[str, ...]], script: str,
                   junctions: dict[str, RouteJunction] | None) -> tuple[dict[str, float | None], dict[str, Any]]:
    """({ability: percent, "mean": …}, {ability: counts}) over one record per route (the first, as upstream)."""
    first: dict[str, RouteOutcome] = {}
    for record in records:
        first.setdefault(record.route_key, record)
    members: dict[str, list[RouteOutcome]] = {name: [] for name in ABILITY_NAMES}
    for key, record in first.items():
        kind = (scenario_types or {}).get(key) or record.scenario_type
        for name in ABILITY_NAMES:
            if kind in abilities[name]:
                members[name].append(record)
    counts: dict[str, Any] = {}
    rates: dict[str, float | None] = {}
    for name in ABILITY_NAMES[:-1]:
        successes = sum(r.success for r in members[name])
        counts[name] = {"routes": len(members[name]), "success": successes}
        rates[name] = _ratio(100.0 * successes, len(members[name]))
    signs = _traffic_signs(members["Traffic_Signs"], script, junctions)
    rates["Traffic_Signs"] = signs.pop("value")
    counts["Traffic_Signs"] = signs
    values = list(rates.values())
    rates["mean"] = None if None in values else sum(values) / len(ABILITY_NAMES)
    return rates, counts


# ------------------------------------------------------------------------------------------------ one file


def _check(name: str, recorded: float, computed: float, alternatives: dict[str, float]) -> dict[str, Any]:
    entry: dict[str, Any] = {"field": name, "recorded": recorded, "computed": computed,
                             "match": _close(recorded, computed)}
    if not entry["match"]:
        explained = [label for label, value in alternatives.items() if _close(recorded, value)]
        entry["note"] = f"recorded value equals {explained[0]}" if explained else "recorded value not reproduced"
    return entry


def _checks(result: ResultFile, summary: dict[str, Any], totals: _Totals) -> list[dict[str, Any]]:
    """Compare with the values the file records itself; explain a mismatch where another denominator fits."""
    checks = []
    n, expected = totals.records, summary["n_expected"]
    if result.recorded_driving_score is not None and summary["driving_score"] is not None:
        alternatives = {f"the sum over the {expected} expected routes": totals.composed / max(expected, 1),
                        "the sum over 220 routes": totals.composed / 220}
        checks.append(_check("driving score", result.recorded_driving_score, summary["driving_score"], alternatives))
    if result.recorded_success_rate is not None and summary["success_rate"] is not None:
        alternatives = {f"successes over the {expected} expected routes": 100.0 * totals.successes / max(expected, 1),
                        "successes over 220 routes": 100.0 * totals.successes / 220}
        checks.append(
            _check("success rate", 100.0 * result.recorded_success_rate, summary["success_rate"], alternatives)
        )
    if result.recorded_eval_num is not None:
        checks.append(_check("eval num", float(result.recorded_eval_num), float(n), {}))
    return checks


def summarize_file(
    result: ResultFile,
    expected: list[str],
    scenario_types: dict[str, str] | None,
    abilities: dict[str, tuple[str, ...]],
    *,
    ability_script: str = DEFAULT_ABILITY_SCRIPT,
    junctions: dict[str, RouteJunction] | None = None,
) -> dict[str, Any]:
    """One file's metrics against the expected route keys (see the module docstring)."""
    records = list(result.records)
    present = {r.route_key for r in records}
    missing = _sort_keys(set(expected) - present)
    unexpected = _sort_keys(present - set(expected))
    totals = _Totals(
        composed=sum(r.score_composed for r in records),
        route=sum(r.score_route for r in records),
        penalty=sum(r.score_penalty for r in records),
        successes=sum(r.success for r in records),
        records=len(records),
    )
    n = totals.records
    n_expected = n + len(missing)  # expected routes; a duplicate record counts once more, as in the merge
    in_expected = [r for r in records if r.route_key in set(expected)]
    rates, counts = ability_scores(in_expected, scenario_types, abilities, ability_script, junctions)
    summary: dict[str, Any] = {
        "path": str(result.path),
        "n_routes": n,
        "n_expected": n_expected,
        "missing_routes": missing,
        "unexpected_routes": unexpected,
        "driving_score": _ratio(totals.composed, n),
        "success_rate": _ratio(100.0 * totals.successes, n),
        "route_completion": _ratio(totals.route, n),
        "infraction_score": _ratio(totals.penalty, n),
        "driving_score_present": _ratio(totals.composed, n),
        "success_rate_present": _ratio(100.0 * totals.successes, n),
        "route_completion_present": _ratio(totals.route, n),
        "driving_score_expected": _ratio(totals.composed, n_expected),
        "success_rate_expected": _ratio(100.0 * totals.successes, n_expected),
        "route_completion_expected": _ratio(totals.route, n_expected),
        "n_success": totals.successes,
        "abilities": rates,
        "ability_counts": counts,
    }
    summary["checks"] = _checks(result, summary, totals)
    return summary


# ------------------------------------------------------------------------------------------------ over files


def mean_std(values: list[float | None], ddof: int) -> tuple[float | None, float | None]:
    """Mean and standard deviation with `ddof` (0: population, 1: sample); None when a value is missing,
    std 0.0 when there are no more values than ddof."""
    if not values or None in values:
        return None, None
    present = [float(v) for v in values if v is not None]
    mean = sum(present) / len(present)
    if len(present) <= ddof:
        return mean, 0.0
    return mean, math.sqrt(sum((v - mean) ** 2 for v in present) / (len(present) - ddof))


def _over_files(files: list[dict[str, Any]], ddof: int) -> tuple[dict[str, Any], dict[str, Any]]:
    mean: dict[str, Any] = {"abilities": {}}
    std: dict[str, Any] = {"abilities": {}}
    for metric in (*METRICS, "driving_score_expected", "success_rate_expected"):
        mean[metric], std[metric] = mean_std([f[metric] for f in files], ddof)
    for name in (*ABILITY_NAMES, "mean"):
        mean["abilities"][name], std["abilities"][name] = mean_std([f["abilities"][name] for f in files], ddof)
    return mean, std


def traffic_signs_note(script: str, junctions_path: str | Path | None) -> str:
    if junctions_path is None:
        return ("Traffic_Signs: SUCCESS ONLY. Bench2Drive's rule adds a junction check that needs the CARLA map; "
                "give --junctions FILE (python -m bluevla.clients.carla_agent junctions) to apply it.")
    if script == "0.0.4":
        return (f"Traffic_Signs: Bench2Drive 0.0.4 rule (success, or a passed junction check on a failed route), "
                f"junctions from {junctions_path}.")
    return (f"Traffic_Signs: Bench2Drive {script} rule (success and junction check, one entry each), junctions from "
            f"{junctions_path}.")


def analyze_results(paths: list[str | Path], routes_dir: str | Path | None = None, *,
                    junctions_path: str | Path | None = None,
                    ability_script: str = DEFAULT_ABILITY_SCRIPT) -> dict[str, Any]:
    """The `analyze results` report: {"files", "mean", "std", "std_sample", "std_ddof", "traffic_signs_rule",
    "ability_script", "notes"}."""
    if not paths:
        raise ValueError("FILE: give at least one result file")
    abilities = load_abilities(ability_script)
    results = [load_results(p) for p in paths]
    scenario_types = load_route_scenarios(routes_dir) if routes_dir is not None else None
    junctions = load_route_junctions(junctions_path) if junctions_path is not None else None
    if scenario_types is not None:
        expected = _sort_keys(list(scenario_types))
        expected_from = f"the route files in {routes_dir}"
    else:
        expected = _sort_keys({r.route_key for result in results for r in result.records})
        expected_from = "the union of the routes over the given files"
    files = [summarize_file(r, expected, scenario_types, abilities, ability_script=ability_script,
                            junctions=junctions) for r in results]
    mean, std = _over_files(files, STD_DDOF)
    _, std_sample = _over_files(files, 1)
    listed = {t for types in abilities.values() for t in types}
    seen = set(scenario_types.values()) if scenario_types else {r.scenario_type for x in results for r in x.records}
    unmatched = sorted(seen - listed)
    notes = [
        "DS, SR, RC, IS: means over the records present in each file (Bench2Drive's merge_route_json.py, the files' "
        "own fields); '÷ expected' divides by the expected routes, missing ones counting 0.",
        f"expected routes: {len(expected)}, from {expected_from}.",
        "over files: mean and population std (ddof 0) of the per-file values; std_sample has ddof 1.",
        f"abilities: Bench2Drive's ability script {ability_script} (lists and rule).",
        traffic_signs_note(ability_script, junctions_path),
    ]
    if unmatched:
        notes.append(f"scenario types in no ability list of script {ability_script}: {', '.join(unmatched)}")
    return {"files": files, "mean": mean, "std": std, "std_sample": std_sample, "std_ddof": STD_DDOF,
            "ability_script": ability_script,
            "traffic_signs_rule": files[0]["ability_counts"]["Traffic_Signs"]["rule"], "notes": notes}


# ------------------------------------------------------------------------------------------------ console


def _fmt(value: float | None, width: int = 7, digits: int = 2) -> str:
    return f"{'-':>{width}}" if value is None else f"{value:>{width}.{digits}f}"


def format_report(report: dict[str, Any]) -> str:
    """Console tables: metrics and abilities per file, then mean ± std, missing routes, checks and notes."""
    short = {"Overtaking": "Overtake", "Merging": "Merge", "Emergency_Brake": "EmgBrake",
             "Give_Way": "GiveWay", "Traffic_Signs": "TrafSign", "mean": "AbilMean"}
    head = f"{'file':<32} {'routes':>9} {'DS':>7} {'SR%':>7} {'RC':>7} {'IS':>7} " + " ".join(
        f"{short[n]:>8}" for n in short
    )
    lines = [head, "-" * len(head)]

    def row(label: str, routes: str, values: dict[str, Any]) -> str:
        cells = " ".join(_fmt(values[m]) for m in METRICS[:3]) + " " + _fmt(values["infraction_score"], 7, 3)
        ability = " ".join(_fmt(values["abilities"][n], 8) for n in short)
        return f"{label[-32:]:<32} {routes:>9} {cells} {ability}"

    for f in report["files"]:
        lines.append(row(Path(f["path"]).name, f"{f['n_routes']}/{f['n_expected']}", f))
    if len(report["files"]) > 1:
        lines.append(row("mean", "", report["mean"]))
        lines.append(row("std (population, ddof 0)", "", report["std"]))
        lines.append(row("std (sample, ddof 1)", "", report["std_sample"]))
    for f in report["files"]:
        name = Path(f["path"]).name
        if f["missing_routes"]:
            lines.append(f"{name}: missing routes ({len(f['missing_routes'])}): {' '.join(f['missing_routes'])}; "
                         f"÷ {f['n_expected']} expected (missing = 0): DS {f['driving_score_expected']:.2f}, "
                         f"SR {f['success_rate_expected']:.2f} %")
        if f["unexpected_routes"]:
            lines.append(f"{name}: routes not in the route files: {' '.join(f['unexpected_routes'])}")
        for check in f["checks"]:
            verdict = "matches" if check["match"] else f"MISMATCH ({check['note']})"
            lines.append(f"{name}: {check['field']}: recorded {check['recorded']:.6g}, "
                         f"computed {check['computed']:.6g}: {verdict}")
    lines.extend(f"note: {n}" for n in report["notes"])
    return "\n".join(lines)


__all__ = [
    "ABILITY_NAMES",
    "ABILITY_SCRIPTS",
    "DEFAULT_ABILITY_SCRIPT",
    "ability_scores",
    "analyze_results",
    "format_report",
    "junction_passed",
    "load_abilities",
    "mean_std",
    "summarize_file",
    "traffic_signs_note",
]
