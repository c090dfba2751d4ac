"""`analyze results` metrics: hand-computed small files, missing routes, self-checks, and the real release file."""

from __future__ import annotations

import json
import math

import pytest

from bluevla.models.toolkit.analyze_results import ABILITY_NAMES, analyze_results, load_abilities

from outcome_builders import record, write_results

MIN_SPEED_ONLY = {"min_speed_infractions": ["Average speed is 55.83% of the surrounding traffic's one"]}


def _file_a(tmp_path, **top):
    return write_results(tmp_path / "a.json", [
        record("RouteScenario_1_rep0", scenario="Accident_1"),  # Overtaking, success, DS 100
        record("RouteScenario_2_rep0", scenario="InvadingTurn_1", success=False),  # Give_Way, DS 60 (penalty 0.6)
        record("RouteScenario_3_rep0", scenario="ControlLoss_1", infractions=MIN_SPEED_ONLY),  # success
        record("RouteScenario_4_rep0", scenario="PedestrianCrossing_1", status="Failed - Agent timed out",
               score_route=50.0),  # Emergency_Brake + Traffic_Signs, DS 50, no infraction but failed status
        record("RouteScenario_5_rep0", scenario="HighwayExit_1"),  # Merging, success
    ], **top)


def _file_b(tmp_path, **top):
    return write_results(tmp_path / "b.json", [  # route 5 missing, route 2 succeeds this time
        record("RouteScenario_1_rep0", scenario="Accident_1"),
        record("RouteScenario_2_rep0", scenario="InvadingTurn_1"),
        record("RouteScenario_3_rep0", scenario="ControlLoss_1"),
        record("RouteScenario_4_rep0", scenario="PedestrianCrossing_1", status="Failed - Agent timed out",
               score_route=50.0),
    ], **top)


def test_hand_computed_metrics_and_abilities(tmp_path):
    report = analyze_results([_file_a(tmp_path, driving_score=82.0, success_rate=0.6, eval_num=5)])
    (a,) = report["files"]
    assert a["n_routes"] == 5 and a["missing_routes"] == []
    assert a["driving_score"] == pytest.approx((100 + 60 + 100 + 50 + 100) / 5)  # 82
    assert a["success_rate"] == pytest.approx(60.0)  # routes 1, 3, 5
    assert a["route_completion"] == pytest.approx(450 / 5)
    assert a["infraction_score"] == pytest.approx(4.6 / 5)
    assert a["abilities"] == pytest.approx({"Overtaking": 100.0, "Merging": 100.0, "Emergency_Brake": 50.0,
                                            "Give_Way": 0.0, "Traffic_Signs": 0.0, "mean": 50.0})
    assert all(check["match"] for check in a["checks"]) and len(a["checks"]) == 3
    assert any("Traffic_Signs is scored by success alone" in note for note in report["notes"])


def test_missing_routes_are_listed_and_count_as_zero(tmp_path):
    report = analyze_results([_file_a(tmp_path), _file_b(tmp_path, driving_score=87.5)])
    a, b = report["files"]
    assert a["missing_routes"] == [] and b["missing_routes"] == ["5"]
    assert b["n_routes"] == 4 and b["n_expected"] == 5
    assert b["driving_score"] == pytest.approx(350 / 5)  # the missing route scores 0
    assert b["driving_score_present"] == pytest.approx(350 / 4)
    assert b["success_rate"] == pytest.approx(60.0) and b["success_rate_present"] == pytest.approx(75.0)
    assert b["infraction_score"] == pytest.approx(1.0)  # over the records present
    (check,) = b["checks"]  # the file recorded the mean over its present records: reported, explained
    assert not check["match"] and "mean over the records present" in check["note"]
    assert report["mean"]["driving_score"] == pytest.approx(76.0)
    assert report["std"]["driving_score"] == pytest.approx(math.sqrt(72.0))  # sample std of 82 and 70
    assert report["mean"]["success_rate"] == pytest.approx(60.0) and report["std"]["success_rate"] == 0.0
    assert report["mean"]["abilities"]["Give_Way"] == pytest.approx(50.0)


def test_embedded_ability_lists_equal_bench2drives(shared_data):
    released = json.loads((shared_data / "bench2drive_abilities.json").read_text())["abilities"]
    embedded = load_abilities()
    assert tuple(embedded) == ABILITY_NAMES
    assert {k: list(v) for k, v in embedded.items()} == released


def _independent_scores(records: list[dict], n_routes: int) -> tuple[float, float]:
    """The leaderboard merge's formulas, written out again: sums over the 220 routes."""
    successes = 0
    for rd in records:
        if rd["status"] in ("Completed", "Perfect") and not any(
            v for k, v in rd["infractions"].items() if k != "min_speed_infractions"
        ):
            successes += 1
    return sum(rd["scores"]["score_composed"] for rd in records) / n_routes, successes / n_routes


def test_real_file_matches_its_own_scores(shared_data):
    path = shared_data / "blue_release" / "bench2drive_merged_1.json"
    raw = json.loads(path.read_text())
    driving, success = _independent_scores(raw["_checkpoint"]["records"], 220)
    assert driving == pytest.approx(raw["driving score"], abs=1e-9)
    assert success == pytest.approx(raw["success rate"], abs=1e-12)
    report = analyze_results([path], routes_dir=shared_data / "blue_release" / "routes")
    (f,) = report["files"]
    assert f["n_routes"] == 220 and f["missing_routes"] == []
    assert f["driving_score"] == pytest.approx(raw["driving score"], abs=1e-9)
    assert f["success_rate"] == pytest.approx(100.0 * raw["success rate"], abs=1e-9)
    assert all(check["match"] for check in f["checks"])
    counts = f["ability_counts"]
    assert sum(c["routes"] for c in counts.values()) > 0
    assert counts["Give_Way"]["routes"] == 10  # InvadingTurn and YieldToEmergencyVehicle, 5 routes each


def test_real_file_with_routes_removed(shared_data, tmp_path):
    source = shared_data / "blue_release" / "bench2drive_merged_1.json"
    raw = json.loads(source.read_text())
    records = raw["_checkpoint"]["records"]
    removed = {records[0]["route_id"], records[17]["route_id"], records[100]["route_id"]}
    kept = [r for r in records if r["route_id"] not in removed]
    driving, success = _independent_scores(kept, 220)
    # as the leaderboard's merge would write it for the remaining 217 records
    merged = write_results(tmp_path / "merged_217.json", kept, driving_score=driving, success_rate=success,
                           eval_num=len(kept))
    stale = write_results(tmp_path / "stale.json", kept, driving_score=raw["driving score"],
                          success_rate=raw["success rate"], eval_num=raw["eval num"])
    report = analyze_results([merged, stale], routes_dir=shared_data / "blue_release" / "routes")
    expected_missing = sorted((r.split("_")[1] for r in removed), key=int)
    for f in report["files"]:
        assert f["missing_routes"] == expected_missing and f["n_routes"] == 217
        assert f["driving_score"] == pytest.approx(driving, abs=1e-9)
        assert f["success_rate"] == pytest.approx(100.0 * success, abs=1e-9)
    assert all(c["match"] for c in report["files"][0]["checks"])
    assert [c["match"] for c in report["files"][1]["checks"]] == [False, False, False]
    # without route files, missing routes are found against the union over the given files
    union = analyze_results([source, merged])
    assert union["files"][0]["missing_routes"] == [] and union["files"][1]["missing_routes"] == expected_missing
