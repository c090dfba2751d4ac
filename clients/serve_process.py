"""`bluevla serve` as a subprocess on 127.0.0.1 and a free port, stopped by its PID: for the commands that start
their own server (`bluevla loop`, `bluevla soak`). Standard library and httpx only."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _die_with_parent() -> None:  # pragma: no cover - runs in the child between fork and exec
    """Linux: the server gets SIGTERM (and drains, flushing what it records) if its parent dies, even by SIGKILL."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


class ServeProcess:
    """`bluevla serve ARGS` on 127.0.0.1 and a free port, its output in `log`; a context manager that waits for
    /readyz on entry and stops the process by its PID on exit (SIGTERM, then SIGKILL after `stop_timeout_s`)."""

    def __init__(self, args: list[str], log: Path, *, ready_timeout_s: float = 600.0, stop_timeout_s: float = 60.0):
        self.args, self.log = list(args), Path(log)
        self.ready_timeout_s, self.stop_timeout_s = ready_timeout_s, stop_timeout_s
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.proc: subprocess.Popen | None = None
        self.ready_s: float | None = None  # seconds from start to /readyz 200

    def __enter__(self) -> ServeProcess:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def start(self) -> None:
        import httpx

        cmd = [sys.executable, "-m", "bluevla.service.cli", "serve", *self.args, "--host", "127.0.0.1",
               "--port", str(self.port)]
        self.log.parent.mkdir(parents=True, exist_ok=True)
        started = time.monotonic()
        with open(self.log, "ab") as sink:
            sink.write(f"$ {' '.join(cmd)}\n".encode())
            sink.flush()
            self.proc = subprocess.Popen(cmd, stdout=sink, stderr=subprocess.STDOUT,
                                         env=os.environ | {"HF_HUB_OFFLINE": "1"},
                                         preexec_fn=_die_with_parent if sys.platform == "linux" else None)
        try:
            with httpx.Client(base_url=self.url, timeout=5.0, trust_env=False) as client:
                while True:
                    if self.proc.poll() is not None:
                        raise RuntimeError(f"bluevla serve {' '.join(self.args)} exited with {self.proc.returncode} "
                                           f"before it was ready; its log: {self.log}\n{self.log_tail()}")
                    if time.monotonic() - started > self.ready_timeout_s:
                        raise RuntimeError(f"bluevla serve {' '.join(self.args)} not ready after "
                                           f"{self.ready_timeout_s:.0f} s; its log: {self.log}")
                    try:
                        if client.get("/readyz").status_code == 200:
                            break
                    except httpx.TransportError:
                        pass  # not listening yet
                    time.sleep(0.2)
        except BaseException:
            self.stop()
            raise
        self.ready_s = time.monotonic() - started

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def log_tail(self, lines: int = 15) -> str:
        try:
            return "\n".join(self.log.read_text(errors="replace").splitlines()[-lines:])
        except OSError:
            return ""

    def stop(self) -> None:
        """SIGTERM by PID (the server drains and flushes its recorder), SIGKILL if it outlives the timeout."""
        proc, self.proc = self.proc, None
        if proc is None or proc.poll() is not None:
            return
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(self.stop_timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)


__all__ = ["ServeProcess", "free_port"]
