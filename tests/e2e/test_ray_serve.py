"""deploy/ray_serve.py on a local Ray instance: two replicas (deploy/ray/serve.yaml's application and deployment
options, its backbone set to tiny, whose slower frames keep both replicas busy; drive's are all answered by one),
two concurrent WebSocket sessions plus concurrent HTTP posts. Both replicas answer, each reply names its replica,
every replica's own /metrics counts the frames it answered, and the replies equal the same policy run in this
process.

Ray binds to the machine's network interface by default, so the driver runs inside a fresh network namespace with
only loopback (and a PID namespace, so nothing Ray started outlives the test)."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from bluevla.models.types import Frame

from ray_serve_driver import SPEED, TARGET_POINTS, camera, session_seeds

pytestmark = [pytest.mark.ray, pytest.mark.slow]

DRIVER = Path(__file__).resolve().parents[1] / "support" / "ray_serve_driver.py"
FRAMES_PER_SESSION = 2
POSTS = 4
GATE_KIND = "speed"  # a deterministic gate that needs no calibration at start-up (the default gate calibrates)


def _namespace_prefix() -> list[str]:
    """unshare flags giving a loopback-only network namespace and a PID namespace, as root or as a user."""
    if shutil.which("unshare") is None or shutil.which("ip") is None:
        pytest.skip("Ray Serve test needs unshare and ip (util-linux, iproute2) to keep Ray on loopback")
    flags = ["-n", "-p", "-f", "--kill-child", "--mount-proc"]
    for prefix in (["unshare", *flags], ["unshare", "-r", *flags]):
        probe = subprocess.run([*prefix, "sh", "-c", "ip link set lo up"], capture_output=True, timeout=30)
        if probe.returncode == 0:
            return prefix
    pytest.skip(f"cannot create a loopback-only network namespace here: {probe.stderr.decode().strip()}")


@pytest.fixture(scope="module")
def ray_run(tmp_path_factory):
    pytest.importorskip("ray.serve", reason="ray[serve] is not installed: `.venv/bin/pip install -e '.[ray]'`")
    prefix = _namespace_prefix()
    out = tmp_path_factory.mktemp("ray") / "result.json"
    log = out.with_name("driver.log")
    inner = (f"ip link set lo up; exec {sys.executable} {DRIVER} {out} --frames {FRAMES_PER_SESSION} "
             f"--posts {POSTS} --set gate_kind={GATE_KIND} --set backbone=tiny")
    with open(log, "wb") as sink:
        proc = subprocess.Popen([*prefix, "sh", "-c", inner], stdout=sink, stderr=subprocess.STDOUT,
                                env=os.environ | {"RAY_USAGE_STATS_ENABLED": "0"}, start_new_session=True)
    try:
        # the reference answers, computed while Ray starts
        from bluevla.models import load_policy

        policy = load_policy(backbone="tiny", gate_kind=GATE_KIND)
        rc = proc.wait(timeout=400)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)  # --kill-child takes everything in the namespace with it
            proc.wait()
    assert rc == 0 and out.exists(), f"Ray Serve driver failed (rc {rc}):\n{log.read_text()[-6000:]}"
    result = json.loads(out.read_text())
    print(f"Ray Serve: start {result['seconds']['ray_start']:.1f} s, two replicas ready "
          f"{result['seconds']['deploy']:.1f} s, traffic {result['seconds']['traffic']:.1f} s")
    return result, policy


def test_both_replicas_answer_and_sessions_stay_on_theirs(ray_run) -> None:
    result, _ = ray_run
    assert result["readyz"] == 200
    replies = result["replies"]
    assert len(replies) == 2 * FRAMES_PER_SESSION + POSTS
    replicas = Counter(r["replica"] for r in replies)
    assert None not in replicas, "a reply without the x-bluevla-replica header"
    assert len(replicas) == 2, f"expected both replicas to answer, got {dict(replicas)}"
    for session in (0, 1):
        on = {r["replica"] for r in replies if r["session"] == session}
        assert len(on) == 1, f"WebSocket session {session} moved between replicas: {on}"
        assert [r["seed"] for r in replies if r["session"] == session] == session_seeds(session, FRAMES_PER_SESSION)


def test_every_replica_exports_its_own_metrics(ray_run) -> None:
    result, _ = ray_run
    per_port = result["frames_per_replica_port"]
    assert None not in per_port, f"a replica's metrics port did not answer: {per_port}"
    per_header = Counter(r["replica"] for r in result["replies"])
    assert sorted(per_port) == sorted(per_header.values())
    proxied = result["proxied_metrics"]
    assert proxied["status"] == 200 and proxied["has_frames"] and proxied["replica"] in per_header


def test_replies_equal_the_policy_in_process(ray_run) -> None:
    result, policy = ray_run
    for reply in result["replies"]:
        d = policy.infer(Frame(camera(reply["seed"]), SPEED, np.asarray(TARGET_POINTS, np.float32), mode=reply["mode"]))
        where = f"{reply['via']} seed {reply['seed']}"
        assert reply["mode"] == d.mode and reply["language"] == d.language, where
        assert reply["gate_prob"] == pytest.approx(d.gate_prob, abs=1e-6), where
        np.testing.assert_allclose(reply["route"], d.route, atol=1e-4, err_msg=where)
        np.testing.assert_allclose(reply["speed_wps"], d.speed_wps, atol=1e-4, err_msg=where)
