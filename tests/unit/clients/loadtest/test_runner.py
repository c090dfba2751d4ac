"""The load-test runner and CLI against the loopback stand-in server (tests/unit/standin_server.py), whose
language branch takes 40 ms and direct branch 10 ms and whose gate takes language iff speed >= 8 m/s."""

from __future__ import annotations

import asyncio
import json

import numpy as np
import pytest

from bluevla.clients.loadtest.frames import LoadFrame, frames_from_dir, synthetic_frames
from bluevla.clients.loadtest.report import format_table
from bluevla.clients.loadtest.runner import LoadtestConfig, run_loadtest
from bluevla.clients.loadtest.stats import poisson_arrivals
from bluevla.clients.protocol import encode_png
from bluevla.service.cli import main

from standin_server import LANGUAGE_SPEED, SLOW, StandIn


@pytest.fixture()
def stand_in():
    server = StandIn(branch_delay=True)
    yield server
    server.close()


def frames_with_speeds(speeds: list[float]) -> list[LoadFrame]:
    return [LoadFrame(np.zeros((8, 16, 3), np.uint8), s, np.array([[5.0, 0.0], [10.0, 0.0]], np.float32))
            for s in speeds]


SPEEDS = [2.0, 9.0, 3.0, 4.0]  # one frame in four takes language under the gate


def test_closed_loop_passes_agree_with_server_and_ideal(stand_in):
    config = LoadtestConfig(url=stand_in.url, sessions=2, frames=16, warmup=1)
    report = asyncio.run(run_loadtest(config, frames_with_speeds(SPEEDS)))
    gate, language, direct = (report["passes"][m] for m in ("gate", "language", "direct"))
    assert gate["frames"] == language["frames"] == direct["frames"] == 16
    assert gate["errors"] == 0 and gate["warmup_frames"] == 1
    assert gate["activation_ratio"] == pytest.approx(0.25)  # frame indices 0..15 cycle over SPEEDS
    assert language["activation_ratio"] == 1.0 and direct["activation_ratio"] == 0.0
    for mode, counts in report["server_frames"].items():
        p = report["passes"][mode]
        assert counts["frames"] == p["frames"] + p["warmup_frames"]
        assert counts["language_frames"] == p["language_frames"] + p["warmup_language_frames"]
    assert gate["compute_ms"]["mean"] == pytest.approx(0.25 * 40 + 0.75 * 10)
    assert gate["server_latency_ms"]["mean"] == pytest.approx(0.25 * 40 + 0.75 * 10 + 0.5)  # request_ms
    assert gate["queue_ms"]["mean"] == pytest.approx(0.25)
    assert report["server_speedup"] == pytest.approx(report["server_ideal_speedup"], rel=0.02)
    assert report["speedup"] == pytest.approx(report["ideal_speedup"], rel=0.3)  # client side: loopback noise
    assert gate["latency_ms"]["p50"] <= gate["latency_ms"]["p99"]
    assert gate["fps"] > 0 and len(report["samples"]["gate"]["client_ms"]) == 16
    assert "speedup" in format_table(report)
    assert gate["retries"] == 0 and "client retries" in format_table(report)


def test_open_loop_over_websocket_is_bounded(stand_in, monkeypatch):
    ws_url = f"ws://127.0.0.1:{stand_in.ws_port}/v1/ws"
    config = LoadtestConfig(url=ws_url, protocol="ws", rate=40.0, max_concurrency=2, frames=10, warmup=0,
                            modes=("gate",))
    # the WebSocket stand-in has its own port: readiness is asked of the HTTP one
    import bluevla.clients.loadtest.runner as loadtest

    original = loadtest.AsyncWebsocketPolicy.open

    async def open_with_ready_url(url, **kwargs):
        return await original(url, ready_url=stand_in.url, **kwargs)

    monkeypatch.setattr(loadtest.AsyncWebsocketPolicy, "open", open_with_ready_url)
    report = asyncio.run(run_loadtest(config, frames_with_speeds([LANGUAGE_SPEED, 1.0])))
    gate = report["passes"]["gate"]
    assert gate["frames"] == 10 and gate["errors"] == 0
    assert gate["activation_ratio"] == pytest.approx(0.5)
    assert "speedup" not in report  # one pass only: nothing to compare


def test_open_loop_duration_split_over_rounds_sends_the_whole_schedule(stand_in):
    config = LoadtestConfig(url=stand_in.url, rate=20.0, max_concurrency=2, duration_s=0.6, warmup=0, rounds=3,
                            modes=("direct",))
    report = asyncio.run(run_loadtest(config, frames_with_speeds([1.0])))
    expected = len(poisson_arrivals(20.0, seed=0, duration_s=0.6))
    assert report["passes"]["direct"]["frames"] == expected == report["server_frames"]["direct"]["frames"]


def test_duration_bound_and_timeouts_count_as_errors(stand_in):
    config = LoadtestConfig(url=stand_in.url, duration_s=1.0, warmup=0, timeout_s=0.3, rounds=1, modes=("direct",))
    report = asyncio.run(run_loadtest(config, frames_with_speeds([1.0, SLOW])))
    direct = report["passes"]["direct"]
    assert direct["errors"] >= 1 and direct["errors_by_kind"] == {"timeout": direct["errors"]}
    assert direct["frames"] >= 1
    assert direct["elapsed_s"] < 1.0 + 0.3 + 0.5  # the bound plus at most one reply timeout


def test_config_needs_a_bound():
    with pytest.raises(ValueError, match="--frames N or --duration"):
        LoadtestConfig(url="http://127.0.0.1:1").check()
    with pytest.raises(ValueError, match="--fps"):
        LoadtestConfig(url="http://127.0.0.1:1", frames=3, fps=0).check()


def test_cli_json_and_plot(stand_in, tmp_path, capsys):
    out, plot = tmp_path / "lt.json", tmp_path / "lt.png"
    rc = main(["loadtest", "--url", stand_in.url, "--source", "synthetic", "--distinct-frames", "4", "--frames", "6",
               "--warmup", "1", "--format", "json", "--json", str(out), "--plot", str(plot)])
    assert rc == 0
    report = json.loads(out.read_text())
    assert set(report["passes"]) == {"gate", "language", "direct"}
    for p in report["passes"].values():
        assert set(p["latency_ms"]) == {"n", "mean", "p50", "p90", "p99"}
        assert p["latency_ms"]["n"] == p["frames"] == 6
        assert {"fps", "throughput", "activation_ratio", "frames", "errors"} <= set(p)
    assert report["speedup"] > 0 and report["ideal_speedup"] > 0 and report["frames_source"] == "synthetic"
    assert plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "ideal at rho" in capsys.readouterr().out


def test_cli_user_errors_exit_2(capsys):
    assert main(["loadtest", "--url", "http://127.0.0.1:1", "--rate", "5", "--sessions", "2"]) == 2
    assert "--rate" in capsys.readouterr().err
    assert main(["loadtest", "--url", "http://127.0.0.1:1", "--frames-dir", "/nonexistent"]) == 2
    assert "--frames-dir: /nonexistent" in capsys.readouterr().err
    assert main(["loadtest", "--url", "http://127.0.0.1:1", "--ready-timeout", "0.2"]) == 2
    assert "--url" in capsys.readouterr().err


def test_frames_from_dir(tmp_path):
    rgb = np.full((4, 6, 3), 7, np.uint8)
    (tmp_path / "a.png").write_bytes(encode_png(rgb))
    np.save(tmp_path / "b.npy", rgb)
    (tmp_path / "b.json").write_text(json.dumps({"speed": 3.5, "target_points": [[8, 1], [20, 2]]}))
    frames = frames_from_dir(tmp_path)
    assert isinstance(frames[0].image, bytes) and frames[0].speed == 5.0
    assert frames[1].image.shape == (4, 6, 3) and frames[1].speed == 3.5
    assert np.allclose(frames[1].target_points, [[8, 1], [20, 2]])
    np.save(tmp_path / "c.npy", np.zeros((4, 6), np.float32))
    with pytest.raises(ValueError, match="c.npy"):
        frames_from_dir(tmp_path)
    with pytest.raises(FileNotFoundError, match="--frames-dir"):
        frames_from_dir(tmp_path / "missing")


def test_synthetic_frames_are_seeded_and_varied():
    a, b = synthetic_frames(3, (32, 64), seed=5), synthetic_frames(3, (32, 64), seed=5)
    assert all(np.array_equal(x.image, y.image) for x, y in zip(a, b))
    assert a[0].image.shape == (32, 64, 3) and not np.array_equal(a[0].image, a[1].image)
    assert len({round(f.speed, 3) for f in a}) == 3
