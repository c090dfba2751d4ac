"""Result files of `bluevla sim`: the leaderboard's merged format, its penalties and totals, the manifest."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest

from bluevla.clients.leaderboard import is_success
from bluevla.clients.sim.results import (
    INFRACTION_KINDS,
    STATUS_COLLISION,
    STATUS_COMPLETED,
    RouteResult,
    location,
    manifest_entry,
    results_document,
    update_manifest,
    write_json,
)
from bluevla.clients.sim.route import LanePiece, route_from_pieces
from bluevla.clients.sim.rules import EgoSample, RouteMonitor, Rules


def _result(route_id="RouteScenario_highway_0", status=STATUS_COMPLETED, completion=100.0, infractions=None,
            outside=0.0):
    return RouteResult(route_id=route_id, scenario_name="HighwayCruise_0", town_name="highway-v0", status=status,
                       completion=completion, route_length=300.0, duration_game=12.0, duration_system=30.0,
                       outside_lanes_percent=outside, infractions=infractions or {}, seed=3,
                       extra_meta={"steps": 60})


def test_records_have_the_released_files_keys_and_infraction_kinds(shared_data):
    released = json.loads((shared_data / "blue_release" / "bench2drive_merged_1.json").read_text())
    reference = released["_checkpoint"]["records"][0]
    record = _result().record()
    assert set(record) == set(reference)
    assert set(record["infractions"]) == set(reference["infractions"]) == set(INFRACTION_KINDS)
    assert set(record["scores"]) == set(reference["scores"])
    assert set(reference["meta"]) <= set(record["meta"])
    assert set(results_document([record])) == set(released)


def test_penalties_reproduce_every_record_of_the_released_file(shared_data):
    """The coefficient table recomputes each released record's score_penalty from its infraction lists."""
    released = json.loads((shared_data / "blue_release" / "bench2drive_merged_1.json").read_text())
    for raw in released["_checkpoint"]["records"]:
        outside = 0.0
        for message in raw["infractions"]["outside_route_lanes"]:
            outside = float(re.search(r"\(([\d.]+)% of the completed route\)", message).group(1))
        result = _result(infractions=raw["infractions"], outside=outside)
        assert result.penalty == pytest.approx(raw["scores"]["score_penalty"], abs=2e-4), raw["route_id"]


def test_scores_totals_and_success_follow_the_leaderboard():
    crash = _result("RouteScenario_highway_1", STATUS_COLLISION, 40.0,
                    {"collisions_vehicle": [f"Agent collided against object with type=vehicle.IDMVehicle and id=3 at "
                                            f"{location(1.5, -2.25)} at time=3.000s [Agent Step: 15]"]})
    outside = _result("RouteScenario_highway_2", outside=2.95, infractions={
        "outside_route_lanes": [
            "Agent went outside its route lanes for about 5.0 meters (2.95% of the completed route)"]})
    records = [_result().record(), crash.record(), outside.record()]
    assert records[1]["scores"] == {"score_route": 40.0, "score_penalty": 0.6, "score_composed": 24.0}
    assert records[2]["scores"]["score_penalty"] == pytest.approx(0.9705)
    doc = results_document(records)
    assert doc["driving score"] == pytest.approx(np.mean([r["scores"]["score_composed"] for r in records]))
    assert doc["success rate"] == pytest.approx(1 / 3)  # only the clean completed route; outside lanes fails it
    assert doc["eval num"] == 3
    assert [is_success(r["status"], r["infractions"]) for r in records] == [True, False, False]
    assert records[1]["num_infractions"] == 1


def test_the_gate_toolkit_reads_the_file_and_the_manifest(tmp_path):
    from bluevla.models.toolkit.outcomes import load_manifest, load_results, parse_location

    crash = _result("RouteScenario_merge_4", STATUS_COLLISION, 55.5, {"collisions_vehicle": [
        f"Agent collided against object with type=vehicle.IDMVehicle and id=2 at {location(341.478, 4.0)} "
        "at time=15.000s [Agent Step: 74]"]})
    run_dir = tmp_path / "gate_s3"
    write_json(run_dir / "results.json", results_document([_result().record(), crash.record()]))
    loaded = load_results(run_dir / "results.json")
    assert [r.route_key for r in loaded.records] == ["RouteScenario_highway_0", "RouteScenario_merge_4"]
    assert loaded.records[1].infraction_locations[0].x == pytest.approx(341.478)
    assert parse_location(location(-1.0, 2.5)) == (-1.0, 2.5, 0.0)
    assert loaded.recorded_driving_score == pytest.approx((100.0 + 55.5 * 0.6) / 2)
    assert [r.success for r in loaded.records] == [True, False]  # the reader counts success as the writer did
    assert loaded.recorded_success_rate == pytest.approx(0.5)

    manifest = tmp_path / "manifest.json"
    update_manifest(manifest, manifest_entry("gate", 3, run_dir / "results.json", None, tmp_path))
    update_manifest(manifest, manifest_entry("direct", 3, run_dir / "results.json", run_dir, tmp_path))
    runs = load_manifest(manifest)  # the same results file is one run, the later entry wins
    assert [(r.mode, r.seed, r.features) for r in runs] == [("direct", 3, run_dir)]
    assert json.loads(manifest.read_text())["runs"][0]["results"] == "gate_s3/results.json"


def _straight_route(length=100.0):
    class Lane:
        def position(self, s, lateral):
            return np.array([s, lateral])

        def local_coordinates(self, p):
            return float(p[0]), float(p[1])

    Lane.length = length
    return route_from_pieces([LanePiece(Lane(), 0.0, length, ("0", "1"))])


def _sample(t, x, y=0.0, speed=10.0, crashed=False, on_road=True, edge=("0", "1"), other=None):
    return EgoSample(time=t, step=int(t * 5), xy=np.array([x, y]), speed=speed, crashed=crashed, on_road=on_road,
                     edge=edge, collided_with=other)


def test_monitor_maps_highway_env_events_to_leaderboard_outcomes():
    from bluevla.models.toolkit.outcomes import parse_location

    m = RouteMonitor(_straight_route(), time_limit_s=30.0)
    m.start(np.zeros(2))
    assert m.update(_sample(1.0, 10.0)) is None
    assert m.update(_sample(2.0, 20.0, crashed=True, other=("vehicle", "vehicle.IDMVehicle", 7))) == STATUS_COLLISION
    message = m.infractions["collisions_vehicle"][0]
    assert "id=7" in message and parse_location(message) == (20.0, 0.0, 0.0)
    assert m.progress.completion == pytest.approx(20.0)

    m = RouteMonitor(_straight_route(), time_limit_s=30.0)
    m.start(np.zeros(2))
    m.update(_sample(1.0, 10.0, y=-4.0, on_road=False))  # off the road for the first step
    assert [m.update(_sample(t, x)) for t, x in ((2.0, 40.0), (3.0, 70.0), (4.0, 99.0))] == [None, None,
                                                                                           STATUS_COMPLETED]
    assert "outside_route_lanes" in m.infractions  # the first 10 route metres of 99 were made off the road
    assert m.outside_percent == pytest.approx(100 * 10 / 99, rel=1e-3)
    m = RouteMonitor(_straight_route(), time_limit_s=30.0)
    m.start(np.zeros(2))
    m.update(_sample(1.0, 2.0, y=-6.0, on_road=False))  # wandering off-road without progress costs nothing here
    m.update(_sample(2.0, 1.0, y=-9.0, on_road=False))
    assert m.outside_m == pytest.approx(2.0)

    m = RouteMonitor(_straight_route(), time_limit_s=30.0, rules=Rules(route_deviation_m=30.0))
    m.start(np.zeros(2))
    assert m.update(_sample(1.0, 10.0, y=-31.0, on_road=False)) == "Failed - Agent deviated from the route"
    assert m.infractions["route_dev"][0].startswith("Agent deviated from the route at (x=10.0, y=-31.0")

    m = RouteMonitor(_straight_route(), time_limit_s=100.0, rules=Rules(blocked_s=10.0))
    m.start(np.zeros(2))
    statuses = [m.update(_sample(t, 5.0, speed=0.0)) for t in np.arange(1.0, 12.0, 1.0)]
    assert statuses[-2:] == [None, "Failed - Agent got blocked"]  # 10 s after first standing still at t=1

    m = RouteMonitor(_straight_route(), time_limit_s=3.0)
    m.start(np.zeros(2))
    assert [m.update(_sample(t, 3.0 * t)) for t in (1.0, 2.0, 3.0)] == [None, None, "Failed - Agent timed out"]
    assert m.infractions["route_timeout"] == ["Route timeout."]
