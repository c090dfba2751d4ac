"""/metrics after traffic: every metric of docs/design.md with its type, and counters that moved as the traffic says."""

from __future__ import annotations

from bluevla.clients import protocol as P

from serve_support import MSGPACK, metric_types, msgpack_body, scrape, value

EXPECTED_TYPES = {
    "bluevla_request_duration_seconds": "histogram",
    "bluevla_stage_duration_seconds": "histogram",
    "bluevla_frames": "counter",
    "bluevla_language_activation_ratio": "gauge",
    "bluevla_fps": "gauge",
    "bluevla_gate_probability": "histogram",
    "bluevla_generated_tokens": "counter",
    "bluevla_time_to_first_token_seconds": "histogram",
    "bluevla_inter_token_latency_seconds": "histogram",
    "bluevla_requests_running": "gauge",
    "bluevla_requests_waiting": "gauge",
    "bluevla_requests_rejected": "counter",
    "bluevla_errors": "counter",
    "bluevla_client_disconnects": "counter",
    "bluevla_model_info": "gauge",
}


def test_counters_follow_the_traffic(client, frame):
    before = scrape(client.get("/metrics").text)
    replies = []
    for mode in ["language", "direct", "gate", "language", "direct"]:
        replies.append(P.unpackb(client.post("/v1/act", content=msgpack_body(frame, mode), headers=MSGPACK).content))
    with client.websocket_connect("/v1/ws") as ws:
        ws.receive_bytes()
        ws.send_bytes(msgpack_body(frame, "language"))
        replies.append(P.unpackb(ws.receive_bytes()))
    text = client.get("/metrics").text
    after = scrape(text)

    def delta(name, **labels):
        return value(after, name, **labels) - value(before, name, **labels)

    spoke = sum(r["language"] for r in replies)
    assert spoke >= 3
    assert delta("bluevla_frames_total", branch="language") == spoke
    assert delta("bluevla_frames_total", branch="direct") == len(replies) - spoke
    assert delta("bluevla_request_duration_seconds_count", branch="language") == spoke
    assert delta("bluevla_generated_tokens_total") == sum(r["generated_tokens"] for r in replies)
    assert delta("bluevla_gate_probability_count") == len(replies)
    assert delta("bluevla_stage_duration_seconds_count", stage="prefill") == len(replies)
    assert delta("bluevla_stage_duration_seconds_count", stage="decode_language") == spoke
    assert delta("bluevla_time_to_first_token_seconds_count") == spoke
    tokens = sum(r["generated_tokens"] for r in replies)
    assert delta("bluevla_inter_token_latency_seconds_count") == tokens - spoke  # n tokens, n - 1 gaps each
    assert value(after, "bluevla_requests_running") == 0 and value(after, "bluevla_requests_waiting") == 0
    assert value(after, "bluevla_fps") > 0 and 0 < value(after, "bluevla_language_activation_ratio") < 1

    info = client.get("/v1/info").json()
    assert value(after, "bluevla_model_info", preset="tiny", gate_sha256=info["gate_sha256"],
                 threshold=repr(info["threshold"])) == 1
    assert metric_types(text) | EXPECTED_TYPES == metric_types(text)  # all there, with these types
    assert not any("route" in k or "session" in k for (_, labels) in after for k, _ in labels)


def test_ratio_and_fps_windows():
    import numpy as np

    from bluevla.models.types import Decision, StageTimings, branch_name
    from bluevla.service.metrics import ServiceMetrics

    metrics = ServiceMetrics(fps_window_s=0.5, ratio_window_frames=4)

    def frame(language):
        return Decision(route=np.zeros((20, 2)), speed_wps=np.zeros((10, 2)), text="a" if language else None,
                        gate_prob=0.9 if language else 0.1, branch=branch_name(language), mode="gate",
                        hidden=np.zeros(4), timings=StageTimings(prefill=1.0, total=2.0))

    for language in [True, False, False, False, True]:  # the first falls out of the 4-frame window
        metrics.observe_frame(frame(language), 0.01)
    samples = scrape(metrics.render()[0].decode())
    assert value(samples, "bluevla_language_activation_ratio") == 0.25
    assert value(samples, "bluevla_fps") > 0
    import time

    time.sleep(0.6)  # every frame is now older than the FPS window
    assert value(scrape(metrics.render()[0].decode()), "bluevla_fps") == 0


def test_process_memory_is_exported():
    """The standard process collector on the app's registry: what `bluevla soak` reads without the server's PID."""
    from bluevla.service.metrics import ServiceMetrics

    samples = scrape(ServiceMetrics().render()[0].decode())
    assert value(samples, "process_resident_memory_bytes") > 10 * 2**20  # this test process: tens of MB at least
    assert value(samples, "process_cpu_seconds_total") > 0
