"""Load-test arithmetic: per-pass summaries (latencies via `bluevla.clients.latency`), the speedup and its ideal
value, the open-loop arrival schedule.

Pure numpy so it can be unit-tested on hand-made numbers; `loadtest/runner.py` does the traffic.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from bluevla.clients.latency import latency_summary


def ideal_speedup(activation_ratio: float, mean_direct_ms: float, mean_language_ms: float) -> float:
    """1 / (ρ + (1 − ρ)·T_direct/T_language): the speedup of gating over language-on-every-frame when a gated
    frame costs exactly T_language (language) or T_direct (direct) and nothing else."""
    if not 0.0 <= activation_ratio <= 1.0:
        raise ValueError(f"activation_ratio: must lie in [0, 1], got {activation_ratio}")
    if mean_direct_ms <= 0 or mean_language_ms <= 0:
        raise ValueError("mean latencies must be > 0 ms")
    return 1.0 / (activation_ratio + (1.0 - activation_ratio) * mean_direct_ms / mean_language_ms)


def poisson_arrivals(
    rate_hz: float, *, seed: int, duration_s: float | None = None, max_arrivals: int | None = None
) -> np.ndarray:
    """Arrival offsets in seconds (sorted, starting after 0) of a Poisson process at `rate_hz`.

    Bounded by `duration_s` (arrivals strictly before it) and/or `max_arrivals` (the first that many); at least
    one bound is required so the schedule is finite. The same seed gives the same schedule in every pass.
    """
    if rate_hz <= 0:
        raise ValueError(f"--rate: must be > 0 requests/s, got {rate_hz}")
    if duration_s is None and max_arrivals is None:
        raise ValueError("an open-loop schedule needs --duration or --frames")
    rng = np.random.default_rng(seed)
    limit = max_arrivals if max_arrivals is not None else int(rate_hz * duration_s * 3 + 100)
    # Draw in one go: the count needed for `duration_s` is ~rate·duration, 3× + 100 leaves no realistic shortfall.
    times = np.cumsum(rng.exponential(1.0 / rate_hz, size=limit))
    if duration_s is not None:
        times = times[times < duration_s]
    return times


@dataclass
class PassRecord:
    """What one pass (gate | language | direct) measured, excluding warm-up frames."""

    mode: str
    client_ms: list[float] = field(default_factory=list)  # send → reply, per successful frame
    server_ms: list[float] = field(default_factory=list)  # server_timing request_ms: server receive → reply
    compute_ms: list[float] = field(default_factory=list)  # server_timing total_ms: the policy's own time
    queue_ms: list[float] = field(default_factory=list)  # server_timing queue_ms: waiting for the worker
    language: list[bool] = field(default_factory=list)  # which branch the server ran, per frame
    indices: list[int] = field(default_factory=list)  # workload frame index, per frame (the same in every pass)
    tokens: list[int] = field(default_factory=list)  # generated tokens, per frame
    session_rates: list[float] = field(default_factory=list)  # frames/s achieved per closed-loop session
    errors: dict[str, int] = field(default_factory=dict)  # kind → count
    elapsed_s: float = 0.0  # measured phase wall time
    warmup_frames: int = 0  # sent before the measured phase (successful ones; not in the statistics)
    warmup_language: int = 0

    def add_error(self, kind: str) -> None:
        self.errors[kind] = self.errors.get(kind, 0) + 1

    def summary(self) -> dict:
        frames = len(self.client_ms)
        throughput = frames / self.elapsed_s if self.elapsed_s > 0 else 0.0
        language_frames = int(sum(self.language))
        overhead = np.asarray(self.client_ms) - np.asarray(self.server_ms) if frames else np.zeros(0)
        return {
            "latency_ms": latency_summary(self.client_ms),
            "server_latency_ms": latency_summary(self.server_ms),
            "overhead_ms": latency_summary(overhead),  # client − server: transport and (de)serialisation
            "compute_ms": latency_summary(self.compute_ms),
            "queue_ms": latency_summary(self.queue_ms),
            # closed loop: mean per-session frame rate; open loop: the same as throughput
            "fps": float(np.mean(self.session_rates)) if self.session_rates else throughput,
            "throughput": throughput,  # frames/s over all sessions
            "activation_ratio": language_frames / frames if frames else None,
            "frames": frames,
            "language_frames": language_frames,
            "tokens_per_language_frame": (
                float(np.mean([t for t, lang in zip(self.tokens, self.language) if lang]))
                if language_frames and len(self.tokens) == frames else None),
            "errors": int(sum(self.errors.values())),
            "errors_by_kind": dict(self.errors),
            "elapsed_s": self.elapsed_s,
            "warmup_frames": self.warmup_frames,
            "warmup_language_frames": self.warmup_language,
        }


def compare_passes(passes: dict[str, dict]) -> dict[str, float | None]:
    """speedup = mean latency(language) ÷ mean latency(gate), and the ideal speedup at the gate pass's ρ,
    both from client-side latencies and from the server's own timings."""
    out: dict[str, float | None] = {}
    rho = passes["gate"]["activation_ratio"]
    for key, prefix in (("latency_ms", ""), ("server_latency_ms", "server_")):
        t_gate = passes["gate"][key]["mean"]
        t_lang = passes["language"][key]["mean"]
        t_direct = passes["direct"][key]["mean"]
        ok = None not in (t_gate, t_lang, t_direct, rho) and min(t_gate, t_lang, t_direct) > 0
        out[f"{prefix}speedup"] = t_lang / t_gate if ok else None
        out[f"{prefix}ideal_speedup"] = ideal_speedup(rho, t_direct, t_lang) if ok else None
    return out


def paired_ideal_speedup(samples: dict[str, dict], key: str = "client_ms") -> float | None:
    """The ideal speedup frame by frame: the gate pass's branch choice per workload frame index, priced at that
    same frame's cost in the language and direct passes. Unlike `ideal_speedup` it does not assume that the frames
    the gate sends to language cost the average language frame (a frame's text length is its own)."""
    try:
        by_index = {m: dict(zip(samples[m]["indices"], samples[m][key])) for m in ("language", "direct")}
        gate = dict(zip(samples["gate"]["indices"], samples["gate"]["language"]))
    except KeyError:
        return None
    common = [i for i in gate if i in by_index["language"] and i in by_index["direct"]]
    if not common:
        return None
    lang = np.array([by_index["language"][i] for i in common])
    gated = np.array([by_index["language"][i] if gate[i] else by_index["direct"][i] for i in common])
    return float(lang.mean() / gated.mean()) if gated.mean() > 0 else None
