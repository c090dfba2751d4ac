"""CARLA leaderboard agent adapter: SimLingo's sensor set → the service → the PID controller → VehicleControl.

The logic lives in `CarlaDriver`, which needs neither CARLA nor the leaderboard and is tested on fabricated sensor
dicts in the leaderboard's format `{sensor_id: (frame, data)}`. The `AutonomousAgent` subclass at the bottom is
defined only when `leaderboard` and `carla` import, so this module loads anywhere.

Frames. CARLA's world frame is left-handed (x east, y south, z up; yaw in degrees from +x towards +y, i.e.
clockwise seen from above). GNSS (lat, lon in degrees) maps to it by CARLA's Mercator projection around the
map's geo-reference (0°, 0° on the standard towns). The IMU compass is radians clockwise from north (−y), so
yaw = compass − π/2. The service's ego frame is x forward, y left, metres (`bluevla.clients.geometry`).

Run it (leaderboard / Bench2Drive): `TEAM_AGENT=clients/carla_agent.py`, `TEAM_CONFIG` a JSON file with
{"url": ..., "protocol": "ws"|"http", "mode": "gate"|"language"|"direct", "seed": N} (or empty: `BLUEVLA_URL`,
`BLUEVLA_PROTOCOL`, `BLUEVLA_MODE`, `BLUEVLA_SEED` environment variables, defaults below). See
docs/simulator.md, "CARLA leaderboard agent".

What the labeller needs from each frame (`bluevla.models.toolkit.labels` matches recorded frames to result
records by route key and to manifest runs by seed and mode): the route id is the leaderboard's route name,
`RouteScenario_<id>_rep<n>`, read from the `+<save_name>` Bench2Drive's evaluator appends to the agent config
(`route_from_agent_config`); the seed is the run's, `seed` in the config (use the value the manifest gives this
run, e.g. the evaluator's `--traffic-manager-seed`), else the route's repetition index; `ego.steer` is the steer of
the control applied on the previous tick (0 on the first).

Route junctions for `bluevla analyze results --junctions` (Bench2Drive's Traffic_Signs rule), once, with CARLA
running: `python -m bluevla.clients.carla_agent junctions --routes bench2drive220.xml --out junctions.json
[--host localhost --port 2000]` (`route_junctions`). Nothing here imports CARLA until it is asked for: the
leaderboard agent class is built on first access (`getattr(module, "BlueVLAAgent")`, what the leaderboard does).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import sys
import xml.etree.ElementTree as ET
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from bluevla.clients.controller import Control, PIDController
from bluevla.clients.geometry import world_to_ego

EARTH_RADIUS_M = 6378137.0  # CARLA's geo-projection radius (WGS84 equatorial)

# SimLingo's sensor set (ids are ours; the leaderboard keys input_data by them).
CAMERA_ID, IMU_ID, GNSS_ID, SPEED_ID = "rgb_front", "imu", "gps", "speed"
SENSOR_HZ = 20.0
IMU_GRAVITY = 9.81  # m/s², what CARLA's IMU adds to its z reading


def simlingo_sensors() -> list[dict[str, Any]]:
    """The leaderboard sensor spec: front RGB 1024×512 FOV 110° at x −1.5 m, z 2.0 m; IMU; GNSS; speedometer."""
    tick = 1.0 / SENSOR_HZ
    zero = {"x": 0.0, "y": 0.0, "z": 0.0, "roll": 0.0, "pitch": 0.0, "yaw": 0.0}
    return [
        {"type": "sensor.camera.rgb", "id": CAMERA_ID, **zero, "x": -1.5, "z": 2.0,
         "width": 1024, "height": 512, "fov": 110},
        {"type": "sensor.other.imu", "id": IMU_ID, **zero, "sensor_tick": tick},
        {"type": "sensor.other.gnss", "id": GNSS_ID, **zero, "sensor_tick": tick},
        {"type": "sensor.speedometer", "id": SPEED_ID, "reading_frequency": SENSOR_HZ},
    ]


def gnss_to_world(lat: float, lon: float, lat_ref: float = 0.0, lon_ref: float = 0.0) -> np.ndarray:
    """(2,) CARLA world x, y in metres from GNSS degrees (inverse of CARLA's `location_to_gps`)."""
    scale = math.cos(math.radians(lat_ref))
    mx_ref = scale * math.radians(lon_ref) * EARTH_RADIUS_M
    my_ref = scale * EARTH_RADIUS_M * math.log(math.tan((90.0 + lat_ref) * math.pi / 360.0))
    mx = scale * math.radians(lon) * EARTH_RADIUS_M
    my = scale * EARTH_RADIUS_M * math.log(math.tan((90.0 + lat) * math.pi / 360.0))
    return np.array([mx - mx_ref, -(my - my_ref)])


def imu_acceleration(imu: np.ndarray) -> list[float]:
    """The IMU's accelerometer (sensor frame) without gravity: CARLA's IMU adds
    g = 9.81 m/s² to the z axis (InertialMeasurementUnit.cpp), so a car at rest reads about (0, 0, 9.81). The
    acceleration gate thresholds the L2 norm of this vector, so the axes' signs do not matter."""
    return [float(imu[0]), float(imu[1]), float(imu[2]) - IMU_GRAVITY]


def compass_to_yaw(compass: float) -> float:
    """CARLA yaw in radians (from +x towards +y) from the IMU compass (radians clockwise from north)."""
    if not math.isfinite(compass):  # the IMU reports NaN on some ticks
        compass = 0.0
    return math.atan2(math.sin(compass - math.pi / 2), math.cos(compass - math.pi / 2))


class RoutePlanner:
    """The route as CARLA world points; pops those already reached and gives the next two as target points."""

    def __init__(self, route_world: np.ndarray, reached_m: float = 7.5) -> None:
        route = np.asarray(route_world, dtype=np.float64)
        if route.ndim != 2 or route.shape[1] != 2 or len(route) == 0:
            raise ValueError(f"route: expected (N>=1, 2) world points, got shape {route.shape}")
        self._route = list(route)
        self.reached_m = reached_m  # a route point within this distance counts as reached

    def target_points(self, ego_xy: np.ndarray, yaw: float) -> np.ndarray:
        """(2, 2) ego frame: the next and the following route point (the last one twice at the route's end)."""
        while len(self._route) > 1:
            here = np.linalg.norm(self._route[0] - ego_xy)
            passed = np.linalg.norm(self._route[1] - ego_xy) < here and world_to_ego(self._route[0], ego_xy, yaw)[0] < 0
            if here >= self.reached_m and not passed:
                break
            self._route.pop(0)
        following = self._route[1] if len(self._route) > 1 else self._route[0]
        return world_to_ego(np.stack([self._route[0], following]), ego_xy, yaw).astype(np.float32)

    @property
    def remaining(self) -> int:
        return len(self._route)


class PolicyClient(Protocol):
    def infer(self, obs: dict) -> dict: ...

    def reset(self) -> None: ...


@dataclass(frozen=True)
class Step:
    """One tick's outcome (for logging): the command applied and what the service said."""

    control: Control
    target_points: np.ndarray  # (2, 2) ego frame, metres
    speed: float  # m/s
    language: bool | None  # None when no reply came (timeout/error → brake)
    text: str
    error: str | None


class CarlaDriver:
    """Sensor dict → observation → service reply → controller. One instance drives one route."""

    def __init__(self, policy: PolicyClient, *, mode: str = "gate", route_id: str = "carla",
                 seed: int | None = None, controller: PIDController | None = None):
        self.policy = policy
        self.mode = mode
        self.route_id = route_id  # the leaderboard's route name, e.g. RouteScenario_4937_rep0
        self.seed = seed  # the run's seed (the manifest's), sent with every frame
        self.controller = controller or PIDController()
        self.planner: RoutePlanner | None = None
        self._frame = 0
        self._last_steer = 0.0  # steer of the control applied on the previous tick

    def set_route_gps(self, route_gps: list[tuple[float, float]]) -> None:
        """The route as GNSS (lat, lon) degrees: the leaderboard's `_global_plan` after its down-sampling."""
        self.planner = RoutePlanner(np.array([gnss_to_world(lat, lon) for lat, lon in route_gps]))

    def observation(self, input_data: dict[str, tuple[int, Any]]) -> tuple[dict, float]:
        """The service observation for this tick and the ego speed (m/s)."""
        if self.planner is None:
            raise RuntimeError("set_route_gps() must be called before the first step")
        for sensor in (CAMERA_ID, IMU_ID, GNSS_ID, SPEED_ID):
            if sensor not in input_data:
                raise ValueError(f"input_data: missing sensor {sensor!r}")
        bgra = np.asarray(input_data[CAMERA_ID][1])
        if bgra.ndim != 3 or bgra.shape[2] != 4:
            raise ValueError(f"input_data[{CAMERA_ID!r}]: expected a BGRA (H, W, 4) array, got {bgra.shape}")
        rgb = np.ascontiguousarray(bgra[:, :, 2::-1], dtype=np.uint8)  # BGRA → RGB
        imu = np.asarray(input_data[IMU_ID][1], dtype=np.float64)  # accel xyz, gyro xyz, compass
        lat, lon = (float(v) for v in np.asarray(input_data[GNSS_ID][1])[:2])
        speed = max(0.0, float(input_data[SPEED_ID][1]["speed"]))
        ego_xy, yaw = gnss_to_world(lat, lon), compass_to_yaw(float(imu[-1]))
        targets = self.planner.target_points(ego_xy, yaw)
        obs = {
            "image": rgb,
            "speed": speed,
            "target_points": targets,
            "mode": self.mode,
            "route_id": self.route_id,
            "frame": self._frame,
            "ego": {"x": float(ego_xy[0]), "y": float(ego_xy[1]), "yaw": yaw, "speed": speed,
                    "acceleration": float(imu[0]), "acceleration_xyz": imu_acceleration(imu),
                    "steer": self._last_steer},
        }
        if self.seed is not None:
            obs["seed"] = self.seed
        return obs, speed

    def step(self, input_data: dict[str, tuple[int, Any]]) -> Step:
        obs, speed = self.observation(input_data)
        self._frame += 1
        try:
            reply = self.policy.infer(obs)
        except Exception as exc:  # any failure of the service means: stop the car this tick
            brake = Control(steer=0.0, throttle=0.0, brake=True, desired_speed=0.0, lookahead_index=0,
                            heading_error_deg=0.0)
            self._last_steer = brake.steer
            return Step(brake, obs["target_points"], speed, None, "", f"{type(exc).__name__}: {exc}")
        control = self.controller.control(np.asarray(reply["route"]), np.asarray(reply["speed_wps"]), speed)
        self._last_steer = float(np.clip(control.steer, -1.0, 1.0))
        return Step(control, obs["target_points"], speed, bool(reply.get("language")), reply.get("text") or "", None)

    def reset(self) -> None:
        self.controller.reset()
        self.policy.reset()
        self._frame = 0
        self._last_steer = 0.0


_ROUTE_NAME = re.compile(r"^(RouteScenario_\d+)_rep(\d+)(?:_|$)")


def route_from_agent_config(agent_config: str | None) -> tuple[str | None, str | None, int | None]:
    """(config path or None, route name or None, repetition index or None) from the leaderboard's agent config.

    Bench2Drive's evaluator calls `setup(agent_config + "+" + save_name)` with save_name
    `RouteScenario_<id>_rep<n>_<town>_<scenario>_<weather>_<time>`, and appends once more on every route of a
    run; the route is the last such part, the config path what comes before the first. A plain path (CARLA's
    own leaderboard) gives (path, None, None)."""
    if not agent_config:
        return None, None, None
    parts = agent_config.split("+")
    names = [i for i, part in enumerate(parts) if _ROUTE_NAME.match(part)]
    if not names:
        return agent_config, None, None
    match = _ROUTE_NAME.match(parts[names[-1]])
    path = "+".join(parts[: names[0]]) or None
    return path, f"{match.group(1)}_rep{match.group(2)}", int(match.group(2))


def load_agent_config(path: str | None) -> dict[str, str]:
    """{"url", "protocol", "mode"[, "seed"]}: a JSON file if given, else BLUEVLA_URL / BLUEVLA_PROTOCOL /
    BLUEVLA_MODE / BLUEVLA_SEED."""
    config = {
        "url": os.environ.get("BLUEVLA_URL", "http://127.0.0.1:8000"),
        "protocol": os.environ.get("BLUEVLA_PROTOCOL", "ws"),
        "mode": os.environ.get("BLUEVLA_MODE", "gate"),
    }
    if os.environ.get("BLUEVLA_SEED"):
        config["seed"] = os.environ["BLUEVLA_SEED"]
    if path and Path(path).is_file():
        try:
            config.update({k: str(v) for k, v in json.loads(Path(path).read_text()).items()})
        except json.JSONDecodeError as exc:
            raise ValueError(f"{path}: agent config is not JSON ({exc})") from exc
    if config["protocol"] not in ("ws", "http"):
        raise ValueError(f"protocol: expected ws or http, got {config['protocol']!r}")
    if "seed" in config and not re.fullmatch(r"-?\d+", config["seed"]):
        raise ValueError(f"seed (agent config or BLUEVLA_SEED): expected an integer, got {config['seed']!r}")
    return config


def driver_for_run(policy: PolicyClient, agent_config: str | None) -> CarlaDriver:
    """The driver for one leaderboard route: config from the file part of `agent_config`, route id and seed from
    the route part (see `route_from_agent_config`); an explicit seed wins over the repetition index."""
    path, route, repetition = route_from_agent_config(agent_config)
    config = load_agent_config(path)
    seed = int(config["seed"]) if "seed" in config else repetition
    return CarlaDriver(policy, mode=config["mode"], route_id=route or "carla", seed=seed)


def connect_policy(config: dict[str, str]) -> PolicyClient:
    """Open the configured client after the service reports ready."""
    if config["protocol"] == "ws":
        from bluevla.clients.ws_client import WebsocketPolicy

        return WebsocketPolicy(config["url"])
    from bluevla.clients.http_client import HttpPolicy

    return HttpPolicy(config["url"])


# ------------------------------------------------------------------------------ route junctions (needs CARLA)


def junction_entry(is_junction: Sequence[bool]) -> dict[str, int | None]:
    """{"waypoints", "first_junction"} of a traced route: its length and the 1-based position of its first
    junction waypoint (None when there is none), as Bench2Drive's ability script counts them."""
    first = next((i + 1 for i, flag in enumerate(is_junction) if flag), None)
    return {"waypoints": len(is_junction), "first_junction": first}


def trace_positions(positions: Sequence[Any], trace: Callable[[Any, Any], Iterable[tuple[Any, Any]]]) -> list[Any]:
    """The waypoints of `trace(a, b)` (GlobalRoutePlanner.trace_route) over consecutive positions, concatenated."""
    return [wp for a, b in zip(positions[:-1], positions[1:]) for wp, _ in trace(a, b)]


def read_route_positions(xml_path: str | Path) -> list[dict[str, Any]]:
    """[{"id", "town", "positions": [(x, y, z), …]}] of every <route> in a route XML (its <waypoints>)."""
    routes = []
    for route in ET.parse(xml_path).getroot().iter("route"):
        points = [(float(p.get("x")), float(p.get("y")), float(p.get("z"))) for p in route.iter("position")]
        if route.get("id") is None or len(points) < 2:
            raise ValueError(f"{xml_path}: route {route.get('id')!r} needs an id and at least two <position>s")
        routes.append({"id": route.get("id"), "town": route.get("town", ""), "positions": points})
    return routes


def route_junctions(xml_paths: Sequence[str | Path], host: str = "localhost", port: int = 2000,
                    timeout_s: float = 300.0) -> dict[str, Any]:
    """The junctions file for `bluevla analyze results --junctions`, from a running CARLA server: per route, the
    trace CARLA's GlobalRoutePlanner (1 m) gives between its <position>s, town by town."""
    import carla  # only here: the module must load without CARLA
    from agents.navigation.global_route_planner import GlobalRoutePlanner

    routes = [r for path in xml_paths for r in read_route_positions(path)]
    client = carla.Client(host, port)
    client.set_timeout(timeout_s)
    entries: dict[str, Any] = {}
    for town in sorted({r["town"] for r in routes}):
        world = client.load_world(town)
        planner = GlobalRoutePlanner(world.get_map(), 1.0)
        for route in (r for r in routes if r["town"] == town):
            locations = [carla.Location(*xyz) for xyz in route["positions"]]
            waypoints = trace_positions(locations, planner.trace_route)
            entries[route["id"]] = {"town": town, **junction_entry([wp.is_junction for wp in waypoints])}
        print(f"{town}: {sum(r['town'] == town for r in routes)} routes", file=sys.stderr)
    return {"format": "bluevla.route_junctions/1", "source": "CARLA GlobalRoutePlanner(map, 1.0) over each "
            "route's <position>s (Bench2Drive tools/ability_benchmark.py)", "routes_files": [str(p) for p in xml_paths],
            "routes": entries}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bluevla.clients.carla_agent",
                                     description="CARLA-side helpers of the bluevla leaderboard agent.")
    sub = parser.add_subparsers(dest="command", required=True)
    junctions = sub.add_parser("junctions", help="per-route junction positions for `bluevla analyze results "
                                                 "--junctions` (needs a running CARLA)")
    junctions.add_argument("--routes", type=Path, nargs="+", required=True, help="route XML files")
    junctions.add_argument("--out", type=Path, required=True, help="junctions JSON to write")
    junctions.add_argument("--host", default="localhost")
    junctions.add_argument("--port", type=int, default=2000)
    args = parser.parse_args(argv)
    for path in args.routes:
        if not path.is_file():
            parser.error(f"--routes: file not found: {path}")
    if not args.out.parent.is_dir():
        parser.error(f"--out: folder does not exist: {args.out.parent}")
    try:
        data = route_junctions(args.routes, host=args.host, port=args.port)
    except ImportError as exc:
        parser.error(f"junctions needs CARLA's Python API (carla, and its agents package) on PYTHONPATH: {exc}")
    args.out.write_text(json.dumps(data, indent=1) + "\n")
    print(f"wrote {args.out} ({len(data['routes'])} routes)")
    return 0


# ------------------------------------------------------------------------------ leaderboard agent (needs CARLA)


def get_entry_point() -> str:
    return "BlueVLAAgent"


def _build_agent_class() -> type:  # pragma: no cover - needs CARLA and the leaderboard
    import carla
    from leaderboard.autoagents.autonomous_agent import AutonomousAgent, Track

    class BlueVLAAgent(AutonomousAgent):
        """Leaderboard SENSORS-track agent that drives through a bluevla service."""

        def setup(self, path_to_conf_file):
            self.track = Track.SENSORS
            path, _, _ = route_from_agent_config(path_to_conf_file)
            self._driver = driver_for_run(connect_policy(load_agent_config(path)), path_to_conf_file)
            self._route_set = False

        def sensors(self):
            return simlingo_sensors()

        def run_step(self, input_data, timestamp):
            if not self._route_set:  # _global_plan: [(gps dict, RoadOption)], set by the leaderboard before the run
                self._driver.set_route_gps([(gps["lat"], gps["lon"]) for gps, _ in self._global_plan])
                self._route_set = True
            c = self._driver.step(input_data).control
            return carla.VehicleControl(steer=c.steer, throttle=c.throttle, brake=float(c.brake))

        def destroy(self, *args, **kwargs):
            close = getattr(self._driver.policy, "close", None)
            if close is not None:
                close()

    return BlueVLAAgent


def __getattr__(name: str) -> Any:
    """`BlueVLAAgent` on first access (CARLA and the leaderboard imported then); AttributeError without them."""
    if name == "BlueVLAAgent":
        try:
            cls = _build_agent_class()
        except ImportError as exc:
            raise AttributeError(f"BlueVLAAgent needs CARLA and the leaderboard on the path ({exc})") from exc
        globals()[name] = cls
        return cls
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


if __name__ == "__main__":
    raise SystemExit(main())
