"""The embedded default gate: an MLP of BLUE's shape with seeded random weights, honestly reported as untrained.

Its threshold is the 80th percentile of its probabilities on deterministic synthetic road frames, so about 20%
of such frames take language (the paper's trained gate: 21.4% on Bench2Drive). Recalibrate it on real traffic
with `bluevla gate calibrate`; train a real one with `bluevla gate train`.
"""

from __future__ import annotations

import hashlib
import tempfile
from pathlib import Path

import numpy as np
import torch

from .gate import OnnxGate, load_onnx_gate
from .gate_export import GateMLP, export_gate

TARGET_ACTIVATION = 0.20
CALIBRATION_SEED = 1234


def default_gate_module(hidden_size: int, seed: int = 0) -> GateMLP:
    torch.manual_seed(10_000 + seed)
    return GateMLP(input_dim=hidden_size).eval()


class _NoGate:
    """Stands in while the default gate is being calibrated: never asks for language."""

    kind, threshold, sha256, hidden_size, untrained = "none", 1.0, None, None, True

    def probability(self, hidden, ctx) -> float:
        return 0.0

    def info(self) -> dict:
        return {"kind": self.kind}


def calibration_hidden_states(model, n_frames: int) -> np.ndarray:
    """(n, d) gate inputs of `model` on synthetic frames (direct mode: one prefill each, no text)."""
    from .policy import Policy
    from .synthetic import synthetic_frames

    policy = Policy(model, _NoGate())
    frames = synthetic_frames(n_frames, seed=CALIBRATION_SEED)
    return np.stack([policy.infer(f.image, f.speed, f.target_points, mode="direct").hidden for f in frames])


def build_default_gate(hidden: np.ndarray, *, seed: int = 0, cache_dir: str | Path | None = None) -> OnnxGate:
    """Export the seeded MLP through the checked ONNX path, threshold at the (1 − 20%) quantile of `hidden`."""
    module = default_gate_module(hidden.shape[1], seed)
    with torch.no_grad():
        probs = module(torch.from_numpy(hidden.astype(np.float32))).numpy()
    threshold = float(np.quantile(probs, 1.0 - TARGET_ACTIVATION))
    source = {
        "kind": "embedded-default",
        "untrained": True,
        "seed": seed,
        "calibration": {"frames": len(hidden), "target_activation": TARGET_ACTIVATION,
                        "synthetic_seed": CALIBRATION_SEED,
                        "hidden_sha256": hashlib.sha256(hidden.astype(np.float32).tobytes()).hexdigest()},
    }
    directory = Path(cache_dir) if cache_dir else Path(tempfile.mkdtemp(prefix="bluevla-gate-"))
    out = directory / "default_gate.onnx"
    export_gate(module, out, threshold=threshold, source=source, check_inputs=hidden, extra={"untrained": True})
    return load_onnx_gate(out)
