"""Metrics (AUC, F1) against hand-computed values; calibration hits the asked activation ratio within 1/N."""

from __future__ import annotations

import json

import numpy as np
import pytest

from bluevla.models.features import FeatureRecorder
from bluevla.models.toolkit.gate_calibrate import activation_ratio, calibrate, threshold_for_ratio
from bluevla.models.toolkit.gate_metrics import average_ranks, best_f1_threshold, binary_scores, roc_auc
from bluevla.service.cli import main


def test_auc_by_hand():
    # positives 0.9, 0.4; negatives 0.5, 0.1: pairs (0.9>0.5, 0.9>0.1, 0.4<0.5, 0.4>0.1) → 3/4
    assert roc_auc([1, 1, 0, 0], [0.9, 0.4, 0.5, 0.1]) == pytest.approx(0.75)
    assert roc_auc([1, 0], [0.5, 0.5]) == pytest.approx(0.5)  # a tie counts half
    assert roc_auc([1, 1], [0.1, 0.2]) is None
    np.testing.assert_array_equal(average_ranks([3.0, 1.0, 3.0, 2.0]), [3.5, 1.0, 3.5, 2.0])
    rng = np.random.default_rng(0)  # brute-force pair count on a larger case with ties
    labels, scores = rng.integers(0, 2, 300), np.round(rng.random(300), 1)
    pos, neg = scores[labels == 1], scores[labels == 0]
    pairs = (pos[:, None] > neg[None, :]).mean() + 0.5 * (pos[:, None] == neg[None, :]).mean()
    assert roc_auc(labels, scores) == pytest.approx(pairs)


def test_f1_and_best_threshold():
    labels, scores = [1, 1, 0, 0, 1], [0.9, 0.8, 0.7, 0.2, 0.1]
    s = binary_scores(labels, scores, 0.75)  # decided: first two → TP 2, FP 0, FN 1
    assert s["precision"] == 1.0 and s["recall"] == pytest.approx(2 / 3) and s["f1"] == pytest.approx(0.8)
    assert s["activation_ratio"] == pytest.approx(0.4)
    # at 0.8: F1 0.8; at 0.1 (all): P 3/5, R 1 → 0.75; so 0.8 wins
    assert best_f1_threshold(labels, scores) == pytest.approx(0.8)


@pytest.mark.parametrize("target", [0.0, 0.05, 0.214, 0.5, 0.999, 1.0])
def test_threshold_hits_ratio_within_one_over_n(target):
    scores = np.random.default_rng(1).random(1000)
    t = threshold_for_ratio(scores, target)
    assert abs(activation_ratio(scores, t) - target) <= 1 / len(scores)


def test_ties_give_the_nearest_achievable_ratio():
    scores = np.array([0.1] * 5 + [0.9] * 5)
    assert activation_ratio(scores, threshold_for_ratio(scores, 0.4)) == 0.5
    assert activation_ratio(scores, threshold_for_ratio(scores, 0.2)) == 0.0
    result = calibrate(scores, 0.5)
    table = dict(result.table)
    assert table[0.0] == 1.0 and table[0.5] == 0.5 and table[1.0] == 0.0 and result.achieved_ratio == 0.5
    with pytest.raises(ValueError, match="target-ratio"):
        threshold_for_ratio(scores, 1.5)


def test_calibrate_cli_on_recorded_features(tmp_path):
    rng = np.random.default_rng(2)
    probs = rng.random(300)
    with FeatureRecorder(tmp_path / "feat", shard_rows=64) as recorder:
        for i, p in enumerate(probs):
            recorder.write(rng.standard_normal(8).astype(np.float32),
                           {"gate_prob": float(p), "speed": float(i % 30), "frame": i})
    out = tmp_path / "cal.json"
    assert main(["gate", "calibrate", "--features", str(tmp_path / "feat"), "--target-ratio", "0.214",
                 "--json", str(out)]) == 0
    report = json.loads(out.read_text())
    assert report["n_frames"] == 300
    assert abs(np.mean(probs >= report["threshold"]) - 0.214) <= 1 / 300
    assert any(row["threshold"] == report["threshold"] for row in report["table"])
    # a kinematic score, in its own units: speeds 0..29 evenly → ~10% of frames have speed >= 27
    assert main(["gate", "calibrate", "--features", str(tmp_path / "feat"), "--target-ratio", "0.1",
                 "--score", "speed", "--json", str(out)]) == 0
    assert json.loads(out.read_text())["threshold"] == pytest.approx(26.5)
