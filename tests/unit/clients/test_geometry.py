"""World ↔ ego frame: the axes of a y-down world (highway-env, CARLA), a hand-computed case, and the round trip."""

from __future__ import annotations

import numpy as np
import pytest

from bluevla.clients.geometry import ego_to_world, world_to_ego


def test_left_is_positive_y_in_a_y_down_world():
    # heading 0 looks along +x; world +y is down the frame (CARLA: south), i.e. the ego's right
    ego = np.array([10.0, 10.0])
    local = world_to_ego(np.array([[15.0, 10.0], [10.0, 13.0], [10.0, 7.0], [6.0, 10.0]]), ego, 0.0)
    np.testing.assert_allclose(local, [[5.0, 0.0], [0.0, -3.0], [0.0, 3.0], [-4.0, 0.0]], atol=1e-12)
    # heading +90° (down the frame): forward is +y, left is +x
    np.testing.assert_allclose(world_to_ego(np.array([[3.0, 10.0]]), (0, 0), np.pi / 2), [[10.0, 3.0]], atol=1e-9)


def test_hand_computed_case_at_an_oblique_heading():
    # ego at (2, 1) facing 30°: forward (cos 30°, sin 30°) = (√3/2, 1/2), left (sin 30°, −cos 30°) = (1/2, −√3/2).
    # The point (2 + √3, 2) is d = (√3, 1) away: forward = 3/2 + 1/2 = 2, left = √3/2 − √3/2 = 0.
    # The point (3, 1 − √3) is d = (1, −√3): forward = √3/2 − √3/2 = 0, left = 1/2 + 3/2 = 2.
    r3 = np.sqrt(3.0)
    local = world_to_ego(np.array([[2.0 + r3, 2.0], [3.0, 1.0 - r3]]), (2.0, 1.0), np.pi / 6)
    np.testing.assert_allclose(local, [[2.0, 0.0], [0.0, 2.0]], atol=1e-12)
    np.testing.assert_allclose(ego_to_world(local, (2.0, 1.0), np.pi / 6), [[2.0 + r3, 2.0], [3.0, 1.0 - r3]],
                               atol=1e-12)


@pytest.mark.parametrize("heading", [0.0, 0.7, -2.4, np.pi, 5.0])
def test_round_trip_world_ego_world(heading):
    rng = np.random.default_rng(7)
    world = rng.uniform(-50.0, 50.0, size=(16, 2))
    ego_xy = rng.uniform(-20.0, 20.0, size=2)
    local = world_to_ego(world, ego_xy, heading)
    np.testing.assert_allclose(ego_to_world(local, ego_xy, heading), world, atol=1e-9)
    np.testing.assert_allclose(world_to_ego(ego_to_world(local, ego_xy, heading), ego_xy, heading), local, atol=1e-9)
    # distances to the ego are kept (a rotation and a mirror, no scaling)
    np.testing.assert_allclose(np.linalg.norm(local, axis=1), np.linalg.norm(world - ego_xy, axis=1), atol=1e-9)


def test_shapes_follow_the_input():
    point = world_to_ego(np.array([1.0, 0.0]), (0.0, 0.0), 0.0)  # one point (2,) → (2,)
    assert point.shape == (2,) and point.dtype == np.float64
    np.testing.assert_allclose(point, [1.0, 0.0])
    batch = ego_to_world(np.zeros((3, 4, 2), np.float32), (5.0, -1.0), 1.0)  # (..., 2) → (..., 2)
    assert batch.shape == (3, 4, 2)
    np.testing.assert_allclose(batch, np.broadcast_to([5.0, -1.0], (3, 4, 2)))
