"""Classification and deployment metrics: accuracy, precision, recall, F1, AUC, 95% CIs."""

from __future__ import annotations

import numpy as np

from av_clpf.core.config import MU


def confusion(pred: np.ndarray, truth: np.ndarray, weights: np.ndarray | None = None) -> dict[str, float]:
    """Accuracy, precision, recall, F1 and the accuracy of predicting 'no constraint' everywhere."""
    pred = np.asarray(pred, bool)
    truth = np.asarray(truth, bool)
    w = np.ones(len(pred)) if weights is None else np.asarray(weights, np.float64)
    tp = float((w * (pred & truth)).sum())
    fp = float((w * (pred & ~truth)).sum())
    fn = float((w * (~pred & truth)).sum())
    tn = float((w * (~pred & ~truth)).sum())
    total = max(tp + fp + fn + tn, 1e-12)
    precision = tp / (tp + fp) if tp + fp > 0 else 0.0
    recall = tp / (tp + fn) if tp + fn > 0 else 0.0
    f1 = 2 * precision * recall / (precision + recall) if precision + recall > 0 else 0.0
    return {
        "acc": (tp + tn) / total,
        "precision": precision,
        "recall": recall,
        "f1": f1,
        "acc_none": (tn + fp) / total,
    }


def weighted_auc(scores: np.ndarray, n1: np.ndarray, n0: np.ndarray) -> float:
    """ROC AUC of scores for rows carrying n1 positive and n0 negative samples (ties count 1/2)."""
    scores = np.asarray(scores, np.float64)
    p_total, n_total = float(n1.sum()), float(n0.sum())
    if p_total == 0 or n_total == 0:
        return float("nan")
    uniq, inv = np.unique(scores, return_inverse=True)
    pos = np.bincount(inv, weights=n1, minlength=len(uniq))
    neg = np.bincount(inv, weights=n0, minlength=len(uniq))
    neg_below = np.cumsum(neg) - neg
    return float(((pos * (neg_below + 0.5 * neg)).sum()) / (p_total * n_total))


def intervention_scores(
    prob: np.ndarray, n1: np.ndarray, n0: np.ndarray, threshold: float = MU
) -> dict[str, float]:
    """I Acc (f-hat > mu), AUC and mean log-loss of predicted intervention probabilities."""
    total = max(float((n1 + n0).sum()), 1e-12)
    pred = prob > threshold
    acc = float(((n1 * pred) + (n0 * ~pred)).sum() / total)
    p = np.clip(prob, 1e-7, 1 - 1e-7)
    logloss = float(-(n1 * np.log(p) + n0 * np.log(1 - p)).sum() / total)
    return {"acc": acc, "auc": weighted_auc(prob, n1, n0), "logloss": logloss}


def mean_ci95(x: np.ndarray) -> tuple[float, float]:
    """Sample mean and the half-width of its normal-approximation 95% confidence interval."""
    x = np.asarray(x, np.float64)
    if len(x) == 0:
        return float("nan"), float("nan")
    half = 1.959963984540054 * x.std(ddof=1) / np.sqrt(len(x)) if len(x) > 1 else 0.0
    return float(x.mean()), float(half)
