"""One closed-loop episode on highway-env: render → target points → service → PID controller → continuous action.

The model decides at POLICY_HZ (5 Hz); the controller runs at SIMULATION_HZ (every 15 Hz physics tick) on the
latest prediction moved into the ego's current pose, as SimLingo's agent controls every tick. SimLingo's lateral
gains are tuned for 20 Hz control: run once per 5 Hz decision they are unstable above about 11.5 m/s.

Control mapping (SimLingo's controller speaks CARLA's `VehicleControl`):
- steering: highway-env's world has y pointing down on the frame, so its positive steering angle turns the
  vehicle to its right, the same sign as CARLA's `steer`; `steer` in [-1, 1] maps onto highway-env's ±45° range.
- longitudinal: acceleration = THROTTLE_ACCEL·throttle − DRAG (rolling resistance, so a car that does not
  throttle slows down as in CARLA), or −BRAKE_DECEL when braking, never below −speed/dt: the car stops instead of
  reversing (highway-env's kinematic model would otherwise drive backwards).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from bluevla.clients.controller import Control, PIDController
from bluevla.clients.geometry import ego_to_world, world_to_ego
from bluevla.clients.protocol import branch_name
from bluevla.clients.sim.camera import Camera
from bluevla.clients.sim.results import STATUS_AGENT_CRASHED, STATUS_COMPLETED, RouteResult
from bluevla.clients.sim.route import target_points
from bluevla.clients.sim.rules import EgoSample, RouteMonitor, Rules
from bluevla.clients.sim.scenarios import POLICY_HZ, SIMULATION_HZ, RoutePlan, Scenario

ACCEL_RANGE = 5.0  # m/s²: highway-env ContinuousAction maps [-1, 1] onto [-5, 5]
THROTTLE_ACCEL = 3.0  # m/s² at full throttle
BRAKE_DECEL = 5.0  # m/s² while braking
DRAG = 0.3  # m/s² while moving
MIN_TIME_LIMIT_SPEED = 4.0  # m/s: the route's time limit assumes at least this average speed


@dataclass(frozen=True)
class StepLog:
    """One agent step, as written to steps.jsonl."""

    frame: int
    time: float  # simulated s
    x: float  # world m (highway-env frame)
    y: float
    yaw: float  # rad
    speed: float  # m/s
    acceleration: float  # m/s², measured over the step
    steer: float  # applied, CARLA sign, [-1, 1]
    throttle: float
    brake: bool
    target_points: list[list[float]]  # ego frame, m
    gate_prob: float
    language: bool
    text: str
    client_ms: float  # request → reply, as the client measures it
    server_ms: float  # the policy's compute, server side (server_timing total_ms)
    server_request_ms: float  # the server's whole time for the request, queue included (request_ms)
    completion: float  # route completion so far, %
    # the whole agent step, wall clock: render, target points, the request, then the controller and simulator over
    # the step's physics ticks and the outcome rules; the simulator's share is loop_ms - client_ms
    loop_ms: float = float("nan")


@dataclass
class EpisodeOutput:
    result: RouteResult
    steps: list[StepLog] = field(default_factory=list)
    frames: list[np.ndarray] = field(default_factory=list)  # annotated video frames (only when asked)
    error: str | None = None  # the service failure that ended the episode, if any


def control_to_action(control: Control, speed: float, dt: float) -> np.ndarray:
    """CARLA-style control → highway-env ContinuousAction [acceleration, steering], both in [-1, 1]."""
    if control.brake:
        accel = -BRAKE_DECEL
    else:
        accel = THROTTLE_ACCEL * control.throttle - (DRAG if speed > 0.0 else 0.0)
    accel = max(accel, -max(speed, 0.0) / dt)
    return np.array([np.clip(accel / ACCEL_RANGE, -1.0, 1.0), np.clip(control.steer, -1.0, 1.0)], dtype=np.float64)


def time_limit_s(route_length: float, reference_speed: float) -> float:
    """Simulated seconds allowed for a route: twice the time at the reference speed, plus 5 s."""
    return route_length / max(0.5 * reference_speed, MIN_TIME_LIMIT_SPEED) + 5.0


def collision_party(env: Any) -> tuple[str, str, int] | None:
    """(kind, type name, id) of what the crashed ego hit: the closest other crashed vehicle or hit object."""
    ego = env.vehicle
    best: tuple[float, tuple[str, str, int]] | None = None
    for i, other in enumerate(env.road.vehicles):
        if other is not ego and getattr(other, "crashed", False):
            d = float(np.linalg.norm(other.position - ego.position))
            if best is None or d < best[0]:
                best = (d, ("vehicle", f"vehicle.{type(other).__name__}", i))
    for i, obj in enumerate(getattr(env.road, "objects", [])):
        if getattr(obj, "hit", False) or getattr(obj, "crashed", False):
            d = float(np.linalg.norm(obj.position - ego.position))
            if best is None or d < best[0]:
                best = (d, ("layout", f"static.{type(obj).__name__}", i))
    return None if best is None else best[1]


def controller_inputs(route_world: np.ndarray, speed_world: np.ndarray, xy: np.ndarray, heading: float
                      ) -> tuple[np.ndarray, np.ndarray]:
    """A prediction held in world coordinates (k, 2) → the current ego frame, for the controller of this tick.

    The route keeps its points from the first one ahead of the ego on: the ego has driven past the earlier ones
    since the decision, and the controller's polyline starts at the ego. The speed waypoints only set the desired
    speed (a distance between two of them), which the move leaves unchanged.
    """
    route = world_to_ego(route_world, xy, heading)  # (20, 2)
    ahead = np.flatnonzero(route[:, 0] > 0.0)
    if len(ahead):
        route = route[ahead[0]:]
    return route, world_to_ego(speed_world, xy, heading)


def run_episode(env: Any, scenario: Scenario, episode: int, *, seed: int, mode: str, route_id: str,
                infer: Callable[[dict], dict], camera_hw: tuple[int, int], max_steps: int | None = None,
                record: bool = False, rules: Rules | None = None, video: bool = False,
                on_step: Callable[[StepLog], None] | None = None,
                on_start: Callable[[Any, RoutePlan], None] | None = None, render: bool = True,
                control_ticks: int = 1, camera_view: str = "world") -> EpisodeOutput:
    """Drive one route. `infer(observation dict) -> reply dict` is the service call (a policy client's infer), asked
    every decision (POLICY_HZ); the controller acts every `control_ticks` physics ticks (SIMULATION_HZ; 1, as
    SimLingo's agent controls every tick; POLICY ticks reproduce a controller run once per decision).

    `on_start(unwrapped env, plan)` runs after the reset, for a privileged agent that reads the true state;
    `render=False` sends no image (`image` is None), for agents that need none: rendering is most of a step's cost.
    `camera_view` must be the one `env` was configured for (scenarios.env_config).
    """
    from bluevla.clients.sim.scenarios import reset_seed

    camera = Camera(tuple(camera_hw), camera_view)
    started = time.perf_counter()
    env.reset(seed=reset_seed(seed, episode))
    u = env.unwrapped
    plan = scenario.plan(u, episode)
    if on_start is not None:
        on_start(u, plan)
    route = plan.route
    monitor = RouteMonitor(route, time_limit_s(route.length, plan.reference_speed), rules or Rules())
    monitor.start(u.vehicle.position)
    controller = PIDController()
    ticks_per_decision = SIMULATION_HZ // POLICY_HZ  # env_config makes one env.step one tick
    tick_dt = 1.0 / SIMULATION_HZ
    out = EpisodeOutput(result=None)  # type: ignore[arg-type]
    accel, lateral, steer, frame, tick = 0.0, 0.0, 0.0, 0, 0
    while monitor.status is None:
        # -- decision: ask the model on this tick's frame, hold its prediction in world coordinates
        if max_steps is not None and frame >= max_steps:
            monitor.timeout("max_steps")
            break
        step_started = time.perf_counter()
        ego = u.vehicle
        xy, heading, speed = ego.position.copy(), float(ego.heading), max(float(ego.speed), 0.0)
        image = None
        if render or video:
            camera.before_render(u)
            rendered = env.render()
            image = camera.frame(rendered, heading, camera.route_pixels(u, route, monitor.progress.station))
        tps = target_points(route, monitor.progress.station, xy, heading)
        obs = {"image": image if render else None, "speed": speed, "target_points": tps, "mode": mode,
               "route_id": route_id, "frame": frame, "seed": seed, "record": True if record else None,
               "ego": {"x": float(xy[0]), "y": float(xy[1]), "yaw": heading, "speed": speed,
                       "acceleration": accel, "acceleration_xyz": [accel, lateral, 0.0], "steer": steer}}
        t0 = time.perf_counter()
        try:
            reply = infer(obs)
        except Exception as exc:  # noqa: BLE001  the agent failed: the leaderboard records "Agent crashed"
            out.error = f"{type(exc).__name__}: {exc}"
            monitor.status, monitor.end_reason = STATUS_AGENT_CRASHED, "agent_error"
            break
        client_ms = 1000.0 * (time.perf_counter() - t0)
        route_world = ego_to_world(np.asarray(reply["route"], dtype=np.float64), xy, heading)  # (20, 2)
        speed_world = ego_to_world(np.asarray(reply["speed_wps"], dtype=np.float64), xy, heading)  # (10, 2)
        # -- control: every tick until the next decision, the prediction moved into the ego's current pose; the
        # outcome rules see every tick, so a crash or the goal is caught when it happens
        first: Control | None = None
        for k in range(ticks_per_decision):
            v_now = max(float(u.vehicle.speed), 0.0)
            if k % control_ticks == 0:
                path, speed_wps = controller_inputs(route_world, speed_world, u.vehicle.position, u.vehicle.heading)
                control = controller.control(path, speed_wps, v_now)
                action = control_to_action(control, v_now, control_ticks * tick_dt)
                first = first or control
            env.step(action)
            tick += 1
            sample = EgoSample(time=tick * tick_dt, step=frame, xy=u.vehicle.position.copy(),
                               speed=max(float(u.vehicle.speed), 0.0), crashed=bool(u.vehicle.crashed),
                               on_road=bool(u.vehicle.on_road), edge=tuple(u.vehicle.lane_index[:2]),
                               collided_with=collision_party(u) if u.vehicle.crashed else None)
            if monitor.update(sample) is not None:
                break
        elapsed = tick * tick_dt - frame * ticks_per_decision * tick_dt
        v_end = max(float(u.vehicle.speed), 0.0)
        accel = (v_end - speed) / elapsed
        yaw_rate = math.remainder(float(u.vehicle.heading) - heading, math.tau) / elapsed
        lateral = 0.5 * (speed + v_end) * yaw_rate  # centripetal, m/s², left positive
        steer = float(first.steer)
        log = StepLog(frame, tick * tick_dt, float(xy[0]), float(xy[1]), heading, speed, accel, steer,
                      float(first.throttle), bool(first.brake), tps.round(3).tolist(),
                      float(reply["gate_prob"]), bool(reply["language"]), str(reply.get("text") or ""), client_ms,
                      float(reply.get("server_timing", {}).get("total_ms", float("nan"))),
                      float(reply.get("server_timing", {}).get("request_ms", float("nan"))),
                      monitor.progress.completion, 1000.0 * (time.perf_counter() - step_started))
        out.steps.append(log)
        if video:
            out.frames.append(_video_frame(u, image, log, reply, route, mode, xy, heading))
        if on_step is not None:
            on_step(log)
        frame += 1
    game_s = tick * tick_dt
    extra = {"steps": frame, "ticks": tick, "end_reason": monitor.end_reason, "mode": mode, "seed": seed,
             "language_frames": sum(s.language for s in out.steps)}
    if out.error:
        extra["agent_error"] = out.error
    out.result = RouteResult(
        route_id=route_id, scenario_name=f"{plan.scenario_type}_{episode}", town_name=scenario.env_id,
        status=monitor.status,
        completion=100.0 if monitor.status == STATUS_COMPLETED else monitor.progress.completion,
        route_length=route.length,
        duration_game=game_s, duration_system=time.perf_counter() - started,
        outside_lanes_percent=monitor.outside_percent, infractions=monitor.infractions, seed=seed, extra_meta=extra)
    return out


def _video_frame(u: Any, image: np.ndarray, log: StepLog, reply: dict, route: Any, mode: str, xy: np.ndarray,
                 heading: float) -> np.ndarray:
    from bluevla.clients.sim.video import annotate

    surface = getattr(getattr(u, "viewer", None), "sim_surface", None)
    scale_y = image.shape[0] / max(getattr(surface, "get_height", lambda: image.shape[0])(), 1)
    scale_x = image.shape[1] / max(getattr(surface, "get_width", lambda: image.shape[1])(), 1)

    def to_pixels(points: np.ndarray) -> np.ndarray:
        return np.array([surface.pos2pix(float(x), float(y)) for x, y in points], dtype=np.float64) * [scale_x, scale_y]

    lines = [f"{mode} | gate p={log.gate_prob:.2f} -> {branch_name(log.language)} | {log.speed:.1f} m/s | "
             f"frame {log.frame} | "
             f"route {log.completion:.0f}% | {log.client_ms:.0f} ms"]
    if log.text:
        lines.append(log.text)
    return annotate(image, lines, to_pixels if surface is not None else None,
                    route_world=route.points, targets_world=ego_to_world(np.array(log.target_points), xy, heading),
                    predicted_world=ego_to_world(np.asarray(reply["route"]), xy, heading), language=log.language)
