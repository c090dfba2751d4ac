"""The one synthetic-frame generator (load test, default-gate calibration, bench-model): seeded, sized, in range."""

from __future__ import annotations

import numpy as np

from bluevla.clients.synthetic import CAMERA_HW, synthetic_frames


def test_same_seed_same_frames_other_seed_other_frames():
    a, b, c = synthetic_frames(3, seed=4), synthetic_frames(3, seed=4), synthetic_frames(3, seed=5)
    assert all(np.array_equal(x.image, y.image) and x.speed == y.speed for x, y in zip(a, b))
    assert not np.array_equal(a[0].image, c[0].image)
    assert a[0].image.shape == (*CAMERA_HW, 3) and a[0].image.dtype == np.uint8


def test_kinematics_do_not_depend_on_the_image_size():
    small, full = synthetic_frames(4, seed=2, image_size=(32, 64)), synthetic_frames(4, seed=2)
    assert small[0].image.shape == (32, 64, 3)
    assert [f.speed for f in small] == [f.speed for f in full]
    assert all(np.array_equal(s.target_points, f.target_points) for s, f in zip(small, full))


def test_speeds_and_target_points_lie_in_their_ranges():
    frames = synthetic_frames(50, seed=0, image_size=(16, 32))
    speeds = np.array([f.speed for f in frames])
    targets = np.stack([f.target_points for f in frames])  # (50, 2, 2)
    assert targets.dtype == np.float32 and ((0.0 <= speeds) & (speeds < 15.0)).all()
    assert ((5.0 <= targets[:, 0, 0]) & (targets[:, 0, 0] < 15.0)).all()
    assert ((20.0 <= targets[:, 1, 0]) & (targets[:, 1, 0] < 35.0)).all()
    np.testing.assert_allclose(targets[:, 0, 1], targets[:, 1, 1] / 2)  # the first point half as far off-centre
    assert np.abs(targets[:, 1, 1]).max() <= 3.0


def test_the_picture_has_one_sky_colour_above_the_horizon_and_a_road_below():
    image = synthetic_frames(1, seed=9, image_size=(128, 256))[0].image.astype(np.int16)
    sky = image[:30].reshape(-1, 3)  # the horizon lies at 30–55 % of the height: rows 0–29 are sky
    assert (np.ptp(sky, axis=0) <= 9).all()  # one colour plus sensor noise in [0, 10)
    bottom = image[-1]  # (W, 3): road in the middle, ground at the sides
    road, ground = bottom[128], bottom[0]
    assert np.ptp(road) <= 9  # grey: the same value in every channel, plus noise
    assert np.abs(road - ground).max() > 9
