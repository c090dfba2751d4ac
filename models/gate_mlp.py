"""BLUE's gate MLP in torch, and its ONNX graph written directly (no exporter), checked against torch.

The graph is four nodes — Gemm → Relu → Gemm → Sigmoid, then Squeeze to [B] — so it is built with onnx's
helper API from the module's weights: no tracing, no onnxscript, the same bytes for the same weights, and
nothing from the training stack at serve time. Dropout is the identity at inference and is left out.
Every gate that reaches ONNX Runtime (the embedded default, imported, trained) is written by `mlp_onnx_bytes`
and passes `check_parity` first.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from bluevla.models.gate import ONNX_INPUT, ONNX_OUTPUT

PARITY_ATOL = 1e-5
ONNX_OPSET = 17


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


def mlp_onnx_bytes(module: GateMLP) -> bytes:
    """The ONNX model of `module`: input `hidden` [B, d] float32 → output `prob` [B] float32."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    first, last = module.classifier[0], module.classifier[3]

    def init(name: str, value: torch.Tensor) -> onnx.TensorProto:
        return numpy_helper.from_array(value.detach().cpu().float().numpy().copy(), name)

    initializers = [
        init("w1", first.weight),  # (128, d)
        init("b1", first.bias),  # (128,)
        init("w2", last.weight),  # (1, 128)
        init("b2", last.bias),  # (1,)
        numpy_helper.from_array(np.array([1], dtype=np.int64), "squeeze_axes"),
    ]
    nodes = [
        helper.make_node("Gemm", [ONNX_INPUT, "w1", "b1"], ["h1"], transB=1),  # (B, 128)
        helper.make_node("Relu", ["h1"], ["a1"]),
        helper.make_node("Gemm", ["a1", "w2", "b2"], ["logit"], transB=1),  # (B, 1)
        helper.make_node("Sigmoid", ["logit"], ["p1"]),
        helper.make_node("Squeeze", ["p1", "squeeze_axes"], [ONNX_OUTPUT]),  # (B,)
    ]
    graph = helper.make_graph(
        nodes, "bluevla_gate",
        inputs=[helper.make_tensor_value_info(ONNX_INPUT, TensorProto.FLOAT, ["batch", module.input_dim])],
        outputs=[helper.make_tensor_value_info(ONNX_OUTPUT, TensorProto.FLOAT, ["batch"])],
        initializer=initializers,
    )
    model = helper.make_model(graph, producer_name="bluevla", opset_imports=[helper.make_opsetid("", ONNX_OPSET)])
    model.ir_version = 8  # readable by every onnxruntime release bluevla supports
    onnx.checker.check_model(model)
    return model.SerializeToString()


def check_parity(module: GateMLP, onnx_bytes: bytes, inputs: np.ndarray, threshold: float) -> float:
    """Max |ORT − torch| over `inputs` (N, d); raises ValueError when over tolerance or a decision flips."""
    import onnxruntime as ort

    session = ort.InferenceSession(onnx_bytes, providers=["CPUExecutionProvider"])
    x = np.ascontiguousarray(inputs, dtype=np.float32)
    got = session.run([ONNX_OUTPUT], {ONNX_INPUT: x})[0]
    with torch.no_grad():
        want = module.eval()(torch.from_numpy(x)).numpy()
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
