"""The gate MLP's ONNX graph, written directly from its weights: same probabilities as torch for any batch size,
the same bytes for the same weights, and different bytes for different weights."""

from __future__ import annotations

import numpy as np
import onnxruntime as ort
import pytest
import torch

from bluevla.models.gate import ONNX_INPUT, ONNX_OUTPUT
from bluevla.models.gate_mlp import GateMLP, check_parity, mlp_onnx_bytes


def seeded(seed: int, d: int = 32) -> GateMLP:
    torch.manual_seed(seed)
    return GateMLP(input_dim=d).eval()


@pytest.mark.parametrize("batch", [1, 7, 300])
def test_onnx_graph_equals_torch(batch):
    module = seeded(0)
    session = ort.InferenceSession(mlp_onnx_bytes(module), providers=["CPUExecutionProvider"])
    x = np.random.default_rng(batch).standard_normal((batch, 32)).astype(np.float32) * 3
    got = session.run([ONNX_OUTPUT], {ONNX_INPUT: x})[0]
    with torch.no_grad():
        want = module(torch.from_numpy(x)).numpy()
    assert got.shape == (batch,)
    np.testing.assert_allclose(got, want, atol=1e-6)
    assert check_parity(module, mlp_onnx_bytes(module), x, threshold=0.5) <= 1e-6


def test_bytes_follow_the_weights():
    assert mlp_onnx_bytes(seeded(1)) == mlp_onnx_bytes(seeded(1))
    assert mlp_onnx_bytes(seeded(1)) != mlp_onnx_bytes(seeded(2))


def test_parity_check_catches_a_different_graph():
    x = np.random.default_rng(0).standard_normal((16, 32)).astype(np.float32)
    with pytest.raises(ValueError, match="differs from torch"):
        check_parity(seeded(1), mlp_onnx_bytes(seeded(2)), x, threshold=0.5)
