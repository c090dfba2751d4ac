"""BLUE's released gate, converted to ONNX, plugs into the tiny backbone unchanged (d = 896 on both sides)."""

from __future__ import annotations

import numpy as np
import torch

from bluevla.clients.synthetic import synthetic_frames
from bluevla.models import load_policy
from bluevla.models.policy import Policy
from bluevla.models.toolkit.gate_import import build_gate_module, import_blue, load_blue_checkpoint
from bluevla.models.types import Frame


def test_released_gate_serves_tiny(shared_data, tmp_path, tiny_policy):
    pt = shared_data / "blue_release" / "blue_simlingo_gate.pt"
    meta = import_blue(pt, tmp_path / "blue.onnx")
    assert meta["threshold"] == 0.66 and meta["hidden_size"] == 896
    policy = load_policy("tiny", gate=tmp_path / "blue.onnx")
    assert policy.gate.sha256 == meta["sha256"] and policy.threshold == 0.66
    info = policy.info()
    assert info.gate.sha256 == meta["sha256"] and not info.gate.untrained

    frame = synthetic_frames(1, seed=11)[0]
    d = policy.infer(Frame(frame.image, frame.speed, frame.target_points))
    # the probability is the released MLP applied to this frame's prefill hidden state
    module = build_gate_module(load_blue_checkpoint(pt)).eval()
    with torch.no_grad():
        want = float(module(torch.from_numpy(d.hidden[None]))[0])
    assert abs(d.gate_prob - want) < 1e-5
    assert d.language == (want >= 0.66)
    # same backbone, same hidden state as the default policy: only the gate differs
    base = tiny_policy.infer(Frame(frame.image, frame.speed, frame.target_points, mode="direct"))
    np.testing.assert_array_equal(base.hidden, d.hidden)
    same = Policy(tiny_policy.model, policy.gate).infer(Frame(frame.image, frame.speed, frame.target_points))
    assert same.gate_prob == d.gate_prob
