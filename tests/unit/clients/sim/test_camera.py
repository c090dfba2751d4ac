"""The camera `bluevla sim` sends (clients/sim/camera.py): the ego_forward view turns with the car, keeps the ego at
its column and shows the promised distance ahead; the world view is highway-env's own render."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bluevla.clients.sim.camera import EGO_COLUMN, FORWARD_M, ROUTE_AHEAD_M, ROUTE_COLOUR, Camera, paint_route
from bluevla.models.config import DRIVE, TINY, BackboneConfig

HW = (192, 384)


def _dot(canvas: np.ndarray, col: float, row: float, colour: tuple[int, int, int]) -> None:
    """A 5 px square centred at the continuous point (col, row) (pixel i spans [i, i + 1)), to half a pixel."""
    r, c = int(round(row - 0.5)), int(round(col - 0.5))
    canvas[r - 2:r + 3, c - 2:c + 3] = colour


def _centre(frame: np.ndarray, colour: tuple[int, int, int]) -> tuple[float, float]:
    """Continuous (row, column) of the pixels of that colour."""
    rows, cols = np.nonzero(np.abs(frame.astype(int) - colour).sum(axis=2) < 60)
    assert len(rows), f"no {colour} pixels in the frame"
    return float(rows.mean()) + 0.5, float(cols.mean()) + 0.5


@pytest.mark.parametrize("heading", [0.0, 0.7, math.pi / 2, -2.4, math.pi])
def test_forward_crop_puts_the_heading_to_the_right_and_the_right_side_down(heading):
    cam = Camera(HW, "ego_forward")
    side = cam.canvas
    canvas = np.full((side, side, 3), 90, np.uint8)
    ego = np.array([side / 2.0, side / 2.0])  # (column, row): highway-env centres the ego on the square render
    ahead = np.array([math.cos(heading), math.sin(heading)])  # y down on the render as in the world
    right = np.array([-math.sin(heading), math.cos(heading)])
    _dot(canvas, *(ego + 60 * ahead), (255, 0, 0))  # 60 px ahead
    _dot(canvas, *(ego + 40 * right), (0, 0, 255))  # 40 px to the right
    _dot(canvas, *(ego - 50 * ahead), (0, 255, 0))  # 50 px behind
    frame = cam.frame(canvas, heading)
    assert frame.shape == (*HW, 3) and frame.dtype == np.uint8
    ego_rc = np.array([HW[0] / 2.0, EGO_COLUMN * HW[1]])
    np.testing.assert_allclose(_centre(frame, (255, 0, 0)), ego_rc + [0, 60], atol=1.5)
    np.testing.assert_allclose(_centre(frame, (0, 0, 255)), ego_rc + [40, 0], atol=1.5)
    np.testing.assert_allclose(_centre(frame, (0, 255, 0)), ego_rc + [0, -50], atol=1.5)


def test_the_canvas_holds_the_frame_at_any_heading():
    cam = Camera(HW, "ego_forward")
    canvas = np.full((cam.canvas, cam.canvas, 3), 200, np.uint8)
    for heading in np.linspace(-math.pi, math.pi, 13):
        frame = cam.frame(canvas, float(heading))
        assert frame.min() == 200, f"black corners at heading {heading:.2f}: the canvas is too small"


def test_render_config_per_view():
    world = Camera(HW, "world").env_config()
    assert world == {"screen_height": 192, "screen_width": 384}
    assert Camera(HW, "world_trails").env_config() == {**world, "show_trajectories": True}
    fwd = Camera(HW, "ego_forward").env_config()
    assert fwd["screen_height"] == fwd["screen_width"] == Camera(HW, "ego_forward").canvas
    assert fwd["centering_position"] == [0.5, 0.5]
    assert fwd["scaling"] * FORWARD_M == pytest.approx((1 - EGO_COLUMN) * HW[1])  # FORWARD_M ahead fit exactly


def test_unknown_views_are_refused_by_the_camera_and_the_backbone_config():
    with pytest.raises(ValueError, match="camera_view"):
        Camera(HW, "fisheye")
    data = DRIVE.to_dict()
    data["camera_view"] = "fisheye"
    with pytest.raises(ValueError, match="camera_view"):
        BackboneConfig.from_dict(data)
    assert DRIVE.camera_view == TINY.camera_view == "world"  # ego_forward was tried on drive: it drove worse


def test_an_old_config_without_a_view_is_the_world_view():
    data = DRIVE.to_dict()
    del data["camera_view"]
    assert BackboneConfig.from_dict(data).camera_view == "world"


def test_highway_env_renders_the_ego_where_the_crop_expects_it():
    """On a real render at a steep heading, the ego car lies at its column, centred, drawn lengthwise."""
    pytest.importorskip("highway_env")
    from bluevla.clients.sim.scenarios import SCENARIOS, env_config, make_env

    scenario = SCENARIOS["highway"]
    env = make_env(scenario, env_config(scenario, 0, HW, duration_s=1e6, camera_view="ego_forward"))
    try:
        env.reset(seed=0)
        ego = env.unwrapped.vehicle
        ego.heading = 1.1  # turned well off the road's direction: the view must turn with it
        env.unwrapped.road.vehicles[:] = [ego]  # alone, so the only car drawn is the ego
        frame = Camera(HW, "ego_forward").frame(env.render(), ego.heading)
    finally:
        env.close()
    car = np.abs(frame.astype(int) - (200, 200, 0)).sum(axis=2) < 80  # highway-env draws the ego in yellow
    rows, cols = np.nonzero(car)
    assert len(rows) > 50
    assert abs(rows.mean() + 0.5 - HW[0] / 2) < 1.5 and abs(cols.mean() + 0.5 - EGO_COLUMN * HW[1]) < 1.5
    scale = Camera(HW, "ego_forward").scale
    assert np.ptp(cols) == pytest.approx(ego.LENGTH * scale, abs=3)  # lengthwise along the frame's columns
    assert np.ptp(rows) <= ego.WIDTH * scale + 1 < np.ptp(cols)  # (the outline and the resample thin it)


def test_world_trails_draws_where_each_car_was_and_the_world_view_does_not():
    """A real render after 2 s of driving: with trails, translucent copies of the ego lie behind it (left of it,
    driving along +x), reaching back as far as it drove in 25 ticks (the oldest copy drawn); the plain world view
    draws nothing there."""
    pytest.importorskip("highway_env")
    from bluevla.clients.sim.scenarios import SCENARIOS, env_config, make_env

    scenario = SCENARIOS["highway"]
    frames = {}
    for view in ("world", "world_trails"):
        env = make_env(scenario, env_config(scenario, 0, HW, duration_s=1e6, camera_view=view))
        try:
            env.reset(seed=0)
            u = env.unwrapped
            u.road.vehicles[:] = [u.vehicle]  # alone: whatever is drawn off the ego is its own history
            u.vehicle.heading, u.vehicle.speed = 0.0, 6.0  # slow, so its history stays in the frame
            for _ in range(30):  # 2 s at 15 Hz, holding the speed
                env.step(np.zeros(2, dtype=np.float32))
            frames[view] = Camera(HW, view).frame(env.render(), u.vehicle.heading).astype(int)
            speed = float(u.vehicle.speed)
        finally:
            env.close()
    assert_trail_behind_ego(frames["world_trails"], frames["world"], scenario, u.vehicle.LENGTH, speed,
                            behind_share=0.6)


def assert_trail_behind_ego(with_trail: np.ndarray, without: np.ndarray, scenario, length: float, speed: float,
                            behind_share: float | None = None) -> None:
    """The pixels where two highway frames of a lone ego driving along +x differ are its trail: nothing ahead of
    its front, (a `behind_share` of them behind its tail,) and reaching back to the oldest copy drawn, 25 ticks at
    `speed`."""
    changed = np.abs(with_trail - without).sum(axis=2) > 30
    rows, cols = np.nonzero(changed)
    assert len(rows) > 100, "no history was drawn"
    ego_col = scenario.config.get("centering_position", [0.3, 0.5])[0] * HW[1]
    scaling = scenario.config.get("scaling", 5.5)
    assert cols.max() < ego_col + length / 2 * scaling  # nothing ahead of the ego's front
    if behind_share is not None:
        assert np.mean(cols < ego_col - length / 2 * scaling) > behind_share  # mostly behind its tail
    reach = 25 / 15 * speed + length / 2 + 1.0  # the oldest copy's tail (highway-env draws 1 m tyres)
    assert ego_col - cols.min() == pytest.approx(reach * scaling, abs=4)


def test_world_trails_fills_the_history_a_car_has_not_yet_recorded():
    """Right after the reset highway-env has recorded no state, so its trails would be missing for the first 2 s:
    `Camera.before_render` draws the ego's past at its current speed (reaching back as far as 25 ticks at that
    speed), where without it the two views are the same frame."""
    pytest.importorskip("highway_env")
    from bluevla.clients.sim.scenarios import SCENARIOS, env_config, make_env

    scenario = SCENARIOS["highway"]
    frames = {}
    for fill in (False, True):
        env = make_env(scenario, env_config(scenario, 0, HW, duration_s=1e6, camera_view="world_trails"))
        try:
            env.reset(seed=0)
            u = env.unwrapped
            u.road.vehicles[:] = [u.vehicle]
            u.vehicle.heading, u.vehicle.speed = 0.0, 6.0
            u.vehicle.history.clear()
            camera = Camera(HW, "world_trails")
            if fill:
                camera.before_render(u)
                assert len(u.vehicle.history) == u.vehicle.history.maxlen
                oldest = u.vehicle.history[-1].position
                assert oldest[0] == pytest.approx(u.vehicle.position[0] - 29 / 15 * 6.0)
                assert oldest[1] == pytest.approx(u.vehicle.position[1])
            frames[fill] = camera.frame(env.render(), u.vehicle.heading).astype(int)
        finally:
            env.close()
    assert_trail_behind_ego(frames[True], frames[False], scenario, u.vehicle.LENGTH, 6.0)


def test_paint_route_paints_road_and_markings_along_the_line_and_never_a_vehicle():
    frame = np.full((40, 80, 3), 100, np.uint8)  # road grey
    frame[:, 40] = 255  # a marking across the line
    frame[15:25, 50:60] = (100, 200, 255)  # a car on it
    painted = paint_route(frame, np.array([[10.0, 20.0], [70.0, 20.0]]), width=3)
    changed = np.nonzero((painted != frame).any(axis=2))
    assert set(changed[0]) == {19, 20, 21}  # 3 px wide about row 20
    assert changed[1].min() == 9 and changed[1].max() == 71  # round caps, 1 px past each end
    assert (painted[changed] == ROUTE_COLOUR).all()
    assert (painted[15:25, 50:60] == (100, 200, 255)).all()  # the car is untouched: the route passes under it
    assert (painted[20, 40] == ROUTE_COLOUR).all()  # the marking is painted over
    assert (painted == frame).all(axis=2)[:, :9].all()  # nothing before the line's start


def test_world_route_paints_the_route_ahead_of_the_ego_in_its_lane():
    """A real highway render of a lone ego: the route (its start lane, straight on) is painted from the ego's
    position along its lane's row for ROUTE_AHEAD_M (or to the frame's edge), and the world view paints nothing."""
    pytest.importorskip("highway_env")
    from bluevla.clients.sim.scenarios import SCENARIOS, env_config, make_env

    scenario = SCENARIOS["highway"]
    env = make_env(scenario, env_config(scenario, 0, HW, duration_s=1e6, camera_view="world_route"))
    try:
        env.reset(seed=0)
        u = env.unwrapped
        u.road.vehicles[:] = [u.vehicle]
        plan = scenario.plan(u, 0)
        rendered = env.render()
        station = plan.route.project(u.vehicle.position)[0]
        cam = Camera(HW, "world_route")
        frame = cam.frame(rendered, u.vehicle.heading, cam.route_pixels(u, plan.route, station))
        assert Camera(HW, "world").route_pixels(u, plan.route, station) is None
        ego_col, ego_row = (u.vehicle.position - u.viewer.sim_surface.origin) * u.viewer.sim_surface.scaling
        scaling, half = u.viewer.sim_surface.scaling, u.vehicle.LENGTH / 2
    finally:
        env.close()
    rows, cols = np.nonzero((frame != rendered).any(axis=2))
    assert (frame[rows, cols] == ROUTE_COLOUR).all()
    assert np.abs(rows + 0.5 - ego_row).max() <= 2.5  # along the ego's lane
    assert cols.min() == pytest.approx(ego_col + half * scaling, abs=2)  # from the ego's front: under its body
    assert cols.max() == pytest.approx(min(ego_col + ROUTE_AHEAD_M * scaling, HW[1] - 1), abs=2)
