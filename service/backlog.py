"""How long the work already accepted will take: measured per-branch service times, so Retry-After and the
deadline check at admission are estimates from the real backlog instead of a constant."""

from __future__ import annotations

import math
import threading

_ALPHA = 0.2  # EWMA weight of the newest frame: follows a load change within ~10 frames, ignores one outlier


class ServiceTimes:
    """Exponentially weighted service seconds per branch, and the share of gate-mode frames that took language."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._seconds: dict[str, float] = {}  # branch → EWMA seconds
        self._language_share = 0.0  # of gate-mode frames

    def observe(self, mode: str, language: bool, seconds: float) -> None:
        with self._lock:
            branch = "language" if language else "direct"
            old = self._seconds.get(branch)
            self._seconds[branch] = seconds if old is None else old + _ALPHA * (seconds - old)
            if mode == "gate":
                self._language_share += _ALPHA * (float(language) - self._language_share)

    @property
    def measured(self) -> bool:
        with self._lock:
            return bool(self._seconds)

    def estimate(self, mode: str) -> float:
        """Expected seconds for a frame of `mode`; a branch not seen yet borrows the other's time."""
        with self._lock:
            if not self._seconds:
                return 0.0
            language = self._seconds.get("language", self._seconds.get("direct", 0.0))
            direct = self._seconds.get("direct", language)
            if mode == "language":
                return language
            if mode == "direct":
                return direct
            return self._language_share * language + (1.0 - self._language_share) * direct


def retry_after_s(backlog_s: float, measured: bool, fallback_s: int) -> int:
    """Retry-After in whole seconds: the time the accepted backlog needs, at least 1; the configured fallback
    until a frame has been measured."""
    if not measured:
        return fallback_s
    return max(1, math.ceil(backlog_s))
