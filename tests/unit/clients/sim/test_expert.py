"""The privileged drivers (clients/sim/expert.py): the service's reply shape, the corridor leader, crossing traffic,
and the lane keeper's blindness; and `bluevla sim --policy` writing the service run's files without a server."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("highway_env")

from bluevla.clients.controller import desired_speed  # noqa: E402
from bluevla.clients.sim.conflicts import Obstacle  # noqa: E402
from bluevla.clients.sim.expert import Expert, ExpertConfig, LaneKeeper, commentary  # noqa: E402
from bluevla.clients.sim.scenarios import SCENARIOS, env_config, make_env  # noqa: E402

CAMERA = (64, 128)


def _started(driver, name, episode=0, **overrides):
    scenario = SCENARIOS[name]
    config = env_config(scenario, episode, CAMERA, duration_s=1e6)
    config.update(overrides)
    env = make_env(scenario, config)
    env.reset(seed=episode)
    u = env.unwrapped
    driver.begin(u, scenario.plan(u, episode))
    return env, u


def _place_ahead(u, gap_m, speed):
    """Put one traffic vehicle `gap_m` bumper to bumper ahead of the ego in its lane, at `speed` m/s."""
    other = next(v for v in u.road.vehicles if v is not u.vehicle)
    u.road.vehicles = [u.vehicle, other]
    s, _ = u.vehicle.lane.local_coordinates(u.vehicle.position)
    other.position = u.vehicle.lane.position(s + gap_m + 5.0, 0.0)
    other.heading, other.speed = u.vehicle.lane.heading_at(s + gap_m + 5.0), speed
    other.lane_index, other.lane = u.vehicle.lane_index, u.vehicle.lane
    other.target_speed = speed
    return other


def test_expert_replies_in_the_service_shape_along_the_lane_at_cruise_speed():
    expert = Expert()
    env, u = _started(expert, "highway", vehicles_count=0)
    try:
        u.vehicle.speed = 25.0
        reply = expert.infer({"mode": "direct"})
    finally:
        env.close()
    assert reply["route"].shape == (20, 2) and reply["speed_wps"].shape == (10, 2)
    assert set(reply) >= {"route", "speed_wps", "text", "gate_prob", "language", "mode"}
    assert reply["language"] is False and reply["mode"] == "direct"
    assert np.diff(reply["route"][:, 0]) == pytest.approx(np.ones(19), abs=0.05)  # ~1 m apart, straight ahead
    assert np.abs(reply["route"][:, 1]).max() < 0.1
    assert desired_speed(reply["speed_wps"]) == pytest.approx(25.0, abs=0.5)
    assert reply["text"] == "Keeping the lane at 25 m/s."


def test_expert_slows_for_a_slow_car_ahead_and_the_lane_keeper_does_not():
    expert, keeper = Expert(), LaneKeeper(speed=20.0)
    env, u = _started(expert, "highway", vehicles_count=3)
    keeper.begin(u, SCENARIOS["highway"].plan(u, 0))
    try:
        u.vehicle.speed = 20.0
        _place_ahead(u, gap_m=15.0, speed=5.0)
        slow, blind = expert.infer({}), keeper.infer({})
    finally:
        env.close()
    assert desired_speed(slow["speed_wps"]) < 17.0  # braking hard ...
    assert np.linalg.norm(slow["speed_wps"][-1] - slow["speed_wps"][-2]) / 0.25 < 6.0  # ... to the car's speed
    assert slow["text"].startswith("Slowing down for the car ahead, 15 m")
    assert desired_speed(blind["speed_wps"]) == pytest.approx(20.0, abs=0.1)


def test_expert_waits_for_crossing_traffic_at_the_intersection():
    expert = Expert()
    env, u = _started(expert, "intersection", initial_vehicle_count=0, spawn_probability=0.0)
    try:
        free = expert.infer({})["speed_wps"]
        # a car on the priority road (from the east, o1) about to cross in front of the ego
        from highway_env.vehicle.behavior import IDMVehicle

        ego_s = u.vehicle.lane.local_coordinates(u.vehicle.position)[0]
        car = IDMVehicle.make_on_lane(u.road, ("o1", "ir1", 0), longitudinal=ego_s,
                                      speed=9.0)
        car.plan_route_to("o3")
        u.road.vehicles.append(car)
        reply = expert.infer({})
    finally:
        env.close()
    def end_speed(wps):  # m/s over the last 0.25 s of the 2.5 s plan
        return float(np.linalg.norm(wps[-1] - wps[-2])) / 0.25

    assert end_speed(free) > 8.5  # an empty junction: on at the approach speed
    assert end_speed(reply["speed_wps"]) < 7.0  # the same junction with a car crossing in time: slowing to stop
    assert reply["text"].startswith("Yielding to the crossing car")


def test_sim_cli_runs_the_expert_without_a_server_and_writes_the_service_runs_files(tmp_path, capsys):
    from bluevla.service.cli import main

    out = tmp_path / "run"
    assert main(["sim", "--policy", "expert", "--scenario", "highway", "--episodes", "2", "--seed", "1000",
                 "--max-steps", "10", "--out", str(out), "--no-progress", "--url", "http://127.0.0.1:1"]) == 0
    results = json.loads((out / "results.json").read_text())
    summary = json.loads((out / "summary.json").read_text())
    assert len(results["_checkpoint"]["records"]) == 2 and summary["policy"] == "expert"
    assert summary["frames"] == 20 and summary["routes"][0]["status"] == "Failed - Agent timed out"  # --max-steps
    assert "expert:" in capsys.readouterr().out
    assert main(["sim", "--policy", "lane-keeper", "--record", "--out", str(tmp_path / "x")]) == 2
    assert "--record" in capsys.readouterr().err


def _put(u, vehicle, lane_index, x, speed):
    """Move `vehicle` onto lane `lane_index` at world x = `x` (the exit motorway runs along +x), at `speed` m/s."""
    lane = u.road.network.get_lane(lane_index)
    s = x - float(lane.position(0.0, 0.0)[0])
    vehicle.position, vehicle.heading, vehicle.speed = lane.position(s, 0.0), lane.heading_at(s), speed
    vehicle.lane_index, vehicle.lane = lane_index, lane
    vehicle.target_lane_index, vehicle.target_speed = lane_index, speed


def _exit_expert_at(lane_id, x, speed, vehicles_count=0):
    expert = Expert()
    env, u = _started(expert, "exit", vehicles_count=vehicles_count)
    _put(u, u.vehicle, ("0", "1", lane_id), x, speed)
    expert.station = expert.route.project(u.vehicle.position, near=x - float(expert.route.points[0, 0]))[0]
    return expert, env, u


def test_expert_behind_the_exit_route_changes_one_lane_at_a_time():
    # at x = 330 m the route is three lanes to the right (lane 3); the expert's path goes into lane 1 only
    expert, env, u = _exit_expert_at(0, 330.0, 12.0)
    try:
        reply = expert.infer({})
    finally:
        env.close()
    right = -reply["route"][:, 1]  # ego frame: y left
    assert 3.0 < right[-1] <= 4.0 + 1e-3  # 20 m ahead: on the way into the next lane, not further
    assert np.all(np.diff(right) >= -1e-6) and right[0] < 0.5  # a gentle diagonal from where the ego is


def test_expert_waits_for_a_gap_at_the_motorway_join_and_not_for_the_car_behind():
    # lane 4 at x = 385 m, 15 m before the edge join, the route's change into lane 5 ahead and a car beside in
    # lane 5: the expert waits (it used to go, the lane "ending" with its road edge); a car closing in behind it
    # in its own lane is not a leader to brake for
    expert, env, u = _exit_expert_at(4, 385.0, 12.0, vehicles_count=2)
    try:
        beside, behind = (v for v in u.road.vehicles if v is not u.vehicle)
        _put(u, beside, ("0", "1", 5), 386.0, 12.0)
        _put(u, behind, ("0", "1", 4), 365.0, 14.0)
        reply = expert.infer({})
    finally:
        env.close()
    assert reply["text"].startswith("Waiting for a gap")
    assert np.abs(reply["route"][:, 1]).max() < 0.1  # holds its lane
    assert desired_speed(reply["speed_wps"]) > 8.0  # drops behind the car beside, no emergency stop


def test_commentary_names_the_nearest_obstacle_and_a_car_alongside_is_not_a_negative_distance():
    ahead, alongside = Obstacle(14.2, 20.0, "leader"), Obstacle(-5.0, 25.0, "leader")
    assert commentary("obstacle", 24.0, [ahead]) == "Slowing down for the car ahead, 14 m away."
    assert commentary("obstacle", 24.0, [ahead, alongside]) == "Slowing down for the car alongside."
    assert commentary("curve", 7.4, [ahead]) == "Slowing down for the bend at 7 m/s."
    # the shipped weights' labels (ExpertConfig(name_alongside=False)) kept the old wording
    old = commentary("obstacle", 24.0, [ahead, alongside], alongside=False)
    assert old == "Slowing down for the car ahead, -5 m away."


def test_expert_follows_a_car_on_the_ending_acceleration_lane_before_it_merges_and_not_one_whose_lane_goes_on():
    # merge-v0: lane ("b", "c", 2) ends at x = 310 m (the road narrows to two lanes); a car on it 35 m ahead of the
    # ego, slower, will change into the ego's lane: the expert slows for it now. The same car one lane to the
    # other side, whose lane goes on, is passed at cruise speed, and so is one crawling to its lane's end (it waits
    # there for a gap: followed to a stop, neither would give way).
    from bluevla.clients.sim.conflicts import metres_to_lane_end

    replies = {}
    for lane, speed, rule in ((("b", "c", 2), 20.0, True), (("b", "c", 0), 20.0, True), (("b", "c", 2), 5.0, True),
                              (("b", "c", 2), 20.0, False)):
        expert = Expert(ExpertConfig(merging_leaders=rule))
        env, u = _started(expert, "merge", vehicles_count=0)
        try:
            network = u.road.network
            assert metres_to_lane_end(network, ("b", "c", 2), 20.0, 100.0) == pytest.approx(60.0)
            assert metres_to_lane_end(network, ("b", "c", 1), 20.0, 1e4) is None  # goes on; the map's end is no merge
            car = next(v for v in u.road.vehicles if v is not u.vehicle)
            u.road.vehicles = [u.vehicle, car]
            _put(u, u.vehicle, ("a", "b", 1), 215.0, 28.0)
            _put(u, car, lane, 250.0, speed)
            expert.begin(u, SCENARIOS["merge"].plan(u, 0))  # the ego's station where it now is
            replies[lane[2], speed, rule] = expert.infer({})
        finally:
            env.close()
    assert replies[2, 20.0, True]["text"] == "Slowing down for the car ahead, 30 m away."
    assert desired_speed(replies[2, 20.0, True]["speed_wps"]) < 25.0
    assert replies[0, 20.0, True]["text"].startswith("Keeping the lane")
    assert replies[2, 5.0, True]["text"].startswith("Keeping the lane")
    assert replies[2, 20.0, False]["text"].startswith("Keeping the lane")  # the shipped weights' labels: no rule


@pytest.mark.parametrize("name", sorted(SCENARIOS))
def test_only_merge_has_a_lane_that_ends_so_the_merging_rule_fires_nowhere_else(name):
    from bluevla.clients.sim.conflicts import metres_to_lane_end

    env, u = _started(Expert(), name, vehicles_count=0)
    try:
        graph = u.road.network.graph
        ending = [(a, b, i) for a in graph for b in graph[a] for i in range(len(graph[a][b]))
                  if metres_to_lane_end(u.road.network, (a, b, i), 0.0, 1e5) is not None]
    finally:
        env.close()
    assert ending == ([("b", "c", 2), ("j", "k", 0), ("k", "b", 0)] if name == "merge" else [])
