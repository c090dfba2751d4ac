"""SimLingo's PID controller on hand-made waypoints (ego frame: x forward, y left; steer positive = right)."""

from __future__ import annotations

import numpy as np
import pytest

from bluevla.clients.controller import PID, ControllerConfig, PIDController, desired_speed, resample_route


def straight_route(n: int = 20) -> np.ndarray:
    return np.stack([np.arange(1, n + 1, dtype=float), np.zeros(n)], axis=1)  # (20, 2) 1 m apart


def speed_waypoints(v: float) -> np.ndarray:
    """(10, 2): constant speed v m/s straight ahead, positions at 0.25 s steps."""
    t = 0.25 * np.arange(1, 11)
    return np.stack([v * t, np.zeros(10)], axis=1)


def arc_route(radius: float, left: bool, n: int = 20) -> np.ndarray:
    """Points 1 m apart along a circle of `radius` m tangent to the x axis at the ego."""
    s = np.arange(1, n + 1, dtype=float)
    phi = s / radius
    sign = 1.0 if left else -1.0
    return np.stack([radius * np.sin(phi), sign * radius * (1 - np.cos(phi))], axis=1)


def test_desired_speed_is_twice_the_gap_over_half_a_second():
    assert desired_speed(speed_waypoints(6.0)) == pytest.approx(6.0)
    with pytest.raises(ValueError, match="speed_wps"):
        desired_speed(np.zeros((2, 2)))


def test_resample_starts_at_ego_and_keeps_spacing():
    dense = resample_route(straight_route(), 0.1)
    assert np.allclose(dense[0], 0.0)
    assert np.allclose(np.diff(dense[:, 0]), 0.1)
    assert dense[-1, 0] == pytest.approx(20.0)
    assert resample_route(np.zeros((20, 2))).shape == (1, 2)  # degenerate route: only the ego


def test_straight_route_goes_straight_and_accelerates():
    ctl = PIDController()
    c = ctl.control(straight_route(), speed_waypoints(8.0), speed=4.0)
    assert abs(c.steer) < 1e-9
    assert c.throttle > 0.0 and not c.brake
    assert c.desired_speed == pytest.approx(8.0)


def test_left_curve_steers_left_right_curve_steers_right():
    left = PIDController().control(arc_route(15.0, left=True), speed_waypoints(5.0), speed=5.0)
    right = PIDController().control(arc_route(15.0, left=False), speed_waypoints(5.0), speed=5.0)
    assert left.steer < -0.05  # CARLA: negative = left
    assert right.steer > 0.05
    assert left.steer == pytest.approx(-right.steer)
    assert left.heading_error_deg < 0


def test_stop_waypoints_brake_with_zero_throttle():
    ctl = PIDController()
    stop = np.zeros((10, 2)) + np.array([0.05, 0.0])  # all positions at the same spot: desired 0 m/s
    c = ctl.control(straight_route(), stop, speed=6.0)
    assert c.brake and c.throttle == 0.0
    assert c.desired_speed < ControllerConfig().brake_speed


def test_overspeed_brakes():
    c = PIDController().control(straight_route(), speed_waypoints(5.0), speed=5.0 * 1.2)
    assert c.brake and c.throttle == 0.0


def test_lookahead_index_follows_speed_and_clips():
    ctl = PIDController()
    assert ctl.control(straight_route(), speed_waypoints(3.0), speed=0.0).lookahead_index == 24
    # 10 m/s = 36 km/h: 0.9755·36 + 1.9153 = 37.03 → index 37
    assert ctl.control(straight_route(), speed_waypoints(10.0), speed=10.0).lookahead_index == 37
    assert ctl.control(straight_route(), speed_waypoints(30.0), speed=30.0).lookahead_index == 105


def test_lookahead_beyond_short_route_uses_last_point():
    short = np.array([[0.5, 0.0], [1.0, 0.2]] + [[1.0, 0.2]] * 18)  # 1 m of path, 10 resampled points
    c = PIDController().control(short, speed_waypoints(2.0), speed=1.0)
    assert c.lookahead_index == len(resample_route(short)) - 1
    assert c.steer < 0  # the last point lies to the left


def test_pid_window_integral_and_derivative():
    pid = PID(kp=1.0, ki=1.0, kd=1.0, window=4)
    # window [0, 0, 0, 1]: p 1 + i 0.25 + d 1
    assert pid.step(1.0) == pytest.approx(2.25)
    # window [0, 0, 1, 1]: p 1 + i 0.5 + d 0
    assert pid.step(1.0) == pytest.approx(1.5)
    pid.reset()
    assert pid.step(0.0) == 0.0


def test_reset_clears_history():
    ctl = PIDController()
    wps, speed = speed_waypoints(2.1), 2.0  # 0.1 m/s short: the throttle PID stays unsaturated
    first = ctl.control(straight_route(), wps, speed=speed)
    assert 0.0 < first.throttle < 1.0
    for _ in range(5):
        ctl.control(straight_route(), wps, speed=speed)
    assert ctl.control(straight_route(), wps, speed=speed).throttle != pytest.approx(first.throttle)
    ctl.reset()
    assert ctl.control(straight_route(), wps, speed=speed).throttle == pytest.approx(first.throttle)


def test_bad_speed_is_a_value_error():
    with pytest.raises(ValueError, match="speed"):
        PIDController().control(straight_route(), speed_waypoints(1.0), speed=float("nan"))
