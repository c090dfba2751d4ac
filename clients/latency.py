"""Latency summaries: one shape for every report that lists per-frame latencies (sim, load test, bench-model).

Pure numpy. Percentiles are numpy's default linear interpolation between order statistics.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

PERCENTILES = (50, 90, 99)


def latency_summary(latencies_ms: Sequence[float] | np.ndarray) -> dict[str, float | int | None]:
    """{"n", "mean", "p50", "p90", "p99"} in ms over the finite values (a reply without server timing is recorded
    as NaN); `n` counts those values, and the statistics are None when there are none (JSON null, not NaN)."""
    values = np.asarray(latencies_ms, dtype=np.float64).ravel()
    values = values[np.isfinite(values)]
    if values.size == 0:
        return {"n": 0, "mean": None, **{f"p{q}": None for q in PERCENTILES}}
    summary: dict[str, float | int | None] = {"n": int(values.size), "mean": float(values.mean())}
    for q in PERCENTILES:
        summary[f"p{q}"] = float(np.percentile(values, q))
    return summary
