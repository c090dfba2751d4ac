"""`analyze results` metrics: hand-computed small files, missing routes, self-checks, the Traffic_Signs rule, and
the real release file."""

from __future__ import annotations

import json
import math

import pytest

from bluevla.models.toolkit.analyze_results import (
    ABILITY_NAMES,
    analyze_results,
    format_report,
    load_abilities,
    mean_std,
)

from outcome_builders import record, write_junctions, write_results

MIN_SPEED_ONLY = {"min_speed_infractions": ["Average speed is 55.83% of the surrounding traffic's one"]}
RED_LIGHT = {"red_light": ["Agent ran a red light 3101 at (x=1.0, y=2.0, z=0.0)"]}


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
    assert report["traffic_signs_rule"] == "success only"
    assert any("Traffic_Signs: SUCCESS ONLY" in note for note in report["notes"])


def test_headline_averages_over_the_records_present(tmp_path):
    # b has 4 of the 5 routes; its own fields were written by Bench2Drive's merge: mean over its records
    report = analyze_results([_file_a(tmp_path), _file_b(tmp_path, driving_score=87.5, success_rate=0.75,
                                                         eval_num=4)])
    a, b = report["files"]
    assert a["missing_routes"] == [] and b["missing_routes"] == ["5"]
    assert b["n_routes"] == 4 and b["n_expected"] == 5
    assert b["driving_score"] == pytest.approx(350 / 4)  # 87.5: the headline, as the merge
    assert b["success_rate"] == pytest.approx(75.0) and b["route_completion"] == pytest.approx(350 / 4)
    assert b["driving_score_expected"] == pytest.approx(350 / 5)  # 70: ÷ expected, missing = 0, labelled
    assert b["success_rate_expected"] == pytest.approx(60.0)
    assert b["infraction_score"] == pytest.approx(1.0)
    assert all(check["match"] for check in b["checks"]) and len(b["checks"]) == 3
    # over files: mean of 82 and 87.5, population std 2.75; sample std 2.75·√2
    assert report["mean"]["driving_score"] == pytest.approx(84.75)
    assert report["std"]["driving_score"] == pytest.approx(2.75) and report["std_ddof"] == 0
    assert report["std_sample"]["driving_score"] == pytest.approx(2.75 * math.sqrt(2))
    assert report["mean"]["success_rate"] == pytest.approx(67.5) and report["std"]["success_rate"] == 7.5
    assert report["mean"]["driving_score_expected"] == pytest.approx(76.0)
    printed = format_report(report)
    assert "b.json: missing routes (1): 5; ÷ 5 expected (missing = 0): DS 70.00, SR 60.00 %" in printed
    assert "std (population, ddof 0)" in printed and "std (sample, ddof 1)" in printed


def test_a_file_that_divided_by_the_expected_routes_is_flagged_and_explained(tmp_path):
    report = analyze_results([_file_a(tmp_path), _file_b(tmp_path, driving_score=70.0, success_rate=0.6)])
    b = report["files"][1]
    assert [c["match"] for c in b["checks"]] == [False, False]
    assert all("over the 5 expected routes" in c["note"] for c in b["checks"])


def test_mean_std_conventions():
    assert mean_std([1.0, 2.0, 3.0], 0) == pytest.approx((2.0, math.sqrt(2 / 3)))
    assert mean_std([1.0, 2.0, 3.0], 1) == pytest.approx((2.0, 1.0))
    assert mean_std([5.0], 1) == (5.0, 0.0)
    assert mean_std([1.0, None], 0) == (None, None)


def _signs_file(tmp_path):
    """Four Traffic_Signs routes (T_Junction is in no other list), 100 m traced, junction at waypoint 50:
    a pass needs completion > (50 + 8) / 100."""
    return write_results(tmp_path / "signs.json", [
        record("RouteScenario_11_rep0", scenario="T_Junction_1"),  # success; junction passed
        record("RouteScenario_12_rep0", scenario="T_Junction_2", status="Failed - Agent timed out",
               score_route=60.0),  # failed; 0.60 > 0.58, no sign infraction: junction passed
        record("RouteScenario_13_rep0", scenario="T_Junction_3", status="Failed - Agent timed out",
               score_route=58.0),  # failed; 0.58 is not > 0.58
        record("RouteScenario_14_rep0", scenario="T_Junction_4", infractions=RED_LIGHT),  # failed; red light
    ])


def test_traffic_signs_junction_rule_by_script_version(tmp_path):
    path = _signs_file(tmp_path)
    junctions = write_junctions(tmp_path / "j.json", {k: (100, 50) for k in ("11", "12", "13", "14")})
    plain = analyze_results([path])["files"][0]
    assert plain["abilities"]["Traffic_Signs"] == pytest.approx(25.0)  # 1 success of 4
    v003 = analyze_results([path], junctions_path=junctions)
    counts = v003["files"][0]["ability_counts"]["Traffic_Signs"]
    assert counts["routes"] == 4 and counts["success"] == 1 and counts["junction_pass"] == 2
    assert v003["files"][0]["abilities"]["Traffic_Signs"] == pytest.approx(100 * (1 + 2) / 8)  # 37.5
    assert v003["traffic_signs_rule"].startswith("Bench2Drive 0.0.3")
    assert any("junctions from" in n and "j.json" in n for n in v003["notes"])
    v004 = analyze_results([path], junctions_path=junctions, ability_script="0.0.4")
    assert v004["files"][0]["ability_counts"]["Traffic_Signs"]["junction_pass"] == 1  # failed routes only
    assert v004["files"][0]["abilities"]["Traffic_Signs"] == pytest.approx(100 * (1 + 1) / 4)  # 50
    # the other four abilities have no route here: no mean
    assert v003["files"][0]["abilities"]["mean"] is None


def test_junction_file_problems_name_the_route_or_field(tmp_path):
    path = _signs_file(tmp_path)
    partial = write_junctions(tmp_path / "partial.json", {"11": (100, 50), "12": (100, 50)})
    with pytest.raises(ValueError, match=r"no junction entry for Traffic_Signs route\(s\) 13 14"):
        analyze_results([path], junctions_path=partial)
    none = write_junctions(tmp_path / "none.json", {k: (100, None) for k in ("11", "12", "13", "14")})
    with pytest.raises(ValueError, match="route 11: no junction waypoint"):
        analyze_results([path], junctions_path=none)
    # 0.0.4 checks failed routes only: route 11 succeeds, so its missing junction is never asked for
    partial_ok = write_junctions(tmp_path / "failed_only.json", {k: (100, 50) for k in ("12", "13", "14")})
    assert analyze_results([path], junctions_path=partial_ok, ability_script="0.0.4")["files"][0]["abilities"][
        "Traffic_Signs"] == pytest.approx(50.0)
    bad = write_junctions(tmp_path / "bad.json", {"11": (10, 11)})
    with pytest.raises(ValueError, match=r"bad.json: routes.11.first_junction"):
        analyze_results([path], junctions_path=bad)
    (tmp_path / "other.json").write_text(json.dumps({"routes": {}}))
    with pytest.raises(ValueError, match="other.json: format"):
        analyze_results([path], junctions_path=tmp_path / "other.json")
    with pytest.raises(FileNotFoundError, match="--junctions: file not found"):
        analyze_results([path], junctions_path=tmp_path / "absent.json")


def test_ability_lists_by_script_version(tmp_path):
    path = write_results(tmp_path / "s.json", [record("RouteScenario_1_rep0", scenario="MergerIntoSlowTraffic_1"),
                                               record("RouteScenario_2_rep0", scenario="ParkingCrossingPedestrian_1",
                                                      success=False)])
    new = analyze_results([path])["files"][0]["ability_counts"]  # default 0.0.3: the route files' spellings
    assert new["Merging"] == {"routes": 1, "success": 1} and new["Emergency_Brake"] == {"routes": 1, "success": 0}
    old = analyze_results([path], ability_script="pre-0.0.3")
    assert old["files"][0]["ability_counts"]["Merging"]["routes"] == 0
    assert any("MergerIntoSlowTraffic" in n for n in old["notes"])
    with pytest.raises(ValueError, match="--ability-script"):
        load_abilities("9.9")


def test_abilities_use_the_first_record_of_a_repeated_route(tmp_path):
    path = write_results(tmp_path / "dup.json", [record("RouteScenario_1_rep0", scenario="Accident_1"),
                                                 record("RouteScenario_1_rep1", scenario="Accident_1",
                                                        success=False)])
    (f,) = analyze_results([path])["files"]
    assert f["ability_counts"]["Overtaking"] == {"routes": 1, "success": 1}  # as the ability script's lookup
    assert f["n_routes"] == 2 and f["success_rate"] == pytest.approx(50.0)  # as the merge: every record


def test_embedded_ability_lists_equal_bench2drives(shared_data):
    released = json.loads((shared_data / "bench2drive_abilities.json").read_text())["abilities"]
    embedded = load_abilities("pre-0.0.3")
    assert tuple(embedded) == ABILITY_NAMES
    assert {k: list(v) for k, v in embedded.items()} == released


def _independent_scores(records: list[dict]) -> tuple[float, float]:
    """Bench2Drive's merge formulas, written out again: means over the records."""
    successes = 0
    for rd in records:
        if rd["status"] in ("Completed", "Perfect") and not any(
            v for k, v in rd["infractions"].items() if k != "min_speed_infractions"
        ):
            successes += 1
    return sum(rd["scores"]["score_composed"] for rd in records) / len(records), successes / len(records)


def test_real_file_matches_its_own_scores(shared_data):
    path = shared_data / "blue_release" / "bench2drive_merged_1.json"
    raw = json.loads(path.read_text())
    driving, success = _independent_scores(raw["_checkpoint"]["records"])
    assert driving == pytest.approx(raw["driving score"], abs=1e-9)
    assert success == pytest.approx(raw["success rate"], abs=1e-12)
    report = analyze_results([path], routes_dir=shared_data / "blue_release" / "routes")
    (f,) = report["files"]
    assert f["n_routes"] == 220 and f["missing_routes"] == []
    assert f["driving_score"] == pytest.approx(raw["driving score"], abs=1e-9)
    assert f["success_rate"] == pytest.approx(100.0 * raw["success rate"], abs=1e-9)
    assert all(check["match"] for check in f["checks"])
    counts = f["ability_counts"]
    assert counts["Give_Way"]["routes"] == 10  # InvadingTurn and YieldToEmergencyVehicle, 5 routes each
    assert counts["Traffic_Signs"]["routes"] == 95  # 19 scenario types × 5 routes under the 0.0.3 lists
    old = analyze_results([path], routes_dir=shared_data / "blue_release" / "routes", ability_script="pre-0.0.3")
    assert old["files"][0]["ability_counts"]["Traffic_Signs"]["routes"] == 90


def test_real_file_with_routes_removed(shared_data, tmp_path):
    source = shared_data / "blue_release" / "bench2drive_merged_1.json"
    raw = json.loads(source.read_text())
    records = raw["_checkpoint"]["records"]
    removed = {records[0]["route_id"], records[17]["route_id"]}
    kept = [r for r in records if r["route_id"] not in removed]
    driving, success = _independent_scores(kept)
    # as Bench2Drive's merge writes it for the remaining 218 records
    merged = write_results(tmp_path / "merged_218.json", kept, driving_score=driving, success_rate=success,
                           eval_num=len(kept))
    report = analyze_results([merged], routes_dir=shared_data / "blue_release" / "routes")
    (f,) = report["files"]
    assert f["missing_routes"] == sorted((r.split("_")[1] for r in removed), key=int) and f["n_routes"] == 218
    assert f["driving_score"] == pytest.approx(driving, abs=1e-9)
    assert f["success_rate"] == pytest.approx(100.0 * success, abs=1e-9)
    total = sum(r["scores"]["score_composed"] for r in kept)
    assert f["driving_score_expected"] == pytest.approx(total / 220, abs=1e-9)
    assert f["driving_score_expected"] < f["driving_score"]
    assert all(c["match"] for c in f["checks"])
    # without route files, missing routes are found against the union over the given files
    union = analyze_results([source, merged])
    assert union["files"][0]["missing_routes"] == [] and union["files"][1]["missing_routes"] == f["missing_routes"]
