"""The gate MLP (BLUE's shape) and its one export path to ONNX, checked against torch before it is kept.

Every gate that reaches the service (imported, trained, the embedded default) goes through `export_gate`,
so every `.onnx` on disk has passed the same parity check and carries the same metadata JSON beside it.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
import tempfile
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

ONNX_INPUT = "hidden"  # [B, d] float32
ONNX_OUTPUT = "prob"  # [B] float32
PARITY_ATOL = 1e-5


class GateMLP(nn.Module):
    """Linear(d,128) → ReLU → Dropout(0.5) → Linear(128,1) → sigmoid; parameter names match BLUE's release."""

    def __init__(self, input_dim: int = 896, hidden_dim: int = 128, dropout: float = 0.5):
        super().__init__()
        self.input_dim, self.hidden_dim, self.dropout = input_dim, hidden_dim, dropout
        self.classifier = nn.Sequential(
            nn.Linear(input_dim, hidden_dim), nn.ReLU(), nn.Dropout(dropout), nn.Linear(hidden_dim, 1)
        )

    def logits(self, hidden: torch.Tensor) -> torch.Tensor:
        return self.classifier(hidden).squeeze(-1)  # (B,)

    def forward(self, hidden: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.logits(hidden))  # (B,) probabilities


def sha256_file(path: str | Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def metadata_path(onnx_path: str | Path) -> Path:
    """GATE.onnx → GATE.json."""
    return Path(onnx_path).with_suffix(".json")


def _onnx_bytes(module: GateMLP) -> bytes:
    example = torch.zeros(2, module.input_dim)
    with tempfile.TemporaryDirectory() as tmp, _quiet_exporter():
        out = Path(tmp) / "gate.onnx"
        torch.onnx.export(
            module,
            (example,),
            str(out),
            input_names=[ONNX_INPUT],
            output_names=[ONNX_OUTPUT],
            dynamic_shapes={"hidden": {0: torch.export.Dim("batch", min=1, max=65536)}},
            external_data=False,  # one self-contained file: its sha256 identifies the gate
            dynamo=True,
            verbose=False,
        )
        return out.read_bytes()


@contextlib.contextmanager
def _quiet_exporter():
    """The dynamo exporter logs optional-op registrations (torchvision is absent by design) and deprecations."""
    logger = logging.getLogger("torch.onnx")
    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", FutureWarning)
            warnings.simplefilter("ignore", DeprecationWarning)
            yield
    finally:
        logger.setLevel(level)


def check_parity(module: GateMLP, onnx_bytes: bytes, inputs: np.ndarray, threshold: float) -> float:
    """Max |ORT − torch| over `inputs` (N, d); raises ValueError when over tolerance or a decision flips."""
    import onnxruntime as ort

    session = ort.InferenceSession(onnx_bytes, providers=["CPUExecutionProvider"])
    x = np.ascontiguousarray(inputs, dtype=np.float32)
    got = session.run([ONNX_OUTPUT], {ONNX_INPUT: x})[0]
    with torch.no_grad():
        want = module(torch.from_numpy(x)).numpy()
    if got.shape != want.shape:
        raise ValueError(f"gate export: ONNX output shape {got.shape} != torch {want.shape}")
    diff = float(np.max(np.abs(got - want))) if len(x) else 0.0
    if not diff <= PARITY_ATOL:
        raise ValueError(f"gate export: ONNX Runtime differs from torch by {diff:.3g} (> {PARITY_ATOL})")
    # A decision may only flip where torch itself sits within tolerance of the threshold.
    flips = (got >= threshold) != (want >= threshold)
    if np.any(flips & (np.abs(want - threshold) > PARITY_ATOL)):
        raise ValueError("gate export: ONNX Runtime and torch disagree on a language decision")
    return diff


def export_gate(
    module: GateMLP,
    out_path: str | Path,
    *,
    threshold: float,
    source: dict[str, Any],
    check_inputs: np.ndarray | None = None,
    seed: int = 0,
    extra: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Export `module` to OUT.onnx + OUT.json after checking ORT against torch; nothing is written on failure."""
    if not 0.0 <= threshold <= 1.0:
        raise ValueError(f"threshold must be in [0, 1], got {threshold}")
    module = module.eval()
    blob = _onnx_bytes(module)
    rng = np.random.default_rng(seed)
    probes = [rng.standard_normal((64, module.input_dim)).astype(np.float32)]
    probes.append(probes[0] * 10.0)  # saturating inputs too
    if check_inputs is not None:
        given = np.asarray(check_inputs, dtype=np.float32).reshape(-1, module.input_dim)
        probes.append(given)
    max_diff = max(check_parity(module, blob, p, threshold) for p in probes)

    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    meta = {
        "format": "bluevla-gate/1",
        "kind": "mlp",
        "hidden_size": module.input_dim,
        "mlp_hidden_size": module.hidden_dim,
        "dropout": module.dropout,
        "threshold": float(threshold),
        "sha256": hashlib.sha256(blob).hexdigest(),
        "onnx_input": ONNX_INPUT,
        "onnx_output": ONNX_OUTPUT,
        "parity_max_abs_diff": max_diff,
        "source": source,
        **(extra or {}),
    }
    _atomic_write(out_path, blob)
    _atomic_write(metadata_path(out_path), (json.dumps(meta, indent=2, sort_keys=True) + "\n").encode())
    return meta


def _atomic_write(path: Path, data: bytes) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
