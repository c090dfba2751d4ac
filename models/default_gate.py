"""The embedded default gate: an MLP of BLUE's shape with seeded random weights, honestly reported as untrained.

Its threshold is the 80th percentile of its probabilities on deterministic synthetic front-camera frames, so
about 20% of such frames take language (the paper's trained gate: 21.4% on Bench2Drive). An untrained gate's
probabilities shift with image statistics: on highway-env's flat top-down renders every frame lands on one side
(measured: p 0.500–0.506 there vs 0.435–0.473 on camera-style frames, threshold 0.482, so all go to language).
Recalibrate on recorded traffic with `bluevla gate calibrate`; train a real one with `bluevla gate train`.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
from pathlib import Path

import numpy as np
import torch

from bluevla.models.gate import OnnxGate, load_onnx_gate, save_gate_file
from bluevla.models.gate_mlp import GateMLP, check_parity, mlp_onnx_bytes
from bluevla.models.types import Frame, GateInfo

TARGET_ACTIVATION = 0.20
CALIBRATION_SEED = 1234
CALIBRATION_VERSION = 2  # bump when the calibration recipe changes: old cache entries are then ignored


def default_gate_module(hidden_size: int, seed: int = 0) -> GateMLP:
    torch.manual_seed(10_000 + seed)
    return GateMLP(input_dim=hidden_size).eval()


class _NoGate:
    """Stands in while the default gate is being calibrated: never asks for language."""

    kind, threshold, sha256, hidden_size, untrained = "none", 1.0, None, None, True

    def probability(self, hidden, ctx) -> float:
        return 0.0

    def info(self) -> GateInfo:
        return GateInfo(kind=self.kind, threshold=self.threshold, untrained=True)


def calibration_frames(n_frames: int) -> list:
    from bluevla.clients.synthetic import synthetic_frames

    return synthetic_frames(n_frames, seed=CALIBRATION_SEED)


def calibration_hidden_states(model, n_frames: int, frames: list | None = None) -> np.ndarray:
    """(n, d) gate inputs of `model` on the synthetic calibration frames (direct mode: one prefill each)."""
    from bluevla.models.policy import Policy

    policy = Policy(model, _NoGate())
    frames = frames if frames is not None else calibration_frames(n_frames)
    return np.stack([policy.infer(Frame(f.image, f.speed, f.target_points, mode="direct")).hidden for f in frames])


def build_default_gate(hidden: np.ndarray, *, seed: int = 0, cache_dir: str | Path | None = None,
                       frames_source: dict | None = None) -> OnnxGate:
    """The seeded MLP as a checked ONNX file, threshold at the (1 − 20%) quantile of its p on `hidden`.
    `frames_source` says where the calibration frames came from (default: the synthetic frames)."""
    module = default_gate_module(hidden.shape[1], seed)
    with torch.no_grad():
        probs = module(torch.from_numpy(hidden.astype(np.float32))).numpy()
    threshold = float(np.quantile(probs, 1.0 - TARGET_ACTIVATION))
    source = {
        "kind": "embedded-default",
        "untrained": True,
        "seed": seed,
        "calibration": {"frames": len(hidden), "target_activation": TARGET_ACTIVATION,
                        **(frames_source or {"synthetic_seed": CALIBRATION_SEED}),
                        "hidden_sha256": hashlib.sha256(hidden.astype(np.float32).tobytes()).hexdigest()},
    }
    directory = Path(cache_dir) if cache_dir else Path(tempfile.mkdtemp(prefix="bluevla-gate-"))
    out = directory / "default_gate.onnx"
    blob = mlp_onnx_bytes(module)
    diff = check_parity(module, blob, hidden, threshold)
    save_gate_file(out, blob, {"format": "bluevla-gate/1", "kind": "mlp", "hidden_size": module.input_dim,
                               "threshold": threshold, "untrained": True, "parity_max_abs_diff": diff,
                               "source": source})
    return load_onnx_gate(out)


def cache_root() -> Path:
    """Where built default gates are kept between starts: $BLUEVLA_CACHE_DIR, else ~/.cache/bluevla."""
    return Path(os.environ.get("BLUEVLA_CACHE_DIR") or Path.home() / ".cache" / "bluevla")


def backbone_fingerprint(model) -> str:
    """Identifies a backbone's weights cheaply: config, tokenizer and a few tensors from each part."""
    digest = hashlib.sha256(model.cfg.to_json().encode())
    digest.update(model.tokenizer.to_str().encode())
    for tensor in (model.action_queries, model.vlm.lm_head.weight[:4], model.path_head[0].weight,
                   next(model.vlm.model.vision_tower.parameters()).flatten()[:4096]):
        digest.update(tensor.detach().float().cpu().contiguous().numpy().tobytes())
    return digest.hexdigest()


SHIPPED_GATE_FILE = "default_gate.onnx"  # beside a trained backbone's weights: calibrated at training time


def default_gate(model, *, seed: int = 0, n_frames: int = 16) -> OnnxGate:
    """The default gate for `model`: the one shipped beside its weights (threshold calibrated on its own simulator
    frames when it was trained), else built and cached here (calibration on synthetic frames costs one prefill per
    frame: seconds on `tiny`, minutes on `simlingo-1b`)."""
    source_dir = getattr(model, "source_dir", None)
    if seed == 0 and source_dir is not None and (Path(source_dir) / SHIPPED_GATE_FILE).is_file():
        return load_onnx_gate(Path(source_dir) / SHIPPED_GATE_FILE)
    frames = calibration_frames(n_frames)
    digest = hashlib.sha256()  # the calibration input itself is part of the key: change the frames, lose the entry
    for f in frames:
        digest.update(f.image.tobytes() + f.target_points.tobytes() + np.float64(f.speed).tobytes())
    key = hashlib.sha256(
        f"{backbone_fingerprint(model)}:{seed}:{digest.hexdigest()}:{CALIBRATION_VERSION}".encode()
    ).hexdigest()[:20]
    directory = cache_root() / "default-gate" / key
    cached = directory / "default_gate.onnx"
    if cached.is_file():
        try:
            return load_onnx_gate(cached)
        except ValueError:
            pass  # a damaged entry is rebuilt below
    hidden = calibration_hidden_states(model, n_frames, frames)
    try:
        directory.mkdir(parents=True, exist_ok=True)
    except OSError:
        directory = Path(tempfile.mkdtemp(prefix="bluevla-gate-"))  # read-only home: no cache, still works
    return build_default_gate(hidden, seed=seed, cache_dir=directory)
