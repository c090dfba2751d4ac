"""Gates at serving time: the protocol every gate follows and the learned MLP gate run by ONNX Runtime.

A gate maps the prefill's hidden state at the last prompt token (d,) to a probability p; the frame takes
the language branch iff p >= threshold. Baseline gates (kinematic, constant, random) live in gate_baselines.
A gate file is GATE.onnx with GATE.json beside it (threshold, provenance, the ONNX file's sha256).
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from bluevla.clients.protocol import DEFAULT_THRESHOLD
from bluevla.models.types import EgoState, GateInfo

ONNX_INPUT = "hidden"  # [B, d] float32
ONNX_OUTPUT = "prob"  # [B] float32



@dataclass(frozen=True)
class GateContext:
    """What a gate may look at besides the hidden state."""

    speed: float  # m/s, as sent with the frame
    ego: EgoState | None = None


class Gate(Protocol):
    kind: str
    threshold: float
    sha256: str | None
    hidden_size: int | None  # None: the gate ignores the hidden state
    untrained: bool

    def probability(self, hidden: np.ndarray, ctx: GateContext) -> float: ...

    def info(self) -> GateInfo: ...


class OnnxGate:
    """The learned MLP gate: an ONNX model with input `hidden [B, d]` float32 and output `prob [B]`."""

    kind = "mlp"

    def __init__(self, model: bytes | str | Path, *, threshold: float, meta: dict[str, Any], sha256: str):
        import onnxruntime as ort

        options = ort.SessionOptions()
        options.intra_op_num_threads = 1  # a 896×128 matmul: threads only add overhead
        options.inter_op_num_threads = 1
        available = ort.get_available_providers()
        providers = [p for p in ("CUDAExecutionProvider", "CPUExecutionProvider") if p in available]
        source = model if isinstance(model, bytes) else str(model)
        try:
            self._session = ort.InferenceSession(source, options, providers=providers)
        except Exception as exc:  # onnxruntime raises its own exception types
            raise ValueError(f"gate: cannot load ONNX model: {exc}") from exc
        inputs = self._session.get_inputs()
        if len(inputs) != 1 or inputs[0].name != ONNX_INPUT or len(inputs[0].shape) != 2:
            raise ValueError(f"gate: expected one input '{ONNX_INPUT}' of shape [B, d], got {[i.name for i in inputs]}")
        dim = inputs[0].shape[1]
        if not isinstance(dim, int):
            raise ValueError(f"gate: input '{ONNX_INPUT}' has no fixed hidden size ({dim!r})")
        self.hidden_size: int = dim
        self.threshold = float(threshold)
        self.sha256 = sha256
        self.meta = meta
        self.untrained = bool(meta.get("untrained", False))
        self.provider = self._session.get_providers()[0]

    def probabilities(self, hidden: np.ndarray) -> np.ndarray:
        """(B, d) → (B,) probabilities."""
        x = np.ascontiguousarray(hidden, dtype=np.float32)
        return self._session.run([ONNX_OUTPUT], {ONNX_INPUT: x})[0]

    def probability(self, hidden: np.ndarray, ctx: GateContext) -> float:
        return float(self.probabilities(hidden.reshape(1, -1))[0])

    def info(self) -> GateInfo:
        return GateInfo(kind=self.kind, threshold=self.threshold, sha256=self.sha256, hidden_size=self.hidden_size,
                        untrained=self.untrained, provider=self.provider, source=dict(self.meta.get("source", {})))


def sha256_file(path: str | Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def metadata_path(onnx_path: str | Path) -> Path:
    """GATE.onnx → GATE.json."""
    return Path(onnx_path).with_suffix(".json")


def save_gate_file(path: str | Path, onnx_bytes: bytes, meta: dict[str, Any]) -> dict[str, Any]:
    """Write GATE.onnx and GATE.json (meta + the ONNX sha256) atomically, each file complete or absent."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    meta = {**meta, "sha256": hashlib.sha256(onnx_bytes).hexdigest()}
    _atomic_write(path, onnx_bytes)
    _atomic_write(metadata_path(path), (json.dumps(meta, indent=2, sort_keys=True) + "\n").encode())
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


def load_onnx_gate(path: str | Path, *, threshold: float | None = None) -> OnnxGate:
    """A gate from GATE.onnx (+ GATE.json if present). The threshold: argument, else metadata, else 0.66."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"gate file not found: {path}")
    sha = sha256_file(path)
    meta: dict[str, Any] = {}
    meta_file = metadata_path(path)
    if meta_file.is_file():
        try:
            meta = json.loads(meta_file.read_text())
        except json.JSONDecodeError as exc:
            raise ValueError(f"{meta_file}: not valid JSON ({exc})") from exc
        recorded = meta.get("sha256")
        if recorded and recorded != sha:
            raise ValueError(f"{path}: sha256 {sha[:12]}… does not match {meta_file.name} ({recorded[:12]}…)")
    if threshold is None:
        threshold = float(meta.get("threshold", DEFAULT_THRESHOLD))
    try:
        return OnnxGate(path, threshold=threshold, meta=meta, sha256=sha)
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from exc


def check_gate_fits(gate: Gate, hidden_size: int) -> None:
    """Fail at load, not at the first request, when the gate reads a different hidden size than the backbone."""
    if gate.hidden_size is not None and gate.hidden_size != hidden_size:
        raise ValueError(
            f"gate input size {gate.hidden_size} does not match the backbone's hidden size {hidden_size}"
        )
