"""Quantile remapping of predicted CDF values (Kuleshov, Fenner and Ermon 2018).

A forecaster with CDF ``F`` is calibrated when ``q = F(y)`` is uniform on [0, 1]. Quantile
remapping learns a non-decreasing ``R: [0, 1] -> [0, 1]`` with ``R(p) ≈ P(q <= p)`` from held-out
CDF values, so the recalibrated forecaster ``R ∘ F`` is calibrated. Kuleshov et al. fit ``R`` by
isotonic regression of the empirical frequencies ``P̂(q_t) = #{s: q_s <= q_t} / n`` on ``q_t``;
those frequencies already increase with ``q_t``, so the isotonic fit is the empirical CDF of the
validation ``q`` itself. Here it is made continuous by linear interpolation between its knots,
with ``R(0) = 0`` and ``R(1) = 1`` when no validation value sits at an end.

For a Gaussian forecaster ``F(y) = Φ((y - μ) / σ)`` the remapped CDF ``R(Φ(z))`` is generally not
Gaussian. :attr:`QuantileCalibrator.shift_` and :attr:`QuantileCalibrator.scale_` summarise it by
the Gaussian ``Φ((z - m) / s)`` closest to it in the least-squares sense over probability levels
(``∫ (Φ((Φ⁻¹(u) - m) / s) - R(u))² du``), so that a recalibrated forecaster can still be used
where a Gaussian is required: mean ``μ + m σ``, standard deviation ``s σ``.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import least_squares
from scipy.stats import norm

from perception.calibration import state as st
from perception.validation import check_fitted, finite_array, probability_array

#: Probability levels (midpoints of 1000 equal pieces) on which the Gaussian summary is fitted.
_LEVELS = (np.arange(1000) + 0.5) / 1000


def remappable(q) -> bool:
    """Whether CDF values ``q`` (in [0, 1]) can be fitted: two distinct values inside (0, 1)."""
    x = np.unique(np.asarray(q, dtype=np.float64))
    return np.count_nonzero((x > 0.0) & (x < 1.0)) >= 2


class QuantileCalibrator:
    """Recalibration map for predicted CDF values.

    Parameters
    ----------
    max_knots : int, default=1000
        Most knots kept: with more distinct validation values, the empirical CDF is kept at
        ``max_knots`` evenly spaced quantiles (interpolation error below ``1 / max_knots``).

    Attributes
    ----------
    x_knots_, y_knots_ : ndarray
        Knots of the piecewise-linear map ``R`` (non-decreasing, from 0 to 1).
    shift_, scale_ : float
        The closest Gaussian to the remapped standard normal (see module docstring).
    n_samples_ : int
        Number of validation CDF values.

    References
    ----------
    Kuleshov, Fenner and Ermon, "Accurate uncertainties for deep learning using calibrated
    regression", ICML 2018.
    """

    def __init__(self, max_knots: int = 1000):
        self.max_knots = max_knots

    def fit(self, q) -> QuantileCalibrator:
        """Learn the remapping from held-out CDF values ``q = F(y)``.

        Parameters
        ----------
        q : array_like of shape (n,)
            Predicted CDF at the observed value, in [0, 1], with at least two distinct values
            strictly between 0 and 1.

        Returns
        -------
        self

        Raises
        ------
        ValueError
            If ``q`` is malformed, or degenerate: a single value, a constant, or values only at
            0 and 1 (standardised errors all beyond about ±8 where Φ rounds to 0 or 1). The
            piecewise-linear map through such knots would spread a point mass over [0, 1]
            (with every q = 1 it would even be the identity), so no map is a right answer.
        """
        if (isinstance(self.max_knots, bool) or int(self.max_knots) != self.max_knots
                or self.max_knots < 2):
            raise ValueError(f"max_knots must be an integer >= 2, got {self.max_knots!r}")
        q = probability_array(q, "q").astype(np.float64, copy=False)
        if q.ndim != 1 or q.size < 2:
            raise ValueError(f"q must be 1-D with at least two values, got shape {q.shape}")
        qs = np.sort(q)
        x = np.unique(qs)
        if not remappable(x):
            raise ValueError(f"q must hold at least two distinct values strictly between 0 and "
                             f"1 to define a remapping, got {x.size} distinct value(s) "
                             f"{x[:4].tolist()}")
        if x.size > self.max_knots:
            x = np.unique(np.quantile(qs, np.linspace(0.0, 1.0, int(self.max_knots))))
        y = np.searchsorted(qs, x, side="right") / qs.size
        if x[0] > 0.0:
            x, y = np.r_[0.0, x], np.r_[0.0, y]
        if x[-1] < 1.0:
            x, y = np.r_[x, 1.0], np.r_[y, 1.0]
        self.x_knots_, self.y_knots_ = x, y
        self.n_samples_ = int(q.size)
        self.shift_, self.scale_ = self._gaussian_summary()
        return self

    def _gaussian_summary(self) -> tuple[float, float]:
        target = self.predict(_LEVELS)
        z = norm.ppf(_LEVELS)

        def residual(theta):
            return norm.cdf((z - theta[0]) / np.exp(theta[1])) - target

        # Start from the remapped quartiles: they pin a shift and a scale.
        lo, med, hi = np.interp([0.25, 0.5, 0.75], target, z)
        s0 = (hi - lo) / (2 * norm.ppf(0.75)) if hi > lo else 1.0
        fit = least_squares(residual, [med, np.log(max(s0, 1e-3))], xtol=1e-12, ftol=1e-12)
        shift, scale = float(fit.x[0]), float(np.exp(fit.x[1]))
        if not (np.isfinite(shift) and 0.0 < scale < np.inf):
            raise ValueError(f"q has no Gaussian summary (shift={shift}, scale={scale})")
        return shift, scale

    def predict(self, q) -> np.ndarray:
        """Recalibrated CDF values ``R(q)`` in [0, 1], same shape as ``q``."""
        check_fitted(self, "x_knots_")
        q = probability_array(q, "q").astype(np.float64, copy=False)
        return np.interp(q, self.x_knots_, self.y_knots_)

    def standard_cdf(self, z) -> np.ndarray:
        """The remapped CDF of a standardised error ``z = (y - μ) / σ``: ``R(Φ(z))``."""
        z = finite_array(z, "z")
        return self.predict(norm.cdf(z))

    def gaussian_cdf(self, z) -> np.ndarray:
        """The Gaussian summary's CDF of a standardised error: ``Φ((z - shift_) / scale_)``."""
        check_fitted(self, "x_knots_")
        z = finite_array(z, "z")
        return norm.cdf((z - self.shift_) / self.scale_)

    def to_dict(self) -> dict:
        """Learned state as plain JSON types."""
        check_fitted(self, "x_knots_")
        return {"kind": "quantile", "max_knots": int(self.max_knots),
                "n_samples": self.n_samples_, "x": self.x_knots_.tolist(),
                "y": self.y_knots_.tolist(), "shift": self.shift_, "scale": self.scale_}

    @classmethod
    def from_dict(cls, state: dict, name: str = "state") -> QuantileCalibrator:
        """Rebuild a fitted calibrator from :meth:`to_dict` output.

        Every field is checked: knots in [0, 1], x strictly increasing from 0 to 1, y
        non-decreasing to 1, a finite shift, a finite scale > 0, integer counts. A bad one
        raises ``ValueError`` naming it as a path under ``name``.
        """
        st.kind(state, name, "quantile", "QuantileCalibrator.to_dict")
        cal = cls(max_knots=st.whole(state, "max_knots", name, minimum=2))
        x = st.probabilities(state, "x", name)
        y = st.probabilities(state, "y", name)
        if x.shape != y.shape or x.size < 2:
            raise ValueError(f"{name}['x'] and {name}['y'] must hold the same number (>= 2) "
                             f"of knots, got {x.size} and {y.size}")
        st.increasing(x, st.where(name, "x"), strict=True)
        st.increasing(y, st.where(name, "y"), strict=False)
        if x[0] != 0.0 or x[-1] != 1.0 or y[-1] != 1.0:
            raise ValueError(f"{name}['x'] must run from 0 to 1 and {name}['y'] end at 1, got "
                             f"x in [{x[0]}, {x[-1]}], y ending at {y[-1]}")
        cal.x_knots_, cal.y_knots_ = x, y
        cal.shift_ = st.real(state, "shift", name)
        cal.scale_ = st.real(state, "scale", name, minimum=0.0, strict=True)
        cal.n_samples_ = st.whole(state, "n_samples", name, minimum=2)
        return cal

    def __repr__(self) -> str:
        if hasattr(self, "x_knots_"):
            return (f"QuantileCalibrator(n_samples={self.n_samples_}, shift={self.shift_:.3g}, "
                    f"scale={self.scale_:.3g})")
        return f"QuantileCalibrator(max_knots={self.max_knots})"
