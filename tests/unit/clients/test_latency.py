"""The one latency summary (sim summary.json, load-test passes, bench-model) on hand-made numbers."""

from __future__ import annotations

import json

import pytest

from bluevla.clients.latency import latency_summary


def test_percentiles_interpolate_linearly():
    s = latency_summary(list(range(1, 101)))  # 1..100 ms
    assert s["n"] == 100
    assert s["mean"] == pytest.approx(50.5)
    assert s["p50"] == pytest.approx(50.5)
    assert s["p90"] == pytest.approx(90.1)
    assert s["p99"] == pytest.approx(99.01)
    assert latency_summary([7.0]) == {"n": 1, "mean": 7.0, "p50": 7.0, "p90": 7.0, "p99": 7.0}


def test_non_finite_values_are_skipped_and_nothing_left_gives_null():
    s = latency_summary([10.0, float("nan"), 30.0, float("inf")])  # NaN: a reply without server timing
    assert s == {"n": 2, "mean": 20.0, "p50": 20.0, "p90": pytest.approx(28.0), "p99": pytest.approx(29.8)}
    empty = latency_summary([float("nan")])
    assert empty == {"n": 0, "mean": None, "p50": None, "p90": None, "p99": None}
    assert latency_summary([]) == empty
    assert json.loads(json.dumps(empty, allow_nan=False)) == empty  # strict JSON, no NaN literal
