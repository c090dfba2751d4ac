"""`bluevla soak --serve-backbone tiny`: a short soak against the server it starts itself, over all three
transports, with client mistakes and mid-request drops; the report has every field, no error, and agrees with the
server's own /metrics; the server is gone afterwards (stopped by its PID)."""

from __future__ import annotations

import json
import os
import subprocess

import pytest

from serve_support import BLUEVLA

pytestmark = pytest.mark.slow

SOAK_S, WINDOW_S = 18.0, 6.0
# seed 1: the first request of session 1 (HTTP JSON) is a drop and that of session 3 (HTTP msgpack) a client
# mistake, so both happen however slow the machine is
ARGS = ["--minutes", str(SOAK_S / 60), "--sessions", "4", "--window-s", str(WINDOW_S), "--warmup-s", str(WINDOW_S),
        "--rss-interval-s", "1", "--bad-fraction", "0.2", "--disconnect-fraction", "0.2", "--seed", "1",
        "--no-progress",
        # bounded below the subprocess timeout (280 s), so even a starved machine ends in the soak's own cleanup
        # (the server stopped by its PID): ready 120 + traffic 18 + one reply 45 + 10 + the server's stop 60 s
        "--ready-timeout", "120", "--timeout", "45"]
TOP_LEVEL = {"config", "server", "duration_s", "planned_duration_s", "requests", "expected_4xx", "disconnects",
             "errors", "latency_ms", "server_latency_ms", "retries", "server_counters", "rss", "windows",
             "latency_drift", "goals"}
RSS_FIELDS = {"source", "n", "failed", "first_mb", "peak_mb", "last_mb", "baseline_mb", "baseline_t_s", "growth_pct",
              "peak_growth_pct", "slope_mb_per_h"}


def test_short_soak_against_its_own_tiny_server(tmp_path):
    out = tmp_path / "soak.json"
    run = subprocess.run([str(BLUEVLA), "soak", "--serve-backbone", "tiny", *ARGS, "--json", str(out)],
                         capture_output=True, text=True, timeout=280, env=os.environ | {"HF_HUB_OFFLINE": "1"})
    assert out.is_file(), run.stderr[-3000:]
    report = json.loads(out.read_text())
    assert run.returncode == (0 if report["goals"]["pass"] else 1), run.stderr[-3000:]
    assert TOP_LEVEL <= set(report)

    assert report["errors"]["total"] == 0, report["errors"]["listed"]
    assert report["goals"]["errors"] == {"value": 0, "server_internal_errors": 0.0, "limit": 0, "pass": True}
    requests = report["requests"]
    assert set(requests["by_transport"]) == {"http-msgpack", "http-json", "ws"}
    assert report["expected_4xx"] == requests["by_kind"]["bad"] >= 1
    assert report["disconnects"]["sent"] >= 1 and report["disconnects"]["server_counted"] is not None
    assert requests["by_kind"]["frame"] >= 4  # every session answered at least once
    answered = sum(requests["frames_by_branch"].values())
    served = sum(v for k, v in report["server_counters"].items() if k.startswith("bluevla_frames_total"))
    assert answered <= served <= answered + report["disconnects"]["sent"]  # a drop may still have been computed

    assert report["planned_duration_s"] == pytest.approx(SOAK_S) and report["duration_s"] >= SOAK_S
    assert [w["start_s"] for w in report["windows"]] == [0.0, 6.0, 12.0]
    for w in report["windows"]:
        assert {"frames", "throughput", "bad", "disconnects", "errors", "latency_ms", "server_rss_mb"} <= set(w)
        assert set(w["latency_ms"]) == {"language", "direct"} and w["server_rss_mb"] > 0
    assert set(report["latency_drift"]) == {"language", "direct"}
    assert all({"first_window", "last_window", "ratio"} <= set(d) for d in report["latency_drift"].values())

    server_rss = report["rss"]["server"]
    assert RSS_FIELDS <= set(server_rss) and server_rss["source"] == "proc"  # the PID of the server it started
    assert server_rss["n"] >= SOAK_S - 2 and server_rss["baseline_t_s"] >= WINDOW_S
    assert isinstance(server_rss["growth_pct"], float) and server_rss["peak_mb"] >= server_rss["first_mb"] > 50
    assert report["goals"]["rss_growth_pct"]["value"] == server_rss["growth_pct"]
    assert report["rss"]["client"]["last_mb"] > 0

    pid = report["config"]["server_pid"]
    with pytest.raises(ProcessLookupError):  # stopped (and reaped) by the soak
        os.kill(pid, 0)
    assert out.with_suffix(".serve.log").is_file()
    assert ("PASS" if report["goals"]["pass"] else "FAIL") in run.stdout
