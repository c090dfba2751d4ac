"""Helpers shared by the service and e2e tests: frames, the malformed-request list, a Prometheus scrape parser,
and a wrapper that holds the real policy's warm-up or inference until a test lets it go."""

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
import msgpack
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


def bad_requests(image: np.ndarray) -> list[tuple[str, bytes, dict[str, str], int, str, str | None]]:
    """(name, body, headers, HTTP status, counted kind, field named) for every malformed request the service
    must refuse. The same bodies (minus the HTTP-only content-type cases) go over the WebSocket."""
    good = P.observation_to_wire(image, 4.0, TARGET_POINTS, mode="direct")
    small = good | {"image": image[:64, :64]}  # keeps error bodies small; shapes are still checked

    def mp(**over: Any) -> bytes:
        return P.packb({k: v for k, v in (small | over).items() if v is not ...})

    return [
        ("malformed json", b'{"image": ', JSON, 400, "malformed_json", None),
        ("malformed msgpack", b"\xc1\x00\xff", MSGPACK, 400, "malformed_msgpack", None),
        ("image does not decode", json.dumps(
            P.observation_to_wire(image[:8, :8], 4.0, TARGET_POINTS, binary=False) | {"image": "bm90IGFuIGltYWdl"}
        ).encode(), JSON, 422, "invalid_image", "image"),
        ("truncated png", P.packb(small | {"image": P.encode_png(image[:32, :32])[:60]}), MSGPACK, 422,
         "invalid_image", "image"),
        ("image float dtype", mp(image=image[:64, :64].astype(np.float32)), MSGPACK, 422, "invalid_image", "image"),
        ("image wrong shape", mp(image=image[:64, :64, 0]), MSGPACK, 422, "invalid_image", "image"),
        ("speed nan", mp(speed=float("nan")), MSGPACK, 422, "invalid_field", "speed"),
        ("speed inf", json.dumps(  # json.dumps writes the literal Infinity, which JSON parsers accept
            P.observation_to_wire(image[:8, :8], float("inf"), TARGET_POINTS, binary=False)).encode(), JSON, 422,
         "invalid_field", "speed"),
        ("target points nan", mp(target_points=np.array([[1.0, np.nan], [2.0, 0.0]], np.float32)), MSGPACK, 422,
         "invalid_field", "target_points"),
        ("target points shape", mp(target_points=np.zeros((3, 2), np.float32)), MSGPACK, 422, "invalid_field",
         "target_points"),
        ("missing image", mp(image=...), MSGPACK, 422, "missing_field", "image"),
        ("missing speed", mp(speed=...), MSGPACK, 422, "missing_field", "speed"),
        ("unknown mode", mp(mode="always-talk"), MSGPACK, 422, "unknown_mode", "mode"),
        ("unsupported content type", P.packb(small), {"content-type": "text/plain"}, 415, "unsupported_media_type",
         "content-type"),
        ("no content type", P.packb(small), {"content-type": ""}, 415, "unsupported_media_type", "content-type"),
        *strictness_cases(image),
    ]


def strictness_cases(image: np.ndarray) -> list[tuple[str, bytes, dict[str, str], int, str, str | None]]:
    """Mistakes that were answered 500 (RecursionError, UnicodeDecodeError) or accepted though wrong."""
    small = P.observation_to_wire(image[:64, :64], 4.0, TARGET_POINTS, mode="direct")
    as_json = P.observation_to_wire(image[:8, :8], 4.0, TARGET_POINTS, mode="direct", binary=False)
    bad_key = msgpack.packb({b"\xff\xfe": 1}, use_bin_type=True)[1:]  # one bin-typed key/value pair
    return [
        ("deeply nested json", b'{"image": ' + b"[" * 100_000 + b"]" * 100_000 + b"}", JSON, 400,
         "malformed_json", None),
        ("deeply nested msgpack", b"\x91" * 100_000 + b"\xc0", MSGPACK, 400, "malformed_msgpack", None),
        ("msgpack key not utf-8", bytes([0x80 | (len(small) + 1)]) + P.packb(small)[1:] + bad_key, MSGPACK, 400,
         "malformed_msgpack", None),
        ("ego key not utf-8", P.packb(small | {"ego": {b"\xff": 1.0}}), MSGPACK, 400, "malformed_msgpack", "ego"),
        ("target points unicode array", P.packb(small | {"target_points": np.array([["1", "2"], ["3", "4"]])}),
         MSGPACK, 422, "invalid_field", "target_points"),
        ("target points strings", json.dumps(as_json | {"target_points": [["6", "0"], ["14", "1"]]}).encode(), JSON,
         422, "invalid_field", "target_points"),
        ("speed as a string", json.dumps(as_json | {"speed": "5"}).encode(), JSON, 422, "invalid_field", "speed"),
        ("ego speed as a string", P.packb(small | {"ego": {"speed": "5"}}), MSGPACK, 422, "invalid_field",
         "ego.speed"),
        ("frame as a float", P.packb(small | {"frame": 2.5}), MSGPACK, 422, "invalid_field", "frame"),
    ]


def ws_bad_messages(image: np.ndarray) -> list[tuple[str, bytes | str, str, str | None]]:
    """(name, WebSocket message, counted kind, field named) for the in-band error tests."""
    small = P.observation_to_wire(image[:64, :64], 4.0, TARGET_POINTS, mode="direct")

    def mp(**over: Any) -> bytes:
        return P.packb({k: v for k, v in (small | over).items() if v is not ...})

    return [
        ("malformed msgpack", b"\xc1\x00\xff", "malformed_msgpack", None),
        ("text frame", json.dumps({"speed": 1.0}), "malformed_msgpack", None),
        ("not a map", P.packb([1, 2, 3]), "invalid_field", None),
        ("image bytes do not decode", mp(image=b"\xff\xd8\xffnot really a jpeg"), "invalid_image", "image"),
        ("image float dtype", mp(image=image[:64, :64].astype(np.float64)), "invalid_image", "image"),
        ("image wrong shape", mp(image=image[:64, :64, :1]), "invalid_image", "image"),
        ("speed nan", mp(speed=float("nan")), "invalid_field", "speed"),
        ("speed inf", mp(speed=float("-inf")), "invalid_field", "speed"),
        ("target points inf", mp(target_points=[[1.0, 0.0], [float("inf"), 0.0]]), "invalid_field",
         "target_points"),
        ("target points shape", mp(target_points=[1.0, 2.0]), "invalid_field", "target_points"),
        ("missing target points", mp(target_points=...), "missing_field", "target_points"),
        ("unknown mode", mp(mode="loud"), "unknown_mode", "mode"),
        ("object dtype", P.packb(small | {"image": {"__ndarray__": True, "data": b"\x80\x04N.", "dtype": "|O",
                                                  "shape": [1]}}), "invalid_field", "image"),
    ]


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
