"""Import BLUE's released gate checkpoint (a torch zip: state_dict + config + metrics) as a checked ONNX gate.

The checkpoint is read with `torch.load(weights_only=True)`: only tensors, containers and an explicit allow-list
of globals can be rebuilt. Besides what weights_only allows by default, the released file pickles its metrics as
numpy float64 scalars, which need exactly three more names (found from the file's GLOBAL opcodes):
`numpy.core.multiarray.scalar` (the scalar constructor), `numpy.dtype` and `numpy.dtypes.Float64DType`.
Anything else in a file is refused, never executed.
"""

from __future__ import annotations

import json
import math
import pickle
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from bluevla.clients.protocol import DEFAULT_THRESHOLD  # used when the release metadata names no threshold
from bluevla.models.toolkit.gate_export import GateMLP, export_gate, sha256_file

STATE_KEYS = ("classifier.0.weight", "classifier.0.bias", "classifier.3.weight", "classifier.3.bias")


def _numpy_scalar_constructor() -> Any:
    try:  # numpy >= 2 moved numpy.core to numpy._core; pickles written with numpy 1.x keep the old name
        from numpy._core.multiarray import scalar
    except ImportError:  # pragma: no cover - numpy 1.x
        from numpy.core.multiarray import scalar  # type: ignore[no-redef]
    return scalar


def allowed_globals() -> list[Any]:
    """The allow-list for the released checkpoint, under both spellings of numpy's scalar constructor."""
    scalar = _numpy_scalar_constructor()
    return [
        (scalar, "numpy.core.multiarray.scalar"),
        (scalar, "numpy._core.multiarray.scalar"),
        np.dtype,
        np.dtypes.Float64DType,
    ]


def _refusal_reason(exc: Exception) -> str:
    """The one informative part of torch's weights_only error (which global or type it would not build)."""
    text = str(exc)
    if "WeightsUnpickler error:" in text:
        text = text.split("WeightsUnpickler error:", 1)[1].split("Check the documentation", 1)[0]
    return " ".join(text.split())[:400]


@dataclass(frozen=True)
class BlueCheckpoint:
    path: Path
    sha256: str  # of the .pt file
    state_dict: dict[str, Any]  # STATE_KEYS → torch.Tensor (fp32)
    config: dict[str, Any]  # training config, plain JSON values
    metrics: dict[str, float]  # the release's validation metrics, plain floats
    verified_by: tuple[str, ...]  # files beside the checkpoint whose sha256 matched (may be empty)


def verify_checksum(path: Path, sha256: str, expected: str | None = None) -> tuple[str, ...]:
    """Check `sha256` against `expected`, a SHA256SUMS beside the file and <stem>.json's "sha256" where present."""
    verified: list[str] = []
    if expected is not None:
        if expected.lower() != sha256:
            raise ValueError(f"{path}: sha256 {sha256} does not match the expected {expected.lower()}")
        verified.append("--sha256")
    sums = path.parent / "SHA256SUMS"
    if sums.is_file():
        for line in sums.read_text().splitlines():
            parts = line.strip().split(maxsplit=1)
            if len(parts) == 2 and parts[1].lstrip("*") == path.name:
                if parts[0].lower() != sha256:
                    raise ValueError(f"{path}: sha256 {sha256} does not match {sums} ({parts[0]})")
                verified.append(str(sums))
    meta_file = path.with_suffix(".json")
    if meta_file.is_file():
        try:
            recorded = json.loads(meta_file.read_text()).get("sha256")
        except (json.JSONDecodeError, AttributeError) as exc:
            raise ValueError(f"{meta_file}: not a JSON object ({exc})") from exc
        if recorded:
            if str(recorded).lower() != sha256:
                raise ValueError(f"{path}: sha256 {sha256} does not match {meta_file} ({recorded})")
            verified.append(str(meta_file))
    return tuple(verified)


def plain_json(value: Any, where: str = "value") -> Any:
    """Config/metric values as plain JSON (numpy scalars → float/int); anything else is refused."""
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float):
        return value if math.isfinite(value) else str(value)  # JSON has no NaN/inf
    if value is None or isinstance(value, (bool, int, str)):
        return value
    if isinstance(value, (list, tuple)):
        return [plain_json(v, f"{where}[{i}]") for i, v in enumerate(value)]
    if isinstance(value, dict):
        return {str(k): plain_json(v, f"{where}.{k}") for k, v in value.items()}
    raise ValueError(f"{where}: unexpected {type(value).__name__} in checkpoint")


def load_blue_checkpoint(path: str | Path, *, expected_sha256: str | None = None) -> BlueCheckpoint:
    """Read and validate the released checkpoint; errors name the file."""
    import torch

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"gate checkpoint not found: {path}")
    sha = sha256_file(path)
    verified = verify_checksum(path, sha, expected_sha256)
    try:
        with torch.serialization.safe_globals(allowed_globals()):
            raw = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:  # weights_only refusals (a global outside the allow-list)
        raise ValueError(f"{path}: refused by weights_only loading: {_refusal_reason(exc)}") from exc
    except (RuntimeError, EOFError, OSError) as exc:
        raise ValueError(f"{path}: not a readable torch checkpoint ({exc})") from exc
    if not isinstance(raw, dict) or "state_dict" not in raw:
        raise ValueError(f"{path}: expected a dict with 'state_dict', 'config', 'metrics'")
    state = dict(raw["state_dict"])
    if sorted(state) != sorted(STATE_KEYS):
        raise ValueError(f"{path}: state_dict keys {sorted(state)} are not BLUE's gate {list(STATE_KEYS)}")
    for key, tensor in state.items():
        if not isinstance(tensor, torch.Tensor) or tensor.dtype != torch.float32:
            raise ValueError(f"{path}: {key} is not a float32 tensor")
        if not torch.isfinite(tensor).all():
            raise ValueError(f"{path}: {key} holds NaN or inf")
    config = plain_json(raw.get("config", {}), "config")
    metrics = plain_json(raw.get("metrics", {}), "metrics")
    if not isinstance(config, dict) or not isinstance(metrics, dict):
        raise ValueError(f"{path}: 'config' and 'metrics' must be dicts")
    return BlueCheckpoint(path, sha, state, config, metrics, verified)


def build_gate_module(ckpt: BlueCheckpoint) -> GateMLP:
    """GateMLP shaped by the checkpoint's config, its weights loaded strictly (shapes must agree)."""
    input_dim = int(ckpt.config.get("input_dim", ckpt.state_dict["classifier.0.weight"].shape[1]))
    hidden_dim = int(ckpt.config.get("hidden_dim", ckpt.state_dict["classifier.0.weight"].shape[0]))
    dropout = float(ckpt.config.get("dropout", 0.5))
    module = GateMLP(input_dim=input_dim, hidden_dim=hidden_dim, dropout=dropout)
    try:
        module.load_state_dict(ckpt.state_dict, strict=True)
    except RuntimeError as exc:
        raise ValueError(
            f"{ckpt.path}: weights do not fit its config (input_dim {input_dim}, hidden_dim {hidden_dim}): {exc}"
        ) from exc
    return module.eval()


def release_threshold(path: Path) -> float:
    """The release metadata's recommended threshold (<stem>.json), else BLUE's θ (DEFAULT_THRESHOLD, 0.66)."""
    meta_file = path.with_suffix(".json")
    if meta_file.is_file():
        value = json.loads(meta_file.read_text()).get("recommended_threshold")
        if value is not None:
            return float(value)
    return DEFAULT_THRESHOLD


def import_blue(
    path: str | Path,
    out_path: str | Path,
    *,
    threshold: float | None = None,
    check_inputs: np.ndarray | None = None,
    expected_sha256: str | None = None,
) -> dict[str, Any]:
    """Released checkpoint → OUT.onnx + OUT.json (through export_gate's parity check). Returns the metadata."""
    ckpt = load_blue_checkpoint(path, expected_sha256=expected_sha256)
    module = build_gate_module(ckpt)
    if threshold is None:
        threshold = release_threshold(ckpt.path)
    source = {
        "type": "blue-release",
        "checkpoint": str(ckpt.path),
        "checkpoint_sha256": ckpt.sha256,
        "verified_by": list(ckpt.verified_by),
        "config": ckpt.config,
        "metrics": ckpt.metrics,
    }
    return export_gate(module, out_path, threshold=threshold, source=source, check_inputs=check_inputs)


def load_state_dict_file(path: str | Path) -> dict[str, Any]:
    """A GateMLP state dict from .safetensors or a weights-only .pt (plain dict of tensors, or {'state_dict': …})."""
    import torch

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"gate weights not found: {path}")
    if path.suffix == ".safetensors":
        from safetensors import SafetensorError
        from safetensors.torch import load_file

        try:
            return dict(load_file(str(path)))
        except (SafetensorError, OSError) as exc:
            raise ValueError(f"{path}: not a readable safetensors file ({exc})") from exc
    try:
        raw = torch.load(path, map_location="cpu", weights_only=True)  # no extra globals for a plain state dict
    except pickle.UnpicklingError as exc:
        raise ValueError(f"{path}: refused by weights_only loading: {_refusal_reason(exc)}") from exc
    except (RuntimeError, EOFError, OSError) as exc:
        raise ValueError(f"{path}: not a readable torch checkpoint ({exc})") from exc
    if isinstance(raw, dict) and isinstance(raw.get("state_dict"), dict):
        raw = raw["state_dict"]
    if not isinstance(raw, dict) or not all(isinstance(v, torch.Tensor) for v in raw.values()):
        raise ValueError(f"{path}: expected a dict of tensors (a GateMLP state dict)")
    return dict(raw)


def export_state_dict(
    path: str | Path, out_path: str | Path, *, threshold: float = DEFAULT_THRESHOLD, dropout: float = 0.5,
    check_inputs: np.ndarray | None = None,
) -> dict[str, Any]:
    """GateMLP weights file → OUT.onnx + OUT.json; the layer sizes are read from the weight shapes."""
    path = Path(path)
    state = load_state_dict_file(path)
    if sorted(state) != sorted(STATE_KEYS):
        raise ValueError(f"{path}: keys {sorted(state)} are not a GateMLP's {list(STATE_KEYS)}")
    hidden_dim, input_dim = (int(n) for n in state["classifier.0.weight"].shape)
    module = GateMLP(input_dim=input_dim, hidden_dim=hidden_dim, dropout=dropout)
    try:
        module.load_state_dict({k: v.float() for k, v in state.items()}, strict=True)
    except RuntimeError as exc:
        raise ValueError(f"{path}: weights do not form a GateMLP: {exc}") from exc
    source = {"type": "state-dict", "weights": str(path), "weights_sha256": sha256_file(path)}
    return export_gate(module.eval(), out_path, threshold=threshold, source=source, check_inputs=check_inputs)


__all__ = ["BlueCheckpoint", "allowed_globals", "build_gate_module", "import_blue", "load_blue_checkpoint"]
