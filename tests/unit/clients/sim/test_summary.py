"""The sim run's console summary reads the shared latency summary, including a run where no frame got a reply."""

from __future__ import annotations

from bluevla.clients.latency import latency_summary
from bluevla.clients.sim.runner import format_summary


def _summary(client_ms: list[float], error: str | None = None) -> dict:
    route = {"route_id": "RouteScenario_highway_0", "status": "Completed", "score_route": 100.0,
             "score_composed": 100.0, "frames": len(client_ms), "error": error}
    return {"mode": "gate", "driving_score": 100.0, "success_rate": 1.0, "frames": len(client_ms),
            "activation_ratio": 0.25, "client_latency_ms": latency_summary(client_ms), "routes": [route]}


def test_latencies_are_printed_in_ms():
    text = format_summary(_summary([100.0, 200.0, 300.0, 400.0]))
    assert "latency mean 250 ms (p50 250, p90 370)" in text and "language on 25%" in text


def test_a_run_without_replies_still_prints():
    text = format_summary(_summary([], error="ServerError: down"))
    assert "latency mean - ms (p50 -, p90 -)" in text
    assert "service errors on 1 route(s); first: ServerError: down" in text
