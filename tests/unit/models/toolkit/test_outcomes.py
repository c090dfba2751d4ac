"""Outcome ingestion: route keys, infraction locations, the success rule, result files, manifests, route XMLs."""

from __future__ import annotations

import json

import pytest

from bluevla.models.toolkit.outcomes import (
    load_manifest,
    load_results,
    load_route_scenarios,
    parse_location,
    route_key,
)

from outcome_builders import record, write_manifest, write_results


@pytest.mark.parametrize(
    ("spelled", "key"),
    [
        ("RouteScenario_4937_rep0", "4937"),
        ("RouteScenario_12_rep3", "12"),
        ("RouteScenario_4937", "4937"),
        ("4937", "4937"),
        ("highway_seed3_rep1", "highway_seed3"),
        ("my-route", "my-route"),
    ],
)
def test_route_key_matches_repetitions_and_xml_ids(spelled, key):
    assert route_key(spelled) == key


def test_parse_location_reads_leaderboard_messages():
    collision = ("Agent collided against object with type=static.fence and id=0 at (x=-2582.508, y=-93.528, "
                 "z=173.19) at time=12.150s [CARLA Frame: 1581, Agent Step: 242]")
    assert parse_location(collision) == (-2582.508, -93.528, 173.19)
    assert parse_location("Agent ran a stop with id=469 at (x=43.263, y=4842.199, z=372.109)") == (
        43.263, 4842.199, 372.109)
    assert parse_location("Agent deviated from the route at (x=1e2, y=-0.5, z=0)") == (100.0, -0.5, 0.0)
    assert parse_location("Agent timed out a scenario") is None
    assert parse_location("Average speed is 55.83% of the surrounding traffic's one") is None


def test_route_outcome_success_follows_bench2drives_rule(tmp_path):
    min_speed = {"min_speed_infractions": ["Average speed is 50% of the surrounding traffic's one"]}
    path = write_results(tmp_path / "r.json", [
        record("1"),
        record("2", infractions=min_speed),  # min-speed infractions do not count
        record("3", status="Perfect"),
        record("4", success=False),  # a located vehicle collision
        record("5", status="Failed - Agent timed out"),
    ])
    assert [r.success for r in load_results(path).records] == [True, True, True, False, False]


def test_real_result_file_parses(shared_data):
    path = shared_data / "blue_release" / "bench2drive_merged_1.json"
    result = load_results(path)
    raw = json.loads(path.read_text())
    assert len(result.records) == 220 == result.recorded_eval_num
    assert result.recorded_driving_score == raw["driving score"]
    assert len({r.route_key for r in result.records}) == 220
    assert all(r.route_key.isdigit() and r.route_id == f"RouteScenario_{r.route_key}_rep0" for r in result.records)
    # every message that names a location yields one, and no other does
    located = sum("(x=" in m for rec in raw["_checkpoint"]["records"] for ms in rec["infractions"].values() for m in ms)
    assert located > 0
    assert sum(len(r.infraction_locations) for r in result.records) == located
    kinds = {loc.kind for r in result.records for loc in r.infraction_locations}
    assert "collisions_vehicle" in kinds and "min_speed_infractions" not in kinds


def test_route_xmls_give_scenario_types_matching_records(shared_data):
    types = load_route_scenarios(shared_data / "blue_release" / "routes")
    result = load_results(shared_data / "blue_release" / "bench2drive_merged_1.json")
    assert len(types) == 220
    assert all(types[r.route_key] == r.scenario_type for r in result.records)


def test_result_file_errors_name_file_and_field(tmp_path):
    with pytest.raises(FileNotFoundError, match="nowhere.json"):
        load_results(tmp_path / "nowhere.json")
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(ValueError, match="bad.json.*not valid JSON"):
        load_results(tmp_path / "bad.json")
    write_results(tmp_path / "nockpt.json", [])
    (tmp_path / "nockpt.json").write_text(json.dumps({"records": []}))
    with pytest.raises(ValueError, match=r"nockpt.json: _checkpoint"):
        load_results(tmp_path / "nockpt.json")
    broken = record("RouteScenario_2_rep0")
    broken["scores"]["score_composed"] = "high"
    write_results(tmp_path / "score.json", [record("RouteScenario_1_rep0"), broken])
    with pytest.raises(ValueError, match=r"score.json: _checkpoint.records\[1\].scores.score_composed"):
        load_results(tmp_path / "score.json")
    no_status = record("RouteScenario_1_rep0")
    del no_status["status"]
    write_results(tmp_path / "status.json", [no_status])
    with pytest.raises(ValueError, match=r"records\[0\].status"):
        load_results(tmp_path / "status.json")
    write_results(tmp_path / "top.json", [record("RouteScenario_1_rep0")], driving_score="90")
    with pytest.raises(ValueError, match="top.json: driving score"):
        load_results(tmp_path / "top.json")


def test_manifest_resolves_relative_paths(tmp_path):
    (tmp_path / "runs").mkdir()
    write_results(tmp_path / "runs" / "lang.json", [record("RouteScenario_1_rep0")])
    (tmp_path / "feats").mkdir()
    manifest = write_manifest(tmp_path / "manifest.json", [
        {"mode": "language", "seed": 0, "results": "runs/lang.json", "features": "feats"},
        {"mode": "direct", "seed": 1, "results": "runs/lang.json"},
    ])
    runs = load_manifest(manifest)
    assert [(r.mode, r.seed) for r in runs] == [("language", 0), ("direct", 1)]
    assert runs[0].results == tmp_path / "runs" / "lang.json" and runs[0].features == tmp_path / "feats"
    assert runs[1].features is None


@pytest.mark.parametrize(
    ("run", "error", "pattern"),
    [
        ({"mode": "talky", "seed": 0, "results": "r.json"}, ValueError, r"runs\[0\].mode"),
        ({"mode": "gate", "seed": True, "results": "r.json"}, ValueError, r"runs\[0\].seed"),
        ({"mode": "gate", "seed": 0}, ValueError, r"runs\[0\].results"),
        ({"mode": "gate", "seed": 0, "results": "absent.json"}, FileNotFoundError, r"runs\[0\].results.*absent"),
        ({"mode": "gate", "seed": 0, "results": "r.json", "features": "nodir"}, FileNotFoundError,
         r"runs\[0\].features"),
    ],
)
def test_manifest_errors_name_the_field(tmp_path, run, error, pattern):
    write_results(tmp_path / "r.json", [record("RouteScenario_1_rep0")])
    manifest = write_manifest(tmp_path / "m.json", [run])
    with pytest.raises(error, match=pattern):
        load_manifest(manifest)


def test_manifest_needs_runs(tmp_path):
    (tmp_path / "m.json").write_text(json.dumps({"runs": []}))
    with pytest.raises(ValueError, match="m.json: runs"):
        load_manifest(tmp_path / "m.json")
