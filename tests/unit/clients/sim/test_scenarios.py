"""The exit route (clients/sim/scenarios.py `_plan_exit`): one lane at a time, its changes spread from the start to
the ramp so that each can wait for a gap, about as long as before; and exit traffic that sees across edge joins."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("highway_env")

from bluevla.clients.sim.scenarios import EXIT_LANE_M, SCENARIOS, env_config, make_env  # noqa: E402

LANE_M = 4.0  # highway-env's lane width


def _exit_plan(episode=0, seed=0):
    scenario = SCENARIOS["exit"]
    env = make_env(scenario, env_config(scenario, episode, (64, 128), duration_s=1e6))
    try:
        env.reset(seed=seed)
        u = env.unwrapped
        return scenario.plan(u, episode), u
    finally:
        env.close()


def _lane_changes(points: np.ndarray) -> list[tuple[float, float, float]]:
    """(x start, x end, metres across) of each run of the route that moves across the motorway (x < 500 m)."""
    x, y = points[:, 0], points[:, 1]
    slope = np.abs(np.diff(y)) > 1e-3
    slope &= x[1:] <= 500.0
    runs, i = [], 0
    while i < len(slope):
        if slope[i]:
            j = i
            while j + 1 < len(slope) and slope[j + 1]:
                j += 1
            runs.append((float(x[i]), float(x[j + 1]), float(y[j + 1] - y[i])))
            i = j + 1
        else:
            i += 1
    return runs


@pytest.mark.parametrize("episode", [0, 7])
def test_exit_route_changes_one_lane_at_a_time_spread_from_the_start_to_the_ramp(episode):
    plan, u = _exit_plan(episode, seed=episode)
    route = plan.route
    start_x = float(route.points[0, 0])
    changes = _lane_changes(route.points)
    assert len(changes) == 6  # lane 0 to the exit lane 6, one lane each
    for x0, x1, across in changes:
        assert across == pytest.approx(LANE_M, abs=0.05)  # one lane, to the right (y down)
        assert x1 - x0 == pytest.approx(6 * LANE_M, abs=1.5)  # route.py's 6 m along per metre across
    starts, ends = np.array([c[0] for c in changes]), np.array([c[1] for c in changes])
    assert starts[0] - start_x >= 15.0  # a lead-in in the start lane
    assert np.all(starts[1:] - ends[:-1] >= 30.0)  # room in every lane to wait for a gap
    assert 500.0 - ends[-1] >= 15.0  # in the exit lane before the ramp begins at x = 500 m
    assert ends[-2] > 400.0  # the exit lane (x 400..500 m only) is entered from its own road edge
    assert 400.0 < route.length < 440.0  # as long as the old route (about 420 m)
    np.testing.assert_allclose(route.points[-1], u.road.network.get_lane(("2", "exit", 0)).position(EXIT_LANE_M, 0),
                               atol=0.5)  # ends EXIT_LANE_M down the ramp
    assert route.edges == {("0", "1"), ("1", "2"), ("2", "exit")}
    assert np.linalg.norm(np.diff(route.points, axis=0), axis=1).max() < 1.2  # no jump anywhere


def test_exit_traffic_sees_vehicles_across_edge_joins():
    _, u = _exit_plan()
    assert u.road.neighbour_vehicles_connected_lanes  # highway-env's default is blind across them


def test_complexity_parts_count_the_routes_events_and_the_traffic_around_the_start():
    from bluevla.models.toolkit.loop_baselines import COMPLEXITY_RADIUS_M, complexity_parts

    highway, merge, exit_ = (complexity_parts(name, 0, 1000) for name in ("highway", "merge", "exit"))
    assert highway.sub_scenarios == 0  # one straight road, one lane
    assert merge.sub_scenarios == 1  # the on-ramp joins the route's road once
    assert exit_.sub_scenarios == 6  # the exit route's six lane changes
    assert all(p.weather == 0 and 0 <= p.opposing <= p.density for p in (highway, merge, exit_))
    assert exit_.density > highway.density > 0  # exit starts in denser traffic (vehicles within the radius)
    assert COMPLEXITY_RADIUS_M == 50.0
