"""`bluevla loadtest` and the client library against a real `bluevla serve` process (tiny backbone).

The server runs the speed baseline gate (language iff the frame's speed >= its feature threshold, 8 m/s), so the
activation ratio of the gate pass is known in advance from the synthetic frames' speeds; the report is checked
against the server's own /metrics (frames and language frames), and the speedups against the report's own means
(their size is a measurement, not an assertion).
"""

from __future__ import annotations

import json
import math
import subprocess

import httpx
import numpy as np
import pytest

from bluevla.clients.carla_agent import CAMERA_ID, EARTH_RADIUS_M, GNSS_ID, IMU_ID, SPEED_ID, CarlaDriver
from bluevla.clients.http_client import HttpPolicy
from bluevla.clients.loadtest.frames import synthetic_frames
from bluevla.clients.loadtest.stats import ideal_speedup
from bluevla.clients.ws_client import WebsocketPolicy

from serve_support import BLUEVLA, serve_process

pytestmark = pytest.mark.slow

FRAMES, WARMUP, SEED = 4, 1, 2  # per pass; synthetic frames of seed 2 have speeds 13.4, 0.6, 1.6, 2.3 m/s
_FRAMES_TOTAL = "bluevla_frames_total"


def frame_counts(base: str) -> dict[str, float]:
    """{branch: frames} from /metrics."""
    text = httpx.get(f"{base}/metrics", timeout=10, trust_env=False).text
    counts = {}
    for line in text.splitlines():
        if line.startswith(_FRAMES_TOTAL + "{"):
            labels, value = line.rsplit(" ", 1)
            counts[labels.split('branch="')[1].split('"')[0]] = float(value)
    return counts


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    log = tmp_path_factory.mktemp("serve-loadtest") / "serve.log"
    # tiny, not the default: see test_serve_process.py
    args = ["serve", "--backbone", "tiny", "--gate-kind", "speed", "--log-level", "warning"]
    with serve_process(args, log) as (base, _, _):
        yield base


def test_loadtest_report_agrees_with_server_metrics(server, tmp_path):
    gate = httpx.get(f"{server}/v1/info", timeout=10, trust_env=False).json()["policy"]["gate"]
    assert gate["kind"] == "speed"
    speeds = [f.speed for f in synthetic_frames(FRAMES, (512, 1024), seed=SEED)]
    expected_rho = sum(s >= gate["source"]["feature_threshold"] for s in speeds) / FRAMES
    assert 0 < expected_rho < 1  # the gate pass mixes both branches
    out = tmp_path / "loadtest.json"
    before = frame_counts(server)
    run = subprocess.run(
        [str(BLUEVLA), "loadtest", "--url", server, "--protocol", "ws", "--source", "synthetic",
         "--distinct-frames", str(FRAMES), "--frames", str(FRAMES), "--warmup", str(WARMUP), "--seed", str(SEED),
         "--json", str(out)], capture_output=True, text=True, timeout=900)
    assert run.returncode == 0, run.stderr[-3000:]
    after = frame_counts(server)
    report = json.loads(out.read_text())
    passes = report["passes"]

    # client and server count the same frames, warm-up included, per pass and in total
    client_frames = sum(p["frames"] + p["warmup_frames"] for p in passes.values())
    client_language = sum(p["language_frames"] + p["warmup_language_frames"] for p in passes.values())
    assert sum(after.values()) - sum(before.values()) == client_frames == 3 * (FRAMES + WARMUP)
    assert after["language"] - before["language"] == client_language
    for mode, counts in report["server_frames"].items():
        p = passes[mode]
        assert counts["frames"] == p["frames"] + p["warmup_frames"]
        assert counts["language_frames"] == p["language_frames"] + p["warmup_language_frames"]

    assert all(p["errors"] == 0 and p["frames"] == FRAMES for p in passes.values())
    assert passes["gate"]["activation_ratio"] == pytest.approx(expected_rho)
    assert passes["language"]["activation_ratio"] == 1.0 and passes["direct"]["activation_ratio"] == 0.0
    # the speedups are what the report's own pass means say. How large they are is a measurement for
    # `bluevla loadtest` itself (docs/loadtest.md), not an assertion here: on a loaded 2-core machine a direct
    # pass can come out slower than a language pass.
    for prefix, key in (("", "latency_ms"), ("server_", "server_latency_ms")):
        lang, gate, direct = (passes[m][key]["mean"] for m in ("language", "gate", "direct"))
        assert report[f"{prefix}speedup"] == pytest.approx(lang / gate)
        assert report[f"{prefix}ideal_speedup"] == pytest.approx(ideal_speedup(expected_rho, direct, lang))
    for p in passes.values():  # the client sees at least the server's time, plus transport
        assert p["latency_ms"]["mean"] >= p["server_latency_ms"]["mean"] > 0
    assert "ideal at rho" in run.stdout


def _location_to_gps(x: float, y: float) -> tuple[float, float]:
    return 360.0 * math.atan(math.exp(-y / EARTH_RADIUS_M)) / math.pi - 90.0, x * 180.0 / (math.pi * EARTH_RADIUS_M)


def test_clients_and_carla_driver_against_the_real_service(server):
    frame = synthetic_frames(1, (512, 1024), seed=3)[0]
    with WebsocketPolicy(server) as ws, HttpPolicy(server, fmt="json") as http:
        assert ws.metadata["backbone"] == http.metadata["backbone"] == "tiny"
        obs = {"image": frame.image, "speed": 3.0, "target_points": frame.target_points, "mode": "direct", "frame": 7}
        a, b = ws.infer(obs), http.infer(obs)
        assert a["frame"] == b["frame"] == 7 and a["route"].shape == (20, 2)
        assert np.allclose(a["route"], b["route"], atol=1e-4)  # same frame, same policy, either transport

        driver = CarlaDriver(http, mode="direct", route_id="e2e-carla")
        driver.set_route_gps([_location_to_gps(x, 0.0) for x in (0.0, 20.0, 40.0, 60.0)])
        bgra = np.concatenate([frame.image[..., ::-1], np.full((512, 1024, 1), 255, np.uint8)], axis=2)
        sensors = {CAMERA_ID: (0, bgra), IMU_ID: (0, np.array([0, 0, 9.8, 0, 0, 0, math.pi / 2])),
                   GNSS_ID: (0, np.array([*_location_to_gps(0.0, 0.0), 0.0])), SPEED_ID: (0, {"speed": 3.0})}
        step = driver.step(sensors)
    assert step.error is None and step.language is False
    assert -1.0 <= step.control.steer <= 1.0 and 0.0 <= step.control.throttle <= 1.0
    assert np.allclose(step.target_points, [[20.0, 0.0], [40.0, 0.0]], atol=0.05)
