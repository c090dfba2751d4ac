"""Baseline gates that ignore the hidden state: constant, random and kinematic (`bluevla serve --gate-kind`).

They follow the same protocol as the learned gate (`bluevla.models.gate.Gate`): `probability(hidden, ctx)` returns a
score p in [0, 1] and the frame takes the language branch iff p >= `gate.threshold`, so they are reported in
`/v1/info` and in the metrics exactly like the learned gate.

- `always` / `never`: p = 1 / p = 0 (threshold 0.5): language on every frame / on none.
- `random`: p ~ Uniform[0, 1) from a seeded generator with threshold 1 − rate, so a frame takes language with
  probability `rate` (default 0.214, BLUE's activation ratio on Bench2Drive); `serve --threshold t` means rate 1 − t.
- `speed`, `acceleration`, `steering`: a kinematic feature f of the frame (ego speed in m/s; the L2 norm of the
  3-D acceleration in m/s², as BLUE's acceleration baseline, from `ego.acceleration_xyz`, or |acceleration| when a
  client sends only the scalar; |steer| in [0, 1]) against `feature_threshold` in the feature's own units.
  p = sigmoid((f − f₀)/scale) with threshold 0.5, so p ≥ 0.5 exactly when f ≥ f₀ (or f ≤ f₀ with `below=True`)
  and p stays a probability for the gate-probability histogram. Missing ego fields count as 0 (the EgoState defaults).
  `serve --gate-kind speed --threshold 6.5` means language when the ego speed is at least 6.5 m/s.
  `bluevla gate calibrate --score speed` finds f₀ for a target activation ratio from recorded features.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from bluevla.models.gate import GateContext
from bluevla.models.types import GateInfo

BASELINE_KINDS = ("random", "speed", "acceleration", "steering", "always", "never")
KINEMATIC_KINDS = ("speed", "acceleration", "steering")
# Defaults in each feature's units, and the sigmoid's width (same units) that turns f − f₀ into p.
KINEMATIC_DEFAULTS: dict[str, dict[str, float]] = {
    "speed": {"feature_threshold": 8.0, "scale": 1.0},  # m/s
    "acceleration": {"feature_threshold": 1.0, "scale": 0.5},  # m/s², magnitude (braking counts)
    "steering": {"feature_threshold": 0.1, "scale": 0.05},  # |steer| command
}
DEFAULT_RANDOM_RATE = 0.214
FEATURE_UNITS = {"speed": "m/s", "acceleration": "m/s² (L2 norm)", "steering": "|steer|"}


def kinematic_feature(kind: str, *, speed: Any, acceleration: Any, steer: Any) -> np.ndarray:
    """The feature a kinematic gate thresholds, vectorised (also used by calibration on recorded columns)."""
    if kind == "speed":
        return np.asarray(speed, dtype=np.float64)
    if kind == "acceleration":  # a magnitude: the L2 norm when given (acceleration_magnitude), else |a|
        return np.abs(np.asarray(acceleration, dtype=np.float64))
    if kind == "steering":
        return np.abs(np.asarray(steer, dtype=np.float64))
    raise ValueError(f"unknown kinematic feature {kind!r}; known: {list(KINEMATIC_KINDS)}")


def acceleration_magnitude(columns: dict[str, np.ndarray]) -> np.ndarray:
    """Recorded frames' acceleration as the gate sees it: `acceleration_l2` where recorded, else |acceleration|
    (recordings made before the 3-D acceleration existed, or clients that send only the scalar)."""
    scalar = np.abs(np.asarray(columns["acceleration"], dtype=np.float64))
    if "acceleration_l2" not in columns:
        return scalar
    l2 = np.asarray(columns["acceleration_l2"], dtype=np.float64)
    return np.where(np.isfinite(l2), l2, scalar)


@dataclass
class ConstantGate:
    kind: str  # always | never
    threshold: float = 0.5
    sha256: str | None = None
    hidden_size: int | None = None
    untrained: bool = False

    def probability(self, hidden: np.ndarray, ctx: GateContext) -> float:
        return 1.0 if self.kind == "always" else 0.0

    def info(self) -> GateInfo:
        return _info(self, {"language": "every frame" if self.kind == "always" else "never"})


@dataclass
class RandomGate:
    rate: float = DEFAULT_RANDOM_RATE  # probability that a frame takes language
    seed: int = 0
    kind: str = "random"
    sha256: str | None = None
    hidden_size: int | None = None
    untrained: bool = False
    _rng: np.random.Generator = field(init=False, repr=False)
    _lock: threading.Lock = field(init=False, repr=False, default_factory=threading.Lock)

    def __post_init__(self) -> None:
        if not 0.0 <= self.rate <= 1.0:
            raise ValueError(f"rate: must be in [0, 1], got {self.rate}")
        self._rng = np.random.default_rng(self.seed)

    @property
    def threshold(self) -> float:
        # P(U >= 1 − rate) = rate for U ~ Uniform[0, 1); rate 0 → threshold 1, which U never reaches.
        return 1.0 - self.rate

    def probability(self, hidden: np.ndarray, ctx: GateContext) -> float:
        with self._lock:  # the generator is shared by concurrent requests
            return float(self._rng.random())

    def info(self) -> GateInfo:
        return _info(self, {"rate": self.rate, "seed": self.seed})


@dataclass
class KinematicGate:
    kind: str  # speed | acceleration | steering
    feature_threshold: float  # f₀ in the feature's units
    scale: float  # sigmoid width, feature units
    below: bool = False  # language when f <= f₀ instead of f >= f₀
    threshold: float = 0.5
    sha256: str | None = None
    hidden_size: int | None = None
    untrained: bool = False

    def __post_init__(self) -> None:
        if self.kind not in KINEMATIC_KINDS:
            raise ValueError(f"unknown kinematic gate {self.kind!r}; known: {list(KINEMATIC_KINDS)}")
        if not (math.isfinite(self.feature_threshold) and self.scale > 0):
            raise ValueError(f"{self.kind} gate: feature_threshold must be finite and scale > 0")

    def feature(self, ctx: GateContext) -> float:
        ego = ctx.ego
        speed = ego.speed if ego is not None else ctx.speed
        acceleration = ego.acceleration_norm if ego is not None else 0.0
        steer = ego.steer if ego is not None else 0.0
        return float(kinematic_feature(self.kind, speed=speed, acceleration=acceleration, steer=steer))

    def probability(self, hidden: np.ndarray, ctx: GateContext) -> float:
        margin = self.feature(ctx) - self.feature_threshold
        if self.below:
            margin = -margin
        if margin == 0.0:
            return 0.5  # on the threshold: language, as f >= f₀ says
        z = margin / self.scale
        return 1.0 / (1.0 + math.exp(-z)) if z > -700 else 0.0

    def info(self) -> GateInfo:
        rule = f"{self.kind} {'<=' if self.below else '>='} {self.feature_threshold} {FEATURE_UNITS[self.kind]}"
        return _info(self, {"feature_threshold": self.feature_threshold, "scale": self.scale, "rule": rule})


def _info(gate: Any, extra: dict[str, Any]) -> GateInfo:
    return GateInfo(kind=gate.kind, threshold=gate.threshold, source={"type": "baseline", **extra})


def make_baseline_gate(kind: str, **params: Any) -> Any:
    """A baseline gate by kind. Params: random: rate (or threshold t, meaning rate 1 − t), seed;
    speed/acceleration/steering: feature_threshold (alias threshold, in the feature's units), scale, below;
    always/never: none. None values count as not given; unknown params are refused."""
    if kind not in BASELINE_KINDS:
        raise ValueError(f"--gate-kind: unknown baseline {kind!r}; known: mlp, {', '.join(BASELINE_KINDS)}")
    params = {k: v for k, v in params.items() if v is not None}
    if kind in ("always", "never"):
        _refuse_unknown(kind, params, set())
        return ConstantGate(kind=kind)
    if kind == "random":
        if "p" in params:
            params["rate"] = params.pop("p")
        if "threshold" in params:  # the serving rule p >= t with p ~ U[0, 1): language at rate 1 − t
            if "rate" in params:
                raise ValueError("random gate: give rate or threshold, not both")
            params["rate"] = 1.0 - float(params.pop("threshold"))
        _refuse_unknown(kind, params, {"rate", "seed"})
        return RandomGate(rate=float(params.get("rate", DEFAULT_RANDOM_RATE)), seed=int(params.get("seed", 0)))
    if "threshold" in params:
        params["feature_threshold"] = params.pop("threshold")
    params.pop("seed", None)  # deterministic: a seed changes nothing
    _refuse_unknown(kind, params, {"feature_threshold", "scale", "below"})
    defaults = KINEMATIC_DEFAULTS[kind]
    return KinematicGate(
        kind=kind,
        feature_threshold=float(params.get("feature_threshold", defaults["feature_threshold"])),
        scale=float(params.get("scale", defaults["scale"])),
        below=bool(params.get("below", False)),
    )


def _refuse_unknown(kind: str, params: dict[str, Any], known: set[str]) -> None:
    unknown = sorted(set(params) - known - {"seed"})
    if unknown:
        raise ValueError(f"{kind} gate: unknown parameters {unknown}; it takes {sorted(known) or 'none'}")


__all__ = [
    "BASELINE_KINDS",
    "ConstantGate",
    "KinematicGate",
    "RandomGate",
    "acceleration_magnitude",
    "kinematic_feature",
    "make_baseline_gate",
]
