"""Shutdown that loses no accepted work. On the first SIGTERM (or SIGINT) the server stops admitting (readyz and
new frames answer 503 with Retry-After), lets the worker finish what is queued and running for up to
`--drain-timeout-s`, fails what is left with a JSON 503, lets each WebSocket send its last reply and close with
1001, and only then lets uvicorn close the listener and run the lifespan shutdown. The signal counts as handled,
so the process exits 0; a second signal falls back to uvicorn's own hurried exit."""

from __future__ import annotations

import asyncio
import logging
import signal
import time
from types import FrameType
from typing import Any

import uvicorn

log = logging.getLogger("bluevla.drain")
_POLL_S = 0.05
_CANCEL_GRACE_S = 5.0  # a cancelled frame stops at the policy's next stage or token: well under this
_WS_CLOSE_GRACE_S = 5.0  # for sessions to send their last reply and the 1001 close


async def _until(predicate: Any, deadline: float) -> bool:
    while not predicate():
        if time.monotonic() >= deadline:
            return False
        await asyncio.sleep(_POLL_S)
    return True


async def drain(state: Any, timeout_s: float) -> dict[str, Any]:
    """Drain `state` (the app's ServiceState): returns what happened, for the log and the tests."""
    started = time.monotonic()
    state.begin_drain()
    worker = state.worker
    finished = worker is None or await _until(worker.idle, started + timeout_s)
    failed = 0
    if not finished:
        failed = worker.fail_pending()
        await _until(worker.idle, time.monotonic() + _CANCEL_GRACE_S)
    closed = await _until(lambda: state.ws_sessions == 0, time.monotonic() + _WS_CLOSE_GRACE_S)
    report = {"seconds": round(time.monotonic() - started, 3), "finished": finished, "failed": failed,
              "websockets_left": 0 if closed else state.ws_sessions}
    log.info("drained in %.1f s: %s", report["seconds"], report)
    return report


class DrainingServer(uvicorn.Server):
    """uvicorn's server with a drain in front of its own shutdown."""

    def __init__(self, config: uvicorn.Config, state: Any, drain_timeout_s: float):
        super().__init__(config)
        self.state = state  # the app's ServiceState
        self.drain_timeout_s = drain_timeout_s
        self._loop: asyncio.AbstractEventLoop | None = None
        self._drain_task: asyncio.Task | None = None

    async def startup(self, sockets: Any = None) -> None:
        self._loop = asyncio.get_running_loop()
        await super().startup(sockets)

    def handle_exit(self, sig: int, frame: FrameType | None) -> None:
        if sig not in (signal.SIGTERM, signal.SIGINT) or self._drain_task is not None or self.should_exit:
            super().handle_exit(sig, frame)  # a second signal: uvicorn hurries (and re-raises it at exit)
            return
        if self._loop is None:  # not serving yet: nothing was accepted, nothing to drain
            self.should_exit = True
            return
        # Not appended to uvicorn's captured signals: the signal is handled here, so the exit code is 0.
        # Python runs signal handlers on the main thread, which runs the loop; still go through the loop.
        self._loop.call_soon_threadsafe(self._start_drain)

    def _start_drain(self) -> None:
        if self._drain_task is None:
            self._drain_task = asyncio.ensure_future(self._drain_then_exit())

    async def _drain_then_exit(self) -> None:
        try:
            await drain(self.state, self.drain_timeout_s)
        except Exception:  # a drain that fails must still let the server stop
            log.exception("drain failed")
        finally:
            self.should_exit = True
