"""The embedded default gate: untrained, calibrated to ~20% language on synthetic frames, cached per backbone."""

from __future__ import annotations

import numpy as np
import pytest

from bluevla.clients.synthetic import synthetic_frames
from bluevla.models import default_gate as dg
from bluevla.models.types import Frame


def test_default_gate_is_reported_untrained_and_calibrated(tiny_policy):
    info = tiny_policy.info().gate
    assert info.kind == "mlp" and info.untrained is True
    assert info.source["kind"] == "embedded-default"
    hidden = dg.calibration_hidden_states(tiny_policy.model, 16)
    probs = tiny_policy.gate.probabilities(hidden)
    assert np.mean(probs >= tiny_policy.threshold) == pytest.approx(0.20, abs=1 / 16 + 1e-9)


def test_default_gate_is_cached_per_backbone(tiny_policy, tmp_path, monkeypatch):
    monkeypatch.setenv("BLUEVLA_CACHE_DIR", str(tmp_path))
    first = dg.default_gate(tiny_policy.model, n_frames=4)
    assert list(tmp_path.glob("default-gate/*/default_gate.onnx"))

    def no_calibration(*args, **kwargs):
        raise AssertionError("the cached gate should have been used")

    monkeypatch.setattr(dg, "calibration_hidden_states", no_calibration)
    second = dg.default_gate(tiny_policy.model, n_frames=4)
    assert second.sha256 == first.sha256 and second.threshold == first.threshold
    with pytest.raises(AssertionError, match="cached"):  # another seed is another gate
        dg.default_gate(tiny_policy.model, seed=1, n_frames=4)


def test_default_gate_sends_some_frames_each_way(tiny_policy):
    frames = synthetic_frames(12, seed=99)  # not the calibration frames
    decisions = [tiny_policy.infer(Frame(f.image, f.speed, f.target_points, mode="direct")) for f in frames]
    above = sum(d.gate_prob >= tiny_policy.threshold for d in decisions)
    assert 0 < above < len(frames)
