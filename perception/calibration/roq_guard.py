"""Covariate-shift guard of the final ROQ map: the identity where the scene is unlike the fit's.

The final ROQ map (:class:`~perception.calibration.roq.ROQMap`) learns how the composed ROQ of
the validation scenes errs, e.g. that forecasts over-predict corridor occupancy at t >= 2.
A scene family with other tracks and other sensor settings can err the other way, and no
validation data of one family reveals that. What a query can observe is its own scene: the
:func:`~perception.calibration.roq.frame_covariates` of its detections (how many, how
confident, how far they reach, how much of the grid their masks cover).
:class:`CovariateGuard` measures how far a frame's covariates lie from the validation frames'
(the Mahalanobis distance, per timestep) and gives the final map a weight ``w`` in [0, 1]:

* ``w = 1`` up to ``d_in``, the ``inner`` quantile (default 0.9) of the validation frames' own
  distances: the scene looks like those the map was fitted on;
* ``w = 0`` from ``d_out = outer * d_in`` (default 2): the scene is unlike every validation
  scene, and the composed ROQ is left as it is;
* linear in between.

The guarded ROQ is ``w * map(q) + (1 - w) * q``: for one frame (one ``w``) a convex
combination of two increasing functions of q, so it never reorders the regions of a frame.
"""

from __future__ import annotations

import numpy as np

from perception.calibration import state as st
from perception.validation import (
    check_fitted,
    finite_array,
    probability,
    probability_array,
    real_number,
)

#: Ridge added to the covariance of the validation covariates, relative to its trace / k.
_RIDGE = 1e-3


class CovariateGuard:
    """Weight of the final ROQ map by how familiar a frame's scene covariates are.

    Parameters
    ----------
    inner : float, default=0.9
        Quantile of the validation frames' distances up to which the map keeps full weight.
    outer : float, default=2.0
        The weight reaches 0 at ``outer`` times that distance (> 1).

    Attributes
    ----------
    centre_ : list of ndarray (k,)
        Mean covariates of the validation frames, per timestep.
    precision_ : list of ndarray (k, k)
        Inverse of their (slightly ridged) covariance, per timestep.
    d_in_ : list of float
        The ``inner`` quantile of the validation frames' distances, per timestep.
    n_frames_ : list of int
    n_timesteps_ : int
    """

    def __init__(self, inner: float = 0.9, outer: float = 2.0):
        self.inner = probability(inner, "inner")
        outer = real_number(outer, "outer")
        if not outer > 1.0:
            raise ValueError(f"outer must be above 1, got {outer}")
        self.outer = outer

    def fit(self, covariates_per_t) -> CovariateGuard:
        """Fit on the validation frames' covariates.

        Parameters
        ----------
        covariates_per_t : sequence of array_like (n_frames, k)
            One array per timestep, one row per validation frame
            (:func:`~perception.calibration.roq.frame_covariates`).

        Returns
        -------
        self
        """
        per_t = list(covariates_per_t)
        if not per_t:
            raise ValueError("covariates_per_t must hold at least one timestep")
        self.centre_, self.precision_, self.d_in_, self.n_frames_ = [], [], [], []
        k = None
        for t, c in enumerate(per_t):
            c = finite_array(c, f"covariates_per_t[{t}]")
            if c.ndim != 2 or c.shape[0] < 2 or (k is not None and c.shape[1] != k):
                raise ValueError(f"covariates_per_t[{t}] must be (n_frames >= 2, k) with one "
                                 f"k for every timestep, got shape {c.shape}")
            k = c.shape[1]
            centre = c.mean(axis=0)
            cov = np.atleast_2d(np.cov(c, rowvar=False))
            cov = cov + np.eye(k) * _RIDGE * max(np.trace(cov) / k, 1e-12)
            precision = np.linalg.inv(cov)
            self.centre_.append(centre)
            self.precision_.append((precision + precision.T) / 2)
            d = self._distance(c, centre, self.precision_[-1])
            self.d_in_.append(max(float(np.quantile(d, self.inner)), 1e-12))
            self.n_frames_.append(int(c.shape[0]))
        self.n_timesteps_ = len(per_t)
        return self

    @staticmethod
    def _distance(c, centre, precision) -> np.ndarray:
        z = np.atleast_2d(c) - centre
        return np.sqrt(np.maximum(np.einsum("ij,jk,ik->i", z, precision, z), 0.0))

    def distance(self, covariates, t: int) -> np.ndarray:
        """Mahalanobis distances (n,) of frames' covariates (n, k) from the fit's at ``t``."""
        check_fitted(self, "centre_")
        t = self._t(t)
        c = finite_array(np.atleast_2d(covariates), "covariates",
                         shape=(None, self.centre_[t].size))
        return self._distance(c, self.centre_[t], self.precision_[t])

    def weight(self, covariates, t: int) -> np.ndarray:
        """Weight (n,) in [0, 1] of the final map for frames' covariates (n, k) at ``t``."""
        d = self.distance(covariates, t)
        d_in = self.d_in_[self._t(t)]
        d_out = self.outer * d_in
        return np.clip((d_out - d) / (d_out - d_in), 0.0, 1.0)

    def blend(self, composed, mapped, weight) -> np.ndarray:
        """The guarded ROQ ``w * mapped + (1 - w) * composed`` (arrays in [0, 1])."""
        q = probability_array(composed, "composed").astype(float)
        m = probability_array(mapped, "mapped").astype(float)
        w = probability_array(np.broadcast_to(weight, q.shape), "weight").astype(float)
        return w * m + (1.0 - w) * q

    def _t(self, t) -> int:
        if isinstance(t, bool) or not isinstance(t, (int, np.integer)):
            raise TypeError(f"t must be an integer, got {type(t).__name__}")
        if not 0 <= t < self.n_timesteps_:
            raise ValueError(f"t must be in [0, {self.n_timesteps_ - 1}], got {t}")
        return int(t)

    def to_dict(self) -> dict:
        """Learned state as plain JSON types."""
        check_fitted(self, "centre_")
        return {"kind": "covariate-guard", "inner": self.inner, "outer": self.outer,
                "centre": [c.tolist() for c in self.centre_],
                "precision": [p.tolist() for p in self.precision_],
                "d_in": list(self.d_in_), "n_frames": list(self.n_frames_)}

    @classmethod
    def from_dict(cls, state: dict, name: str = "state") -> CovariateGuard:
        """Rebuild from :meth:`to_dict` output, every field checked (ValueError naming it)."""
        st.kind(state, name, "covariate-guard", "CovariateGuard.to_dict")
        inner = st.real(state, "inner", name, minimum=0.0)
        outer = st.real(state, "outer", name)
        try:
            out = cls(inner, outer)
        except (TypeError, ValueError) as err:
            raise ValueError(f"{st.where(name, 'inner')} / {st.where(name, 'outer')}: {err}") \
                from None
        centres = st.seq(st.field(state, "centre", name), st.where(name, "centre"))
        n = len(centres)
        if n == 0:
            raise ValueError(f"{st.where(name, 'centre')} must hold at least one timestep")
        precisions = st.seq(st.field(state, "precision", name), st.where(name, "precision"), n)
        d_in = st.seq(st.field(state, "d_in", name), st.where(name, "d_in"), n)
        frames = st.seq(st.field(state, "n_frames", name), st.where(name, "n_frames"), n)
        out.centre_, out.precision_, out.d_in_, out.n_frames_ = [], [], [], []
        k = None
        for t in range(n):
            cpath = f"{st.where(name, 'centre')}[{t}]"
            c = np.array([st._number(v, f"{cpath}[{i}]")
                          for i, v in enumerate(st.seq(centres[t], cpath))], dtype=float)
            k = c.size if k is None else k
            if c.size != k or k == 0:
                raise ValueError(f"{cpath} must hold {k or 'at least one'} numbers")
            ppath = f"{st.where(name, 'precision')}[{t}]"
            rows = st.seq(precisions[t], ppath, k)
            p = np.array([[st._number(v, f"{ppath}[{i}][{j}]")
                           for j, v in enumerate(st.seq(r, f"{ppath}[{i}]", k))]
                          for i, r in enumerate(rows)], dtype=float)
            dpath = f"{st.where(name, 'd_in')}[{t}]"
            d = st._number(d_in[t], dpath)
            if not d > 0:
                raise ValueError(f"{dpath} must be positive, got {d}")
            fpath = f"{st.where(name, 'n_frames')}[{t}]"
            f = frames[t]
            if isinstance(f, bool) or not isinstance(f, int) or f < 2:
                raise ValueError(f"{fpath} must be an integer >= 2, got {f!r}")
            out.centre_.append(c)
            out.precision_.append(p)
            out.d_in_.append(float(d))
            out.n_frames_.append(f)
        out.n_timesteps_ = n
        return out

    def __repr__(self) -> str:
        if hasattr(self, "centre_"):
            return f"CovariateGuard(inner={self.inner}, outer={self.outer}, T={self.n_timesteps_})"
        return f"CovariateGuard(inner={self.inner}, outer={self.outer})"


def frame_rows(covariates, frames) -> np.ndarray:
    """One row of per-region scene covariates per distinct frame (first occurrence order).

    Parameters
    ----------
    covariates : array_like (n, k)
        Scene covariates repeated on every region of a frame.
    frames : array_like of int (n,)
        The frame of each row.
    """
    frames = np.asarray(frames)
    _, first = np.unique(frames, return_index=True)
    return np.asarray(covariates, dtype=float)[np.sort(first)]
