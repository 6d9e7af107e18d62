"""Pixel-wise calibration of BEV segmentation probabilities by isotonic regression.

One monotone map is applied to every cell (method paper §4.2). Isotonic regression is fitted on
the *distinct* predicted values, each weighted by how many validation cells carry it and labelled
with the fraction of those cells that were occupied. For isotonic regression this is exactly the
fit on all cells (tied inputs are pooled into their weighted mean label before the pool-adjacent-
violators pass either way), so tens of millions of cells cost one ``np.unique`` rather than a
pass over every cell. :class:`PixelCounts` builds that histogram frame by frame.

Isotonic outputs are floored at ``1 / n_val`` (n_val = number of validation cells): below the
smallest frequency a validation set of that size can resolve, a 0 would be an unsupported
certainty (Allikivi and Kull 2019). By the same argument they are capped at ``1 - 1 / n_val``
by default: the top block of the isotonic fit is often all positives, and a calibrated 1 makes
the NLL of any test cell that turns out free infinite.
"""

from __future__ import annotations

import numpy as np
from sklearn.isotonic import isotonic_regression

from perception.calibration import state as st
from perception.calibration.knots import KnotTable
from perception.grid import as_numpy
from perception.metrics import BinaryHistogram
from perception.validation import check_fitted, finite_array, probability_array


class PixelCounts:
    """Histogram of validation cells by distinct predicted value, built incrementally.

    Cells with 0/1 labels and no weights go into a
    :class:`perception.metrics.BinaryHistogram` (the evaluation's exact histogram: one integer
    key per cell, counted by one sort when first read); pre-aggregated cells (label fractions,
    or weights) are counted per distinct value as they come. Reading merges both.

    Examples
    --------
    >>> counts = PixelCounts()
    >>> counts.add(np.array([0.1, 0.1, 0.5]), np.array([0, 1, 1]))
    >>> counts.add(np.array([0.5]), np.array([0]))
    >>> counts.values, counts.counts, counts.positives
    (array([0.1, 0.5]), array([2., 2.]), array([1., 1.]))
    """

    def __init__(self):
        self._binary = BinaryHistogram()
        self._has_binary = False
        self._weighted: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        self._merged: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    def add(self, p, y, sample_weight=None) -> None:
        """Add cells: probabilities ``p`` and labels ``y`` (same shape, any ndim).

        ``y`` holds occupancy labels (bool, 0/1) or, with ``sample_weight``, fractions in
        [0, 1] (pre-aggregated cells).
        """
        p = probability_array(p, "p")
        y = np.asarray(y)
        if y.dtype != bool:
            y = probability_array(y, "y")
        if y.shape != p.shape:
            raise ValueError(f"y must have the shape of p {p.shape}, got {y.shape}")
        binary = y.dtype == bool or bool(np.all((y == 0) | (y == 1)))
        if sample_weight is None and binary:
            self._binary.add(p, y.astype(bool, copy=False))
            self._has_binary = True
        else:
            p, y = p.ravel(), y.ravel()
            if sample_weight is None:
                w = np.ones(p.size)
            else:
                w = finite_array(sample_weight, "sample_weight").ravel()
                if w.shape != p.shape:
                    raise ValueError(f"sample_weight must have one weight per cell ({p.size})")
                if np.any(w < 0):
                    raise ValueError("sample_weight must be non-negative")
            # +0.0 for -0.0, as the binary histogram keys do.
            values, inverse = np.unique(np.abs(p.astype(np.float64)), return_inverse=True)
            n = np.bincount(inverse, weights=w, minlength=values.size)
            pos = np.bincount(inverse, weights=w * y.astype(np.float64), minlength=values.size)
            self._weighted.append((values, n, pos))
        self._merged = None

    def merge(self, other: PixelCounts) -> None:
        """Add every cell counted by ``other`` (counts built elsewhere, e.g. on a worker).

        The histogram is then exactly that of adding the same cells here, in any order: counts
        and positives of 0/1 cells are integers, summed exactly in float64 (below 2**53 cells),
        and the distinct values are the union of both.
        """
        if not isinstance(other, PixelCounts):
            raise TypeError(f"other must be a PixelCounts, got {type(other).__name__}")
        if not (other._has_binary or other._weighted):
            return  # nothing was added to it
        self._weighted.append(other._histogram())
        self._merged = None

    def compact(self) -> PixelCounts:
        """Reduce the cells added so far to their histogram (distinct values, counts,
        positives), e.g. before sending the counts to another process; returns ``self``."""
        if self._has_binary or self._weighted:
            self._histogram()
        return self

    def _histogram(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if self._merged is not None:
            return self._merged
        parts = list(self._weighted)  # (sorted distinct values, counts, positives)
        if self._has_binary:
            parts.append((self._binary.values, self._binary.counts, self._binary.positives))
        if not parts:
            raise ValueError("no cells were added to these counts")
        if len(parts) == 1:
            merged = parts[0]
        else:
            values = np.concatenate([q[0] for q in parts])
            uniq = np.unique(values)
            where = np.searchsorted(uniq, values)
            n = np.bincount(where, np.concatenate([q[1] for q in parts]), uniq.size)
            pos = np.bincount(where, np.concatenate([q[2] for q in parts]), uniq.size)
            merged = (uniq, n, pos)
        # Keep the merged histogram only: it replaces the raw chunks.
        self._binary, self._has_binary = BinaryHistogram(), False
        self._weighted = [merged]
        self._merged = merged
        return merged

    @property
    def values(self) -> np.ndarray:
        """Distinct predicted values, ascending."""
        return self._histogram()[0]

    @property
    def counts(self) -> np.ndarray:
        """Number (total weight) of cells with each value."""
        return self._histogram()[1]

    @property
    def positives(self) -> np.ndarray:
        """Number (weight) of occupied cells with each value."""
        return self._histogram()[2]

    @property
    def n_cells(self) -> float:
        """Total number (weight) of cells added."""
        return float(self.counts.sum())


class PixelCalibrator:
    """Isotonic pixel-wise calibration with outputs floored at ``1 / n_val``.

    Parameters
    ----------
    floor : "auto" or float, default="auto"
        Lower bound of the calibrated probabilities. "auto" is ``1 / n_val``, the number of
        validation cells (the total ``sample_weight`` when weights are counts).
    ceiling : "auto", float or None, default="auto"
        Upper bound: "auto" is ``1 - floor_``; None leaves the isotonic values (up to 1).

    Attributes
    ----------
    x_thresholds_, y_thresholds_ : ndarray
        Knots of the fitted piecewise-linear non-decreasing map (redundant knots inside flat
        pieces removed); inputs outside the knots take the end values.
    floor_, ceiling_ : float
        The bounds applied to every output.
    n_val_ : float
        Number (total weight) of validation cells.

    References
    ----------
    Zadrozny and Elkan, "Transforming classifier scores into accurate multiclass probability
    estimates", KDD 2002. Allikivi and Kull, "Non-parametric Bayesian isotonic calibration:
    fighting over-confidence in binary classification", ECML PKDD 2019.
    """

    def __init__(self, floor="auto", ceiling="auto"):
        self.floor = floor
        self.ceiling = ceiling

    def fit(self, p, y, sample_weight=None) -> PixelCalibrator:
        """Fit on validation cells.

        Parameters
        ----------
        p : array_like, any shape
            Predicted cell probabilities in [0, 1].
        y : array_like, same shape
            Occupancy labels (bool, 0/1) or, for histogram input, fractions in [0, 1].
        sample_weight : array_like, optional
            Cell counts (or weights) of each entry.

        Returns
        -------
        self

        Notes
        -----
        Degenerate data have a closed-form answer: with every label 0 every output is
        ``floor_``, with every label 1 it is ``ceiling_``, and with one distinct ``p`` it is
        the (weighted) base rate of ``y`` within ``[floor_, ceiling_]``. Fewer than two cells
        under ``floor="auto"`` raise ``ValueError`` (the floor 1 / n_val would exceed the
        ceiling).
        """
        counts = PixelCounts()
        counts.add(p, y, sample_weight)
        return self.fit_counts(counts)

    def fit_counts(self, counts: PixelCounts) -> PixelCalibrator:
        """Fit on a :class:`PixelCounts` histogram (exactly the fit on the cells it counts)."""
        if not isinstance(counts, PixelCounts):
            raise TypeError(f"counts must be a PixelCounts, got {type(counts).__name__}")
        values, n, pos = counts.values, counts.counts, counts.positives
        keep = n > 0
        values, n, pos = values[keep], n[keep], pos[keep]
        if values.size == 0:
            raise ValueError("the calibration cells are empty: p holds no cell, or "
                             "sample_weight has no positive entry")
        n_val = float(n.sum())
        if isinstance(self.floor, str):
            if self.floor != "auto":
                raise ValueError(f"floor must be 'auto' or a probability, got {self.floor!r}")
            if n_val < 2:
                # 1/n_val >= 1 - 1/n_val: no probability is left between floor and ceiling.
                raise ValueError(f"floor='auto' (1 / n_val) needs at least two validation "
                                 f"cells (total sample_weight >= 2), got n_val={n_val:g}")
            floor = 1.0 / n_val
        else:
            floor = float(self.floor)
            if not 0.0 <= floor <= 1.0:
                raise ValueError(f"floor must lie in [0, 1], got {self.floor}")
        if self.ceiling is None:
            ceiling = 1.0
        elif isinstance(self.ceiling, str):
            if self.ceiling != "auto":
                raise ValueError(f"ceiling must be 'auto', None or a probability, "
                                 f"got {self.ceiling!r}")
            ceiling = 1.0 - floor
        else:
            ceiling = float(self.ceiling)
        if not floor <= ceiling <= 1.0:
            raise ValueError(f"ceiling must lie in [floor, 1] = [{floor}, 1], got {ceiling}")
        fitted = np.asarray(isotonic_regression(pos / n, sample_weight=n, increasing=True))
        # Only the ends of each constant run matter to linear interpolation.
        same_prev = np.r_[False, fitted[1:] == fitted[:-1]]
        same_next = np.r_[fitted[:-1] == fitted[1:], False]
        keep = ~(same_prev & same_next)
        self.x_thresholds_ = values[keep]
        self.y_thresholds_ = np.clip(fitted[keep], 0.0, 1.0)  # PAV means of [0, 1] labels
        self.floor_ = floor
        self.ceiling_ = ceiling
        self.n_val_ = n_val
        return self

    def predict(self, p) -> np.ndarray:
        """Calibrated probabilities in [floor_, ceiling_], same shape as ``p`` (float64).

        ``p`` may be a torch tensor (a model's output grid), converted as
        :func:`perception.grid.as_numpy` does.
        """
        check_fitted(self, "x_thresholds_")
        p = probability_array(as_numpy(p, "p"), "p")
        table = self._knot_table() if p.dtype == np.float32 else None
        if table is not None and table.finite:
            out = table(p)  # np.interp's numbers, without a search per cell
        else:
            out = np.interp(p.astype(np.float64, copy=False), self.x_thresholds_,
                            self.y_thresholds_)
        return np.clip(out, self.floor_, self.ceiling_, out=out)

    def _knot_table(self) -> KnotTable:
        """The lookup table of the current knots (built once, rebuilt if they are replaced)."""
        x, y = self.x_thresholds_, self.y_thresholds_
        cached = getattr(self, "_table", None)
        if cached is None or cached[0] is not x or cached[1] is not y:
            cached = self._table = (x, y, KnotTable(np.asarray(x, dtype=np.float64),
                                                    np.asarray(y, dtype=np.float64)))
        return cached[2]

    def __getstate__(self) -> dict:
        # The table is a cache (about 1.6 MB): rebuilt where it is used, not sent along.
        state = dict(self.__dict__)
        state.pop("_table", None)
        return state

    def to_dict(self) -> dict:
        """Learned state as plain JSON types (floats survive JSON exactly via repr)."""
        check_fitted(self, "x_thresholds_")
        def setting(v):
            return v if v is None or isinstance(v, str) else float(v)

        return {"kind": "isotonic", "floor": setting(self.floor),
                "ceiling": setting(self.ceiling), "floor_value": self.floor_,
                "ceiling_value": self.ceiling_, "n_val": self.n_val_,
                "x": self.x_thresholds_.tolist(), "y": self.y_thresholds_.tolist()}

    @classmethod
    def from_dict(cls, state: dict, name: str = "state") -> PixelCalibrator:
        """Rebuild a fitted calibrator from :meth:`to_dict` output.

        Every field is checked: settings "auto" (or None for the ceiling) or a probability,
        knots in [0, 1] (x strictly increasing, y non-decreasing), 0 <= floor_value <=
        ceiling_value <= 1 and n_val > 0. A bad one raises ``ValueError`` naming it as a path
        under ``name``.
        """
        st.kind(state, name, "isotonic", "PixelCalibrator.to_dict")
        floor = _setting(state, "floor", name, allow_none=False)
        ceiling = _setting(state, "ceiling", name, allow_none=True)
        cal = cls(floor=floor, ceiling=ceiling)
        x = st.probabilities(state, "x", name)
        y = st.probabilities(state, "y", name)
        if x.shape != y.shape:
            raise ValueError(f"{name}['x'] and {name}['y'] must hold the same number of knots, "
                             f"got {x.size} and {y.size}")
        st.increasing(x, st.where(name, "x"), strict=True)
        st.increasing(y, st.where(name, "y"), strict=False)
        cal.x_thresholds_, cal.y_thresholds_ = x, y
        cal.floor_ = st.real(state, "floor_value", name, minimum=0.0, maximum=1.0)
        cal.ceiling_ = st.real(state, "ceiling_value", name, minimum=cal.floor_, maximum=1.0)
        cal.n_val_ = st.real(state, "n_val", name, minimum=0.0, strict=True)
        return cal

    def __repr__(self) -> str:
        if hasattr(self, "x_thresholds_"):
            return (f"PixelCalibrator(knots={self.x_thresholds_.size}, "
                    f"floor={self.floor_:.3g}, n_val={self.n_val_:.0f})")
        return f"PixelCalibrator(floor={self.floor!r})"


def _setting(state, key: str, name: str, *, allow_none: bool):
    """A floor/ceiling setting read back from a state: "auto", a probability (or None)."""
    value = st.field(state, key, name)
    if value == "auto" or (value is None and allow_none):
        return value
    if isinstance(value, str) or value is None:
        options = '"auto", None or a probability' if allow_none else '"auto" or a probability'
        raise ValueError(f"{st.where(name, key)} must be {options}, got {value!r}")
    return st.real(state, key, name, minimum=0.0, maximum=1.0)
