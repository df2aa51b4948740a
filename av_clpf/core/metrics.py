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


HELDOUT_KEYS = ("heldout_loglik", "heldout_gain", "heldout_foreseen", "heldout_visits", "heldout_n1")
"""Per-epoch keys of :func:`heldout_likelihood`."""
FORESEEN_FLOOR = 0.5
"""A run is flagged as not supported by its feedback when its models foresaw fewer than this
fraction of the next epoch's interventions (:func:`fit_diagnostic`) [fraction]."""


def heldout_likelihood(
    prob: np.ndarray, n1: np.ndarray, n0: np.ndarray, prior_n1: float, prior_visits: float
) -> dict[str, float]:
    """How well a model fitted on D predicts feedback it has not yet seen (prequential), against a
    constant intervention rate fitted on the same D, r = (prior_n1 + 1) / (prior_visits + 2).

    * ``heldout_loglik``: the mean log-likelihood of the new visits' labels under f-hat [nats per
      visit];
    * ``heldout_gain``: that minus the constant rate's [nats per visit];
    * ``heldout_foreseen``: the fraction of the new interventions with f-hat > r, the ones the
      model saw coming better than the base rate [fraction]. A model stuck at C-hat ~ 0, or on
      pairs that do not cause the interventions, misses most of them even where it beats the base
      rate on the many visits without one (box-pushing, 5 supervised episodes per epoch: 0.41 for
      the collapsed seed of issue 18, 0.69-1.00 for the runs that learned C);
    * ``heldout_visits``, ``heldout_n1``: the visits and interventions scored.

    NaN where there is nothing to score (no new visits, no new intervention).
    """
    total = float((n1 + n0).sum())
    seen = float(n1.sum())
    nan = float("nan")
    if total == 0:
        return {**dict.fromkeys(HELDOUT_KEYS[:3], nan), "heldout_visits": 0.0, "heldout_n1": 0.0}
    p = np.clip(prob, 1e-7, 1 - 1e-7)
    rate = (prior_n1 + 1.0) / (prior_visits + 2.0)
    model = float((n1 * np.log(p) + n0 * np.log(1 - p)).sum() / total)
    base = float((seen * np.log(rate) + (total - seen) * np.log(1 - rate)) / total)
    foreseen = float((n1 * (prob > rate)).sum() / seen) if seen else nan
    return {
        "heldout_loglik": model,
        "heldout_gain": model - base,
        "heldout_foreseen": foreseen,
        "heldout_visits": total,
        "heldout_n1": seen,
    }


def fit_diagnostic(epochs: list[dict]) -> dict[str, float | bool]:
    """Whether a run's final model is supported by its own feedback (issue 18, "no silent collapse").

    Pooled over the second half of the epochs (:func:`heldout_likelihood` of each): the
    visit-weighted ``heldout_gain`` [nats per visit] and the intervention-weighted
    ``heldout_foreseen`` [fraction]. ``supported`` when the gain is > 0 and at least
    :data:`FORESEEN_FLOOR` of the interventions were foreseen: the models of those epochs predicted
    the next epoch's feedback better than a constant rate and saw most of its interventions coming.
    False without a scored epoch (e.g. a single epoch, or no intervention late in training).

    ``unsupported``, of the last epoch: the fraction of the feature rows C-hat flags that no
    feedback reached (``c_unsupported``, :func:`~av_clpf.core.training.unsupported_share`; NaN if
    not recorded, 0 if nothing is flagged) -- what the held-out scores cannot see, since no feedback
    is collected there. It is reported, not folded into ``supported``: it does not tell a wrong
    extrapolation from a right one (AV, tN(4,0.5) seed 0 stuck at C F1 0.80: 0.45; the same
    prior and seeds 0-2 at C F1 1.00: 0.11; box-pushing at C F1 1.00: 0.58-0.60).
    """
    late = [e for e in epochs[len(epochs) // 2 :] if e.get("heldout_visits")]  # epoch 1 has none
    visits = sum(e["heldout_visits"] for e in late)
    n1 = sum(e["heldout_n1"] for e in late if np.isfinite(e["heldout_foreseen"]))
    nan = float("nan")
    gain = sum(e["heldout_gain"] * e["heldout_visits"] for e in late) / visits if visits else nan
    foreseen = (
        sum(e["heldout_foreseen"] * e["heldout_n1"] for e in late if np.isfinite(e["heldout_foreseen"])) / n1
        if n1
        else nan
    )
    unsupported = float(epochs[-1].get("c_unsupported", nan)) if epochs else nan
    return {
        "heldout_gain": float(gain),
        "heldout_foreseen": float(foreseen),
        "unsupported": unsupported,
        "supported": bool(gain > 0 and foreseen >= FORESEEN_FLOOR),
    }


def mean_ci95(x: np.ndarray) -> tuple[float, float]:
    """Sample mean and the half-width of its normal-approximation 95% confidence interval."""
    x = np.asarray(x, np.float64)
    if len(x) == 0:
        return float("nan"), float("nan")
    half = 1.959963984540054 * x.std(ddof=1) / np.sqrt(len(x)) if len(x) > 1 else 0.0
    return float(x.mean()), float(half)
