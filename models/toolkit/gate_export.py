"""Exporting a gate MLP for serving: probes ONNX Runtime against torch, then writes GATE.onnx + GATE.json.

Every gate a user hands to the service (imported from BLUE's release, trained here) goes through
`export_gate`, so every `.onnx` on disk has passed the same parity check and carries the same metadata.
The graph itself is written by `bluevla.models.gate_mlp.mlp_onnx_bytes`, as for the embedded default gate.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from bluevla.models.gate import ONNX_INPUT, ONNX_OUTPUT, metadata_path, save_gate_file, sha256_file
from bluevla.models.gate_mlp import PARITY_ATOL, GateMLP, check_parity, mlp_onnx_bytes

__all__ = ["GateMLP", "export_gate", "metadata_path", "sha256_file", "PARITY_ATOL", "ONNX_INPUT", "ONNX_OUTPUT"]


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
    blob = mlp_onnx_bytes(module)
    rng = np.random.default_rng(seed)
    probes = [rng.standard_normal((64, module.input_dim)).astype(np.float32)]
    probes.append(probes[0] * 10.0)  # saturating inputs too
    if check_inputs is not None:
        given = np.asarray(check_inputs, dtype=np.float32).reshape(-1, module.input_dim)
        probes.append(given)
    max_diff = max(check_parity(module, blob, p, threshold) for p in probes)

    meta = {
        "format": "bluevla-gate/1",
        "kind": "mlp",
        "hidden_size": module.input_dim,
        "mlp_hidden_size": module.hidden_dim,
        "dropout": module.dropout,
        "threshold": float(threshold),
        "onnx_input": ONNX_INPUT,
        "onnx_output": ONNX_OUTPUT,
        "parity_max_abs_diff": max_diff,
        "source": source,
        **(extra or {}),
    }
    return save_gate_file(out_path, blob, meta)
