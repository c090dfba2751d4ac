"""The load test: the same workload three times (gate, forced language, forced direct) against one service.

Workloads: closed-loop sessions (each sends its next frame when the reply is in, at `fps` or as fast as replies
come) or open-loop Poisson arrivals at `rate` with at most `max_concurrency` frames in flight (one connection per
slot; an arrival waits for a free slot). Warm-up frames are sent first, one at a time, and kept out of the
statistics. A pass is bounded by `frames` (measured frames, all sessions together) or `duration_s`, and every
request by the client timeout, so a pass always ends. The three passes are interleaved in `rounds` rounds, each
sending its share of every pass, so that a change in background load during the run hits all three alike. Around
each pass the server's /metrics is scraped so the report carries the server's own frame and language-frame counts
next to the client's.
"""

from __future__ import annotations

import asyncio
import math
import re
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass

import httpx
import numpy as np

from bluevla.clients.http_client import AsyncHttpPolicy
from bluevla.clients.loadtest.frames import LoadFrame
from bluevla.clients.loadtest.stats import PassRecord, compare_passes, paired_ideal_speedup, poisson_arrivals
from bluevla.clients.policy_client import ClientError, auth_headers, http_base
from bluevla.clients.protocol import MODES, Mode
from bluevla.clients.ws_client import AsyncWebsocketPolicy

_FRAMES_LINE = re.compile(r'^bluevla_frames_total\{[^}]*branch="(\w+)"[^}]*\}\s+([0-9.eE+-]+)$', re.M)


@dataclass(frozen=True)
class LoadtestConfig:
    url: str  # the service, http://HOST:PORT (ws:// accepted)
    protocol: str = "http"  # http | ws
    fmt: str = "msgpack"  # HTTP body: msgpack | json
    sessions: int = 1  # closed loop: concurrent sessions, one connection each
    fps: float | None = None  # closed loop: frames/s per session; None = next frame as soon as the reply is in
    rate: float | None = None  # open loop: Poisson arrivals per second (set → open loop)
    max_concurrency: int = 4  # open loop: frames in flight at most
    frames: int | None = None  # measured frames per pass (all sessions together)
    duration_s: float | None = None  # or: measured seconds per pass
    warmup: int = 2  # frames per pass sent before measuring, one at a time, not in the statistics
    rounds: int = 10  # passes interleaved in this many rounds (1: strictly one pass after the other)
    timeout_s: float = 60.0  # per reply
    ready_timeout_s: float = 120.0  # wait-for-ready on connect
    seed: int = 0  # Poisson schedule seed (the same in every pass)
    modes: tuple[Mode, ...] = MODES  # passes, in the order each round sends them

    def check(self) -> None:
        if self.protocol not in ("http", "ws"):
            raise ValueError(f"--protocol: expected http or ws, got {self.protocol!r}")
        if self.frames is None and self.duration_s is None:
            raise ValueError("give --frames N or --duration S so the load test is bounded")
        if self.frames is not None and self.frames < 1:
            raise ValueError(f"--frames: must be >= 1, got {self.frames}")
        if self.duration_s is not None and not 0 < self.duration_s <= 3600:
            raise ValueError(f"--duration: must be in (0, 3600] s, got {self.duration_s}")
        if self.sessions < 1 or self.max_concurrency < 1:
            raise ValueError("--sessions and --max-concurrency must be >= 1")
        if self.fps is not None and self.fps <= 0:
            raise ValueError(f"--fps: must be > 0, got {self.fps}")
        if self.rate is not None and self.rate <= 0:
            raise ValueError(f"--rate: must be > 0, got {self.rate}")
        if self.rounds < 1:
            raise ValueError(f"--rounds: must be >= 1, got {self.rounds}")
        if self.warmup < 0:
            raise ValueError(f"--warmup: must be >= 0, got {self.warmup}")
        if not self.modes or len(set(self.modes)) != len(self.modes):
            raise ValueError(f"--modes: give each of {'|'.join(MODES)} at most once, got {','.join(self.modes)!r}")
        for mode in self.modes:
            if mode not in MODES:
                raise ValueError(f"mode: expected one of {'|'.join(MODES)}, got {mode!r}")

    @property
    def open_loop(self) -> bool:
        return self.rate is not None


async def open_client(config: LoadtestConfig):
    kwargs = {"timeout_s": config.timeout_s, "ready_timeout_s": config.ready_timeout_s}
    if config.protocol == "ws":
        return await AsyncWebsocketPolicy.open(config.url, **kwargs)
    return await AsyncHttpPolicy.open(config.url, fmt=config.fmt, **kwargs)


async def scrape_frame_counts(client: httpx.AsyncClient) -> dict[str, float]:
    """{"language": n, "direct": n} from the server's bluevla_frames_total{branch}; {} when /metrics is absent."""
    try:
        response = await client.get("/metrics")
    except httpx.HTTPError:
        return {}
    if response.status_code != 200:
        return {}
    return {branch: float(value) for branch, value in _FRAMES_LINE.findall(response.text)}


def _observation(frame: LoadFrame, mode: str, index: int, session: str) -> dict:
    return {"image": frame.image, "speed": frame.speed, "target_points": frame.target_points, "mode": mode,
            "route_id": session, "frame": index}


class _PassRunner:
    """One pass (one mode): warm-up, then its share of the workload in each round, filling a PassRecord."""

    def __init__(self, config: LoadtestConfig, frames: list[LoadFrame], mode: str, on_frame: Callable[[], None]):
        self.config, self.frames, self.mode, self.on_frame = config, frames, mode, on_frame
        self.record = PassRecord(mode)
        self._issued = 0  # frame indices handed out so far (they continue across rounds)
        self._limit = 0  # closed loop: cumulative frame bound at the end of this round
        self._round_start = 0.0
        self._session_time: dict[int, list[float]] = {}  # session -> [frames done, seconds]
        self._arrivals = (poisson_arrivals(config.rate, seed=config.seed, duration_s=config.duration_s,
                                           max_arrivals=config.frames) if config.open_loop else None)

    def _claim(self) -> int | None:
        """The next frame index, or None once this round's bound is reached."""
        c = self.config
        if c.frames is not None and self._issued >= self._limit:
            return None
        if c.duration_s is not None and time.perf_counter() - self._round_start >= c.duration_s / c.rounds:
            return None
        self._issued += 1
        return self._issued - 1

    async def _send(self, client, index: int, session: str, *, measured: bool = True) -> bool | None:
        """One frame; returns whether the language branch ran (None on error)."""
        obs = _observation(self.frames[index % len(self.frames)], self.mode, index, session)
        sent = time.perf_counter()
        try:
            reply = await client.infer(obs)
        except ClientError as exc:
            if measured:
                self.record.add_error(exc.kind)
            return None
        except Exception as exc:  # an unexpected failure is counted, the pass goes on
            if measured:
                self.record.add_error(type(exc).__name__)
            return None
        client_ms = (time.perf_counter() - sent) * 1000.0
        language = bool(reply["language"])
        if measured:
            self.record.client_ms.append(client_ms)
            timing = reply["server_timing"]
            compute = float(timing.get("total_ms", math.nan))
            self.record.server_ms.append(float(timing.get("request_ms", compute)))  # older servers: compute only
            self.record.compute_ms.append(compute)
            self.record.queue_ms.append(float(timing.get("queue_ms", math.nan)))
            self.record.language.append(language)
            self.record.indices.append(index)
            self.record.tokens.append(int(reply.get("generated_tokens") or 0))
            self.on_frame()
        return language

    async def warm_up(self, client) -> None:
        for i in range(self.config.warmup):
            language = await self._send(client, i, f"warmup-{self.mode}", measured=False)
            if language is not None:
                self.record.warmup_frames += 1
                self.record.warmup_language += int(language)

    async def run_round(self, clients: list, round_index: int) -> None:
        c = self.config
        if c.frames is not None:
            self._limit = math.ceil(c.frames * (round_index + 1) / c.rounds)
        self._round_start = time.perf_counter()
        if c.open_loop:
            await self._open_loop(clients, round_index)
        else:
            await asyncio.gather(*(self._session(client, s) for s, client in enumerate(clients)))
        self.record.elapsed_s += time.perf_counter() - self._round_start
        self.record.session_rates = [n / t for n, t in self._session_time.values() if n and t > 0]

    async def _session(self, client, session: int) -> None:
        done, started = 0, time.perf_counter()
        period = 1.0 / self.config.fps if self.config.fps else 0.0
        next_at = started
        while (index := self._claim()) is not None:
            if await self._send(client, index, f"loadtest-{session}") is not None:
                done += 1
            if period:
                next_at = max(next_at + period, time.perf_counter())  # late: send now, no catch-up burst
                await asyncio.sleep(max(0.0, next_at - time.perf_counter()))
        total = self._session_time.setdefault(session, [0, 0.0])
        total[0] += done
        total[1] += time.perf_counter() - started

    def _round_arrivals(self, round_index: int) -> list[tuple[int, float]]:
        """(frame index, offset from the round's start in s) of this round's share of the Poisson schedule."""
        c, times = self.config, self._arrivals
        if c.frames is not None:  # split by count
            lo, hi = (math.ceil(len(times) * k / c.rounds) for k in (round_index, round_index + 1))
        else:  # split by time
            lo, hi = (int(np.searchsorted(times, c.duration_s * k / c.rounds)) for k in (round_index, round_index + 1))
        origin = c.duration_s * round_index / c.rounds if c.frames is None else (times[lo - 1] if lo else 0.0)
        return [(i, float(times[i] - origin)) for i in range(lo, hi)]

    async def _open_loop(self, clients: list, round_index: int) -> None:
        pool: asyncio.Queue = asyncio.Queue()
        for client in clients:
            pool.put_nowait(client)

        async def arrival(index: int, at_s: float) -> None:
            await asyncio.sleep(max(0.0, self._round_start + at_s - time.perf_counter()))
            client = await pool.get()  # waits while max_concurrency frames are in flight
            try:
                await self._send(client, index, f"loadtest-open-{index % len(clients)}")
            finally:
                pool.put_nowait(client)

        await asyncio.gather(*(arrival(i, t) for i, t in self._round_arrivals(round_index)))


async def run_loadtest(
    config: LoadtestConfig, frames: list[LoadFrame], on_frame: Callable[[str], None] | None = None
) -> dict:
    """All passes → the report dict (see `bluevla loadtest --help` for its fields).

    The passes are interleaved in `config.rounds` rounds (gate, language, direct, gate, ...), each round sending
    its share of every pass's frames, so that drift in background load affects the three passes alike."""
    config.check()
    if not frames:
        raise ValueError("no frames to send")
    on_frame = on_frame or (lambda mode: None)
    n_clients = config.max_concurrency if config.open_loop else config.sessions
    runners = {mode: _PassRunner(config, frames, mode, lambda m=mode: on_frame(m)) for mode in config.modes}
    clients: dict[str, list] = {}
    server_counts: dict[str, dict[str, float]] = {}
    async with httpx.AsyncClient(base_url=http_base(config.url), timeout=10.0, trust_env=False,
                                 headers=auth_headers()) as ops:
        try:
            for mode in config.modes:
                clients[mode] = [await open_client(config) for _ in range(n_clients)]
            for round_index in range(config.rounds):
                for mode, runner in runners.items():
                    before = await scrape_frame_counts(ops)
                    if round_index == 0:
                        await runner.warm_up(clients[mode][0])
                    await runner.run_round(clients[mode], round_index)
                    after = await scrape_frame_counts(ops)
                    if before or after:
                        counts = server_counts.setdefault(mode, {"frames": 0.0, "language_frames": 0.0})
                        counts["frames"] += sum(after.values()) - sum(before.values())
                        counts["language_frames"] += after.get("language", 0.0) - before.get("language", 0.0)
        finally:
            for pool in clients.values():
                for client in pool:
                    await client.close()
    passes = {mode: runner.record.summary() for mode, runner in runners.items()}
    for mode, pool in clients.items():  # frames the clients sent again (never served twice), warm-up included
        passes[mode]["retries"] = sum(client.retries for client in pool)
    report = {
        "config": {**asdict(config), "modes": list(config.modes)},
        "server": clients[config.modes[0]][0].metadata if config.modes else {},
        "frames_source": None,  # set by the caller
        "passes": passes,
        "server_frames": server_counts,  # /metrics deltas per pass (warm-up frames included)
        "samples": {mode: {"client_ms": r.record.client_ms, "server_ms": r.record.server_ms,
                           "language": r.record.language, "indices": r.record.indices,
                           "generated_tokens": r.record.tokens} for mode, r in runners.items()},
    }
    if all(m in passes for m in MODES):
        report.update(compare_passes(passes))
        report["paired_ideal_speedup"] = paired_ideal_speedup(report["samples"])
    return report
