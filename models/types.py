"""The seam between the model and everything that calls it: typed, frozen inputs and outputs, and the `Policy`
protocol the service depends on. numpy only (no torch), so the service can import it without loading a model.

Validation happens once, at the wire (`bluevla.clients.protocol.parse_observation`); a `Frame` built by hand
(using bluevla as a library) gets one cheap guard in `__post_init__`, and the model trusts it after that.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any, Protocol

import numpy as np

from bluevla.clients.protocol import MAX_IMAGE_SIDE, MODES, Branch, Mode, branch_name

__all__ = ["MODES", "STAGES", "Branch", "Mode", "branch_name", "EgoState", "FrameTags", "Frame", "StageTimings",
           "Decision", "GateInfo", "ModelInfo", "Policy", "Cancelled", "raise_if_cancelled"]

STAGES: tuple[str, ...] = ("preprocess", "vision", "prefill", "gate", "decode_language", "decode_action")


@dataclass(frozen=True)
class EgoState:
    """The ego vehicle's state as the client reports it (for kinematic baseline gates and recording)."""

    x: float = 0.0  # world metres
    y: float = 0.0
    yaw: float = 0.0  # radians
    speed: float = 0.0  # m/s
    acceleration: float = 0.0  # m/s², signed, along the heading
    steer: float = 0.0  # last applied steering command, [-1, 1]
    acceleration_xyz: tuple[float, float, float] | None = None  # m/s², ego frame (x fwd, y left, z up), no gravity

    @property
    def acceleration_norm(self) -> float:
        """What the acceleration gate thresholds: the L2 norm of the 3-D acceleration (BLUE's baseline), or
        |acceleration| when the client sent only the scalar."""
        if self.acceleration_xyz is not None:
            return math.sqrt(sum(a * a for a in self.acceleration_xyz))
        return abs(self.acceleration)


@dataclass(frozen=True)
class FrameTags:
    """Where a frame comes from, as the client says. The model ignores it; feature recording stores it."""

    request_id: str = ""
    route_id: str | None = None
    seed: int | None = None
    frame: int | None = None  # frame index within the route, as the client counts
    record: bool = False  # the client asked for this frame to be recorded


@dataclass(frozen=True)
class Frame:
    """One camera frame and what the model needs besides it."""

    image: np.ndarray | bytes  # (H, W, 3) uint8 RGB, or JPEG/PNG bytes (decoded in preprocessing)
    speed: float  # m/s
    target_points: np.ndarray  # (2, 2) float32, ego frame metres (x forward, y left)
    mode: Mode = "gate"
    ego: EgoState | None = None
    tags: FrameTags = field(default_factory=FrameTags)

    def __post_init__(self) -> None:
        if isinstance(self.image, np.ndarray):
            shape = self.image.shape
            if self.image.dtype != np.uint8 or self.image.ndim != 3 or shape[2] != 3:
                raise ValueError(f"image: expected a uint8 (H, W, 3) array, got {self.image.dtype} {shape}")
            if not (1 <= shape[0] <= MAX_IMAGE_SIDE and 1 <= shape[1] <= MAX_IMAGE_SIDE):
                raise ValueError(f"image: size {shape[1]}×{shape[0]} is outside 1…{MAX_IMAGE_SIDE} px")
        elif not isinstance(self.image, (bytes, bytearray, memoryview)):
            raise ValueError(f"image: expected a uint8 array or encoded bytes, got {type(self.image).__name__}")
        if isinstance(self.speed, bool) or not isinstance(self.speed, (int, float, np.floating, np.integer)):
            raise ValueError(f"speed: expected a number, got {type(self.speed).__name__}")
        if not math.isfinite(float(self.speed)):
            raise ValueError(f"speed: must be finite, got {self.speed}")
        points = np.asarray(self.target_points)
        if points.shape != (2, 2) or points.dtype.kind not in "fiu" or not np.all(np.isfinite(points)):
            raise ValueError("target_points: expected a finite float array of shape (2, 2)")
        if self.mode not in MODES:
            raise ValueError(f"mode: must be one of {list(MODES)}, got {self.mode!r}")
        object.__setattr__(self, "speed", float(self.speed))
        object.__setattr__(self, "target_points", points.astype(np.float32, copy=False))


@dataclass(frozen=True)
class StageTimings:
    """Milliseconds per stage of one frame (STAGES) and in all; a stage that did not run is 0."""

    preprocess: float = 0.0
    vision: float = 0.0
    prefill: float = 0.0
    gate: float = 0.0
    decode_language: float = 0.0
    decode_action: float = 0.0
    total: float = 0.0

    def as_dict(self) -> dict[str, float]:
        return asdict(self)


@dataclass(frozen=True)
class Decision:
    """One frame's result. Arrays are float32, ego frame, metres (x forward, y left)."""

    route: np.ndarray  # (20, 2) path points ~1 m apart
    speed_wps: np.ndarray  # (10, 2) positions at 0.25 s steps up to 2.5 s
    text: str | None  # generated commentary; None when the direct branch ran
    gate_prob: float  # gate probability p (computed in every mode)
    branch: Branch  # the branch that ran
    mode: Mode  # the mode asked for
    hidden: np.ndarray  # (d,) final hidden state at the last prompt token: the gate's input
    timings: StageTimings
    generated_tokens: int = 0
    ttft_ms: float | None = None  # request start → first generated token
    inter_token_ms: tuple[float, ...] = ()  # gaps between generated tokens

    @property
    def language(self) -> bool:
        return self.branch == "language"


@dataclass(frozen=True)
class GateInfo:
    """What a gate says about itself (`/v1/info`, the model-info metric)."""

    kind: str  # mlp | always | never | random | speed | acceleration | steering | complexity …
    threshold: float
    sha256: str | None = None  # of the ONNX file; None for baseline gates
    hidden_size: int | None = None  # None: the gate ignores the hidden state
    untrained: bool = False
    provider: str | None = None  # ONNX Runtime execution provider
    source: dict[str, Any] = field(default_factory=dict)  # where the gate came from (import, training, seed …)


@dataclass(frozen=True)
class ModelInfo:
    """What is being served: backbone preset and sizes, the gate, limits of one frame."""

    backbone: str  # preset name or the directory's config name
    seed: int
    device: str
    strategy: str  # fused | reference
    hidden_size: int  # d, the gate's input size
    parameters: int
    vision: dict[str, int]  # hidden_size, num_layers, tile, patch
    language: dict[str, int]  # num_layers, vocab_size, intermediate_size
    num_image_tokens: int  # for a frame of `image_size`
    image_size: tuple[int, int]  # (H, W) of the camera frame the backbone expects
    max_new_tokens: int
    gate: GateInfo
    version: str
    dtype: str = "float32"  # the backbone's weights and activations
    camera_view: str = "world"  # the simulator view it was trained on (BackboneConfig.camera_view)

    @property
    def threshold(self) -> float:
        return self.gate.threshold

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out["image_size"] = list(self.image_size)
        out["threshold"] = self.threshold
        return out


OnGate = Callable[[float, bool], None]  # (p, language) once the gate has decided
OnToken = Callable[[str], None]  # each text piece as it is generated


class Policy(Protocol):
    """What the service needs from a model. `infer` is synchronous; one worker thread owns a policy."""

    @property
    def threshold(self) -> float: ...

    def info(self) -> ModelInfo: ...

    def warmup(self) -> None: ...

    def infer(self, frame: Frame, *, on_gate: OnGate | None = None, on_token: OnToken | None = None,
              cancelled: Callable[[], bool] | None = None) -> Decision: ...


class Cancelled(Exception):
    """Raised inside `Policy.infer` when the caller's `cancelled()` turns true (client went away)."""


def raise_if_cancelled(cancelled: Callable[[], bool] | None) -> None:
    """Polled between stages and tokens: the caller's `cancelled()` turning true stops the frame."""
    if cancelled is not None and cancelled():
        raise Cancelled()
