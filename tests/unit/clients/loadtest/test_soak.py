"""The soak's traffic against the loopback stand-in server (tests/support/standin_server.py, HTTP only: its
WebSocket has a port of its own), its RSS and /metrics readers, its bad requests, and its CLI's user errors."""

from __future__ import annotations

import asyncio
import json
import os

import numpy as np
import pytest

from bluevla.clients.loadtest.frames import LoadFrame
from bluevla.clients.loadtest.soak import (
    BAD_CASES,
    SoakConfig,
    bad_request,
    counters_of,
    metrics_rss_bytes,
    proc_rss_bytes,
    run_soak,
)
from bluevla.clients.loadtest.soak_report import build_report
from bluevla.clients.protocol import ProtocolError, unpackb
from bluevla.service.cli import main

from standin_server import StandIn

FRAME = LoadFrame(np.zeros((8, 16, 3), np.uint8), 3.0, np.array([[5.0, 0.0], [10.0, 0.0]], np.float32))


def test_mixed_traffic_against_the_stand_in():
    stand_in = StandIn(branch_delay=True)
    try:
        # seed 1: the first requests of sessions 0 to 3 are a frame, a drop, a frame and a mistake, so each kind
        # happens however slowly a loaded machine lets the sessions go
        config = SoakConfig(url=stand_in.url, duration_s=3.0, sessions=4, transports=("http-msgpack", "http-json"),
                            bad_fraction=0.2, disconnect_fraction=0.2, window_s=0.5, warmup_s=0.5,
                            rss_interval_s=0.2, timeout_s=5.0, seed=1, server_pid=os.getpid())
        record = asyncio.run(run_soak(config, [FRAME]))
    finally:
        stand_in.close()
    report = build_report({"duration_s": 3.0, "window_s": 0.5, "warmup_s": 0.5, "rss_limit_pct": 5.0}, record)
    assert report["errors"]["total"] == 0, report["errors"]["listed"]
    by_kind = report["requests"]["by_kind"]
    assert by_kind["frame"] >= 2 and by_kind["bad"] >= 1 and by_kind["disconnect"] >= 1
    assert report["expected_4xx"] == by_kind["bad"]  # every client mistake answered 4xx
    assert all(400 <= int(s) < 500 for case in report["requests"]["bad_by_case"].values() for s in case)
    assert set(report["requests"]["by_transport"]) == {"http-msgpack", "http-json"}
    served = stand_in.frames["language"] + stand_in.frames["direct"]  # drops the stand-in answered count too
    assert served >= by_kind["frame"]
    assert 3.0 <= report["duration_s"] < 3.0 + 5.0  # no request starts after the deadline
    assert report["rss"]["server"]["source"] == "proc" and report["rss"]["server"]["n"] >= 5
    assert len(report["windows"]) == 6 and sum(w["frames"] for w in report["windows"]) == by_kind["frame"]


def test_rss_and_counter_readers():
    assert proc_rss_bytes("self") > 1e6 and proc_rss_bytes(2**22 + 12345) is None  # no such process
    text = ('# HELP process_resident_memory_bytes Resident memory size in bytes.\n'
            'process_resident_memory_bytes 6.1234e+08\nbluevla_frames_total{branch="direct"} 12.0\n'
            'bluevla_frames_created{branch="direct"} 1.7e9\nbluevla_client_disconnects_total 3.0\n')
    assert metrics_rss_bytes(text) == 6.1234e8 and metrics_rss_bytes("bluevla_fps 1.0\n") is None
    assert counters_of(text) == {'bluevla_frames_total{branch="direct"}': 12.0,
                                 "bluevla_client_disconnects_total": 3.0}


@pytest.mark.parametrize("fmt", ["msgpack", "json"])
def test_bad_requests_are_what_they_say(fmt):
    for case in BAD_CASES:
        body, content_type = bad_request(case, fmt, FRAME)
        assert fmt in content_type
        if case == "malformed_body":
            with pytest.raises((ProtocolError, ValueError)):
                unpackb(body) if fmt == "msgpack" else json.loads(body)
            continue
        obs = unpackb(body) if fmt == "msgpack" else json.loads(body)
        if case == "speed_not_a_number":
            assert obs["speed"] == "fast"
        elif case == "target_points_shape":
            assert np.asarray(obs["target_points"]).shape == (1, 3)
        else:
            assert "image" not in obs and "speed" in obs
    with pytest.raises(ValueError, match="bad-input case"):
        bad_request("nonsense", "json", FRAME)


def test_cli_user_errors_exit_2(capsys):
    assert main(["soak", "--url", "http://127.0.0.1:1", "--minutes", "0"]) == 2
    assert "--minutes" in capsys.readouterr().err
    assert main(["soak", "--url", "http://127.0.0.1:1", "--minutes", "1", "--warmup-s", "60"]) == 2
    assert "--warmup-s" in capsys.readouterr().err
    assert main(["soak", "--url", "http://127.0.0.1:1", "--minutes", "1", "--transports", "http,ws"]) == 2
    assert "--transports" in capsys.readouterr().err
    assert main(["soak", "--url", "http://127.0.0.1:1", "--minutes", "1", "--ready-timeout", "0.2"]) == 2
    assert "--url" in capsys.readouterr().err
