"""The environments `bluevla sim` builds (clients/sim/envs.py): traffic that does not depend on the step rate and
wrecks that do not stay on the road."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("highway_env")

from bluevla.clients.sim.envs import WRECK_CLEAR_S  # noqa: E402
from bluevla.clients.sim.scenarios import SCENARIOS, env_config, make_env  # noqa: E402

CAMERA = (64, 128)
STANDSTILL = np.array([0.0, 0.0])


def _env(name, **overrides):
    config = env_config(SCENARIOS[name], 0, CAMERA, duration_s=1e6)
    config.update(overrides)
    return make_env(SCENARIOS[name], config)


def test_one_env_step_is_one_physics_tick():
    env = _env("highway", vehicles_count=0)
    try:
        env.reset(seed=0)
        u = env.unwrapped
        env.step(STANDSTILL)
        assert u.steps == 1 and u.time == pytest.approx(1 / 15)
    finally:
        env.close()


def test_intersection_tries_to_spawn_once_per_simulated_second_at_any_step_rate():
    env = _env("intersection")
    try:
        env.reset(seed=0)
        u = env.unwrapped
        attempts = []
        spawn = u._spawn_vehicle
        u._spawn_vehicle = lambda **kw: attempts.append(u.time) or spawn(**kw)
        for _ in range(15 * 4):  # 4 simulated seconds of 15 Hz steps
            env.step(STANDSTILL)
    finally:
        env.close()
    assert len(attempts) == 4  # highway-env's own code would try 60 times (once per step)
    assert np.diff(attempts) == pytest.approx([1.0, 1.0, 1.0], abs=1e-6)


def test_crashed_traffic_is_towed_after_a_while_and_the_ego_stays():
    env = _env("highway", vehicles_count=5)
    try:
        env.reset(seed=0)
        u = env.unwrapped
        wreck = next(v for v in u.road.vehicles if v is not u.vehicle)
        wreck.crashed = True
        for _ in range(int(15 * WRECK_CLEAR_S) - 1):
            env.step(STANDSTILL)
        assert wreck in u.road.vehicles  # not yet: a crash stays visible for WRECK_CLEAR_S
        for _ in range(2):
            env.step(STANDSTILL)
        assert wreck not in u.road.vehicles and u.vehicle in u.road.vehicles
    finally:
        env.close()


def test_a_rendering_sim_process_still_ends_on_sigterm(tmp_path):
    """pygame's SDL swallows SIGTERM by default (it queues a quit event nobody reads): a `bluevla sim` once ran on
    for over 25 s after `kill`. The process below renders as the sim does, says so, then waits; SIGTERM must end it."""
    import signal
    import subprocess
    import sys

    script = ("from bluevla.clients.sim.scenarios import SCENARIOS, env_config, make_env\n"
              "env = make_env(SCENARIOS['highway'], env_config(SCENARIOS['highway'], 0, (64, 128), duration_s=1e6))\n"
              "env.reset(seed=0); env.render(); print('rendered', flush=True)\n"
              "import time; time.sleep(60)\n")
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                            text=True)
    try:
        assert proc.stdout.readline().strip() == "rendered"
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=10) == -signal.SIGTERM
    finally:
        proc.kill()
        proc.wait()
