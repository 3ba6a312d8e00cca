"""Thresholds fit from data: quantiles, the online refit to a target rate, and the gate's quality numbers."""

from __future__ import annotations

import math

import numpy as np

from lerobot_dagger.errors import ConfigError


def upper_quantile(values, rate: float) -> float:
    """The threshold above which a fraction `rate` of `values` lies: the (1 − rate) quantile ("higher" method).

    Raises `ConfigError` for `rate` outside (0, 1) and `ValueError` for no finite values.
    """
    if not (isinstance(rate, (int, float)) and 0 < rate < 1):
        raise ConfigError(f"rate={rate!r} is invalid; expected a fraction in (0, 1)")
    v = np.asarray(values, dtype=np.float64).reshape(-1)
    v = v[np.isfinite(v)]
    if v.size == 0:
        raise ValueError("no finite values to fit a threshold on")
    return float(np.quantile(v, 1.0 - rate, method="higher"))


class OnlineQuantile:
    """ThriftyDAgger's refit: after every episode, the threshold becomes the (1 − rate) quantile of all scores seen.

    `observe(score)` records a score (a learner-controlled step's novelty or risk); `refit()` (call at episode
    ends) moves the threshold so that a fraction `rate` of the history lies above it. Before any score is seen the
    threshold is `initial` (the value fit offline on the aggregate).
    """

    def __init__(self, rate: float, initial: float):
        if not (isinstance(rate, (int, float)) and 0 < rate < 1):
            raise ConfigError(f"rate={rate!r} is invalid; expected a fraction in (0, 1)")
        self.rate = float(rate)
        self.threshold = float(initial)
        self._history: list[float] = []

    def observe(self, score: float) -> None:
        if math.isfinite(score):
            self._history.append(float(score))

    def refit(self) -> float:
        if self._history:
            self.threshold = upper_quantile(self._history, self.rate)
        return self.threshold


def auroc(scores, positives) -> float:
    """Area under the ROC curve of `scores` for the binary `positives` (ties count half); NaN if one class is empty."""
    s = np.asarray(scores, dtype=np.float64).reshape(-1)
    y = np.asarray(positives, dtype=bool).reshape(-1)
    keep = np.isfinite(s)
    s, y = s[keep], y[keep]
    n_pos, n_neg = int(y.sum()), int((~y).sum())
    if n_pos == 0 or n_neg == 0:
        return float("nan")
    order = np.argsort(s, kind="mergesort")
    ranks = np.empty(len(s), dtype=np.float64)
    ranks[order] = np.arange(1, len(s) + 1)
    # average ranks over ties
    _, inverse, counts = np.unique(s, return_inverse=True, return_counts=True)
    sums = np.bincount(inverse, weights=ranks)
    ranks = (sums / counts)[inverse]
    return float((ranks[y].sum() - n_pos * (n_pos + 1) / 2) / (n_pos * n_neg))


def accuracy(predicted, positives) -> float:
    """Fraction of equal booleans (NaN for none)."""
    p = np.asarray(predicted, dtype=bool).reshape(-1)
    y = np.asarray(positives, dtype=bool).reshape(-1)
    return float(np.mean(p == y)) if len(y) else float("nan")
