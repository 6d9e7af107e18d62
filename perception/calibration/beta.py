"""Beta calibration of binary-event probabilities (presence, undetected objects).

The "abm" beta calibration map of Kull, Silva Filho and Flach (2017) is

    mu(p) = 1 / (1 + 1 / (e^c * p^a / (1 - p)^b)),

that is, logistic regression of the label on the two features ``ln p`` and ``-ln(1 - p)`` with
an intercept. The map is monotone non-decreasing only when a, b >= 0, so the fit here is the
maximum-likelihood fit under those two constraints: the unconstrained fit when it is feasible,
else the best of the fits with a = 0, with b = 0 and with a = b = 0 (for a convex likelihood the
constrained optimum is the best feasible optimum over these faces). This is the published
"refit without the negative feature" rule, made exact.

``ln 0`` is undefined, so probabilities are moved into ``[eps, 1 - eps]`` (eps = float64 machine
epsilon) before taking logs, in fitting and in prediction alike; 0 and 1 are valid inputs.
"""

from __future__ import annotations

import numpy as np
from scipy.special import expit

from perception.calibration import state as st
from perception.validation import check_fitted, finite_array, probability_array

_EPS = np.finfo(np.float64).eps
#: Ridge on a and b relative to the total sample weight. Negligible on data whose classes
#: overlap (relative change of the coefficients ~1e-9), it keeps the fit finite on perfectly
#: separable data, where the unpenalised likelihood has no maximiser.
_RIDGE = 1e-9


def _features(p: np.ndarray) -> np.ndarray:
    p = np.clip(p, _EPS, 1.0 - _EPS)
    return np.column_stack([np.log(p), -np.log1p(-p)])


def _objective(theta, X1, y, w, ridge):
    z = X1 @ theta
    loss = np.dot(w, np.logaddexp(0.0, z) - y * z)
    return loss + 0.5 * ridge * np.dot(theta[1:], theta[1:])


def _logistic_fit(X: np.ndarray, y: np.ndarray, w: np.ndarray, ridge: float,
                  max_iter: int = 200) -> tuple[np.ndarray, float]:
    """Newton's method with backtracking for weighted logistic regression.

    Returns the coefficients ``(intercept, *slopes)`` and the penalised objective.
    """
    X1 = np.column_stack([np.ones(len(y)), X])
    k = X1.shape[1]
    base = np.dot(w, y) / w.sum()
    theta = np.zeros(k)
    theta[0] = np.log(base) - np.log1p(-base)
    penalty = np.full(k, ridge)
    penalty[0] = 0.0
    f = _objective(theta, X1, y, w, ridge)
    for _ in range(max_iter):
        mu = expit(X1 @ theta)
        grad = X1.T @ (w * (mu - y)) + penalty * theta
        hess = (X1 * (w * mu * (1.0 - mu))[:, None]).T @ X1 + np.diag(penalty)
        step = np.linalg.lstsq(hess, grad, rcond=None)[0]
        if not np.all(np.isfinite(step)):
            break
        t = 1.0
        while True:
            cand = theta - t * step
            f_new = _objective(cand, X1, y, w, ridge)
            if f_new <= f - 1e-4 * t * np.dot(grad, step) or t < 1e-10:
                break
            t *= 0.5
        decrease = f - f_new
        if f_new <= f:
            theta, f = cand, f_new
        # Newton decrement is the natural scale-free stopping rule.
        if decrease <= 1e-13 * max(1.0, abs(f)) or np.dot(grad, step) < 1e-14 * w.sum():
            break
    return theta, f


class BetaCalibrator:
    """Beta calibration ("abm", with a, b >= 0) of probabilities for a binary event.

    Attributes
    ----------
    a_, b_, c_ : float
        Parameters of the map ``mu(p) = expit(c + a ln p - b ln(1 - p))``; a, b >= 0.
    n_samples_ : int
        Number of calibration samples seen by ``fit``.

    References
    ----------
    Kull, Silva Filho and Flach, "Beta calibration: a well-founded and easily implemented
    improvement on logistic calibration for binary classifiers", AISTATS 2017.

    Examples
    --------
    >>> import numpy as np
    >>> rng = np.random.default_rng(0)
    >>> p = rng.uniform(size=2000)
    >>> y = rng.uniform(size=2000) < p ** 2          # the truth is p squared
    >>> cal = BetaCalibrator().fit(p, y)
    >>> round(cal.a_, 1), round(cal.b_, 1)
    (2.0, 0.0)
    """

    def fit(self, p, y, sample_weight=None) -> BetaCalibrator:
        """Fit the map on held-out predictions ``p`` and their labels ``y``.

        Parameters
        ----------
        p : array_like of shape (n,)
            Uncalibrated probabilities in [0, 1].
        y : array_like of shape (n,)
            Labels: bool, 0/1, or frequencies in [0, 1].
        sample_weight : array_like of shape (n,), optional

        Returns
        -------
        self

        Raises
        ------
        ValueError
            If ``y`` holds a single class (all 0, all 1, or a single sample), or inputs are
            malformed.

        Notes
        -----
        A constant ``p`` (or one whose values all fall below eps or above 1 - eps) says
        nothing about the slopes: the fit is then ``a = b = 0`` and ``c`` the log-odds of the
        weighted base rate of ``y``, so every prediction is that base rate.
        """
        p, y, w = _check_fit_inputs(p, y, sample_weight)
        if np.dot(w, y) <= 0 or np.dot(w, 1.0 - y) <= 0:
            raise ValueError("y must contain both classes (positives and negatives) to fit a "
                             "calibration map")
        X = _features(p)
        ridge = _RIDGE * w.sum()
        if np.ptp(X[:, 0]) == 0.0:
            # Constant input: the data say nothing about a and b; the map is the base rate.
            (c,), _ = _logistic_fit(X[:, :0], y, w, ridge)
            a = b = 0.0
        else:
            a, b, c = self._constrained_fit(X, y, w, ridge)
        self.a_, self.b_, self.c_ = float(a), float(b), float(c)
        self.n_samples_ = int(p.size)
        return self

    @staticmethod
    def _constrained_fit(X, y, w, ridge):
        (c, a, b), _ = _logistic_fit(X, y, w, ridge)
        if a >= 0 and b >= 0:
            return a, b, c
        best = None
        for free in ([1], [0], []):  # a = 0, b = 0, a = b = 0
            theta, f = _logistic_fit(X[:, free], y, w, ridge)
            coef = np.zeros(2)
            coef[free] = theta[1:]
            if np.all(coef >= 0) and (best is None or f < best[0]):
                best = (f, coef[0], coef[1], theta[0])
        _, a, b, c = best
        return a, b, c

    def decision_function(self, p) -> np.ndarray:
        """The calibrated log-odds ``c + a ln p - b ln(1 - p)``, p moved into [eps, 1 - eps]."""
        check_fitted(self, "c_")
        p = probability_array(p, "p").astype(np.float64, copy=False)
        X = _features(p.ravel())
        z = np.full(p.size, self.c_)
        # a = 0 (or b = 0) drops its feature exactly, so 0 * ln(eps) never enters.
        if self.a_:
            z += self.a_ * X[:, 0]
        if self.b_:
            z += self.b_ * X[:, 1]
        return z.reshape(p.shape)

    def predict(self, p) -> np.ndarray:
        """Calibrated probabilities in [0, 1], same shape as ``p``."""
        return expit(self.decision_function(p))

    # serialisation ------------------------------------------------------------------------
    def to_dict(self) -> dict:
        """Learned state as plain JSON types."""
        check_fitted(self, "c_")
        return {"kind": "beta", "a": self.a_, "b": self.b_, "c": self.c_,
                "n_samples": self.n_samples_}

    @classmethod
    def from_dict(cls, state: dict, name: str = "state") -> BetaCalibrator:
        """Rebuild a fitted calibrator from :meth:`to_dict` output.

        Every field is checked (a, b >= 0 and c finite, an integer n_samples >= 1); a bad
        one raises ``ValueError`` naming it as a path under ``name``.
        """
        st.kind(state, name, "beta", "BetaCalibrator.to_dict")
        cal = cls()
        cal.a_ = st.real(state, "a", name, minimum=0.0)
        cal.b_ = st.real(state, "b", name, minimum=0.0)
        cal.c_ = st.real(state, "c", name)
        cal.n_samples_ = st.whole(state, "n_samples", name, minimum=1)
        return cal

    def __repr__(self) -> str:
        if hasattr(self, "c_"):
            return f"BetaCalibrator(a={self.a_:.4g}, b={self.b_:.4g}, c={self.c_:.4g})"
        return "BetaCalibrator()"


def _check_fit_inputs(p, y, sample_weight):
    p = probability_array(p, "p").astype(np.float64, copy=False)
    if p.ndim != 1:
        raise ValueError(f"p must be 1-D, got shape {p.shape}")
    if p.size == 0:
        raise ValueError("p must hold at least one prediction")
    y = np.asarray(y)
    if y.dtype == bool:
        y = y.astype(np.float64)
    y = probability_array(y, "y").astype(np.float64, copy=False)
    if y.shape != p.shape:
        raise ValueError(f"y must have shape {p.shape}, got {y.shape}")
    if sample_weight is None:
        w = np.ones(p.size)
    else:
        w = finite_array(sample_weight, "sample_weight", shape=p.shape)
        if np.any(w < 0) or w.sum() <= 0:
            raise ValueError("sample_weight must be non-negative with a positive sum")
    return p, y, w
