"""Bench2Drive metrics of closed-loop result files: per file and mean ± std over files.

Definitions (Bench2Drive's tools/merge_route_json.py and tools/ability_benchmark.py):
- success: status Completed or Perfect and no infraction other than min_speed_infractions.
- driving score: sum of per-route `score_composed` over the expected routes; success rate (percent) and route
  completion (`score_route`) likewise. A route missing from a file counts as 0 / failed, as the leaderboard's merge
  does (it divides by the 220 routes); the `*_present` variants average over the records present instead.
- infraction score: mean `score_penalty` over the records present (a route never run has no penalty).
- abilities: success rate (percent) over the present routes whose scenario type is in the ability's list (the route
  XML's type with --routes, else the record's scenario_name without its `_N`); mean = sum of the five / 5. The lists
  are Bench2Drive's verbatim, upstream spellings included, so four scenario types match no ability (see notes).
  Traffic_Signs is scored by success alone: upstream also requires junction completion from the CARLA map.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

from bluevla.models.toolkit.outcomes import ResultFile, load_results, load_route_scenarios

ABILITY_NAMES: tuple[str, ...] = ("Overtaking", "Merging", "Emergency_Brake", "Give_Way", "Traffic_Signs")
METRICS: tuple[str, ...] = ("driving_score", "success_rate", "route_completion", "infraction_score")
TRAFFIC_SIGNS_NOTE = (
    "Traffic_Signs is scored by success alone: Bench2Drive also requires junction completion, "
    "which needs the CARLA map (not available offline)."
)
STD_DDOF = 1  # sample standard deviation over files (0.0 for a single file)


def load_abilities() -> dict[str, tuple[str, ...]]:
    """Bench2Drive's five ability → scenario-type lists, embedded in the package."""
    text = resources.files("bluevla.models.toolkit").joinpath("bench2drive_abilities.json").read_text()
    return {name: tuple(types) for name, types in json.loads(text)["abilities"].items()}


def _sort_keys(keys: set[str] | list[str]) -> list[str]:
    """Numeric route keys in numeric order, others after them in text order."""
    return sorted(keys, key=lambda k: (0, int(k), "") if k.isdigit() else (1, 0, k))


def _close(a: float, b: float) -> bool:
    return abs(a - b) <= 1e-6 * max(1.0, abs(a), abs(b))


@dataclass(frozen=True)
class _Totals:
    composed: float  # sum of score_composed
    route: float  # sum of score_route
    penalty: float  # sum of score_penalty
    successes: int
    records: int


def _check(name: str, recorded: float, computed: float, alternatives: dict[str, float]) -> dict[str, Any]:
    entry: dict[str, Any] = {"field": name, "recorded": recorded, "computed": computed,
                             "match": _close(recorded, computed)}
    if not entry["match"]:
        explained = [label for label, value in alternatives.items() if _close(recorded, value)]
        entry["note"] = f"recorded value equals {explained[0]}" if explained else "recorded value not reproduced"
    return entry


def summarize_file(
    result: ResultFile,
    expected: list[str],
    scenario_types: dict[str, str] | None,
    abilities: dict[str, tuple[str, ...]],
) -> dict[str, Any]:
    """One file's metrics against the expected route keys (see the module docstring)."""
    records = result.records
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
    denominator = totals.records + len(missing)  # expected routes; a duplicate record counts once more

    def ratio(total: float, count: int) -> float | None:
        return total / count if count else None

    ability_counts = {name: [0, 0] for name in ABILITY_NAMES}
    for record in records:
        kind = (scenario_types or {}).get(record.route_key) or record.scenario_type
        for name in ABILITY_NAMES:
            if kind in abilities[name]:
                ability_counts[name][1] += 1
                ability_counts[name][0] += int(record.success)
    ability_rates = {name: ratio(100.0 * s, n) for name, (s, n) in ability_counts.items()}
    rates = list(ability_rates.values())
    ability_rates["mean"] = None if None in rates else sum(rates) / len(ABILITY_NAMES)

    summary: dict[str, Any] = {
        "path": str(result.path),
        "n_routes": totals.records,
        "n_expected": len(expected),
        "missing_routes": missing,
        "unexpected_routes": unexpected,
        "driving_score": ratio(totals.composed, denominator),
        "success_rate": ratio(100.0 * totals.successes, denominator),
        "route_completion": ratio(totals.route, denominator),
        "infraction_score": ratio(totals.penalty, totals.records),
        "driving_score_present": ratio(totals.composed, totals.records),
        "success_rate_present": ratio(100.0 * totals.successes, totals.records),
        "route_completion_present": ratio(totals.route, totals.records),
        "n_success": totals.successes,
        "abilities": ability_rates,
        "ability_counts": {name: {"success": s, "routes": n} for name, (s, n) in ability_counts.items()},
    }
    summary["checks"] = _checks(result, summary, totals)
    return summary


def _checks(result: ResultFile, summary: dict[str, Any], totals: _Totals) -> list[dict[str, Any]]:
    """Compare with the values the file records itself; explain a mismatch where another denominator fits."""
    checks = []
    n = totals.records
    if result.recorded_driving_score is not None and summary["driving_score"] is not None:
        alternatives = {"the mean over the records present": totals.composed / n if n else math.nan,
                        "the sum over 220 routes": totals.composed / 220}
        checks.append(_check("driving score", result.recorded_driving_score, summary["driving_score"], alternatives))
    if result.recorded_success_rate is not None and summary["success_rate"] is not None:
        alternatives = {"the rate over the records present": 100.0 * totals.successes / n if n else math.nan,
                        "successes over 220 routes": 100.0 * totals.successes / 220}
        checks.append(
            _check("success rate", 100.0 * result.recorded_success_rate, summary["success_rate"], alternatives)
        )
    if result.recorded_eval_num is not None:
        checks.append(_check("eval num", float(result.recorded_eval_num), float(n), {}))
    return checks


def _mean_std(values: list[float | None]) -> tuple[float | None, float | None]:
    present = [v for v in values if v is not None]
    if not present or len(present) < len(values):
        return None, None
    mean = sum(present) / len(present)
    if len(present) <= STD_DDOF:
        return mean, 0.0
    return mean, math.sqrt(sum((v - mean) ** 2 for v in present) / (len(present) - STD_DDOF))


def analyze_results(paths: list[str | Path], routes_dir: str | Path | None = None) -> dict[str, Any]:
    """The `analyze results` report: {"files": [...], "mean": {...}, "std": {...}, "notes": [...]}."""
    if not paths:
        raise ValueError("FILE: give at least one result file")
    results = [load_results(p) for p in paths]
    scenario_types = load_route_scenarios(routes_dir) if routes_dir is not None else None
    if scenario_types is not None:
        expected = _sort_keys(list(scenario_types))
        expected_from = f"the route files in {routes_dir}"
    else:
        expected = _sort_keys({r.route_key for result in results for r in result.records})
        expected_from = "the union of the routes over the given files"
    abilities = load_abilities()
    files = [summarize_file(r, expected, scenario_types, abilities) for r in results]
    mean: dict[str, Any] = {"abilities": {}}
    std: dict[str, Any] = {"abilities": {}}
    for metric in METRICS:
        mean[metric], std[metric] = _mean_std([f[metric] for f in files])
    for name in (*ABILITY_NAMES, "mean"):
        mean["abilities"][name], std["abilities"][name] = _mean_std([f["abilities"][name] for f in files])
    listed = {t for types in abilities.values() for t in types}
    seen = set(scenario_types.values()) if scenario_types else {r.scenario_type for x in results for r in x.records}
    unmatched = sorted(seen - listed)
    notes = [TRAFFIC_SIGNS_NOTE, f"expected routes: {len(expected)}, from {expected_from}; missing ones count as 0."]
    if unmatched:
        notes.append(f"scenario types in no ability list (upstream spellings differ): {', '.join(unmatched)}")
    return {"files": files, "mean": mean, "std": std, "std_ddof": STD_DDOF, "notes": notes}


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
        lines.append(row(f"std (ddof={report['std_ddof']})", "", report["std"]))
    for f in report["files"]:
        if f["missing_routes"]:
            lines.append(
                f"{Path(f['path']).name}: missing routes ({len(f['missing_routes'])}): {' '.join(f['missing_routes'])}"
            )
        if f["unexpected_routes"]:
            lines.append(f"{Path(f['path']).name}: routes not in the route files: {' '.join(f['unexpected_routes'])}")
        for check in f["checks"]:
            verdict = "matches" if check["match"] else f"MISMATCH ({check['note']})"
            lines.append(
                f"{Path(f['path']).name}: {check['field']}: recorded {check['recorded']:.6g}, "
                f"computed {check['computed']:.6g}: {verdict}"
            )
    lines.extend(f"note: {n}" for n in report["notes"])
    return "\n".join(lines)


__all__ = ["ABILITY_NAMES", "analyze_results", "format_report", "load_abilities", "summarize_file"]
