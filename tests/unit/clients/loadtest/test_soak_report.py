"""The soak's arithmetic on constructed samples: RSS growth after the warm-up, windows, latency drift, the goals."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from bluevla.clients.loadtest.soak_report import (
    Outcome,
    SoakRecord,
    build_report,
    format_summary,
    goals,
    latency_drift,
    rss_summary,
    tally,
    windows,
)

MB = 2**20


def test_rss_growth_is_measured_from_the_first_sample_after_the_warm_up():
    samples = [(0.0, 100 * MB), (5.0, 110 * MB), (10.0, 112 * MB), (15.0, None), (20.0, 111 * MB), (25.0, 115.5 * MB)]
    r = rss_summary(samples, warmup_s=10.0)
    assert (r["first_mb"], r["peak_mb"], r["last_mb"]) == (100.0, 115.5, 115.5)
    assert (r["baseline_mb"], r["baseline_t_s"]) == (112.0, 10.0)  # the warm-up's 100 → 112 MB is not growth
    assert r["growth_pct"] == pytest.approx(100 * 3.5 / 112)
    assert r["peak_growth_pct"] == pytest.approx(r["growth_pct"])
    slope_mb_per_s = np.polyfit([10.0, 20.0, 25.0], [112.0, 111.0, 115.5], 1)[0]
    assert r["slope_mb_per_h"] == pytest.approx(slope_mb_per_s * 3600)
    assert (r["n"], r["failed"]) == (5, 1)
    # memory that falls back after a peak: growth from the baseline to the last sample, the peak reported apart
    fell = rss_summary([(0.0, 200 * MB), (10.0, 210 * MB), (20.0, 200 * MB)], warmup_s=0.0)
    assert fell["growth_pct"] == 0.0 and fell["peak_growth_pct"] == pytest.approx(5.0)
    assert rss_summary([(0.0, 100 * MB)], warmup_s=10.0)["growth_pct"] is None  # nothing after the warm-up
    assert rss_summary([(0.0, None)], warmup_s=0.0)["first_mb"] is None


def frame(t: float, ms: float, branch: str = "direct") -> Outcome:
    return Outcome(t, "ws", "frame", "gate", "200", None, branch, ms, ms - 1.0)


def drifting_outcomes() -> list[Outcome]:
    """Four 5 s windows: a cold warm-up window, then direct p50 100 → 110 → 150 ms; 3 language frames a window."""
    out = []
    for k, direct_ms in enumerate((500.0, 100.0, 110.0, 150.0)):
        out += [frame(5 * k + 0.5 * i, direct_ms) for i in range(5)]
        out += [frame(5 * k + 3 + 0.5 * i, 400.0 + 100 * k, "language") for i in range(3)]
    out.append(Outcome(6.0, "http-json", "bad", "missing_image", "422"))
    out.append(Outcome(7.0, "http-msgpack", "disconnect", "dropped", "dropped"))
    out.append(Outcome(16.0, "ws", "frame", "direct", "timeout", "timeout", detail="no reply within 60.0 s"))
    return sorted(out, key=lambda o: o.t_s)


def test_windows_and_drift_after_the_warm_up():
    server_rss = [(float(t), (100 + t) * MB) for t in range(0, 20, 2)]
    ws = windows(drifting_outcomes(), duration_s=20.0, window_s=5.0, server_rss=server_rss, client_rss=[])
    assert [w["start_s"] for w in ws] == [0.0, 5.0, 10.0, 15.0] and ws[-1]["end_s"] == 20.0
    assert [w["frames"] for w in ws] == [8, 8, 8, 8]  # the timed-out frame is an error, not an answered frame
    assert ws[1]["throughput"] == pytest.approx(8 / 5)
    assert (ws[1]["bad"], ws[1]["disconnects"], ws[3]["errors"]) == (1, 1, 1)
    assert ws[2]["latency_ms"]["direct"]["p50"] == 110.0 and ws[2]["latency_ms"]["language"]["n"] == 3
    assert ws[1]["server_rss_mb"] == 108.0 and ws[0]["client_rss_mb"] is None  # the last sample in the window

    drift = latency_drift(ws, warmup_s=5.0)
    assert (drift["direct"]["first_window"], drift["direct"]["last_window"]) == (1, 3)  # window 0 is warm-up
    assert drift["direct"]["ratio"] == pytest.approx(150.0 / 100.0)
    assert drift["language"]["ratio"] is None  # 3 frames a window: below the 5 a drift anchor needs
    assert latency_drift(ws, warmup_s=5.0, min_samples=3)["language"]["ratio"] == pytest.approx(700 / 500)
    assert latency_drift(ws, warmup_s=0.0)["direct"]["ratio"] == pytest.approx(150.0 / 500.0)
    assert latency_drift(ws, warmup_s=15.0)["direct"]["ratio"] is None  # one window left: no drift to speak of


def test_goals_need_zero_errors_and_growth_below_the_limit():
    assert goals(0, 0.0, 3.1)["pass"] is True
    assert goals(0, 0.0, 5.0)["pass"] is False  # strictly below 5 %
    assert goals(1, 0.0, 0.0)["pass"] is False
    assert goals(0, 2.0, 0.0)["errors"]["pass"] is False  # the server counted internal errors
    assert goals(0, None, 0.0)["pass"] is False  # not measured is not passed
    assert goals(0, 0.0, None)["rss_growth_pct"]["pass"] is False
    assert goals(0, 0.0, 8.0, limit_pct=10.0)["pass"] is True


def test_tally_counts_expected_4xx_apart_from_errors():
    outcomes = drifting_outcomes() + [Outcome(9.0, "ws", "bad", "malformed_body", "200", "bad_request_accepted")]
    t = tally(outcomes)
    assert t["expected_4xx"] == 1  # the accepted bad request is an error, not an expected 4xx
    assert t["errors"]["total"] == 2 and t["errors"]["by_kind"] == {"bad_request_accepted": 1, "timeout": 1}
    assert t["requests"]["by_kind"] == {"bad": 2, "disconnect": 1, "frame": 33}
    assert t["requests"]["by_status"]["422"] == 1 and t["requests"]["by_status"]["dropped"] == 1
    assert t["requests"]["bad_by_case"] == {"malformed_body": {"200": 1}, "missing_image": {"422": 1}}
    assert t["disconnects"] == {"sent": 1, "dropped": 1, "replied_first": 0}
    assert t["latency_ms"]["direct"]["n"] == 20 and t["server_latency_ms"]["direct"]["mean"] == pytest.approx(214.0)


def record(outcomes: list[Outcome], last_mb: float) -> SoakRecord:
    return SoakRecord(
        outcomes=outcomes, server_rss=[(0.0, 500 * MB), (5.0, 600 * MB), (19.0, last_mb * MB)],
        client_rss=[(0.0, 100 * MB), (19.0, 101 * MB)], rss_source="proc", elapsed_s=20.4,
        counters_before={"bluevla_client_disconnects_total": 3.0, 'bluevla_errors_total{kind="internal"}': 0.0},
        counters_after={"bluevla_client_disconnects_total": 4.0, 'bluevla_errors_total{kind="internal"}': 0.0,
                        'bluevla_errors_total{kind="missing_field"}': 1.0},
        retries={"ws": 0}, server={"backbone": "tiny"})


def test_build_report_fields_and_verdict():
    config = {"duration_s": 20.0, "window_s": 5.0, "warmup_s": 5.0, "rss_limit_pct": 5.0}
    clean = [o for o in drifting_outcomes() if o.error is None]
    report = build_report(config, record(clean, last_mb=612.0))
    assert {"config", "server", "duration_s", "requests", "expected_4xx", "disconnects", "errors", "rss", "windows",
            "latency_drift", "goals", "server_counters", "latency_ms"} <= set(report)
    assert report["disconnects"]["server_counted"] == 1.0
    assert report["server_counters"] == {"bluevla_client_disconnects_total": 1.0,
                                         'bluevla_errors_total{kind="missing_field"}': 1.0}
    assert report["rss"]["server"]["baseline_mb"] == 600.0 and report["rss"]["server"]["growth_pct"] == 2.0
    assert report["goals"]["errors"]["server_internal_errors"] == 0.0 and report["goals"]["pass"] is True
    assert "PASS" in format_summary(report)
    json.dumps(report, allow_nan=False)  # what write_json needs

    leaky = build_report(config, record(clean, last_mb=630.0))  # +5 % after the warm-up
    assert leaky["goals"]["rss_growth_pct"]["pass"] is False and "FAIL" in format_summary(leaky)
    failing = build_report(config, record(drifting_outcomes(), last_mb=600.0))
    assert failing["goals"]["errors"]["value"] == 1 and failing["goals"]["pass"] is False
    assert failing["errors"]["listed"][0]["detail"] == "no reply within 60.0 s"
    no_metrics = build_report(config, replace(record(clean, 600.0), counters_after={}))
    assert no_metrics["goals"]["errors"]["server_internal_errors"] is None and no_metrics["goals"]["pass"] is False
