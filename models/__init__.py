"""bluevla's models: pure computation (no web stack). Entry point: `load_policy`."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from bluevla.models.policy import Policy

__version__ = "0.1.0"
STRATEGIES = ("fused", "reference")
DTYPES = ("auto", "float32", "bfloat16", "float16")


def load_policy(
    backbone: str | Path = "tiny",
    gate: str | Path | None = None,
    threshold: float | None = None,
    *,
    gate_kind: str = "mlp",
    seed: int = 0,
    max_new_tokens: int | None = None,
    calibration_frames: int | None = None,
    device: str = "auto",
    dtype: str = "auto",
    strategy: str = "fused",
    **gate_params,
) -> Policy:
    """A ready policy: backbone (preset name or directory) + gate (ONNX file, a baseline kind, or the default).

    With `gate_kind="mlp"` and no `gate`, the embedded default gate is built: untrained, its threshold
    calibrated so about 20% of synthetic road frames take language (unless `threshold` is given).
    `device`: "auto" (CUDA when available, else CPU), "cpu", "cuda", "cuda:1", ….
    `dtype`: "auto" (bfloat16 on CUDA, float32 on CPU, where bf16 is emulated on most chips), "float32",
    "bfloat16", "float16": the backbone's weights and activations (the gate and the heads' outputs stay float32).
    `strategy`: "fused" (bluevla's) or "reference" (SimLingo/BLUE's code path, for benchmarks).
    """
    import torch

    from bluevla.models.backbone import load_backbone
    from bluevla.models.default_gate import default_gate
    from bluevla.models.gate import load_onnx_gate
    from bluevla.models.policy import Policy
    from bluevla.models.reference import ReferencePolicy

    if strategy not in STRATEGIES:
        raise ValueError(f"strategy: must be one of {list(STRATEGIES)}, got {strategy!r}")
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    try:
        torch_device = torch.device(device)
    except RuntimeError as exc:
        raise ValueError(f"device: {exc}") from None
    if torch_device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device: {device!r} asked for, but torch sees no CUDA device")
    if dtype not in DTYPES:
        raise ValueError(f"dtype: must be one of {list(DTYPES)}, got {dtype!r}")
    if dtype == "auto":
        dtype = "bfloat16" if torch_device.type == "cuda" else "float32"
    model = load_backbone(backbone, seed=seed).to(torch_device, dtype=getattr(torch, dtype))
    if gate_kind == "mlp":
        if gate is not None:
            gate_obj = load_onnx_gate(gate, threshold=threshold)
        else:
            if calibration_frames is None:
                n_params = sum(p.numel() for p in model.parameters())
                calibration_frames = 16 if n_params < 200e6 else 3
            gate_obj = default_gate(model, seed=seed, n_frames=calibration_frames)
            if threshold is not None:
                gate_obj.threshold = float(threshold)
    else:
        if gate is not None:
            raise ValueError(f"gate: a gate file is only used with gate kind 'mlp', not {gate_kind!r}")
        from bluevla.models.gate_baselines import make_baseline_gate

        if threshold is not None:
            gate_params["threshold"] = threshold
        gate_params.setdefault("seed", seed)
        gate_obj = make_baseline_gate(gate_kind, **gate_params)
    cls = Policy if strategy == "fused" else ReferencePolicy
    return cls(model, gate_obj, max_new_tokens=max_new_tokens)
