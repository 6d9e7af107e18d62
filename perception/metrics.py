"""Calibration metrics for probabilities and for predicted CDF values (DESIGN §4, Evaluation).

Binary events (presence, undetected objects, pixels) are judged by

* :func:`ece` — expected calibration error over equal-width or equal-size bins,
* :func:`nll` — mean negative log-likelihood (log loss),
* :func:`brier` — mean squared error of the probabilities,
* :func:`auc` — area under the ROC curve,

and :func:`reliability_bins` returns the per-bin statistics behind ECE and reliability diagrams.

Continuous predictions (a detection's location on one axis) are judged through the predicted CDF
at the true value, ``q = F(y)``: a calibrated forecaster gives uniform ``q`` (Kuleshov et al.
2018). :func:`quantile_calibration_curve` returns the observed fraction of ``q <= level`` per
expected level, :func:`miscalibration_area` the area between that curve and the diagonal and
:func:`max_calibration_deviation` its largest vertical gap.

Labels ``y`` may be 0/1 or frequencies in [0, 1] (for histogram-aggregated data: one entry per
distinct prediction, ``y`` = fraction of positives, ``sample_weight`` = count).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.special import xlogy

from perception.validation import finite_array, probability_array

STRATEGIES = ("width", "size")


def _inputs(p, y, sample_weight=None, p_name: str = "p"):
    """Flattened probabilities, labels and weights (None when unweighted), all validated."""
    p = probability_array(p, p_name).astype(np.float64, copy=False).ravel()
    y_arr = np.asarray(y)
    if y_arr.dtype == bool:
        y_arr = y_arr.astype(np.float64)
    y_arr = probability_array(y_arr, "y").astype(np.float64, copy=False).ravel()
    if y_arr.shape != p.shape:
        raise ValueError(f"y must have one label per prediction ({p.size}), got {y_arr.size}")
    if p.size == 0:
        raise ValueError(f"{p_name} must hold at least one prediction")
    w = None
    if sample_weight is not None:
        w = finite_array(sample_weight, "sample_weight").ravel()
        if w.shape != p.shape:
            raise ValueError(f"sample_weight must have one weight per prediction ({p.size}), "
                             f"got {w.size}")
        if np.any(w < 0) or w.sum() <= 0:
            raise ValueError("sample_weight must be non-negative with a positive sum")
    return p, y_arr, w


def _n_bins(n_bins) -> int:
    if isinstance(n_bins, bool) or int(n_bins) != n_bins or n_bins < 1:
        raise ValueError(f"n_bins must be a positive integer, got {n_bins!r}")
    return int(n_bins)


@dataclass(frozen=True)
class ReliabilityBins:
    """Per-bin statistics of a reliability diagram.

    Attributes
    ----------
    strategy : str
        ``"width"`` or ``"size"``.
    lower, upper : ndarray (n_bins,)
        Bin limits: the bin edges for equal-width bins; the smallest and largest prediction in
        the bin for equal-size bins (NaN for an empty bin).
    weight : ndarray (n_bins,)
        Number of predictions (or their total sample weight) in each bin.
    mean_predicted : ndarray (n_bins,)
        Mean predicted probability per bin (NaN where empty).
    frequency : ndarray (n_bins,)
        Observed frequency of positives per bin (NaN where empty).
    """

    strategy: str
    lower: np.ndarray
    upper: np.ndarray
    weight: np.ndarray
    mean_predicted: np.ndarray
    frequency: np.ndarray

    @property
    def nonempty(self) -> np.ndarray:
        """Bool mask of the bins holding any weight."""
        return self.weight > 0

    @property
    def ece(self) -> float:
        """Weighted mean |mean predicted - frequency|; empty bins carry no weight."""
        keep = self.nonempty
        gaps = np.abs(self.mean_predicted[keep] - self.frequency[keep])
        return float(np.dot(self.weight[keep], gaps) / self.weight[keep].sum())


def bin_indices(p, n_bins: int = 10, strategy: str = "width", sample_weight=None) -> np.ndarray:
    """Bin of each prediction under the binning rules of :func:`ece`.

    Parameters
    ----------
    p : array_like
        Probabilities in [0, 1] (flattened).
    n_bins : int, default=10
    strategy : {"width", "size"}, default="width"
    sample_weight : array_like, optional

    Returns
    -------
    ndarray of int in ``[0, n_bins)``, one per prediction.
    """
    p = probability_array(p, "p").astype(np.float64, copy=False).ravel()
    n_bins = _n_bins(n_bins)
    if strategy == "width":
        # Bin b is [b/n, (b+1)/n); the last bin also holds p = 1. Comparing against the edge
        # array (not floor(p * n)) keeps a value equal to an edge in the bin the edge opens.
        edges = np.linspace(0.0, 1.0, n_bins + 1)
        return np.clip(np.searchsorted(edges, p, side="right") - 1, 0, n_bins - 1)
    if strategy == "size":
        order = np.argsort(p, kind="stable")
        if sample_weight is None:
            w = np.ones(p.size)
        else:
            w = finite_array(sample_weight, "sample_weight").ravel()
            if w.shape != p.shape or np.any(w < 0) or w.sum() <= 0:
                raise ValueError("sample_weight must be non-negative, one per prediction, "
                                 "with a positive sum")
        ws = w[order]
        # Each prediction goes to the bin holding the midpoint of its share of the cumulative
        # weight; with unit weights the k-th smallest of n lands in floor(n_bins (k + 1/2) / n).
        mid = np.cumsum(ws) - 0.5 * ws
        sorted_bins = np.minimum((n_bins * mid / ws.sum()).astype(np.int64), n_bins - 1)
        out = np.empty(p.size, dtype=np.int64)
        out[order] = sorted_bins
        return out
    raise ValueError(f"strategy must be one of {STRATEGIES}, got {strategy!r}")


def reliability_bins(p, y, n_bins: int = 10, strategy: str = "width",
                     sample_weight=None) -> ReliabilityBins:
    """Per-bin mean prediction, observed frequency and weight (the data of a reliability diagram).

    Parameters
    ----------
    p : array_like
        Predicted probabilities in [0, 1].
    y : array_like
        Labels (0/1, bool) or observed frequencies in [0, 1], same size as ``p``.
    n_bins : int, default=10
    strategy : {"width", "size"}, default="width"
        See :func:`ece` for the binning rules.
    sample_weight : array_like, optional
        Non-negative weight per prediction (e.g. counts of histogram-aggregated data).

    Returns
    -------
    ReliabilityBins
    """
    p, y, w = _inputs(p, y, sample_weight)
    n_bins = _n_bins(n_bins)
    b = bin_indices(p, n_bins, strategy, w)
    weights = np.ones(p.size) if w is None else w
    weight = np.bincount(b, weights=weights, minlength=n_bins)
    sum_p = np.bincount(b, weights=weights * p, minlength=n_bins)
    sum_y = np.bincount(b, weights=weights * y, minlength=n_bins)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean_p = np.where(weight > 0, sum_p / weight, np.nan)
        freq = np.where(weight > 0, sum_y / weight, np.nan)
    if strategy == "width":
        edges = np.linspace(0.0, 1.0, n_bins + 1)
        lower, upper = edges[:-1].copy(), edges[1:].copy()
    else:
        lower = np.full(n_bins, np.nan)
        upper = np.full(n_bins, np.nan)
        occupied = (weights > 0) if w is not None else np.ones(p.size, dtype=bool)
        lo = np.full(n_bins, np.inf)
        hi = np.full(n_bins, -np.inf)
        np.minimum.at(lo, b[occupied], p[occupied])
        np.maximum.at(hi, b[occupied], p[occupied])
        keep = weight > 0
        lower[keep], upper[keep] = lo[keep], hi[keep]
    return ReliabilityBins(strategy, lower, upper, weight, mean_p, freq)


def ece(p, y, n_bins: int = 10, strategy: str = "width", sample_weight=None) -> float:
    """Expected calibration error: sum over bins of (bin weight / total) * |mean p - frequency|.

    Binning rules:

    * ``"width"``: bin b covers ``[b / n_bins, (b + 1) / n_bins)``; the last bin is closed, so
      p = 0 lands in the first bin and p = 1 in the last. A value equal to an interior edge
      belongs to the bin that edge opens.
    * ``"size"``: predictions sorted by p (stable) are cut into ``n_bins`` runs of (nearly)
      equal count: the k-th smallest of n goes to bin ``floor(n_bins * (k + 1/2) / n)`` (k from
      0), so bin sizes differ by at most one. Ties may straddle a cut. With ``sample_weight``
      the same rule runs on cumulative weight (midpoint of each prediction's share), so a
      weighted prediction is never split between bins.

    Empty bins carry no weight.

    Parameters
    ----------
    p : array_like
        Predicted probabilities in [0, 1].
    y : array_like
        Labels (0/1, bool) or observed frequencies in [0, 1].
    n_bins : int, default=10
    strategy : {"width", "size"}, default="width"
    sample_weight : array_like, optional

    Returns
    -------
    float in [0, 1]

    References
    ----------
    Naeini, Cooper and Hauskrecht, "Obtaining well calibrated probabilities using Bayesian
    binning", AAAI 2015.
    """
    return reliability_bins(p, y, n_bins, strategy, sample_weight).ece


def _mean(values: np.ndarray, w) -> float:
    return float(values.mean() if w is None else np.dot(w, values) / w.sum())


def nll(p, y, sample_weight=None) -> float:
    """Mean negative log-likelihood ``-[y ln p + (1 - y) ln(1 - p)]`` (natural log).

    Nothing is clipped: a prediction of exactly 0 (or 1) for an observed positive (negative)
    gives ``inf``, which is the honest score of a certain, wrong prediction.

    Parameters
    ----------
    p, y, sample_weight : as in :func:`ece`.

    Returns
    -------
    float >= 0 (may be inf)
    """
    p, y, w = _inputs(p, y, sample_weight)
    with np.errstate(divide="ignore"):
        loss = -(xlogy(y, p) + xlogy(1.0 - y, 1.0 - p))
    return _mean(loss, w)


def brier(p, y, sample_weight=None) -> float:
    """Brier score: mean of ``(p - y)^2``.

    Parameters
    ----------
    p, y, sample_weight : as in :func:`ece`.

    Returns
    -------
    float in [0, 1]
    """
    p, y, w = _inputs(p, y, sample_weight)
    return _mean((p - y) ** 2, w)


def auc(p, y, sample_weight=None) -> float:
    """Area under the ROC curve (ties in ``p`` count one half, as in the Mann-Whitney U).

    Parameters
    ----------
    p : array_like
        Scores in [0, 1].
    y : array_like
        Labels (0/1 or bool; frequencies in [0, 1] count as fractional positives).
    sample_weight : array_like, optional

    Returns
    -------
    float in [0, 1]

    Raises
    ------
    ValueError
        If ``y`` holds only one class (the ROC curve is then undefined).
    """
    p, y, w = _inputs(p, y, sample_weight)
    w = np.ones(p.size) if w is None else w
    pos, neg = w * y, w * (1.0 - y)
    if pos.sum() <= 0 or neg.sum() <= 0:
        raise ValueError("y must contain both classes to compute the AUC")
    values, inverse = np.unique(p, return_inverse=True)
    pos_v = np.bincount(inverse, weights=pos, minlength=values.size)
    neg_v = np.bincount(inverse, weights=neg, minlength=values.size)
    # For each distinct score: negatives strictly below, plus half of those tied.
    neg_below = np.cumsum(neg_v) - neg_v
    return float(np.dot(pos_v, neg_below + 0.5 * neg_v) / (pos.sum() * neg.sum()))


# ---------------------------------------------------------------------------------------------
# Predicted CDF values (regression calibration)


def _cdf_values(q) -> np.ndarray:
    q = probability_array(q, "q").astype(np.float64, copy=False).ravel()
    if q.size == 0:
        raise ValueError("q must hold at least one CDF value")
    return np.sort(q)


def quantile_calibration_curve(q, levels=None) -> tuple[np.ndarray, np.ndarray]:
    """Observed fraction of predicted CDF values at or below each expected level.

    A calibrated forecaster's CDF values at the truth are uniform, so the curve follows the
    diagonal (Kuleshov et al. 2018, the "regression calibration plot").

    Parameters
    ----------
    q : array_like
        Predicted CDF at the true value, ``q_i = F_i(y_i)`` in [0, 1].
    levels : array_like, optional
        Expected levels in [0, 1]; default 101 levels 0, 0.01, ..., 1.

    Returns
    -------
    expected : ndarray
        The levels.
    observed : ndarray
        ``mean(q <= level)`` per level.
    """
    qs = _cdf_values(q)
    if levels is None:
        levels = np.linspace(0.0, 1.0, 101)
    levels = probability_array(levels, "levels").astype(np.float64).ravel()
    observed = np.searchsorted(qs, levels, side="right") / qs.size
    return levels, observed


def miscalibration_area(q) -> float:
    """Area between the quantile calibration curve and the diagonal, ``∫ |F̂(u) - u| du``.

    ``F̂`` is the empirical CDF of ``q``; the integral is computed exactly over the pieces where
    ``F̂`` is constant. 0 for a perfectly calibrated sample of infinite size, 0.5 at most.

    Parameters
    ----------
    q : array_like
        Predicted CDF values at the truth, in [0, 1].

    Returns
    -------
    float in [0, 0.5]
    """
    qs = _cdf_values(q)
    n = qs.size
    knots = np.concatenate([[0.0], qs, [1.0]])
    heights = np.arange(n + 1) / n  # F̂ on [knots[k], knots[k + 1])
    a, b = knots[:-1], knots[1:]
    # ∫_a^b |h - u| du in closed form, splitting where u crosses h.
    lo = np.clip(heights, a, b)
    below = (lo - a) * (heights - 0.5 * (a + lo))  # part with u < h
    above = (b - lo) * (0.5 * (lo + b) - heights)  # part with u > h
    return float(np.sum(below + above))


def max_calibration_deviation(q) -> float:
    """Largest vertical gap between the quantile calibration curve and the diagonal.

    ``sup_u |F̂(u) - u|``, the Kolmogorov-Smirnov distance of ``q`` from the uniform
    distribution.

    Parameters
    ----------
    q : array_like
        Predicted CDF values at the truth, in [0, 1].

    Returns
    -------
    float in [0, 1]
    """
    qs = _cdf_values(q)
    n = qs.size
    k = np.arange(1, n + 1)
    return float(max(np.max(k / n - qs), np.max(qs - (k - 1) / n)))
