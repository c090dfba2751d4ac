"""highway-env environments as `bluevla sim` drives them: one env step per physics tick, traffic kept fair.

`env_config` (scenarios.py) sets `policy_frequency` to the simulation frequency, so one `env.step` is one physics
tick and the controller acts every tick (episode.py). Several highway-env scenes assume a slower step, and some of
their traffic never recovers from its own mistakes; the classes built here correct that:

- **Intersection spawning on a simulated clock.** `intersection-v0` tries to spawn a vehicle after every env step.
  Its designer's step is its default `policy_frequency` of 1 Hz, so at 15 steps a second it would try 15 times as
  often (28–35 vehicles measured at 5 Hz). Here it tries `SPAWN_ATTEMPTS_HZ` times per simulated second, whatever the
  step rate.
- **Wrecks are towed.** Traffic vehicles that crash into each other stop for good in highway-env and can block a
  route for any driver. A non-ego vehicle that has been crashed for `WRECK_CLEAR_S` is removed from the road.
- **Continuous actions in merge/roundabout.** With `ContinuousAction`, `merge-v0` and `roundabout-v0` raise in their
  reward code (`action in [0, 2]` on an array, already inside `reset`). Their rewards mean nothing to us (the
  leaderboard rules score the run), so their lane-change reward term sees no action.

highway-env is the `sim` extra: it is imported inside the functions that need it.
"""

from __future__ import annotations

import math
from typing import Any

SPAWN_ATTEMPTS_HZ = 1.0  # intersection-v0's spawn attempts per simulated second (its default policy_frequency)
WRECK_CLEAR_S = 2.0  # simulated seconds a crashed traffic vehicle stays on the road


def make_env(env_id: str, config: dict[str, Any], *, patch_rewards: bool = False) -> Any:
    """A highway-env environment rendering RGB arrays. Raises RuntimeError if the `sim` extra is missing."""
    _private_runtime_dir()
    _keep_default_signals()
    try:
        import highway_env  # noqa: F401  (registers the environments)
    except ImportError as exc:
        raise RuntimeError("bluevla sim needs highway-env and gymnasium: pip install 'bluevla[sim]'") from exc
    return fair_env_class(_env_class(env_id), patch_rewards=patch_rewards)(config=config, render_mode="rgb_array")


def fair_env_class(base: type, *, patch_rewards: bool = False) -> type:
    """A subclass of a highway-env environment class with the corrections of the module docstring."""
    from highway_env.envs.intersection_env import IntersectionEnv

    namespace: dict[str, Any] = {"_reset": _reset, "step": _step}
    if issubclass(base, IntersectionEnv):
        namespace["_traffic_step"] = _intersection_step
    if patch_rewards:
        namespace["_rewards"] = _rewards_without_action
    return type(f"Fair{base.__name__}", (base,), namespace)


def _reset(self: Any) -> None:
    self._wrecked_since = {}  # id(vehicle) → simulated s when first seen crashed
    super(type(self), self)._reset()


def _step(self: Any, action: Any) -> tuple:
    traffic_step = getattr(self, "_traffic_step", None)
    result = traffic_step(action) if traffic_step is not None else super(type(self), self).step(action)
    clear_wrecks(self)
    return result


def _intersection_step(self: Any, action: Any) -> tuple:
    """IntersectionEnv.step with its spawning moved onto the simulated clock (the rest as the parent does it)."""
    from highway_env.envs.common.abstract import AbstractEnv

    result = AbstractEnv.step(self, action)  # self.time has advanced by 1 / policy_frequency
    self._clear_vehicles()
    previous = self.time - 1.0 / self.config["policy_frequency"]
    due = math.floor(self.time * SPAWN_ATTEMPTS_HZ + 1e-6) - math.floor(previous * SPAWN_ATTEMPTS_HZ + 1e-6)
    for _ in range(due):
        self._spawn_vehicle(spawn_probability=self.config["spawn_probability"])
    return result


def clear_wrecks(env: Any) -> int:
    """Remove traffic vehicles crashed for WRECK_CLEAR_S or longer; returns how many were removed. The ego stays
    (its crash ends the route)."""
    since: dict[int, float] = env.__dict__.setdefault("_wrecked_since", {})
    keep, removed = [], 0
    ego = set(map(id, getattr(env, "controlled_vehicles", []) or [env.vehicle]))
    for v in env.road.vehicles:
        if id(v) in ego or not getattr(v, "crashed", False):
            keep.append(v)
            continue
        first = since.setdefault(id(v), float(env.time))
        if env.time - first >= WRECK_CLEAR_S - 1e-9:
            removed += 1
            since.pop(id(v), None)
        else:
            keep.append(v)
    if removed:
        env.road.vehicles = keep
    return removed


def _private_runtime_dir() -> None:
    """SDL (pygame) complains on stderr when XDG_RUNTIME_DIR is unset; give it a private temporary one, removed
    when the process exits (one per sim process otherwise piles up in /tmp)."""
    import atexit
    import os
    import shutil
    import tempfile

    if not os.environ.get("XDG_RUNTIME_DIR"):
        path = tempfile.mkdtemp(prefix="bluevla-sdl-")  # mode 0700
        os.environ["XDG_RUNTIME_DIR"] = path
        atexit.register(shutil.rmtree, path, ignore_errors=True)


def _keep_default_signals() -> None:
    """SDL (pygame's display, which highway-env initialises to render) installs its own SIGINT and SIGTERM handlers
    that only queue a quit event nobody polls: `bluevla sim` then outlives a SIGTERM (kill, a timeout, a job
    scheduler) and runs on against a server that is gone. Ask SDL to leave the signals to Python."""
    import os

    os.environ.setdefault("SDL_NO_SIGNAL_HANDLERS", "1")


def _env_class(env_id: str) -> type:
    import gymnasium as gym

    entry = gym.spec(env_id).entry_point
    module, _, name = entry.partition(":")
    return getattr(__import__(module, fromlist=[name]), name)


def _rewards_without_action(self: Any, action: Any) -> dict[str, float]:
    # The parent's lane-change term is `action in [0, 2]` (discrete actions); a continuous action has none.
    return super(type(self), self)._rewards(None)
