"""The soak: mixed traffic against one service for a fixed time, the server's and the client's RSS sampled.

Closed-loop sessions, one request in flight each: session k speaks `transports[k % len]` (HTTP msgpack, HTTP
JSON, WebSocket) through the real clients and cycles through the modes (gate, language, direct). Per request a
seeded draw makes it, with `bad_fraction`, a client mistake on the session's own connection (a malformed body,
a field of the wrong type or shape, a missing image: a 4xx is expected and counted as such, anything else is an
error), with `disconnect_fraction` a language frame on a fresh connection that is closed 5–200 ms after the send
(the server should cancel it and count a disconnect), and otherwise a frame. The clock starts once every session
has its connection open. No session starts a request after the deadline; one in flight then has its reply timeout
to finish, and whatever is left `timeout_s + 10` s after the deadline is cut and counted as an error. The server's
RSS comes from /proc/PID/status when its PID is known (a server this machine runs), else from its /metrics
(`process_resident_memory_bytes`).
"""

from __future__ import annotations

import asyncio
import json
import re
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import httpx
import numpy as np
import websockets.asyncio.client

from bluevla.clients.http_client import AsyncHttpPolicy
from bluevla.clients.loadtest.frames import LoadFrame
from bluevla.clients.loadtest.soak_report import RSS_GROWTH_LIMIT_PCT, Outcome, SoakRecord
from bluevla.clients.policy_client import (
    ACT_PATH,
    ClientError,
    ServerError,
    auth_headers,
    encode_request,
    http_base,
    ws_endpoint,
)
from bluevla.clients.protocol import CONTENT_TYPE_JSON, CONTENT_TYPE_MSGPACK, MODES, observation_to_wire, packb
from bluevla.clients.ws_client import AsyncWebsocketPolicy

TRANSPORTS = ("http-msgpack", "http-json", "ws")
BAD_CASES = ("malformed_body", "speed_not_a_number", "target_points_shape", "missing_image")
DROP_AFTER_S = (0.005, 0.2)  # a disconnect closes its connection this long after the send (uniform)
_CUT_GRACE_S = 10.0  # after the deadline plus one reply timeout, sessions still running are cut
_COUNTER = re.compile(r"^(bluevla_\w+_total(?:\{[^}]*\})?)\s+(\S+)$", re.M)
_RSS_METRIC = re.compile(r"^process_resident_memory_bytes\s+(\S+)$", re.M)
_VMRSS = re.compile(r"^VmRSS:\s+(\d+)\s+kB$", re.M)


@dataclass(frozen=True)
class SoakConfig:
    url: str  # the service, http://HOST:PORT
    duration_s: float  # traffic for this long (--minutes × 60)
    sessions: int = 3  # closed-loop sessions, one request in flight each
    transports: tuple[str, ...] = TRANSPORTS  # session k speaks transports[k % len]
    modes: tuple[str, ...] = MODES  # each session cycles through these (from its own offset)
    bad_fraction: float = 0.05  # share of requests that are client mistakes (4xx expected)
    disconnect_fraction: float = 0.02  # share of requests dropped mid-way on a fresh connection
    think_s: float = 0.0  # pause between a session's requests
    window_s: float = 60.0  # latency and throughput windows
    warmup_s: float = 60.0  # RSS growth and latency drift are measured after this
    rss_interval_s: float = 5.0  # RSS sampling period
    rss_limit_pct: float = RSS_GROWTH_LIMIT_PCT  # the goal: server RSS growth below this
    timeout_s: float = 60.0  # per reply
    ready_timeout_s: float = 120.0  # wait for /readyz on connect
    seed: int = 0  # request draws and disconnect delays
    server_pid: int | None = None  # read the server's RSS from /proc/PID/status (else from /metrics)

    def check(self) -> None:
        if not 0 < self.duration_s <= 7 * 24 * 3600:
            raise ValueError(f"--minutes: must be > 0 (and at most a week), got {self.duration_s / 60:g}")
        if self.sessions < 1:
            raise ValueError(f"--sessions: must be >= 1, got {self.sessions}")
        for t in self.transports:
            if t not in TRANSPORTS:
                raise ValueError(f"--transports: expected some of {','.join(TRANSPORTS)}, got {t!r}")
        for m in self.modes:
            if m not in MODES:
                raise ValueError(f"--modes: expected some of {','.join(MODES)}, got {m!r}")
        if not self.transports or not self.modes:
            raise ValueError("--transports and --modes must name at least one each")
        if min(self.bad_fraction, self.disconnect_fraction) < 0 or self.bad_fraction + self.disconnect_fraction > 1:
            raise ValueError("--bad-fraction and --disconnect-fraction must be >= 0 and sum to at most 1")
        for name, value in (("--window-s", self.window_s), ("--rss-interval-s", self.rss_interval_s),
                            ("--timeout", self.timeout_s)):
            if value <= 0:
                raise ValueError(f"{name}: must be > 0, got {value}")
        if not 0 <= self.warmup_s < self.duration_s:
            raise ValueError(f"--warmup-s: must be in [0, the run's {self.duration_s:g} s), got {self.warmup_s}")
        if self.think_s < 0:
            raise ValueError(f"--think-ms: must be >= 0, got {self.think_s * 1000:g}")


def proc_rss_bytes(pid: int | str = "self") -> int | None:
    """VmRSS of a process from /proc/PID/status (Linux), None when it cannot be read (gone, not Linux)."""
    try:
        match = _VMRSS.search(Path(f"/proc/{pid}/status").read_text())
    except OSError:
        return None
    return int(match.group(1)) * 1024 if match else None


def metrics_rss_bytes(text: str) -> float | None:
    """process_resident_memory_bytes from a Prometheus text exposition, None when absent."""
    match = _RSS_METRIC.search(text)
    return float(match.group(1)) if match else None


def counters_of(text: str) -> dict[str, float]:
    """Every bluevla_*_total series of a Prometheus text exposition: "name{labels}" → value."""
    return {name: float(value) for name, value in _COUNTER.findall(text)}


def bad_request(case: str, fmt: str, frame: LoadFrame) -> tuple[bytes, str]:
    """(body, content type) of one client mistake of `case` in `fmt` (msgpack | json)."""
    binary = fmt == "msgpack"
    content_type = CONTENT_TYPE_MSGPACK if binary else CONTENT_TYPE_JSON
    if case == "malformed_body":
        return (b"\xc1 not msgpack" if binary else b'{"image": '), content_type  # 0xc1: never used by msgpack
    body = observation_to_wire(frame.image, frame.speed, frame.target_points, mode="direct", binary=binary)
    if case == "speed_not_a_number":
        body["speed"] = "fast"
    elif case == "target_points_shape":
        body["target_points"] = [[1.0, 2.0, 3.0]]
    elif case == "missing_image":
        del body["image"]
    else:
        raise ValueError(f"bad-input case: expected one of {'|'.join(BAD_CASES)}, got {case!r}")
    return (packb(body) if binary else json.dumps(body).encode()), content_type


def _failure(exc: Exception) -> tuple[str, str]:
    """(status, error label) of a failed request."""
    if isinstance(exc, ServerError) and exc.status is not None:
        return str(exc.status), f"{exc.status} {exc.kind}"
    if isinstance(exc, ClientError):
        return exc.kind, exc.kind
    return "exception", type(exc).__name__


class _Soak:
    def __init__(self, config: SoakConfig, frames: list[LoadFrame], png_frames: list[LoadFrame],
                 progress: Callable[[dict], None] | None):
        self.config, self.frames, self.png_frames = config, frames, png_frames
        self.progress = progress or (lambda status: None)
        self.outcomes: list[Outcome] = []
        self.server_rss: list[tuple[float, float | None]] = []
        self.client_rss: list[tuple[float, float | None]] = []
        self.rss_source = "proc" if config.server_pid is not None else None
        self.retries: dict[str, int] = {}  # per transport, summed over its sessions' clients
        self.t0 = 0.0

    def elapsed(self) -> float:
        return time.perf_counter() - self.t0

    async def _open(self, transport: str):
        c = self.config
        kwargs = {"timeout_s": c.timeout_s, "ready_timeout_s": c.ready_timeout_s}
        if transport == "ws":
            return await AsyncWebsocketPolicy.open(c.url, **kwargs)
        return await AsyncHttpPolicy.open(c.url, fmt=transport.removeprefix("http-"), **kwargs)

    # ------------------------------------------------------------ requests

    async def _frame(self, client, transport: str, frame: LoadFrame, mode: str, index: int, session: int) -> None:
        t = self.elapsed()
        obs = {"image": frame.image, "speed": frame.speed, "target_points": frame.target_points, "mode": mode,
               "route_id": f"soak-{session}", "frame": index}
        sent = time.perf_counter()
        try:
            reply = await client.infer(obs)
        except Exception as exc:  # every failure is an error of the soak; the session goes on
            status, error = _failure(exc)
            self.outcomes.append(Outcome(t, transport, "frame", mode, status, error, detail=str(exc)))
            return
        client_ms = (time.perf_counter() - sent) * 1000.0
        server_ms = float(reply["server_timing"].get("request_ms", np.nan))
        self.outcomes.append(Outcome(t, transport, "frame", mode, "200", None, reply.get("branch"), client_ms,
                                     server_ms))

    async def _bad(self, client, transport: str, frame: LoadFrame, case: str) -> None:
        t = self.elapsed()
        fmt = "json" if transport == "http-json" else "msgpack"
        try:
            await client.infer({}, encoded=bad_request(case, fmt, frame))
        except Exception as exc:
            code = exc.status if isinstance(exc, ServerError) else None
            if code is not None and 400 <= code < 500 and code != 429:  # refused as a client mistake: expected
                self.outcomes.append(Outcome(t, transport, "bad", case, str(code)))
            else:
                status, error = _failure(exc)
                self.outcomes.append(Outcome(t, transport, "bad", case, status, error, detail=str(exc)))
        else:
            self.outcomes.append(Outcome(t, transport, "bad", case, "200", "bad_request_accepted"))

    async def _disconnect(self, transport: str, frame: LoadFrame, drop_after_s: float) -> None:
        """A language frame on a fresh connection, closed `drop_after_s` after the send."""
        t = self.elapsed()
        fmt = "json" if transport == "http-json" else "msgpack"
        obs = {"image": frame.image, "speed": frame.speed, "target_points": frame.target_points, "mode": "language"}
        body, content_type = encode_request(obs, fmt)
        status = "dropped"
        try:
            if transport == "ws":
                # the options of the WebSocket client (ws_client.py): no proxy, no compression, no size cap
                async with websockets.asyncio.client.connect(
                        ws_endpoint(self.config.url), open_timeout=self.config.timeout_s, compression=None,
                        max_size=None, proxy=None, ping_interval=None, additional_headers=auth_headers()) as ws:
                    await asyncio.wait_for(ws.recv(), self.config.timeout_s)  # the metadata
                    await ws.send(body)
                    try:
                        reply = await asyncio.wait_for(ws.recv(), drop_after_s)
                        status = "text" if isinstance(reply, str) else "200"  # text: an in-band error
                    except TimeoutError:
                        pass
            else:
                async with httpx.AsyncClient(base_url=http_base(self.config.url), timeout=self.config.timeout_s,
                                             trust_env=False, headers=auth_headers()) as http:
                    try:
                        response = await asyncio.wait_for(
                            http.post(ACT_PATH, content=body, headers={"content-type": content_type}), drop_after_s)
                        status = str(response.status_code)
                    except TimeoutError:
                        pass
        except Exception as exc:
            self.outcomes.append(Outcome(t, transport, "disconnect", "dropped", "exception", type(exc).__name__,
                                         detail=str(exc)))
            return
        case = "dropped" if status == "dropped" else "replied"
        error = None if status in ("dropped", "200") else f"disconnect reply {status}"
        self.outcomes.append(Outcome(t, transport, "disconnect", case, status, error))

    async def _session(self, session: int, client) -> None:
        c = self.config
        transport = c.transports[session % len(c.transports)]
        frames = self.png_frames if transport == "http-json" else self.frames
        rng = np.random.default_rng([c.seed, session])
        try:
            index = 0
            while self.elapsed() < c.duration_s:
                frame, draw = frames[(session + index) % len(frames)], rng.random()
                if draw < c.bad_fraction:
                    await self._bad(client, transport, frame, BAD_CASES[int(rng.integers(len(BAD_CASES)))])
                elif draw < c.bad_fraction + c.disconnect_fraction:
                    await self._disconnect(transport, frame, float(rng.uniform(*DROP_AFTER_S)))
                else:
                    mode = c.modes[(session + index) % len(c.modes)]
                    await self._frame(client, transport, frame, mode, index, session)
                index += 1
                if c.think_s:
                    await asyncio.sleep(min(c.think_s, max(0.0, c.duration_s - self.elapsed())))
        finally:
            self.retries[transport] = self.retries.get(transport, 0) + client.retries
            await client.close()

    # ------------------------------------------------------------ sampling

    async def _sample(self, ops: httpx.AsyncClient) -> None:
        """One RSS sample of the server and of this process, then a progress report."""
        t = self.elapsed()
        if self.config.server_pid is not None:
            server = proc_rss_bytes(self.config.server_pid)
        else:
            server = None
            try:
                server = metrics_rss_bytes((await ops.get("/metrics")).text)
            except httpx.HTTPError:
                pass
            if server is not None:
                self.rss_source = "metrics"
        self.server_rss.append((t, server))
        self.client_rss.append((t, proc_rss_bytes("self")))
        self.progress({"elapsed_s": t, "duration_s": self.config.duration_s, "requests": len(self.outcomes),
                       "errors": sum(o.error is not None for o in self.outcomes),
                       "expected_4xx": sum(o.kind == "bad" and o.error is None for o in self.outcomes),
                       "server_rss_mb": None if server is None else server / 2**20})

    async def _sampler(self, ops: httpx.AsyncClient) -> None:
        while self.elapsed() < self.config.duration_s:
            await self._sample(ops)
            await asyncio.sleep(max(0.0, min(self.config.rss_interval_s, self.config.duration_s - self.elapsed())))

    async def _counters(self, ops: httpx.AsyncClient) -> dict[str, float]:
        try:
            response = await ops.get("/metrics")
        except httpx.HTTPError:
            return {}
        return counters_of(response.text) if response.status_code == 200 else {}

    async def run(self) -> SoakRecord:
        c = self.config
        clients = []
        try:  # every connection is open (and the server ready) before the clock starts
            for k in range(c.sessions):
                clients.append(await self._open(c.transports[k % len(c.transports)]))
        except BaseException:
            for client in clients:
                await client.close()
            raise
        async with httpx.AsyncClient(base_url=http_base(c.url), timeout=10.0, trust_env=False,
                                     headers=auth_headers()) as ops:
            before = await self._counters(ops)
            self.t0 = time.perf_counter()
            sampler = asyncio.ensure_future(self._sampler(ops))
            sessions = [asyncio.ensure_future(self._session(k, client)) for k, client in enumerate(clients)]
            _, cut = await asyncio.wait(sessions, timeout=c.duration_s + c.timeout_s + _CUT_GRACE_S)
            for task in cut:
                task.cancel()
                self.outcomes.append(Outcome(self.elapsed(), "-", "frame", "-", "cut", "unfinished_after_deadline"))
            await asyncio.gather(*sessions, return_exceptions=True)
            for task in sessions:  # a session that failed outside any one request
                if not task.cancelled() and task.exception() is not None:
                    exc = task.exception()
                    status, error = _failure(exc)
                    self.outcomes.append(Outcome(0.0, "-", "frame", "-", status, error, detail=str(exc)))
            elapsed = self.elapsed()
            sampler.cancel()
            await asyncio.gather(sampler, return_exceptions=True)
            await self._sample(ops)  # the last sample, after the traffic
            after = await self._counters(ops)
        return SoakRecord(outcomes=sorted(self.outcomes, key=lambda o: o.t_s), server_rss=self.server_rss,
                          client_rss=self.client_rss, rss_source=self.rss_source, elapsed_s=elapsed,
                          counters_before=before, counters_after=after, retries=self.retries,
                          server=dict(clients[0].metadata))


async def run_soak(config: SoakConfig, frames: list[LoadFrame], png_frames: list[LoadFrame] | None = None,
                   progress: Callable[[dict], None] | None = None) -> SoakRecord:
    """The soak (see the module docstring). `png_frames`: the same frames PNG-encoded, for HTTP JSON sessions
    (default `frames`); `progress` is called with a small status dict at every RSS sample."""
    config.check()
    if not frames:
        raise ValueError("no frames to send")
    return await _Soak(config, frames, png_frames or frames, progress).run()
