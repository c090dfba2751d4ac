"""Plain data that crosses stage boundaries: what one frame asks for and what the policy decides."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

Mode = Literal["gate", "language", "direct"]
MODES: tuple[str, ...] = ("gate", "language", "direct")
STAGES: tuple[str, ...] = ("preprocess", "vision", "prefill", "gate", "decode_language", "decode_action")


@dataclass(frozen=True)
class EgoState:
    """The ego vehicle's state as the client reports it (for kinematic baseline gates and recording)."""

    x: float = 0.0  # world metres
    y: float = 0.0
    yaw: float = 0.0  # radians
    speed: float = 0.0  # m/s
    acceleration: float = 0.0  # m/s²
    steer: float = 0.0  # last applied steering command, [-1, 1]


@dataclass(frozen=True)
class Decision:
    """One frame's result. Arrays are float32, ego frame, metres (x forward, y left)."""

    route: np.ndarray  # (20, 2) path points ~1 m apart
    speed_wps: np.ndarray  # (10, 2) positions at 0.25 s steps up to 2.5 s
    text: str | None  # generated commentary; None when the direct branch ran
    gate_prob: float  # gate probability p (computed in every mode)
    language: bool  # whether the language branch ran
    mode: str  # the mode asked for: gate | language | direct
    hidden: np.ndarray  # (d,) final hidden state at the last prompt token: the gate's input
    timings: dict[str, float]  # ms per stage (STAGES) and "total"
    generated_tokens: int = 0
    ttft_ms: float | None = None  # request start → first generated token
    inter_token_ms: tuple[float, ...] = field(default_factory=tuple)  # gaps between generated tokens
    strategy: str = "fused"  # fused | reference


class Cancelled(Exception):
    """Raised inside `Policy.infer` when the caller's `cancelled()` turns true (client went away)."""


def raise_if_cancelled(cancelled: Callable[[], bool] | None) -> None:
    """Polled between stages and tokens: the caller's `cancelled()` turning true stops the frame."""
    if cancelled is not None and cancelled():
        raise Cancelled()
