"""Prometheus metrics, the only module that creates Prometheus objects. One registry per app, base units,
explicit buckets; the policy hands back plain timings (ms) and this module converts them.

Names (docs/design.md, "Metrics"): request latency per branch, stage latency, frames per branch,
language-activation ratio and FPS over sliding windows, gate probability, generated tokens, time to first token,
inter-token latency, running and waiting requests, rejections, errors, client disconnects, model info; and the
standard process_* series (resident memory, CPU seconds). No session or route ids as labels.
"""

from __future__ import annotations

import threading
import time
from collections import deque

from prometheus_client import (
    CONTENT_TYPE_LATEST,
    CollectorRegistry,
    Counter,
    Gauge,
    Histogram,
    ProcessCollector,
    generate_latest,
)

from bluevla.models.types import STAGES, Decision

# end-to-end request seconds: dense below 200 ms, sparse up to 10 s
REQUEST_BUCKETS = (0.005, 0.01, 0.02, 0.03, 0.04, 0.05, 0.075, 0.1, 0.125, 0.15, 0.175, 0.2,
                   0.3, 0.5, 0.75, 1.0, 1.5, 2.0, 3.0, 5.0, 7.5, 10.0)
STAGE_BUCKETS = (0.0001, 0.0005, 0.001, 0.0025, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0, 10.0)
TOKEN_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.02, 0.03, 0.05, 0.075, 0.1, 0.15, 0.2, 0.3, 0.5, 1.0, 2.0, 5.0)
TTFT_BUCKETS = (0.01, 0.02, 0.05, 0.075, 0.1, 0.15, 0.2, 0.3, 0.5, 0.75, 1.0, 2.0, 5.0, 10.0)
PROBABILITY_BUCKETS = tuple(round(0.05 * i, 2) for i in range(1, 21))  # 0.05 … 1.0
BATCH_BUCKETS = (1, 2, 3, 4, 6, 8, 12, 16, 24, 32, 64)
BRANCHES = ("language", "direct")  # the values of protocol.Branch


class ServiceMetrics:
    """All of one app's metrics on its own registry, plus the sliding windows behind the two gauges."""

    def __init__(self, *, fps_window_s: float = 10.0, ratio_window_frames: int = 200):
        self.registry = CollectorRegistry(auto_describe=True)
        r = self.registry
        self.request_duration = Histogram(
            "bluevla_request_duration_seconds", "Server time per answered frame (queue wait included), by branch.",
            ["branch"], buckets=REQUEST_BUCKETS, registry=r)
        self.stage_duration = Histogram(
            "bluevla_stage_duration_seconds", "Time per inference stage.", ["stage"], buckets=STAGE_BUCKETS,
            registry=r)
        self.frames = Counter("bluevla_frames", "Frames answered, by branch taken.", ["branch"], registry=r)
        self.language_ratio = Gauge(
            "bluevla_language_activation_ratio",
            f"Share of the last {ratio_window_frames} frames that took the language branch.", registry=r)
        self.fps = Gauge("bluevla_fps", f"Frames answered per second over the last {fps_window_s:g} s.",
                         registry=r)
        self.gate_probability = Histogram(
            "bluevla_gate_probability", "Gate probability p per frame.", buckets=PROBABILITY_BUCKETS, registry=r)
        self.generated_tokens = Counter("bluevla_generated_tokens", "Language tokens generated.", registry=r)
        self.ttft = Histogram(
            "bluevla_time_to_first_token_seconds", "Frame start to first generated token (language frames).",
            buckets=TTFT_BUCKETS, registry=r)
        self.inter_token = Histogram(
            "bluevla_inter_token_latency_seconds", "Gap between consecutive generated tokens.",
            buckets=TOKEN_BUCKETS, registry=r)
        self.running = Gauge("bluevla_requests_running", "Frames in flight in the worker (admitted, not answered).",
                             registry=r)
        self.waiting = Gauge("bluevla_requests_waiting", "Frames queued for the worker.", registry=r)
        self.rejected = Counter(
            "bluevla_requests_rejected", "Requests refused before inference, by reason.", ["reason"], registry=r)
        self.errors = Counter("bluevla_errors", "Requests that failed, by kind.", ["kind"], registry=r)
        self.client_disconnects = Counter(
            "bluevla_client_disconnects", "Clients that went away while their frame waited or ran.", registry=r)
        self.batch_size = Histogram(
            "bluevla_batch_size", "Frames per scheduler pass: admitted together (prefill) or decoded together "
            "in one step (decode).", ["phase"], buckets=BATCH_BUCKETS, registry=r)
        self.scheduler_iterations = Counter(
            "bluevla_scheduler_iterations", "Scheduler iterations that admitted or decoded frames.", registry=r)
        self.queue_time = Histogram(
            "bluevla_queue_duration_seconds", "Time a frame waited before the worker took it, by the branch it "
            "then took.", ["branch"], buckets=REQUEST_BUCKETS, registry=r)
        self.model_info = Gauge(
            "bluevla_model_info", "The served model; value 1.", ["preset", "gate_sha256", "threshold"], registry=r)
        # process_resident_memory_bytes, process_cpu_seconds_total, … (Prometheus' standard names, Linux /proc):
        # what a dashboard or `bluevla soak` without the server's PID reads the server's memory from
        ProcessCollector(registry=r)
        for branch in BRANCHES:  # export zeros from the start so rates and ratios exist before traffic
            self.frames.labels(branch=branch)
            self.request_duration.labels(branch=branch)
            self.queue_time.labels(branch=branch)
        for phase in ("prefill", "decode"):
            self.batch_size.labels(phase=phase)
        for stage in STAGES:
            self.stage_duration.labels(stage=stage)

        self._lock = threading.Lock()
        self._fps_window_s = fps_window_s
        self._finished: deque[float] = deque()  # monotonic finish times inside the FPS window
        self._recent_language: deque[bool] = deque(maxlen=ratio_window_frames)
        self._started = time.monotonic()
        self.fps.set_function(self._current_fps)
        self.language_ratio.set_function(self._current_ratio)

    def set_model(self, preset: str, gate_sha256: str | None, threshold: float) -> None:
        self.model_info.clear()
        self.model_info.labels(preset=preset, gate_sha256=gate_sha256 or "", threshold=repr(float(threshold))).set(1)

    def observe_frame(self, decision: Decision, request_seconds: float) -> None:
        """One answered frame (its stage timings in ms)."""
        self.frames.labels(branch=decision.branch).inc()
        self.request_duration.labels(branch=decision.branch).observe(request_seconds)
        timings = decision.timings.as_dict()
        for stage in STAGES:
            if stage == "decode_language" and not decision.language:
                continue
            self.stage_duration.labels(stage=stage).observe(timings[stage] / 1000.0)
        self.gate_probability.observe(float(decision.gate_prob))
        if decision.generated_tokens:
            self.generated_tokens.inc(decision.generated_tokens)
        if decision.ttft_ms is not None:
            self.ttft.observe(decision.ttft_ms / 1000.0)
        for gap_ms in decision.inter_token_ms:
            self.inter_token.observe(gap_ms / 1000.0)
        with self._lock:
            self._finished.append(time.monotonic())
            self._recent_language.append(bool(decision.language))

    def reject(self, reason: str) -> None:
        self.rejected.labels(reason=reason).inc()

    def error(self, kind: str) -> None:
        self.errors.labels(kind=kind).inc()

    def disconnect(self) -> None:
        self.client_disconnects.inc()

    def _current_fps(self) -> float:
        now = time.monotonic()
        with self._lock:
            while self._finished and self._finished[0] < now - self._fps_window_s:
                self._finished.popleft()
            n = len(self._finished)
        span = min(self._fps_window_s, max(now - self._started, 1e-3))  # a young server has a shorter window
        return n / span

    def _current_ratio(self) -> float:
        with self._lock:
            n = len(self._recent_language)
            return sum(self._recent_language) / n if n else 0.0

    def render(self) -> tuple[bytes, str]:
        """Prometheus text exposition of this app's registry, and its content type."""
        return generate_latest(self.registry), CONTENT_TYPE_LATEST
