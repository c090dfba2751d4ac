"""Helpers shared by the service and e2e tests: frames, a Prometheus scrape parser, a wrapper that holds the real
policy's warm-up or inference until a test lets it go, real server processes (the bad-input matrix is in
bad_inputs.py)."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np
from prometheus_client.parser import text_string_to_metric_families

from bluevla.clients import protocol as P

CAMERA = (512, 1024)  # (H, W) the tiny backbone expects
TARGET_POINTS = [[6.0, 0.0], [14.0, 1.0]]
JSON = {"content-type": "application/json"}
MSGPACK = {"content-type": "application/msgpack"}
LIMIT_BYTES = 4 * 1024 * 1024  # body limit of the in-process test app: one raw 1024×512 frame (1.5 MiB) fits


def wait_ready(client: Any, timeout_s: float = 120.0) -> None:
    """Poll /readyz (a TestClient or an httpx.Client) until 200."""
    deadline = time.monotonic() + timeout_s
    while client.get("/readyz").status_code != 200:
        assert time.monotonic() < deadline, "service never became ready"
        time.sleep(0.05)


def wire_frame(image: np.ndarray, mode: str = "direct", speed: float = 4.0) -> Any:
    """What the worker receives: an observation through the wire's validation, as the model's typed Frame."""
    from bluevla.clients import protocol as P
    from bluevla.service.transport import to_frame

    obs = P.parse_observation(P.observation_to_wire(image, speed, TARGET_POINTS, mode=mode))
    return to_frame(obs, request_id="test")


def until(predicate: Any, timeout_s: float = 30.0) -> None:
    """Poll `predicate()` every 10 ms until it holds; fail after `timeout_s`."""
    deadline = time.monotonic() + timeout_s
    while not predicate():
        assert time.monotonic() < deadline, "condition never held"
        time.sleep(0.01)


def camera_frame(seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (*CAMERA, 3), dtype=np.uint8)


def msgpack_body(image: np.ndarray, mode: str = "direct", **extra: Any) -> bytes:
    return P.packb(P.observation_to_wire(image, 4.0, TARGET_POINTS, mode=mode, **extra))


def json_body(image: np.ndarray, mode: str = "direct", **extra: Any) -> bytes:
    return json.dumps(P.observation_to_wire(image, 4.0, TARGET_POINTS, mode=mode, binary=False, **extra)).encode()


def scrape(text: str) -> dict[tuple[str, tuple[tuple[str, str], ...]], float]:
    """Prometheus text → {(sample name, sorted labels): value}."""
    samples = {}
    for family in text_string_to_metric_families(text):
        for s in family.samples:
            samples[(s.name, tuple(sorted(s.labels.items())))] = s.value
    return samples


def metric_types(text: str) -> dict[str, str]:
    return {family.name: family.type for family in text_string_to_metric_families(text)}


def value(samples: dict, name: str, **labels: str) -> float:
    return samples.get((name, tuple(sorted(labels.items()))), 0.0)


class HeldPolicy:
    """The real policy, with warm-up and inference each held until the test sets the matching event."""

    def __init__(self, policy: Any):
        self._policy = policy
        self.warmup_may_run = threading.Event()
        self.infer_may_run = threading.Event()
        self.warmup_may_run.set()
        self.infer_may_run.set()
        self.infer_calls = 0

    def warmup(self) -> None:
        assert self.warmup_may_run.wait(60), "test never released the warm-up"
        self._policy.warmup()

    def infer(self, *args: Any, **kwargs: Any) -> Any:
        self.infer_calls += 1
        assert self.infer_may_run.wait(60), "test never released inference"
        return self._policy.infer(*args, **kwargs)

    def begin(self, frames: list, **kwargs: Any) -> Any:  # the batched scheduler's way in: held the same
        self.infer_calls += len(frames)
        assert self.infer_may_run.wait(60), "test never released inference"
        return self._policy.begin(frames, **kwargs)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._policy, name)


@contextlib.contextmanager
def live_server(app: Any, settings: Any, **config: Any):
    """A real uvicorn server for `app` with `bluevla serve`'s config (`config`: uvicorn_config's keywords) on
    loopback port `settings.port`, in a thread of this process; yields its base URL once /readyz is 200."""
    import uvicorn

    from bluevla.service.serve_cli import uvicorn_config

    server = uvicorn.Server(uvicorn_config(app, settings, **config))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    base = f"http://127.0.0.1:{settings.port}"
    try:
        until(lambda: server.started, 60)
        with httpx.Client(base_url=base, trust_env=False) as http:
            wait_ready(http)
        yield base
    finally:
        server.should_exit = True
        thread.join(30)


class Prewarmed:
    """The real policy without the warm-up frames (seconds on this machine), for tests about the server around it."""

    def __init__(self, policy: Any):
        self._policy = policy

    def warmup(self) -> None:
        pass

    def __getattr__(self, name: str) -> Any:
        return getattr(self._policy, name)


# --- real `bluevla serve` processes (e2e tests) ---

BLUEVLA = Path(sys.executable).with_name("bluevla")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def stop_process(proc: subprocess.Popen) -> None:
    """SIGTERM, then SIGKILL after 30 s: every process a test starts is stopped by its PID."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


@contextlib.contextmanager
def serve_process(args: list[str], log: Path, *, env: dict[str, str] | None = None, port: int | None = None,
                  ready_timeout_s: float = 300.0, argv0: Path | None = None):
    """Start `bluevla serve ARGS --port P` on loopback, yield (base URL, process, /readyz statuses seen while
    starting) once /readyz is 200, stop it afterwards. `port=None` picks a free one and passes `--port`."""
    cmd = [str(argv0 or BLUEVLA), *args]
    if port is None:
        port = free_port()
        cmd += ["--port", str(port)]
    with open(log, "wb") as sink:
        proc = subprocess.Popen(cmd, stdout=sink, stderr=subprocess.STDOUT,
                                env=os.environ | {"HF_HUB_OFFLINE": "1"} | (env or {}))
    base = f"http://127.0.0.1:{port}"
    seen: list[int] = []
    deadline = time.monotonic() + ready_timeout_s
    try:
        with httpx.Client(base_url=base, timeout=5, trust_env=False) as client:
            while not seen or seen[-1] != 200:
                assert proc.poll() is None, f"bluevla serve exited early:\n{log.read_text()}"
                assert time.monotonic() < deadline, f"bluevla serve never became ready:\n{log.read_text()}"
                try:
                    seen.append(client.get("/readyz").status_code)
                except httpx.TransportError:
                    pass  # not listening yet
                time.sleep(0.1)
        yield base, proc, seen
    finally:
        stop_process(proc)
