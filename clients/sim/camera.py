"""The camera `bluevla sim` sends: what part of highway-env's top-down render becomes the frame.

Two views, named by the backbone's config (`camera_view`, reported by /v1/info, so the client sends what the model
was trained on):
- `world`: highway-env's own render at the camera size, world-aligned around the ego with each scenario's scale and
  centring (racetrack 5.5 px/m with the ego centred, so at 384×192 only 17.5 m ahead on a track section that runs
  up the frame). Kept for the random presets and models trained on it.
- `world_trails`: the world view with highway-env's motion history drawn (`show_trajectories`): each vehicle, the ego
  included, leaves six translucent copies of itself, one every 1/3 s over the last 2 s, so one frame shows how fast
  and where each car is going (their spacing is its speed / 3). A single top-down frame otherwise hides the other
  cars' speeds, which the expert's following, merging and lane-change decisions use. highway-env's history starts
  empty at the reset (and for a car spawned later); `fill_history` gives such a car the past it would have had at
  its current speed and heading, so the first frames of a route show every car's speed too.
- `world_route`: the world view with the route the ego is to drive painted on the road, ROUTE_AHEAD_M of it from
  the ego's station, ROUTE_WIDTH_PX wide in ROUTE_COLOUR, on road and marking pixels only (under the vehicles). The
  target points give the route as two points in the prompt; painted, the frame shows which lane it goes into and
  where, and so which car is on it: the nearest car along the route is what the expert's following, its reasons
  and its distances rest on. A BEV policy's route channel, as top-down driving models draw it.
- `ego_forward`: the view turns with the car: heading to the right, the ego at EGO_COLUMN of the width, one scale
  for every scenario (FORWARD_M metres ahead of the ego fit in the frame, the distance the expert's commentary
  looks ahead). highway-env cannot rotate its view, so a square canvas centred on the ego, large enough to hold the
  frame at any heading, is rendered and resampled (one bilinear affine transform in Pillow) into the camera size.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from bluevla.clients.protocol import check_camera_view

EGO_COLUMN = 0.2  # the ego's column, as a fraction of the frame width (ego_forward)
FORWARD_M = 64.0  # metres of road ahead of the ego in the frame (ego_forward)
ROUTE_AHEAD_M = 60.0  # world_route: metres of the route painted ahead of the ego (the expert's look-ahead)
ROUTE_COLOUR = (255, 0, 255)  # world_route: a colour highway-env draws nothing in
ROUTE_WIDTH_PX = 3


@dataclass(frozen=True)
class Camera:
    """A view and the frame size (H, W) it produces."""

    hw: tuple[int, int]
    view: str = "world"

    def __post_init__(self) -> None:
        check_camera_view(self.view)

    @property
    def world_aligned(self) -> bool:
        """highway-env's own render at the camera size (world, world_trails), not the turned ego_forward crop."""
        return self.view != "ego_forward"

    @property
    def scale(self) -> float:
        """Pixels per metre of the ego_forward frame."""
        return (1.0 - EGO_COLUMN) * self.hw[1] / FORWARD_M

    @property
    def canvas(self) -> int:
        """Side of the square render that holds the ego_forward frame at any heading (the farthest corner's
        distance from the ego, twice)."""
        h, w = self.hw
        reach = math.hypot(max(EGO_COLUMN, 1.0 - EGO_COLUMN) * w, h / 2.0)
        return int(math.ceil(2.0 * reach)) + 2

    def env_config(self) -> dict[str, Any]:
        """The render keys of highway-env's config; they override the scenario's own scale and centring."""
        if self.world_aligned:
            config: dict[str, Any] = {"screen_height": int(self.hw[0]), "screen_width": int(self.hw[1])}
            if self.view == "world_trails":  # highway-env records each vehicle's states and draws them
                config["show_trajectories"] = True
            return config
        side = self.canvas
        return {"screen_height": side, "screen_width": side, "scaling": self.scale,
                "centering_position": [0.5, 0.5]}

    def before_render(self, env: Any) -> None:
        """Called on the unwrapped env before each render: fills the trails' missing history (world_trails)."""
        if self.view == "world_trails":
            fill_history(env.road, env.config["simulation_frequency"])

    def route_pixels(self, env: Any, route: Any, station: float) -> np.ndarray | None:
        """world_route: (n, 2) float (column, row) of `route` (clients/sim/route.Route) from `station` to ROUTE_AHEAD_M
        past it, one point a metre, in the render highway-env just drew of the unwrapped `env`; None in the other
        views (the route ends at its goal). Call it after `env.render()`: the viewer's window follows the ego at each
        render."""
        if self.view != "world_route":
            return None
        surface = env.viewer.sim_surface
        ahead = np.clip(np.arange(station, station + ROUTE_AHEAD_M + 0.5, 1.0), 0.0, route.length)  # none past the goal
        points = np.stack([np.interp(ahead, route.stations, route.points[:, k]) for k in (0, 1)], axis=1)
        return (points - np.asarray(surface.origin, dtype=float)) * float(surface.scaling)

    def frame(self, render: np.ndarray, heading: float, route_px: np.ndarray | None = None) -> np.ndarray:
        """highway-env's render (h, w, 3) → the camera frame (H, W, 3) uint8; `route_px` (`route_pixels`) is painted
        on (world_route)."""
        if self.world_aligned:
            frame = fit_frame(render, self.hw)
            if route_px is not None:
                if frame.shape[:2] != render.shape[:2]:
                    raise ValueError("camera: the route is painted in render pixels; the render must be the frame size")
                frame = paint_route(frame, route_px)
            return frame
        return forward_crop(render, heading, self.hw, EGO_COLUMN)


def paint_route(frame: np.ndarray, route_px: np.ndarray, width: int = ROUTE_WIDTH_PX) -> np.ndarray:
    """A copy of `frame` with the polyline `route_px` ((n, 2) column, row) painted ROUTE_COLOUR, `width` px wide, on
    its grey and white pixels only (road and markings: highway-env draws vehicles in colour with a dark outline, so
    the route passes under them)."""
    h, w = frame.shape[:2]
    pts = np.asarray(route_px, dtype=float)
    if len(pts) >= 2:  # a point every 0.5 px along the line, and its end
        along = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
        t = np.append(np.arange(0.0, along[-1], 0.5), along[-1])
        pts = np.stack([np.interp(t, along, pts[:, k]) for k in (0, 1)], axis=1)
    r = (width - 1) / 2.0
    offsets = np.arange(-np.ceil(r), np.ceil(r) + 1)
    dc, dr = np.meshgrid(offsets, offsets)
    disc = np.hypot(dc, dr) <= r + 0.25
    cols = np.rint(pts[:, 0, None] + dc[disc]).astype(int).ravel()
    rows = np.rint(pts[:, 1, None] + dr[disc]).astype(int).ravel()
    inside = (rows >= 0) & (rows < h) & (cols >= 0) & (cols < w)
    rows, cols = rows[inside], cols[inside]
    out = frame.copy()
    px = out[rows, cols].astype(int)
    road = (px[:, 0] == px[:, 1]) & (px[:, 1] == px[:, 2]) & (px[:, 0] >= 80)
    out[rows[road], cols[road]] = ROUTE_COLOUR
    return out


def fill_history(road: Any, simulation_hz: float) -> None:
    """Extend each vehicle's recorded history (newest first, one state per physics tick, at most
    `history.maxlen`) back in time with copies moving at its oldest state's speed along its heading. highway-env
    records a state per tick from the reset on, so without this the trails are missing for the first 2 s of a
    route and for every car that appears later. The copies only feed the drawing: the physics never reads history."""
    dt = 1.0 / float(simulation_hz)
    for vehicle in road.vehicles:
        history = getattr(vehicle, "history", None)
        if history is None or history.maxlen is None or len(history) >= history.maxlen:
            continue
        base = history[-1] if history else vehicle
        step = np.array([math.cos(base.heading), math.sin(base.heading)]) * float(base.speed) * dt
        ticks_back = 1 if history else 0  # an empty history starts with the current state itself
        while len(history) < history.maxlen:
            past = type(vehicle).create_from(base)
            past.position = np.asarray(base.position, dtype=float) - step * ticks_back
            history.append(past)
            ticks_back += 1


def forward_crop(canvas: np.ndarray, heading: float, hw: tuple[int, int], ego_column: float) -> np.ndarray:
    """Resample a render centred on the ego into an (H, W) frame whose +column axis is the ego's heading.

    The frame point (X, Y) (continuous pixels) lies f = X − ego_column·W ahead of the ego and l = Y − H/2 to its
    right; the render and the world both have y pointing down, so that point is ego + f·(cos θ, sin θ) +
    l·(−sin θ, cos θ) in the canvas's (column, row). One affine resample in Pillow (bilinear); off the canvas is black.
    """
    from PIL import Image

    h, w = hw
    ch, cw = canvas.shape[:2]
    cos, sin = math.cos(heading), math.sin(heading)
    f0, l0 = ego_column * w, h / 2.0
    affine = (cos, -sin, cw / 2.0 - f0 * cos + l0 * sin,
              sin, cos, ch / 2.0 - f0 * sin - l0 * cos)
    image = Image.fromarray(np.ascontiguousarray(canvas, dtype=np.uint8))
    return np.asarray(image.transform((w, h), Image.Transform.AFFINE, affine, resample=Image.Resampling.BILINEAR))


def fit_frame(frame: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """(h, w, 3) → (H, W, 3): nearest-neighbour scale to fit, then centre on black. Unchanged when sizes match."""
    if frame.shape[:2] == tuple(hw):
        return frame
    h, w = frame.shape[:2]
    scale = min(hw[0] / h, hw[1] / w)
    nh, nw = max(int(h * scale), 1), max(int(w * scale), 1)
    rows = np.minimum((np.arange(nh) / scale).astype(int), h - 1)
    cols = np.minimum((np.arange(nw) / scale).astype(int), w - 1)
    out = np.zeros((*hw, 3), dtype=np.uint8)
    top, left = (hw[0] - nh) // 2, (hw[1] - nw) // 2
    out[top:top + nh, left:left + nw] = frame[rows][:, cols]
    return out
