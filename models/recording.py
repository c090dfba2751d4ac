"""Feature recording as a wrapper around any policy: each decided frame's gate input, with what the client said
about the frame and what the server did, becomes one row for the gate toolkit (`bluevla serve --record DIR`).

The wrapper is itself a `Policy`, so the service does not know whether it records. A failed write (a full disk)
loses the row, never the client's answer; `on_error` lets the caller count it.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from typing import Any

from bluevla.models.features import FeatureRecorder
from bluevla.models.types import Decision, Frame, ModelInfo, Policy

log = logging.getLogger("bluevla.recording")


def recording_row(frame: Frame, decision: Decision) -> dict[str, Any]:
    """The metadata stored next to the hidden state (the columns of `features.META_COLUMNS`)."""
    tags, ego = frame.tags, frame.ego
    meta: dict[str, Any] = {
        "route_id": tags.route_id or "", "seed": tags.seed, "frame": tags.frame,
        "speed": ego.speed if ego else frame.speed,
        "mode": decision.mode, "gate_prob": float(decision.gate_prob), "language": decision.language,
        "branch": decision.branch, "request_id": tags.request_id, "time": time.time(),
    }
    if ego is not None:
        meta.update(x=ego.x, y=ego.y, yaw=ego.yaw, acceleration=ego.acceleration, steer=ego.steer,
                    acceleration_l2=ego.acceleration_norm)
    return {k: v for k, v in meta.items() if v is not None}


class RecordingPolicy:
    """`policy` + a FeatureRecorder. `record_all=False`: only frames whose tags ask for it (`record: true`)."""

    def __init__(self, policy: Policy, recorder: FeatureRecorder, *, record_all: bool = True,
                 on_error: Callable[[], None] | None = None):
        self.policy, self.recorder, self.record_all, self.on_error = policy, recorder, record_all, on_error
        self.frames_recorded = 0

    @property
    def threshold(self) -> float:
        return self.policy.threshold

    def info(self) -> ModelInfo:
        return self.policy.info()

    def warmup(self) -> None:
        self.policy.warmup()  # warm-up frames are not traffic: nothing recorded

    def infer(self, frame: Frame, **callbacks: Any) -> Decision:
        return self._record(frame, self.policy.infer(frame, **callbacks))

    # the batched entry points of the worker's scheduler, recorded at `finish`
    @property
    def batches_decode(self) -> bool:
        return bool(getattr(self.policy, "batches_decode", False))

    def begin(self, frames: list[Frame], **callbacks: Any) -> list:
        return self.policy.begin(frames, **callbacks)

    def decode_batch(self):
        return self.policy.decode_batch()

    def finish(self, run) -> Decision:
        return self._record(run.frame, self.policy.finish(run))

    def _record(self, frame: Frame, decision: Decision) -> Decision:
        if self.record_all or frame.tags.record:
            try:
                self.recorder.write(decision.hidden, recording_row(frame, decision))
                self.frames_recorded += 1
            except Exception:  # a full disk loses the row, not the client's answer
                log.exception("recording features for request %s failed", frame.tags.request_id)
                if self.on_error is not None:
                    self.on_error()
        return decision

    def close(self) -> None:
        self.recorder.close()
