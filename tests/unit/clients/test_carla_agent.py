"""The CARLA agent's logic without CARLA: fabricated leaderboard sensor dicts {id: (frame, data)}."""

from __future__ import annotations

import importlib
import importlib.util
import json
import math
import sys

import numpy as np
import pytest

from bluevla.clients import carla_agent
from bluevla.clients.carla_agent import (
    CAMERA_ID,
    GNSS_ID,
    IMU_ID,
    SPEED_ID,
    CarlaDriver,
    compass_to_yaw,
    driver_for_run,
    gnss_to_world,
    junction_entry,
    load_agent_config,
    read_route_positions,
    route_from_agent_config,
    simlingo_sensors,
    trace_positions,
)
from bluevla.clients.policy_client import ReplyTimeout
from bluevla.clients.protocol import parse_observation

R = carla_agent.EARTH_RADIUS_M


def location_to_gps(x: float, y: float) -> tuple[float, float]:
    """CARLA's forward projection at geo-reference (0°, 0°), written from its documented formula."""
    mx, my = x, -y  # the reference terms vanish at (0, 0): log(tan(45°)) = 0
    lon = mx * 180.0 / (math.pi * R)
    lat = 360.0 * math.atan(math.exp(my / R)) / math.pi - 90.0
    return lat, lon


def sensors(x: float, y: float, yaw: float, speed: float, frame: int = 0, h: int = 64, w: int = 128) -> dict:
    """Leaderboard-format input_data for an ego at world (x, y) heading `yaw` (CARLA radians)."""
    bgra = np.zeros((h, w, 4), np.uint8)
    bgra[..., 0], bgra[..., 1], bgra[..., 2], bgra[..., 3] = 10, 20, 30, 255  # B, G, R, A
    lat, lon = location_to_gps(x, y)
    compass = (yaw + math.pi / 2) % (2 * math.pi)
    imu = np.array([0.5, 0.0, 9.8, 0.0, 0.0, 0.0, compass])
    return {CAMERA_ID: (frame, bgra), IMU_ID: (frame, imu), GNSS_ID: (frame, np.array([lat, lon, 0.0])),
            SPEED_ID: (frame, {"speed": speed})}


class PursuitPolicy:
    """A stand-in service: a route straight towards the first target point, speed waypoints at 5 m/s. Keeps
    every observation so the test can look at what the driver sent."""

    def __init__(self) -> None:
        self.observations: list[dict] = []

    def infer(self, obs: dict) -> dict:
        self.observations.append(obs)
        tp = np.asarray(obs["target_points"][0], dtype=np.float64)
        direction = tp / max(np.linalg.norm(tp), 1e-6)
        route = np.arange(1, 21)[:, None] * direction  # (20, 2) 1 m apart
        speed_wps = 5.0 * 0.25 * np.arange(1, 11)[:, None] * direction  # (10, 2)
        return {"route": route, "speed_wps": speed_wps, "language": True, "text": "go"}

    def reset(self) -> None:
        pass


class TimeoutPolicy(PursuitPolicy):
    def infer(self, obs: dict) -> dict:
        raise ReplyTimeout("no reply within 0.1 s")


def test_sensor_set_matches_simlingo():
    specs = {s["id"]: s for s in simlingo_sensors()}
    cam = specs[CAMERA_ID]
    assert (cam["type"], cam["width"], cam["height"], cam["fov"]) == ("sensor.camera.rgb", 1024, 512, 110)
    assert (cam["x"], cam["z"]) == (-1.5, 2.0)
    assert {s["type"] for s in specs.values()} == {
        "sensor.camera.rgb", "sensor.other.imu", "sensor.other.gnss", "sensor.speedometer"}
    assert specs[IMU_ID]["sensor_tick"] == pytest.approx(0.05)  # 20 Hz


def test_gnss_round_trip_and_compass():
    for x, y in ((0.0, 0.0), (123.4, -56.7), (-300.0, 250.0)):
        assert np.allclose(gnss_to_world(*location_to_gps(x, y)), [x, y], atol=1e-3)
    assert compass_to_yaw(0.0) == pytest.approx(-math.pi / 2)  # north = −y in CARLA
    assert compass_to_yaw(math.pi / 2) == pytest.approx(0.0)  # east = +x
    assert compass_to_yaw(float("nan")) == pytest.approx(-math.pi / 2)


def test_straight_route_north_drives_straight():
    policy = PursuitPolicy()
    driver = CarlaDriver(policy, mode="direct", route_id="r1")
    driver.set_route_gps([location_to_gps(0.0, -y) for y in (0.0, 10.0, 20.0, 30.0, 40.0)])  # north = −y
    step = driver.step(sensors(0.0, 0.0, yaw=-math.pi / 2, speed=2.0))
    obs = policy.observations[0]
    assert obs["image"].shape == (64, 128, 3) and obs["image"].dtype == np.uint8
    assert tuple(obs["image"][0, 0]) == (30, 20, 10)  # BGRA → RGB
    assert obs["mode"] == "direct" and obs["route_id"] == "r1" and obs["frame"] == 0
    assert obs["speed"] == 2.0 and obs["ego"]["acceleration"] == pytest.approx(0.5)
    # the accelerometer's z reads gravity (9.8 here, as a car at rest): the 3-D acceleration leaves it out
    assert obs["ego"]["acceleration_xyz"] == pytest.approx([0.5, 0.0, -0.01])
    # the first point (at the ego) is reached and popped: targets 10 m and 20 m straight ahead
    assert np.allclose(step.target_points, [[10.0, 0.0], [20.0, 0.0]], atol=1e-2)
    assert abs(step.control.steer) < 1e-3 and step.control.throttle > 0 and not step.control.brake
    assert step.language is True and step.text == "go" and step.error is None


def test_left_turn_ahead_gives_left_target_and_left_steer():
    policy = PursuitPolicy()
    driver = CarlaDriver(policy)
    # heading north (−y); the route turns to the west (−x) = the ego's left
    driver.set_route_gps([location_to_gps(x, y) for x, y in ((0.0, -10.0), (-8.0, -14.0), (-16.0, -16.0))])
    step = driver.step(sensors(0.0, 0.0, yaw=-math.pi / 2, speed=3.0))
    assert step.target_points[0, 0] == pytest.approx(10.0, abs=1e-2)
    assert step.target_points[1, 1] > 5.0  # y left
    policy.observations.clear()
    driver.planner._route.pop(0)  # aim at the point off to the left
    turn = driver.step(sensors(0.0, -10.0, yaw=-math.pi / 2, speed=3.0))
    assert turn.target_points[0, 1] > 0
    assert turn.control.steer < 0  # CARLA: negative = left


def test_planner_pops_reached_points_and_keeps_the_last():
    driver = CarlaDriver(PursuitPolicy())
    driver.set_route_gps([location_to_gps(x, 0.0) for x in (0.0, 5.0, 30.0)])
    driver.step(sensors(0.0, 0.0, yaw=0.0, speed=1.0))
    assert driver.planner.remaining == 1  # 0 m and 5 m are within 7.5 m
    step = driver.step(sensors(29.0, 0.0, yaw=0.0, speed=1.0, frame=1))
    assert np.allclose(step.target_points[0], step.target_points[1])  # last point twice
    assert driver.policy.observations[-1]["frame"] == 1


def test_service_failure_brakes():
    driver = CarlaDriver(TimeoutPolicy())
    driver.set_route_gps([location_to_gps(30.0, 0.0)])
    step = driver.step(sensors(0.0, 0.0, yaw=0.0, speed=5.0))
    assert step.control.brake and step.control.throttle == 0.0
    assert step.error.startswith("ReplyTimeout") and step.language is None


def test_bad_inputs_are_explicit():
    driver = CarlaDriver(PursuitPolicy())
    with pytest.raises(RuntimeError, match="set_route_gps"):
        driver.step(sensors(0.0, 0.0, 0.0, 1.0))
    driver.set_route_gps([location_to_gps(30.0, 0.0)])
    data = sensors(0.0, 0.0, 0.0, 1.0)
    del data[GNSS_ID]
    with pytest.raises(ValueError, match="gps"):
        driver.step(data)
    data = sensors(0.0, 0.0, 0.0, 1.0)
    data[CAMERA_ID] = (0, np.zeros((8, 8, 3), np.uint8))
    with pytest.raises(ValueError, match="BGRA"):
        driver.step(data)


def test_agent_config_from_file_and_env(tmp_path, monkeypatch):
    monkeypatch.setenv("BLUEVLA_URL", "http://127.0.0.1:9")
    monkeypatch.setenv("BLUEVLA_MODE", "language")
    assert load_agent_config(None) == {"url": "http://127.0.0.1:9", "protocol": "ws", "mode": "language"}
    conf = tmp_path / "agent.json"
    conf.write_text(json.dumps({"protocol": "http", "mode": "direct"}))
    assert load_agent_config(str(conf))["protocol"] == "http"
    conf.write_text("{not json")
    with pytest.raises(ValueError, match="agent.json"):
        load_agent_config(str(conf))


def test_leaderboard_subclass_only_with_carla():
    if importlib.util.find_spec("carla") is not None:
        pytest.skip("CARLA is installed here")
    assert carla_agent.get_entry_point() == "BlueVLAAgent"
    assert not hasattr(carla_agent, "BlueVLAAgent")  # built on access, and only with CARLA
    with pytest.raises(AttributeError, match="needs CARLA"):
        carla_agent.BlueVLAAgent  # noqa: B018


class _ImportSpy:
    """A meta-path finder that only records which top-level modules were asked for."""

    def __init__(self) -> None:
        self.asked: list[str] = []

    def find_spec(self, name, path=None, target=None):
        self.asked.append(name.split(".")[0])
        return None


def test_module_import_never_imports_carla(monkeypatch):
    spy = _ImportSpy()
    monkeypatch.setattr(sys, "meta_path", [spy, *sys.meta_path])
    for name in ("carla", "leaderboard", "agents"):
        monkeypatch.delitem(sys.modules, name, raising=False)
    importlib.reload(carla_agent)
    assert not {"carla", "leaderboard", "agents"} & set(spy.asked)


def test_route_and_seed_from_bench2drives_agent_config(tmp_path, monkeypatch):
    monkeypatch.delenv("BLUEVLA_SEED", raising=False)
    save = "RouteScenario_4937_rep2_Town12_SignalizedJunctionRightTurn_1_0_04_10_10_11_15"
    assert route_from_agent_config(f"conf.json+{save}") == ("conf.json", "RouteScenario_4937_rep2", 2)
    # the evaluator appends once per route of a run: the last one is this route's
    older = "RouteScenario_11_rep0_Town01_Accident_1_3_01_01_00_00_00"
    assert route_from_agent_config(f"conf.json+{older}+{save}")[:2] == ("conf.json", "RouteScenario_4937_rep2")
    assert route_from_agent_config(f"+{save}") == (None, "RouteScenario_4937_rep2", 2)  # empty --agent-config
    assert route_from_agent_config("plain.json") == ("plain.json", None, None)  # CARLA's own leaderboard
    assert route_from_agent_config(None) == (None, None, None)
    conf = tmp_path / "agent.json"
    conf.write_text(json.dumps({"mode": "language", "seed": 7}))
    driver = driver_for_run(PursuitPolicy(), f"{conf}+{save}")
    assert (driver.route_id, driver.seed, driver.mode) == ("RouteScenario_4937_rep2", 7, "language")
    assert driver_for_run(PursuitPolicy(), f"+{save}").seed == 2  # no seed given: the repetition index
    monkeypatch.setenv("BLUEVLA_SEED", "x1")
    with pytest.raises(ValueError, match="BLUEVLA_SEED"):
        driver_for_run(PursuitPolicy(), f"+{save}")


def test_frames_carry_route_seed_and_the_last_steer():
    policy = PursuitPolicy()
    driver = CarlaDriver(policy, route_id="RouteScenario_4937_rep0", seed=3)
    driver.set_route_gps([location_to_gps(x, y) for x, y in ((0.0, -10.0), (-8.0, -14.0), (-16.0, -16.0))])
    driver.planner._route.pop(0)  # aim at the point off to the left: the first control steers left
    first = driver.step(sensors(0.0, -10.0, yaw=-math.pi / 2, speed=3.0))
    second = driver.step(sensors(0.0, -10.0, yaw=-math.pi / 2, speed=3.0, frame=1))
    sent = list(policy.observations)
    assert [o["route_id"] for o in sent] == ["RouteScenario_4937_rep0"] * 2 and [o["seed"] for o in sent] == [3, 3]
    assert sent[0]["ego"]["steer"] == 0.0  # nothing applied before the first tick
    assert first.control.steer < 0 and sent[1]["ego"]["steer"] == pytest.approx(first.control.steer)
    assert second.control.steer < 0
    parsed = parse_observation(sent[1])  # the service accepts them and keeps route, seed, steer
    assert parsed.seed == 3 and parsed.route_id == "RouteScenario_4937_rep0"
    assert parsed.ego.steer == pytest.approx(first.control.steer)
    driver.reset()
    driver.step(sensors(0.0, -10.0, yaw=-math.pi / 2, speed=3.0))
    assert policy.observations[-1]["ego"]["steer"] == 0.0 and "seed" in policy.observations[-1]
    unseeded = CarlaDriver(PursuitPolicy())
    unseeded.set_route_gps([location_to_gps(30.0, 0.0)])
    assert "seed" not in unseeded.observation(sensors(0.0, 0.0, 0.0, 1.0))[0]  # no seed known: none sent


def test_junction_entry_counts_like_the_ability_script():
    assert junction_entry([False, False, True, True, False]) == {"waypoints": 5, "first_junction": 3}
    assert junction_entry([True]) == {"waypoints": 1, "first_junction": 1}
    assert junction_entry([False, False]) == {"waypoints": 2, "first_junction": None}


def test_trace_positions_concatenates_segment_traces():
    def trace(a, b):  # one waypoint per metre from a (inclusive) to b (inclusive), as (waypoint, option)
        return [((a + i), "LANEFOLLOW") for i in range(b - a + 1)]

    assert trace_positions([0, 2, 3], trace) == [0, 1, 2, 2, 3]  # segment ends repeat, as upstream
    assert trace_positions([5], trace) == []


def test_route_positions_from_a_route_xml(tmp_path):
    xml = tmp_path / "routes.xml"
    xml.write_text('<routes><route id="4937" town="Town12"><waypoints><position x="1.0" y="2.0" z="0.0"/>'
                   '<position x="3.5" y="-4.0" z="0.5"/></waypoints></route>'
                   '<route id="9" town="Town01"><waypoints><position x="1" y="2" z="0"/></waypoints></route></routes>')
    with pytest.raises(ValueError, match="route '9' needs an id and at least two"):
        read_route_positions(xml)
    xml.write_text('<routes><route id="4937" town="Town12"><waypoints><position x="1.0" y="2.0" z="0.0"/>'
                   '<position x="3.5" y="-4.0" z="0.5"/></waypoints></route></routes>')
    assert read_route_positions(xml) == [{"id": "4937", "town": "Town12",
                                          "positions": [(1.0, 2.0, 0.0), (3.5, -4.0, 0.5)]}]


def test_junctions_command_checks_its_paths_before_carla(tmp_path, capsys):
    with pytest.raises(SystemExit):
        carla_agent.main(["junctions", "--routes", str(tmp_path / "absent.xml"), "--out", str(tmp_path / "j.json")])
    assert "--routes: file not found" in capsys.readouterr().err
    if importlib.util.find_spec("carla") is None:
        xml = tmp_path / "r.xml"
        xml.write_text('<routes><route id="1" town="Town01"><waypoints><position x="0" y="0" z="0"/>'
                       '<position x="1" y="0" z="0"/></waypoints></route></routes>')
        with pytest.raises(SystemExit):
            carla_agent.main(["junctions", "--routes", str(xml), "--out", str(tmp_path / "j.json")])
        assert "needs CARLA's Python API" in capsys.readouterr().err


def test_released_routes_have_positions(shared_data):
    routes = [r for path in sorted((shared_data / "blue_release" / "routes").glob("*.xml"))
              for r in read_route_positions(path)]
    assert len(routes) == 220 and all(len(r["positions"]) >= 2 and r["town"] for r in routes)
