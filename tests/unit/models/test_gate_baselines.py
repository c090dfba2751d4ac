"""Baseline gates: each decides by its own definition (decision = p >= gate.threshold, as the policy applies it)."""

from __future__ import annotations

import numpy as np
import pytest

from bluevla.models.gate import GateContext
from bluevla.models.gate_baselines import BASELINE_KINDS, make_baseline_gate
from bluevla.models.types import EgoState

HIDDEN = np.zeros(896, np.float32)


def decide(gate, ctx: GateContext) -> bool:
    p = gate.probability(HIDDEN, ctx)
    assert 0.0 <= p <= 1.0
    return p >= gate.threshold


def test_protocol_fields_and_info():
    for kind in BASELINE_KINDS:
        gate = make_baseline_gate(kind)
        assert gate.kind == kind and gate.sha256 is None and gate.hidden_size is None and gate.untrained is False
        info = gate.info()
        assert info.kind == kind and info.threshold == gate.threshold and info.source["type"] == "baseline"


def test_always_and_never():
    ctx = GateContext(speed=3.0)
    assert decide(make_baseline_gate("always"), ctx) and not decide(make_baseline_gate("never"), ctx)


def test_random_rate_and_seed():
    ctx = GateContext(speed=0.0)
    gate = make_baseline_gate("random", rate=0.3, seed=7)
    decisions = np.array([decide(gate, ctx) for _ in range(20000)])
    assert abs(decisions.mean() - 0.3) < 0.015  # binomial sd ≈ 0.0032
    again = make_baseline_gate("random", rate=0.3, seed=7)
    assert [decide(again, ctx) for _ in range(50)] == list(decisions[:50])  # seeded: reproducible
    other = make_baseline_gate("random", rate=0.3, seed=8)
    assert [decide(other, ctx) for _ in range(50)] != list(decisions[:50])
    assert not any(decide(make_baseline_gate("random", rate=0.0), ctx) for _ in range(200))
    assert all(decide(make_baseline_gate("random", rate=1.0), ctx) for _ in range(200))
    assert make_baseline_gate("random", threshold=0.75).rate == pytest.approx(0.25)  # serve --threshold


@pytest.mark.parametrize(
    "kind, field, value_under, value_over, threshold",
    [
        ("speed", "speed", 4.9, 5.1, 5.0),
        ("acceleration", "acceleration", -0.5, -2.5, 2.0),  # magnitude: hard braking counts
        ("steering", "steer", 0.19, -0.3, 0.2),
    ],
)
def test_kinematic_gates_threshold_their_feature(kind, field, value_under, value_over, threshold):
    gate = make_baseline_gate(kind, threshold=threshold)
    assert not decide(gate, GateContext(speed=0.0, ego=EgoState(**{field: value_under})))
    assert decide(gate, GateContext(speed=0.0, ego=EgoState(**{field: value_over})))
    on = {"speed": threshold, "acceleration": threshold, "steer": threshold}[field]
    assert decide(gate, GateContext(speed=0.0, ego=EgoState(**{field: on})))  # f >= f0 → language
    below = make_baseline_gate(kind, feature_threshold=threshold, below=True)
    assert decide(below, GateContext(speed=0.0, ego=EgoState(**{field: value_under})))
    assert not decide(below, GateContext(speed=0.0, ego=EgoState(**{field: value_over})))
    assert str(threshold) in gate.info().source["rule"]


def test_acceleration_gate_thresholds_the_l2_norm_of_the_3d_acceleration():
    gate = make_baseline_gate("acceleration", threshold=2.0)
    # neither component reaches 2 m/s² alone; their norm does (1.5² + 1.5² → 2.12): a braking turn
    assert decide(gate, GateContext(speed=0.0, ego=EgoState(acceleration=-1.5, acceleration_xyz=(-1.5, 1.5, 0.0))))
    assert not decide(gate, GateContext(speed=0.0, ego=EgoState(acceleration=-1.5)))  # scalar only: |a| = 1.5
    # the vector wins over the scalar when both are given
    assert not decide(gate, GateContext(speed=0.0, ego=EgoState(acceleration=-3.0, acceleration_xyz=(0.5, 0, 1))))
    assert EgoState(acceleration_xyz=(3.0, 0.0, 4.0)).acceleration_norm == pytest.approx(5.0)


def test_recorded_acceleration_magnitude_prefers_the_norm_where_recorded():
    from bluevla.models.gate_baselines import acceleration_magnitude

    cols = {"acceleration": np.array([-2.0, 1.0, -0.5]), "acceleration_l2": np.array([2.5, np.nan, 0.7])}
    assert acceleration_magnitude(cols).tolist() == [2.5, 1.0, 0.7]
    assert acceleration_magnitude({"acceleration": np.array([-2.0])}).tolist() == [2.0]  # an older recording


def test_speed_gate_uses_frame_speed_without_ego():
    gate = make_baseline_gate("speed", threshold=5.0)
    assert decide(gate, GateContext(speed=6.0)) and not decide(gate, GateContext(speed=4.0))
    # far from the threshold p saturates but stays a probability
    assert gate.probability(HIDDEN, GateContext(speed=1e6)) == 1.0
    assert gate.probability(HIDDEN, GateContext(speed=-1e6)) == 0.0


def test_bad_parameters_are_refused():
    with pytest.raises(ValueError, match="unknown baseline"):
        make_baseline_gate("mlp2")
    with pytest.raises(ValueError, match="unknown parameters"):
        make_baseline_gate("speed", rate=0.1)
    with pytest.raises(ValueError, match="rate"):
        make_baseline_gate("random", rate=1.5)
    with pytest.raises(ValueError, match="unknown parameters"):
        make_baseline_gate("always", threshold=0.3)
