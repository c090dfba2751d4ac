"""`bluevla sim` on highway-env without the service: rendering, the control mapping, and a closed loop driven by a
scripted agent that steers along the target points (so route geometry, controller and action signs are checked
together; the service's part is the end-to-end test's)."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("highway_env")

from bluevla.clients.controller import Control  # noqa: E402
from bluevla.clients.geometry import world_to_ego  # noqa: E402
from bluevla.clients.sim.camera import fit_frame  # noqa: E402
from bluevla.clients.sim.episode import control_to_action, run_episode  # noqa: E402
from bluevla.clients.sim.scenarios import SCENARIOS, env_config, make_env, route_id  # noqa: E402

CAMERA = (512, 1024)  # (H, W) SimLingo's front camera


def _env(name, episode=0, **overrides):
    scenario = SCENARIOS[name]
    config = env_config(scenario, episode, CAMERA, duration_s=1e6)
    config.update(overrides)
    return scenario, make_env(scenario, config)


@pytest.mark.parametrize("name", ["highway", "intersection", "merge", "roundabout"])
def test_rendered_frames_are_camera_sized_and_not_black(name):
    scenario, env = _env(name)
    try:
        env.reset(seed=0)
        env.step(np.array([0.1, 0.0]))  # merge/roundabout: the continuous action passes their reward code
        frame = env.render()
    finally:
        env.close()
    assert frame.shape == (*CAMERA, 3) and frame.dtype == np.uint8
    assert (frame.max(axis=2) > 30).mean() > 0.5  # road and background drawn, not SDL's black
    assert frame.std() > 5  # lane markings and vehicles, not one flat colour


def test_fit_frame_letterboxes_to_the_camera_size():
    frame = np.full((150, 600, 3), 200, np.uint8)
    fitted = fit_frame(frame, CAMERA)
    assert fitted.shape == (*CAMERA, 3)
    assert fitted[256, 512].tolist() == [200, 200, 200] and fitted[0, 0].tolist() == [0, 0, 0]
    assert fit_frame(fitted, CAMERA) is fitted


def test_control_mapping_brakes_to_a_stop_and_keeps_carlas_steer_sign():
    dt = 0.2
    brake = control_to_action(Control(0.3, 0.0, True, 0.0, 24, 10.0), speed=0.5, dt=dt)
    assert brake[0] * 5.0 == pytest.approx(-0.5 / dt)  # only what stops the car, no reversing
    full = control_to_action(Control(-2.0, 1.0, False, 10.0, 24, 0.0), speed=5.0, dt=dt)
    assert full[0] == pytest.approx((3.0 - 0.3) / 5.0) and full[1] == -1.0

    scenario, env = _env("highway", **{"vehicles_count": 0})
    try:
        env.reset(seed=0)
        ego = env.unwrapped.vehicle
        start, heading = ego.position.copy(), float(ego.heading)
        for _ in range(5):
            env.step(control_to_action(Control(0.2, 0.0, False, 25.0, 24, 20.0), ego.speed, dt))
        moved = world_to_ego(ego.position, start, heading)
    finally:
        env.close()
    assert moved[0] > 5 and moved[1] < -1.0  # steer > 0 (CARLA: right) went right: ego-frame y < 0


def _target_follower(speed):
    """A scripted agent: a path through the two target points and speed waypoints for a constant speed."""

    def infer(obs):
        tps = np.asarray(obs["target_points"], dtype=np.float64)
        path = np.concatenate([[[0.0, 0.0]], tps])
        along = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
        s = np.arange(1.0, 21.0)
        route = np.stack([np.interp(s, along, path[:, 0]), np.interp(s, along, path[:, 1])], axis=1)
        speed_wps = np.stack([speed * 0.25 * np.arange(1, 11), np.zeros(10)], axis=1)
        return {"route": route, "speed_wps": speed_wps, "gate_prob": 0.2, "language": False, "text": "",
                "server_timing": {"total_ms": 0.0}}

    return infer


def test_a_target_point_follower_completes_the_left_turn():
    scenario, env = _env("intersection", 0, initial_vehicle_count=0, spawn_probability=0.0)
    sent: list[dict] = []
    follower = _target_follower(7.0)

    def infer(obs):
        sent.append(obs["ego"])
        return follower(obs)

    try:
        out = run_episode(env, scenario, 0, seed=0, mode="direct", route_id=route_id("intersection", 0),
                          infer=infer, camera_hw=CAMERA, max_steps=150)
        heading = float(env.unwrapped.vehicle.heading)
    finally:
        env.close()
    record = out.result.record()
    assert record["status"] == "Completed", record
    assert record["scores"]["score_route"] == 100.0
    assert record["scenario_name"] == "NonSignalizedJunctionLeftTurn_0"
    assert abs(abs(heading) - np.pi) < 0.3  # came in heading up the frame (-90°), leaves towards -x: a left turn
    # the 3-D acceleration: its first axis is the scalar; in the turn the centripetal axis reaches v²/R (~1-3 m/s²
    # at 7 m/s), on the straight approach it stays near 0
    assert all(e["acceleration_xyz"][0] == e["acceleration"] and e["acceleration_xyz"][2] == 0.0 for e in sent)
    assert max(abs(e["acceleration_xyz"][1]) for e in sent) > 1.0
    assert abs(sent[3]["acceleration_xyz"][1]) < 0.3
    assert len(out.steps) == record["meta"]["steps"] and out.steps[0].frame == 0
    # the whole agent step (render, request, 3 physics ticks) takes longer than the request within it
    assert all(0 < s.client_ms < s.loop_ms for s in out.steps)
    assert sum(s.loop_ms for s in out.steps) <= 1000 * record["meta"]["duration_system"]
    # 3 physics ticks per decision; the goal is caught on the tick it is reached, mid-decision
    assert record["meta"]["duration_game"] == pytest.approx(record["meta"]["ticks"] / 15, abs=1e-3)
    assert (len(out.steps) - 1) / 5 < record["meta"]["duration_game"] <= len(out.steps) / 5


def test_a_failing_service_ends_the_route_as_agent_crashed():
    scenario, env = _env("highway", **{"vehicles_count": 0})

    def broken(obs):
        raise ConnectionError("service went away")

    try:
        out = run_episode(env, scenario, 0, seed=0, mode="gate", route_id="r", infer=broken, camera_hw=CAMERA)
    finally:
        env.close()
    assert out.result.status == "Failed - Agent crashed" and "service went away" in out.error
    assert out.result.record()["scores"]["score_route"] == 0.0


def test_cli_names_the_bad_flag_and_the_missing_service(tmp_path, capsys):
    from bluevla.service.cli import main

    assert main(["sim", "--out", str(tmp_path), "--episodes", "0"]) == 2
    assert "--episodes: must be >= 1" in capsys.readouterr().err
    assert main(["sim", "--out", str(tmp_path), "--video", str(tmp_path / "a.avi")]) == 2
    assert "--video" in capsys.readouterr().err
    assert main(["sim", "--url", "http://127.0.0.1:1", "--out", str(tmp_path), "--ready-timeout", "0.3"]) == 1
    assert "not ready" in capsys.readouterr().err
    assert not (tmp_path / "results.json").exists()


def _weave_m(control_ticks, speed=25.0, disturbance_rad=0.005, decisions=50):
    """Largest lateral offset (m) from the lane centre on an empty straight road after a small heading disturbance,
    following the lane (a straight line through the target points) at `speed`."""
    scenario, env = _env("highway", **{"vehicles_count": 0})
    offsets = []

    def disturb(u, plan):
        u.vehicle.speed = speed
        u.vehicle.heading += disturbance_rad

    def lateral(log):
        ego = env.unwrapped.vehicle
        offsets.append(abs(ego.lane.local_coordinates(ego.position)[1]))

    try:
        run_episode(env, scenario, 0, seed=0, mode="direct", route_id="r", infer=_target_follower(speed),
                    camera_hw=CAMERA, max_steps=decisions, render=False, on_start=disturb, on_step=lateral,
                    control_ticks=control_ticks)
    finally:
        env.close()
    assert len(offsets) == decisions
    return max(offsets)


def test_control_every_tick_keeps_the_lane_at_25_m_s_where_control_per_decision_weaves():
    assert _weave_m(control_ticks=1) < 0.05  # the disturbance is corrected, no oscillation
    assert _weave_m(control_ticks=3) > 1.0  # the old loop (PID once per 5 Hz decision): metres of weave


def test_racetrack_routes_are_exactly_300_m():
    for episode in range(3):
        scenario, env = _env("racetrack", episode)
        try:
            env.reset(seed=episode)
            assert scenario.plan(env.unwrapped, episode).route.length == pytest.approx(300.0, abs=1e-6)
        finally:
            env.close()
