"""Gate quality numbers: rank-based ROC AUC, F1 and friends at a threshold, the activation ratio."""

from __future__ import annotations

import numpy as np


def average_ranks(values: np.ndarray) -> np.ndarray:
    """1-based ranks with ties sharing their mean rank (as the Mann–Whitney statistic needs)."""
    values = np.asarray(values, dtype=np.float64)
    order = np.argsort(values, kind="mergesort")
    sorted_values = values[order]
    # Boundaries of runs of equal values in sorted order.
    starts = np.flatnonzero(np.r_[True, sorted_values[1:] != sorted_values[:-1]])
    ends = np.r_[starts[1:], len(values)]  # exclusive
    mean_rank = (starts + 1 + ends) / 2.0  # mean of ranks start+1 … end
    ranks = np.empty(len(values), dtype=np.float64)
    ranks[order] = np.repeat(mean_rank, ends - starts)
    return ranks


def roc_auc(labels: np.ndarray, scores: np.ndarray) -> float | None:
    """P(score of a random positive > score of a random negative), ties counted half; None with one class."""
    positive = np.asarray(labels) >= 0.5
    n_pos, n_neg = int(positive.sum()), int((~positive).sum())
    if n_pos == 0 or n_neg == 0:
        return None
    ranks = average_ranks(scores)
    u_statistic = ranks[positive].sum() - n_pos * (n_pos + 1) / 2.0
    return float(u_statistic / (n_pos * n_neg))


def binary_scores(labels: np.ndarray, scores: np.ndarray, threshold: float) -> dict[str, float | int | None]:
    """Accuracy, precision, recall, F1 and activation ratio of `scores >= threshold` against `labels`."""
    truth = np.asarray(labels) >= 0.5
    decided = np.asarray(scores) >= threshold
    n = len(truth)
    tp = int(np.sum(decided & truth))
    fp = int(np.sum(decided & ~truth))
    fn = int(np.sum(~decided & truth))
    precision = tp / (tp + fp) if tp + fp else 0.0
    recall = tp / (tp + fn) if tp + fn else 0.0
    f1 = 2 * precision * recall / (precision + recall) if precision + recall else 0.0
    return {
        "n": n,
        "positives": int(truth.sum()),
        "accuracy": float(np.mean(decided == truth)) if n else None,
        "precision": precision,
        "recall": recall,
        "f1": f1,
        "activation_ratio": float(decided.mean()) if n else None,
        "auc": roc_auc(truth, scores),
    }


def best_f1_threshold(labels: np.ndarray, scores: np.ndarray) -> float:
    """The threshold (one of the scores) that maximises F1; the highest such score on ties."""
    scores = np.asarray(scores, dtype=np.float64)
    if len(scores) == 0:
        raise ValueError("cannot choose a threshold from no scores")
    order = np.argsort(-scores, kind="mergesort")
    s, truth = scores[order], (np.asarray(labels) >= 0.5)[order]
    last_of_run = np.r_[s[1:] != s[:-1], True]  # cutting after a run of ties: decision = scores >= s[i]
    tp = np.cumsum(truth)[last_of_run]
    decided = (np.arange(len(s)) + 1)[last_of_run]
    f1 = 2.0 * tp / (decided + truth.sum())  # 2TP / (2TP + FP + FN)
    best = np.flatnonzero(f1 == f1.max())[0]  # first cut in descending order = highest threshold
    return float(s[last_of_run][best])
