"""Route geometry for `bluevla sim`: target points in the ego frame, lane-change joins, progress on loops."""

from __future__ import annotations

import numpy as np
import pytest

from bluevla.clients.sim.route import LanePiece, RouteProgress, route_from_pieces, target_points


class StraightLane:
    """A lane from `start` to `end` (highway-env's world frame), duck-typing highway-env's lanes."""

    def __init__(self, start, end):
        self.start, self.end = np.asarray(start, float), np.asarray(end, float)
        self.length = float(np.linalg.norm(self.end - self.start))
        self.direction = (self.end - self.start) / self.length
        self.right = np.array([-self.direction[1], self.direction[0]])  # y is down: (-sin, cos) is the right

    def position(self, longitudinal, lateral):
        return self.start + longitudinal * self.direction + lateral * self.right

    def local_coordinates(self, position):
        d = np.asarray(position, float) - self.start
        return float(d @ self.direction), float(d @ self.right)


class ArcLane:
    """A quarter circle turning to the vehicle's left (towards -y on highway-env's y-down frame)."""

    def __init__(self, radius=20.0):
        self.radius, self.length = radius, radius * np.pi / 2

    def position(self, longitudinal, lateral):
        a = longitudinal / self.radius  # start at (0, 0) heading +x, centre at (0, -radius)
        r = self.radius - lateral
        return np.array([r * np.sin(a), -self.radius + r * np.cos(a)])

    def local_coordinates(self, position):
        x, y = position
        return float(self.radius * np.arctan2(x, y + self.radius)), float(self.radius - np.hypot(x, y + self.radius))


def test_point_straight_ahead_is_on_the_x_axis():
    route = route_from_pieces([LanePiece(StraightLane((0, 0), (100, 0)), 0.0, 100.0)])
    tps = target_points(route, 0.0, (0.0, 0.0), 0.0, ahead=(10.0, 30.0))
    np.testing.assert_allclose(tps, [[10.0, 0.0], [30.0, 0.0]], atol=1e-5)


def test_target_points_on_a_left_curve_point_left():
    route = route_from_pieces([LanePiece(ArcLane(20.0), 0.0, ArcLane(20.0).length)])
    tps = target_points(route, 0.0, (0.0, 0.0), 0.0, ahead=(10.0, 30.0))
    assert tps[0, 0] > 0 and tps[0, 1] > 0  # ahead and to the left
    assert tps[1, 1] > tps[0, 1]  # further along the bend, further left
    assert np.hypot(*tps[0]) == pytest.approx(2 * 20 * np.sin(10 / 40), abs=0.05)  # chord of a 10 m arc


def test_target_points_past_the_goal_extend_straight():
    route = route_from_pieces([LanePiece(StraightLane((0, 0), (20, 0)), 0.0, 20.0)])
    tps = target_points(route, 15.0, (15.0, 0.0), 0.0, ahead=(10.0, 30.0))
    np.testing.assert_allclose(tps, [[10.0, 0.0], [30.0, 0.0]], atol=1e-5)


def test_lane_change_is_a_gentle_diagonal_and_junction_gaps_join_directly():
    lane_a, lane_b = StraightLane((0, 0), (100, 0)), StraightLane((100, 4), (200, 4))  # b starts 4 m beside a's end
    route = route_from_pieces([LanePiece(lane_a, 0, 100), LanePiece(lane_b, 0, 100)])
    steps = np.linalg.norm(np.diff(route.points, axis=0), axis=1)
    assert steps.max() < 1.2  # no jump
    lateral_at = lambda x: float(np.interp(x, route.points[:, 0], route.points[:, 1]))  # noqa: E731
    assert lateral_at(70.0) == pytest.approx(0.0, abs=1e-6)
    assert lateral_at(90.0) == pytest.approx(4 * 14 / 24, abs=0.05)  # 6 m along per m across
    assert route.length == pytest.approx(76 + np.hypot(24, 4) + 100, abs=0.05)
    # a lane that starts 3 m *ahead* of the previous end (a junction gap) is joined without cutting
    lane_c = StraightLane((103, 0), (150, 0))
    gap_route = route_from_pieces([LanePiece(lane_a, 0, 100), LanePiece(lane_c, 0, 47)])
    assert gap_route.project(np.array([99.0, 0.0]), near=95.0)[1] == pytest.approx(0.0, abs=1e-9)


def test_progress_is_furthest_reached_and_does_not_jump_across_a_loop():
    # out along y=0 and back along y=-3 (a hairpin): the return leg passes 3 m from the start.
    out_lane, back_lane = StraightLane((0, 0), (50, 0)), StraightLane((50, -3), (0, -3))
    route = route_from_pieces([LanePiece(out_lane, 0, 50), LanePiece(back_lane, 0, 50)])
    progress = RouteProgress(route)
    for x, y in ((1.0, -1.4), (5.0, -1.6), (9.0, -1.6)):
        progress.update(np.array([x, y]))  # the last two lie nearer the return leg than the outbound one
        assert progress.station < 12.0  # still on the outbound leg: the search window is local
    progress.update(np.array([4.0, 0.0]))
    assert progress.best_station == pytest.approx(9.0, abs=0.1)  # completion keeps the furthest point
    assert 0 < progress.completion < 100


def test_truncated_cuts_a_route_to_the_exact_length():
    from bluevla.clients.sim.route import Route, truncated

    points = np.stack([np.arange(0.0, 11.0), np.zeros(11)], axis=1)
    route = Route(points=points, stations=np.arange(0.0, 11.0), edges=frozenset({("a", "b")}))
    cut = truncated(route, 7.5)
    assert cut.length == 7.5 and cut.points[-1].tolist() == [7.5, 0.0] and len(cut.points) == 9
    assert cut.edges == route.edges
    with pytest.raises(ValueError, match="cannot cut"):
        truncated(route, 12.0)


def test_lane_change_just_after_a_join_cuts_back_across_the_short_piece():
    # lane a (edge 1) continues into a2 (edge 2); the route changes to b, beside a2, 10 m after the join: the 24 m
    # diagonal starts 14 m before the join, on lane a, instead of jumping sideways within a2's 10 m
    lane_a, lane_a2 = StraightLane((0, 0), (100, 0)), StraightLane((100, 0), (200, 0))
    lane_b = StraightLane((100, 4), (200, 4))
    route = route_from_pieces([LanePiece(lane_a, 0, 100, ("1", "2")), LanePiece(lane_a2, 0, 10, ("2", "3")),
                               LanePiece(lane_b, 10, 100, ("2", "3"))])
    assert np.linalg.norm(np.diff(route.points, axis=0), axis=1).max() < 1.2
    lateral_at = lambda x: float(np.interp(x, route.points[:, 0], route.points[:, 1]))  # noqa: E731
    assert lateral_at(85.0) == pytest.approx(0.0, abs=1e-6)
    assert lateral_at(98.0) == pytest.approx(4 * 12 / 24, abs=0.05)  # 6 m along per m across, from x = 86
    assert lateral_at(111.0) == pytest.approx(4.0, abs=0.05)
