"""Load-test arithmetic on hand-made numbers: percentiles, the ideal speedup, the Poisson schedule."""

from __future__ import annotations

import numpy as np
import pytest

from bluevla.clients.loadtest.stats import (
    PassRecord,
    compare_passes,
    ideal_speedup,
    paired_ideal_speedup,
    poisson_arrivals,
)


def test_ideal_speedup_formula():
    # ρ = 0.25, T_direct = 100 ms, T_language = 1000 ms: 1 / (0.25 + 0.75·0.1) = 1 / 0.325
    assert ideal_speedup(0.25, 100.0, 1000.0) == pytest.approx(1 / 0.325)
    assert ideal_speedup(1.0, 100.0, 1000.0) == pytest.approx(1.0)  # language everywhere: no gain
    assert ideal_speedup(0.0, 100.0, 1000.0) == pytest.approx(10.0)  # never language: T_lang / T_direct
    with pytest.raises(ValueError):
        ideal_speedup(1.5, 100.0, 1000.0)


def test_compare_passes_matches_ideal_when_gate_mixes_branch_costs():
    def record(mode: str, latencies: list[float], language: list[bool]) -> dict:
        r = PassRecord(mode, client_ms=latencies, server_ms=[x - 2.0 for x in latencies], language=language)
        r.elapsed_s = 1.0
        return r.summary()

    # gate pass: 1 language frame of 4 at 1000 ms, 3 direct at 100 ms → mean 325 ms
    passes = {
        "gate": record("gate", [1000.0, 100.0, 100.0, 100.0], [True, False, False, False]),
        "language": record("language", [1000.0] * 4, [True] * 4),
        "direct": record("direct", [100.0] * 4, [False] * 4),
    }
    assert passes["gate"]["activation_ratio"] == 0.25
    assert passes["gate"]["overhead_ms"]["mean"] == pytest.approx(2.0)
    cmp = compare_passes(passes)
    assert cmp["speedup"] == pytest.approx(1000.0 / 325.0)
    assert cmp["ideal_speedup"] == pytest.approx(cmp["speedup"])
    assert cmp["server_speedup"] == pytest.approx(998.0 / 323.0)


def test_pass_record_counts_errors_and_rates():
    r = PassRecord("gate", client_ms=[10.0, 20.0], server_ms=[9.0, 18.0], language=[False, True])
    r.elapsed_s = 0.5
    r.add_error("timeout")
    r.add_error("timeout")
    s = r.summary()
    assert s["frames"] == 2 and s["errors"] == 2 and s["errors_by_kind"] == {"timeout": 2}
    assert s["throughput"] == pytest.approx(4.0)
    assert s["fps"] == pytest.approx(4.0)  # no session rates: open loop reports throughput


def test_poisson_schedule_is_bounded_seeded_and_at_the_rate():
    by_count = poisson_arrivals(20.0, seed=1, max_arrivals=50)
    assert by_count.shape == (50,)
    assert np.all(np.diff(by_count) > 0) and by_count[0] > 0
    assert np.array_equal(by_count, poisson_arrivals(20.0, seed=1, max_arrivals=50))
    by_time = poisson_arrivals(50.0, seed=2, duration_s=20.0)
    assert by_time.max() < 20.0
    assert len(by_time) == pytest.approx(1000, rel=0.15)  # ~rate·duration
    both = poisson_arrivals(50.0, seed=2, duration_s=20.0, max_arrivals=10)
    assert len(both) == 10
    with pytest.raises(ValueError, match="--duration or --frames"):
        poisson_arrivals(5.0, seed=0)
    with pytest.raises(ValueError, match="--rate"):
        poisson_arrivals(0.0, seed=0, max_arrivals=3)


def test_paired_ideal_prices_each_frame_at_its_own_cost():
    # frame 0 has a long text (1000 ms), frames 1-3 short ones (200 ms); direct costs 100 ms everywhere.
    # The gate sends only frame 0 to language: T_gate = (1000 + 300) / 4 = 325, T_language = 1600 / 4 = 400.
    samples = {
        "gate": {"indices": [0, 1, 2, 3], "language": [True, False, False, False], "client_ms": [1000, 100, 100, 100]},
        "language": {"indices": [3, 2, 1, 0], "language": [True] * 4, "client_ms": [200, 200, 200, 1000]},
        "direct": {"indices": [0, 1, 2, 3], "language": [False] * 4, "client_ms": [100] * 4},
    }
    assert paired_ideal_speedup(samples) == pytest.approx(400 / 325)
    # the mean-based formula assumes frame 0 costs the average language frame: 1 / (0.25 + 0.75 · 100/400)
    assert ideal_speedup(0.25, 100, 400) == pytest.approx(1 / 0.4375)
    assert paired_ideal_speedup({"gate": samples["gate"]}) is None


def test_tokens_per_language_frame():
    r = PassRecord("gate", client_ms=[1.0, 2.0, 3.0], server_ms=[1.0, 2.0, 3.0], language=[True, False, True],
                   tokens=[10, 0, 30])
    r.elapsed_s = 1.0
    assert r.summary()["tokens_per_language_frame"] == pytest.approx(20.0)
