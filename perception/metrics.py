"""Calibration metrics for probabilities and for predicted CDF values (docs/design.md §9.5).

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

Millions of grid cells are aggregated exactly by :class:`BinaryHistogram` (one integer sort of
float bit patterns) and judged by :func:`histogram_metrics` and
:func:`histogram_reliability_bins`, which give the numbers of the functions above on the
histogram in a few vector passes.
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


# ---------------------------------------------------------------------------------------------
# Histogram-aggregated binary events (millions of grid cells)


class BinaryHistogram:
    """Exact histogram of probabilities with 0/1 labels, built chunk by chunk.

    Each cell is kept as one integer: the bit pattern of its probability shifted left by one,
    with the label in the lowest bit. For non-negative floats the bit patterns sort like the
    values, so one integer sort of all cells yields every distinct value with its count and its
    number of positives: no float comparison sort, no index array, nothing rounded. float32
    input stays 32 bits wide; float64 input (or a mix) is counted on float64 patterns.

    Examples
    --------
    >>> h = BinaryHistogram()
    >>> h.add(np.array([0.1, 0.1, 0.5], dtype=np.float32), np.array([False, True, True]))
    >>> h.add(np.array([0.5], dtype=np.float32), np.array([False]))
    >>> h.counts, h.positives
    (array([2., 2.]), array([1., 1.]))
    """

    def __init__(self):
        self._chunks: list[np.ndarray] = []
        self._merged: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    def add(self, p, y) -> None:
        """Add cells: probabilities ``p`` (float) and labels ``y`` (bool or 0/1), same shape."""
        p = probability_array(p, "p")
        y = np.asarray(y)
        if y.shape != p.shape:
            raise ValueError(f"y must have the shape of p {p.shape}, got {y.shape}")
        if y.dtype != bool:
            if not np.all((y == 0) | (y == 1)):
                raise ValueError("y must hold 0/1 labels")
            y = y.astype(bool)
        # Masking the sign bit turns -0.0 (the one negative value a probability check passes)
        # into +0.0.
        if p.dtype == np.float32:
            bits = np.ascontiguousarray(p).ravel().view(np.uint32) & np.uint32(0x7FFFFFFF)
            key = (bits << np.uint32(1)) | y.ravel().astype(np.uint32)
        else:
            key = _float64_keys(p.astype(np.float64, copy=False).ravel(), y.ravel())
        self._chunks.append(key)
        self._merged = None

    def merge(self, other: BinaryHistogram) -> None:
        """Add every cell of ``other`` (a histogram built elsewhere, e.g. on a worker).

        The result is exactly that of adding the same cells here: the cells are kept as
        integer keys and counted by one sort, whatever the order of ``add`` and ``merge``.
        """
        if not isinstance(other, BinaryHistogram):
            raise TypeError(f"other must be a BinaryHistogram, got {type(other).__name__}")
        self._chunks.extend(other._chunks)
        self._merged = None

    def _histogram(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if self._merged is not None:
            return self._merged
        if not self._chunks:
            raise ValueError("no cells were added to this histogram")
        if all(c.dtype == np.uint32 for c in self._chunks):
            keys = np.sort(np.concatenate(self._chunks))
            pattern = keys >> np.uint32(1)
            as_float = np.float32
        else:
            keys = np.sort(np.concatenate([_widen(c) for c in self._chunks]))
            pattern = keys >> np.uint64(1)
            as_float = np.float64
        if keys.size == 0:  # only empty chunks were added: an empty histogram
            empty = np.zeros(0)
            self._merged = (empty, empty, empty)
            return self._merged
        starts = np.flatnonzero(np.r_[True, pattern[1:] != pattern[:-1]])
        counts = np.diff(np.r_[starts, keys.size]).astype(np.float64)
        positives = np.add.reduceat((keys & 1).astype(np.float64), starts)
        values = pattern[starts].view(as_float).astype(np.float64)
        self._chunks = [keys]  # sorted already: a later add re-sorts cheaply
        self._merged = (values, counts, positives)
        return self._merged

    @property
    def values(self) -> np.ndarray:
        """Distinct probabilities, ascending (float64)."""
        return self._histogram()[0]

    @property
    def counts(self) -> np.ndarray:
        """Number of cells with each value."""
        return self._histogram()[1]

    @property
    def positives(self) -> np.ndarray:
        """Number of positive cells with each value."""
        return self._histogram()[2]


def _float64_keys(p: np.ndarray, y: np.ndarray) -> np.ndarray:
    bits = p.view(np.uint64) & np.uint64(0x7FFFFFFFFFFFFFFF)
    return (bits << np.uint64(1)) | y.astype(np.uint64)


def _widen(keys: np.ndarray) -> np.ndarray:
    if keys.dtype == np.uint64:
        return keys
    values = (keys >> np.uint32(1)).view(np.float32).astype(np.float64)
    return _float64_keys(values, (keys & 1).astype(bool))


def _segment_sums(x: np.ndarray, bounds: np.ndarray) -> np.ndarray:
    """Sums of x over the runs [bounds[b], bounds[b + 1]) (0 for an empty run)."""
    out = np.zeros(bounds.size - 1)
    nonempty = bounds[1:] > bounds[:-1]
    if nonempty.any():
        out[nonempty] = np.add.reduceat(x, bounds[:-1][nonempty])
    return out


class _RunningCounts:
    """Cumulative sums of non-negative counts at chosen positions, without a full cumsum:
    block totals once, then one block's partial sum per query (counts are whole numbers, so
    every order of summation gives the same float)."""

    BLOCK = 4096

    def __init__(self, n: np.ndarray):
        self.n = n
        starts = np.arange(0, n.size, self.BLOCK)
        self.before = np.concatenate([[0.0], np.cumsum(np.add.reduceat(n, starts))])
        self.total = float(self.before[-1])

    def at(self, i: int) -> float:
        """``sum(n[:i + 1])``."""
        block = i // self.BLOCK
        return float(self.before[block] + self.n[block * self.BLOCK: i + 1].sum())

    def first_reaching(self, x: float) -> int:
        """Smallest i with ``sum(n[:i + 1]) >= x`` (the size of n when none)."""
        block = int(np.searchsorted(self.before, x, side="left")) - 1
        if block < 0:
            return 0
        if block >= self.before.size - 1:
            return self.n.size
        lo = block * self.BLOCK
        local = self.before[block] + np.cumsum(self.n[lo: lo + self.BLOCK])
        return lo + int(np.searchsorted(local, x, side="left"))


def _size_bounds(running: _RunningCounts, n_bins: int) -> np.ndarray:
    """Run limits of equal-size bins under :func:`bin_indices`' weighted rule, for entries in
    their binning order: entry i goes to ``min(floor(n_bins * mid_i / total), n_bins - 1)`` with
    ``mid_i = sum(n[:i + 1]) - n[i] / 2``. The first entry of bin j is found by bisection on the
    cumulative counts and checked with that very expression, so no entry changes bin."""
    n, total, size = running.n, running.total, running.n.size

    def bin_of(i):
        return min(int(n_bins * (running.at(i) - 0.5 * n[i]) / total), n_bins - 1)

    bounds = [0]
    for j in range(1, n_bins):
        # mid_i lies between the cumulative counts before and after entry i.
        i = max(running.first_reaching(j * total / n_bins) - 1, bounds[-1])
        while i < size and bin_of(i) < j:
            i += 1
        while i > bounds[-1] and bin_of(i - 1) >= j:
            i -= 1
        bounds.append(i)
    bounds.append(size)
    return np.asarray(bounds)


def histogram_metrics(p, counts, positives, n_bins: int = 10):
    """ECE (both binnings), NLL, Brier score and mean of histogram-aggregated binary events.

    The numbers :func:`ece`, :func:`nll` and :func:`brier` give for ``(p, positives / counts,
    sample_weight=counts)``, computed in a few passes: equal-size bins keep each distinct value
    in one bin, as the weighted rule does. The Brier score is that of the underlying events
    (``sum(counts p^2 - 2 p positives + positives) / sum(counts)``), not of the per-value
    frequencies, which would leave out the spread of the labels among tied predictions.

    Parameters
    ----------
    p : array_like (D,) or dict of str to array_like (D,)
        Predicted probability of each histogram entry, or several predictors of the same
        events. Equal-size bins follow the order of ``p`` (stable), so entries sorted by an
        underlying value with ``p`` a non-decreasing function of it are binned as that value
        would be.
    counts : array_like (D,)
        Number of events with each prediction (> 0).
    positives : array_like (D,)
        Number of them that were positive, in [0, counts].
    n_bins : int, default=10

    Returns
    -------
    dict
        ``ece_width``, ``ece_size``, ``nll``, ``brier``, ``mean_predicted``; for a dict ``p``,
        one such dict per predictor.
    """
    n = finite_array(counts, "counts").astype(np.float64, copy=False).ravel()
    pos = finite_array(positives, "positives").astype(np.float64, copy=False).ravel()
    if pos.shape != n.shape:
        raise ValueError(f"positives must have one entry per count ({n.size}), got {pos.size}")
    if n.size == 0:
        raise ValueError("counts must hold at least one entry")
    if np.any(n <= 0) or np.any(pos < 0) or np.any(pos > n):
        raise ValueError("counts must be > 0 and positives in [0, counts]")
    n_bins = _n_bins(n_bins)
    many = isinstance(p, dict)
    predictors = p if many else {"p": p}
    running = _RunningCounts(n)
    total = running.total
    n_pos = float(pos.sum())
    size_bounds = None
    negatives = n - pos
    has_pos = pos > 0
    has_neg = negatives > 0
    all_neg = bool(has_neg.all())
    out = {}
    for name, values in predictors.items():
        values = probability_array(values, "p" if not many else f"p[{name!r}]")
        values = values.astype(np.float64, copy=False).ravel()
        if values.shape != n.shape:
            raise ValueError(f"p must have one prediction per count ({n.size}), got "
                             f"{values.size}")
        weighted = n * values
        row = {"mean_predicted": float(weighted.sum() / total)}
        in_order = bool(np.all(values[1:] >= values[:-1]))
        for strategy in STRATEGIES:
            if in_order and strategy == "width":
                edges = np.linspace(0.0, 1.0, n_bins + 1)
                bounds = np.r_[0, np.searchsorted(values, edges[1:-1], side="left"), n.size]
            elif in_order:
                if size_bounds is None:
                    size_bounds = _size_bounds(running, n_bins)
                bounds = size_bounds
            else:
                b = bin_indices(values, n_bins, strategy, n)
                gaps = np.abs(np.bincount(b, weights=weighted, minlength=n_bins)
                              - np.bincount(b, weights=pos, minlength=n_bins))
                row[f"ece_{strategy}"] = float(gaps.sum() / total)
                continue
            gaps = np.abs(_segment_sums(weighted, bounds) - _segment_sums(pos, bounds))
            row[f"ece_{strategy}"] = float(gaps.sum() / total)
        with np.errstate(divide="ignore", invalid="ignore"):
            # xlogy's convention 0 log 0 = 0: only entries with positives (negatives) carry
            # log p (log(1 - p)); log(1 - p) as the per-event loss has always been computed.
            loss_pos = np.sum(pos[has_pos] * np.log(values[has_pos]))
            if all_neg:
                loss_neg = np.sum(negatives * np.log(1.0 - values))
            else:
                loss_neg = np.sum(negatives[has_neg] * np.log(1.0 - values[has_neg]))
        row["nll"] = float(-(loss_pos + loss_neg) / total)
        # Products summed elementwise rather than by a BLAS dot, whose threads cost more than
        # the arithmetic at this size.
        row["brier"] = float((np.sum(weighted * values) - 2.0 * np.sum(values * pos) + n_pos)
                             / total)
        out[name] = row
    return out if many else out["p"]


def histogram_reliability_bins(p, counts, positives, n_bins: int = 10,
                               strategy: str = "width") -> ReliabilityBins:
    """:func:`reliability_bins` of histogram-aggregated events, ``(p, positives / counts,
    sample_weight=counts)``, without a sort or per-entry bin indices when ``p`` is already
    non-decreasing (as the values of a :class:`BinaryHistogram` and monotone maps of them are).

    Parameters
    ----------
    p, counts, positives, n_bins :
        As in :func:`histogram_metrics` (one predictor).
    strategy : {"width", "size"}, default="width"

    Returns
    -------
    ReliabilityBins
    """
    p = probability_array(p, "p").astype(np.float64, copy=False).ravel()
    n = finite_array(counts, "counts").astype(np.float64, copy=False).ravel()
    pos = finite_array(positives, "positives").astype(np.float64, copy=False).ravel()
    if n.shape != p.shape or pos.shape != p.shape:
        raise ValueError(f"counts and positives must have one entry per prediction ({p.size})")
    if p.size == 0:
        raise ValueError("p must hold at least one prediction")
    if np.any(n <= 0) or np.any(pos < 0) or np.any(pos > n):
        raise ValueError("counts must be > 0 and positives in [0, counts]")
    n_bins = _n_bins(n_bins)
    if strategy not in STRATEGIES:
        raise ValueError(f"strategy must be one of {STRATEGIES}, got {strategy!r}")
    if not np.all(p[1:] >= p[:-1]):
        return reliability_bins(p, pos / n, n_bins, strategy, n)
    edges = np.linspace(0.0, 1.0, n_bins + 1)
    if strategy == "width":
        bounds = np.r_[0, np.searchsorted(p, edges[1:-1], side="left"), p.size]
    else:
        bounds = _size_bounds(_RunningCounts(n), n_bins)
    weight = _segment_sums(n, bounds)
    keep = weight > 0
    with np.errstate(invalid="ignore", divide="ignore"):
        mean_p = np.where(keep, _segment_sums(n * p, bounds) / weight, np.nan)
        freq = np.where(keep, _segment_sums(pos, bounds) / weight, np.nan)
    if strategy == "width":
        lower, upper = edges[:-1].copy(), edges[1:].copy()
    else:
        lower = np.full(n_bins, np.nan)
        upper = np.full(n_bins, np.nan)
        lower[keep] = p[bounds[:-1][keep]]
        upper[keep] = p[bounds[1:][keep] - 1]
    return ReliabilityBins(strategy, lower, upper, weight, mean_p, freq)
