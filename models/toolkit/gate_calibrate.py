"""Threshold calibration: the gate threshold that gives a target language-activation ratio on recorded frames.

This is a serving convenience, not BLUE's method: the method fixes θ = 0.66 (`DEFAULT_THRESHOLD`, the released
gate's `recommended_threshold`; on NAVSIM the paper selects θ on a held-out 10 %, which `bluevla gate train
--val-fraction 0.1 --choose-threshold f1` does). Calibration picks a threshold for a wanted share of language
frames on your own traffic (an untrained or foreign gate, a latency budget), or matches a baseline gate's ratio to
the learned one's for a comparison at equal cost.

Scores come from recorded features (`FeatureRecorder` directories): the gate probability recorded at serving
time, the probability recomputed from the recorded hidden states through a given ONNX gate, or a kinematic
feature (for the speed / acceleration / steering baselines, in that feature's units). The activation ratio at
threshold t is the fraction of frames with score >= t, matching the serving rule.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from bluevla.models.features import load_hidden_states, read_features
from bluevla.models.gate_baselines import KINEMATIC_KINDS, acceleration_magnitude, kinematic_feature

SCORES = ("gate_prob", *KINEMATIC_KINDS)


@dataclass(frozen=True)
class Calibration:
    score: str  # gate_prob | speed | acceleration | steering
    n_frames: int
    target_ratio: float
    threshold: float  # language iff score >= threshold
    achieved_ratio: float  # fraction of frames at or over `threshold`
    table: list[tuple[float, float]]  # (threshold, activation ratio), thresholds ascending

    def to_dict(self) -> dict[str, Any]:
        return {
            "score": self.score,
            "n_frames": self.n_frames,
            "target_ratio": self.target_ratio,
            "threshold": self.threshold,
            "achieved_ratio": self.achieved_ratio,
            "table": [{"threshold": t, "activation_ratio": r} for t, r in self.table],
        }


def activation_ratio(scores: np.ndarray, threshold: float) -> float:
    return float(np.mean(np.asarray(scores) >= threshold)) if len(scores) else float("nan")


def threshold_for_ratio(scores: np.ndarray, target_ratio: float) -> float:
    """A threshold t whose activation ratio mean(scores >= t) is the achievable one nearest `target_ratio`.

    Without ties that is within 1/(2N) of the target. t sits halfway between the last score taken and the
    next lower one, so tiny numeric differences (ONNX Runtime vs torch, ~1e-7) do not change a decision.
    """
    if not 0.0 <= target_ratio <= 1.0:
        raise ValueError(f"--target-ratio: must be in [0, 1], got {target_ratio}")
    values = np.asarray(scores, dtype=np.float64)
    values = values[np.isfinite(values)]
    if len(values) == 0:
        raise ValueError("calibration: no finite scores to calibrate on")
    distinct = np.unique(values)[::-1]  # descending
    counts = np.searchsorted(np.sort(values), distinct, side="left")  # number of scores < each distinct value
    taken = len(values) - counts  # frames at or over each distinct value (increasing)
    ratios = np.r_[0.0, taken / len(values)]  # option 0: threshold above every score
    k = int(np.argmin(np.abs(ratios - target_ratio)))  # first (highest threshold) among equally near
    if k == 0:
        return float(np.nextafter(distinct[0], np.inf))
    if k == len(distinct):
        return float(distinct[-1])
    return float((distinct[k - 1] + distinct[k]) / 2.0)


def calibrate(scores: np.ndarray, target_ratio: float, *, score: str = "gate_prob",
              grid: np.ndarray | None = None) -> Calibration:
    values = np.asarray(scores, dtype=np.float64)
    values = values[np.isfinite(values)]
    threshold = threshold_for_ratio(values, target_ratio)
    if grid is None:
        grid = np.round(np.linspace(0.0, 1.0, 21), 2) if score == "gate_prob" else np.linspace(
            values.min(), values.max(), 21
        )
    points = sorted({float(t) for t in grid} | {threshold})
    table = [(t, activation_ratio(values, t)) for t in points]
    return Calibration(score, len(values), target_ratio, threshold, activation_ratio(values, threshold), table)


def load_scores(path: str | Path, *, score: str = "gate_prob", gate: str | Path | None = None) -> np.ndarray:
    """Per-frame scores from a features directory (or an .npz with `gate_prob` / `hidden`)."""
    if score not in SCORES:
        raise ValueError(f"--score: unknown {score!r}; known: {list(SCORES)}")
    path = Path(path)
    if gate is not None:  # recompute p from the hidden states through this gate
        if score != "gate_prob":
            raise ValueError("--gate recomputes gate probabilities; it cannot be combined with a kinematic --score")
        from bluevla.models.gate import load_onnx_gate

        onnx_gate = load_onnx_gate(gate)
        hidden = load_hidden_states(path)
        if hidden.shape[1] != onnx_gate.hidden_size:
            raise ValueError(f"{path}: hidden size {hidden.shape[1]} != gate {gate} input {onnx_gate.hidden_size}")
        return np.concatenate([onnx_gate.probabilities(hidden[i : i + 4096]) for i in range(0, len(hidden), 4096)])
    if path.suffix == ".npz":
        with np.load(path, allow_pickle=False) as data:
            if score not in data:
                raise ValueError(f"{path}: no '{score}' array (has {sorted(data.files)})")
            return np.asarray(data[score], dtype=np.float64)
    columns = read_features(path).columns
    if score == "gate_prob":
        return columns["gate_prob"]
    return kinematic_feature(score, speed=columns["speed"], acceleration=acceleration_magnitude(columns),
                             steer=columns["steer"])


def format_table(result: Calibration) -> str:
    lines = [f"{'threshold':>12}  activation ratio"]
    for t, r in result.table:
        mark = "  <- chosen" if t == result.threshold else ""
        lines.append(f"{t:12.6g}  {r:16.4f}{mark}")
    return "\n".join(lines)
