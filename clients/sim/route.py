"""Routes on highway-env's road network: a dense polyline, progress along it, target points in the ego frame.

Pure numpy. World coordinates are highway-env's: metres, x to the right and **y down** on the rendered frame,
heading measured from +x towards +y; `bluevla.clients.geometry` turns that into the protocol's ego frame
(x forward, **y left**).

Lanes are duck-typed (highway-env's `AbstractLane`): `position(longitudinal, lateral) -> (2,)`,
`local_coordinates(position) -> (longitudinal, lateral)` and `length`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from bluevla.clients.geometry import world_to_ego

SAMPLE_SPACING_M = 1.0  # distance between polyline points sampled from a lane
TARGET_AHEAD_M = (10.0, 30.0)  # the two target points: metres of route ahead of the ego's projection
LANE_CHANGE_M_PER_M = 6.0  # a lane change between consecutive route lanes takes 6 m along per 1 m across


class Lane(Protocol):
    length: float

    def position(self, longitudinal: float, lateral: float) -> np.ndarray: ...

    def local_coordinates(self, position: np.ndarray) -> tuple[float, float]: ...


@dataclass(frozen=True)
class LanePiece:
    """The part [start, end] (metres along the lane) of one lane the route drives on."""

    lane: Any  # a Lane
    start: float
    end: float
    edge: tuple[str, str] = ("", "")  # road-network edge (from, to) the lane belongs to; "" when unknown


@dataclass(frozen=True)
class Route:
    points: np.ndarray  # (n, 2) world metres, ~SAMPLE_SPACING_M apart, from the start to the goal
    stations: np.ndarray  # (n,) metres along the route at each point (stations[0] = 0)
    edges: frozenset[tuple[str, str]]  # road edges the route uses: driving on any of their lanes is "on route"

    @property
    def length(self) -> float:
        return float(self.stations[-1])

    def point_at(self, station: float) -> np.ndarray:
        """(2,) world point `station` metres along the route, clamped to [0, length] ... then extended
        straight along the last segment past the goal, so target points never collapse onto one point."""
        s = float(station)
        if s <= self.length:
            s = max(s, 0.0)
            return np.array([np.interp(s, self.stations, self.points[:, 0]),
                             np.interp(s, self.stations, self.points[:, 1])])
        tail = self.points[-1] - self.points[-2]
        tail = tail / max(np.linalg.norm(tail), 1e-9)
        return self.points[-1] + tail * (s - self.length)

    def project(self, xy: np.ndarray, near: float = 0.0,
                window: tuple[float, float] = (-10.0, 60.0)) -> tuple[float, float]:
        """(station, distance): the closest route point to `xy` among segments within `window` metres of station
        `near` (a window, so a loop or a road passing close to itself does not make progress jump)."""
        lo, hi = near + window[0], near + window[1]
        i0 = max(int(np.searchsorted(self.stations, lo)) - 1, 0)
        i1 = min(int(np.searchsorted(self.stations, hi)) + 1, len(self.points) - 1)
        a, b = self.points[i0:i1], self.points[i0 + 1:i1 + 1]  # (k, 2) segment starts and ends
        if len(a) == 0:
            return float(self.stations[i0]), float(np.linalg.norm(self.points[i0] - xy))
        ab = b - a
        along = np.einsum("ij,ij->i", np.asarray(xy) - a, ab)
        t = np.clip(along / np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-12), 0, 1)
        closest = a + ab * t[:, None]
        dist = np.linalg.norm(closest - np.asarray(xy), axis=1)
        k = int(np.argmin(dist))
        seg_len = self.stations[i0 + k + 1] - self.stations[i0 + k]
        return float(self.stations[i0 + k] + t[k] * seg_len), float(dist[k])


def target_points(route: Route, station: float, ego_xy: Sequence[float], heading: float,
                  ahead: tuple[float, float] = TARGET_AHEAD_M) -> np.ndarray:
    """(2, 2) float32: the route points `ahead` metres past the ego's station, in the ego frame."""
    world = np.stack([route.point_at(station + a) for a in ahead])
    return world_to_ego(world, ego_xy, heading).astype(np.float32)


def _is_lane_change(piece: LanePiece, previous_end: np.ndarray) -> bool:
    """The previous piece ends beside (not behind or ahead of) this piece's start: a change to a parallel lane.
    Connected lanes that merely do not meet exactly (junction and roundabout entries) are joined directly."""
    along, across = piece.lane.local_coordinates(np.asarray(previous_end, dtype=np.float64))
    return abs(float(along) - piece.start) < 1.0 and abs(float(across)) > 0.5


def route_from_pieces(pieces: Sequence[LanePiece], spacing: float = SAMPLE_SPACING_M) -> Route:
    """Sample each lane piece every `spacing` m and chain them. Where a piece starts beside the end of the previous
    one (a lane change the route asks for), the end of the earlier piece is cut so that a straight diagonal joins
    them, taking LANE_CHANGE_M_PER_M metres along per metre across."""
    chunks: list[np.ndarray] = []
    for piece in pieces:
        if piece.end <= piece.start:
            continue
        n = max(int(np.ceil((piece.end - piece.start) / spacing)), 1)
        s = np.linspace(piece.start, piece.end, n + 1)
        pts = np.array([piece.lane.position(float(v), 0.0) for v in s], dtype=np.float64)
        if chunks:
            gap = float(np.linalg.norm(pts[0] - chunks[-1][-1]))
            if _is_lane_change(piece, chunks[-1][-1]):
                # the diagonal may reach back past the start of a short previous piece (a lane change just after
                # an edge join): cut across pieces, keeping the route's first point
                cut = int(np.ceil(LANE_CHANGE_M_PER_M * gap / spacing))
                while cut > 0 and (len(chunks) > 1 or len(chunks[0]) > 1):
                    take = min(cut, len(chunks[-1]) - (1 if len(chunks) == 1 else 0))
                    chunks[-1] = chunks[-1][: len(chunks[-1]) - take]
                    cut -= take
                    if len(chunks[-1]) == 0:
                        chunks.pop()
            elif gap <= 0.5:
                pts = pts[1:]  # the shared end point
        chunks.append(pts)
    if not chunks:
        raise ValueError("route: no lane piece with positive length")
    points = np.concatenate(chunks)
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    keep = np.concatenate([[True], seg > 1e-6])
    points = points[keep]
    if len(points) < 2:
        raise ValueError("route: shorter than one sample")
    arclen = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
    stations = np.append(np.arange(0.0, arclen[-1], spacing), arclen[-1])  # evenly spaced, joins included
    stations = stations[np.concatenate([np.diff(stations) > 1e-6, [True]])]
    even = np.stack([np.interp(stations, arclen, points[:, 0]), np.interp(stations, arclen, points[:, 1])], axis=1)
    return Route(points=even, stations=stations, edges=frozenset(p.edge for p in pieces))


def truncated(route: Route, length: float) -> Route:
    """The first `length` metres of `route`, its new end interpolated: a route exactly as long as planned (lane
    pieces give their own lane's length, which differs between the lanes of a curve and shrinks at lane changes)."""
    if not 0.0 < length <= route.length:
        raise ValueError(f"route: cannot cut a {route.length:.1f} m route to {length:.1f} m")
    keep = route.stations < length - 1e-6  # (n,)
    stations = np.append(route.stations[keep], length)
    return Route(points=np.concatenate([route.points[keep], route.point_at(length)[None]]), stations=stations,
                 edges=route.edges)


@dataclass
class RouteProgress:
    """Progress of one vehicle along a route: the furthest station reached (as the leaderboard's route completion
    counts it) and the current distance to the route. Mutable: one per episode."""

    route: Route
    station: float = 0.0  # metres along the route of the latest projection
    best_station: float = 0.0  # furthest station reached
    distance: float = 0.0  # metres from the route polyline now

    def update(self, xy: np.ndarray) -> None:
        self.station, self.distance = self.route.project(np.asarray(xy, dtype=np.float64), near=self.station)
        self.best_station = max(self.best_station, self.station)

    @property
    def completion(self) -> float:
        """Route completion in percent, 0..100."""
        return 100.0 * min(self.best_station / max(self.route.length, 1e-9), 1.0)
