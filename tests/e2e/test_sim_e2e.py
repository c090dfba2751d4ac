"""`bluevla sim` against a real `bluevla serve` process (tiny backbone): a few highway-env steps over HTTP and
WebSocket, the result files read back by `bluevla analyze results`, the recorded features matched to the frames."""

from __future__ import annotations

import json
import os
import signal
import subprocess
from pathlib import Path

import httpx
import pytest

from serve_support import BLUEVLA, serve_process

pytest.importorskip("highway_env")
pytestmark = pytest.mark.slow

STEPS = 3  # agent steps per route: enough for a closed loop, short enough for CPU inference


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    """(base URL, record folder) of a serve process that records frames whose observation asks for it."""
    root = tmp_path_factory.mktemp("serve-sim")
    record_dir = root / "features"
    args = ["serve", "--record", str(record_dir), "--record-mode", "opt-in", "--log-level", "warning"]
    with serve_process(args, root / "serve.log") as (base, proc, _):
        yield base, record_dir, proc


def _bluevla(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([str(BLUEVLA), *args], capture_output=True, text=True, timeout=timeout,
                          env=os.environ | {"HF_HUB_OFFLINE": "1"})


def test_sim_episodes_through_the_service_are_scored_and_recorded(served, tmp_path):
    base, record_dir, proc = served
    shared_manifest = tmp_path / "manifest.json"
    http_out, ws_out = tmp_path / "direct_s0", tmp_path / "ws_direct_s0"
    done = _bluevla("sim", "--url", base, "--scenario", "intersection", "--episodes", "1", "--seed", "0",
                    "--mode", "direct", "--max-steps", str(STEPS), "--record", "--features", str(record_dir),
                    "--out", str(http_out),
                    "--manifest", str(shared_manifest), "--video", str(tmp_path / "ep.gif"), "--no-progress")
    assert done.returncode == 0, done.stdout + done.stderr
    done = _bluevla("sim", "--url", base, "--scenario", "highway", "--episodes", "1", "--seed", "0", "--mode", "direct",
                    "--max-steps", "2", "--protocol", "ws", "--out", str(ws_out), "--no-progress")
    assert done.returncode == 0, done.stdout + done.stderr

    results = json.loads((http_out / "results.json").read_text())
    record = results["_checkpoint"]["records"][0]
    assert record["route_id"] == "RouteScenario_intersection_0"
    assert record["meta"]["steps"] == STEPS and record["meta"]["mode"] == "direct"
    # 0.6 s of a 70 m route: the step bound ends it (no crash, deviation or block can happen that early)
    assert (record["status"], record["meta"]["end_reason"]) == ("Failed - Agent timed out", "max_steps")
    assert record["infractions"]["route_timeout"] == ["Route timeout."] and 0 <= record["scores"]["score_route"] < 20
    steps = [json.loads(line) for line in (http_out / "steps.jsonl").read_text().splitlines()]
    assert [s["frame"] for s in steps] == list(range(STEPS))
    assert all(s["language"] is False and 0 < s["server_ms"] <= s["server_request_ms"] <= s["client_ms"] for s in steps)
    assert steps[0]["target_points"][0][0] > 0  # the route lies ahead at the start
    assert (tmp_path / "ep.gif").stat().st_size > 1000
    summary = json.loads((http_out / "summary.json").read_text())
    assert summary["frames"] == STEPS and summary["activation_ratio"] == 0.0
    info = httpx.get(f"{base}/v1/info", timeout=30, trust_env=False).json()
    assert summary["camera_view"] == info["camera_view"]  # the view the served backbone was trained on

    run_manifest = json.loads((http_out / "manifest.json").read_text())
    assert run_manifest["runs"][0]["mode"] == "direct" and run_manifest["runs"][0]["results"] == "results.json"
    assert Path(http_out, run_manifest["runs"][0]["features"]).resolve() == record_dir.resolve()
    assert json.loads(shared_manifest.read_text())["runs"][0]["results"] == "direct_s0/results.json"

    report_path = tmp_path / "report.json"
    done = _bluevla("analyze", "results", str(http_out / "results.json"), str(ws_out / "results.json"),
                    "--json", str(report_path))
    assert done.returncode == 0, done.stdout + done.stderr
    report = json.loads(report_path.read_text())
    files = {Path(f["path"]).parent.name: f for f in report["files"]}
    assert files["direct_s0"]["n_routes"] == 1
    assert files["direct_s0"]["driving_score_present"] == pytest.approx(results["driving score"])
    # each file lacks the other's route: reported as missing, and its own totals agree over the routes present
    assert files["direct_s0"]["missing_routes"] == ["RouteScenario_highway_0"]
    assert files["ws_direct_s0"]["missing_routes"] == ["RouteScenario_intersection_0"]
    assert all(c["match"] for f in report["files"] for c in f["checks"] if c["field"] == "eval num")

    # features: the server writes its buffered rows when it stops
    proc.send_signal(signal.SIGTERM)
    proc.wait(60)
    from bluevla.models.features import read_features

    table = read_features(record_dir)
    assert len(table) == STEPS  # only the run that asked (opt-in), one row per frame
    assert set(table.columns["route_id"]) == {"RouteScenario_intersection_0"}
    assert table.columns["frame"].tolist() == list(range(STEPS))
    assert table.columns["seed"].tolist() == [0] * STEPS
    assert table.columns["x"].tolist() == pytest.approx([s["x"] for s in steps])  # the ego state the sim sent
