"""Region-aware undetected-object calibration and the final monotone ROQ calibration.

Object-wise calibration fixes each part of the ROQ on its own; what a planner consumes is their
composition over its corridors, where correlated objects, masks overlapping the region and the
region's size all bias it. Two maps act on the region level (method ``"roq-cal"``):

* :class:`RegionUndetectedCalibrator` — the undetected-object probability conditioned on what
  the region is: beta calibration with covariates,
  ``logit p_cal = c + a ln p - b ln(1 - p) + w · z(region)``, with a, b >= 0 so that it stays
  monotone in the raw p (``p = min(raw p_uo, 1)``) for any fixed region, and the covariates
  ``z`` = (ln area in m², distance of the region's centroid from the ego in units of 10 m,
  share of the region's cells inside detection masks, one indicator per timestep t >= 1).
  Fitted by maximum likelihood (L-BFGS-B with the bounds a, b >= 0; a 1e-6 ridge per sample
  on the covariate weights keeps separable data finite) on every region of every family.
* :class:`ROQMap` — a beta map (a, b >= 0) per region family and timestep from the composed
  ROQ to the observed occupancy, applied last. Monotone in the ROQ, so it never reorders the
  regions of one family at one timestep. Each (family, timestep) keeps the composed ROQ
  unless a map fitted on the family's own data (on itself, on the family's timesteps t >= 2
  pooled, or on all its timesteps) beats leaving it as it is in cross-validation over whole
  drives by more than one standard error (the map pooled over every family is only the
  fallback where the family has too little to fit on: it describes other shapes). A queried
  region is assigned the family of the fitted region nearest its shape (ln area and
  ln(perimeter² / area)), unless the family is named: corridors,
  step corridors, boxes and tiles differ in area by factors of 2-20 and the step corridors,
  between boxes and corridors in area, are told apart by their elongation.
"""

from __future__ import annotations

import numpy as np
import shapely
from scipy.optimize import minimize
from scipy.special import expit

from perception.calibration import state as st
from perception.calibration.beta import BetaCalibrator
from perception.calibration.families import shape_features
from perception.regions import RegionSet, cell_sums, prefix_sums
from perception.validation import check_fitted, finite_array, probability_array

_EPS = np.finfo(np.float64).eps
#: Covariates of a region, in the order of :func:`region_covariates`' columns.
COVARIATES = ("log_area", "distance", "mask_share")
#: Scene covariates of a frame at one timestep, in the order of :func:`frame_covariates`.
FRAME_COVARIATES = ("log_detections", "mean_presence", "far_detection", "mask_coverage")
#: Ridge on the covariate weights, per unit of total sample weight.
_RIDGE = 1e-6


def region_covariates(grid, detections, regions: RegionSet) -> np.ndarray:
    """Covariates (M, 3) of each region: ln area (m²), centroid distance / 10 m, mask share.

    Parameters
    ----------
    grid : BEVGrid
        The grid the detections came from (for the cells of each region).
    detections : sequence of Detection
        Detections of the timestep, with masks of the grid's shape (or none).
    regions : RegionSet

    Returns
    -------
    ndarray (M, 3)
        The mask share is the fraction of the region's cells (cell centres inside it) lying in
        the union of the detection masks; 0 for a region holding no cell centre.
    """
    geoms = np.array(regions.geometries, dtype=object)
    area = shapely.area(geoms)
    centroid = shapely.get_coordinates(shapely.centroid(geoms))
    union = np.zeros(grid.shape)
    for d in detections:
        if d.mask is not None:
            union[d.mask] = 1.0
    cells = cell_sums(grid, np.ones(grid.shape), regions)
    covered = cell_sums(grid, None, regions, prefix=prefix_sums(union)) if union.any() \
        else np.zeros(len(regions))
    share = np.divide(covered, cells, out=np.zeros(len(regions)), where=cells > 0)
    return np.column_stack([np.log(np.maximum(area, 1e-12)),
                            np.hypot(centroid[:, 0], centroid[:, 1]) / 10.0,
                            np.clip(share, 0.0, 1.0)])


def frame_covariates(grid, detections) -> np.ndarray:
    """Scene covariates (4,) of one frame at one timestep, observable at query time.

    They describe the scene rather than a region, and travel between scene families (a
    denser crowd, a shorter detection range, more false positives all move them):
    ln(1 + number of detections), their mean presence probability (0 with none), the
    distance of the farthest detection's mean from the ego in units of 10 m (0 with none),
    and the share of the grid's cells inside the union of the detection masks.

    Parameters
    ----------
    grid : BEVGrid or None
        The grid of the masks; None: the masks' own shape (a mask coverage of 0 without any).
    detections : sequence of Detection
        The (calibrated) detections of the timestep, with masks of the grid's shape or none.

    Returns
    -------
    ndarray (4,)
    """
    n = len(detections)
    if n == 0:
        return np.array([0.0, 0.0, 0.0, 0.0])
    presence = np.array([d.presence_probability for d in detections], dtype=float)
    means = np.array([d.mean for d in detections], dtype=float).reshape(n, 2)
    masks = [d.mask for d in detections if d.mask is not None]
    shape = grid.shape if grid is not None else (masks[0].shape if masks else (1,))
    union = np.zeros(shape, dtype=bool)
    for m in masks:
        union |= m
    return np.array([np.log1p(n), float(presence.mean()),
                     float(np.hypot(means[:, 0], means[:, 1]).max()) / 10.0,
                     float(union.mean())])


def _design(p, covariates, t, n_timesteps):
    p = np.clip(p, _EPS, 1.0 - _EPS)
    onehot = np.zeros((p.size, max(n_timesteps - 1, 0)))
    rows = np.flatnonzero(t > 0)
    onehot[rows, t[rows] - 1] = 1.0
    return np.column_stack([np.log(p), -np.log1p(-p)]), np.column_stack([covariates, onehot])


class RegionUndetectedCalibrator:
    """Beta calibration of p_uo with region covariates (see the module docstring).

    Attributes
    ----------
    a_, b_, c_ : float
        Weights of ln p, -ln(1 - p) (both >= 0) and the intercept.
    weights_ : ndarray
        Weights of the standardised covariates, then of the timestep indicators (t = 1..T-1).
    centre_, scale_ : ndarray (3,)
        Standardisation of the covariates learned in ``fit``.
    n_timesteps_ : int
    n_samples_ : int
    """

    def fit(self, p, covariates, t, y, n_timesteps: int | None = None):
        """Fit on validation regions.

        Parameters
        ----------
        p : array_like (n,)
            Raw p_uo clipped to 1, in [0, 1].
        covariates : array_like (n, 3)
            :func:`region_covariates` of each region.
        t : array_like of int (n,)
            Timestep of each sample.
        y : array_like (n,)
            Undetected-object label (bool or 0/1).
        n_timesteps : int, optional
            Timesteps covered (default: ``max(t) + 1``).

        Returns
        -------
        self
        """
        p = probability_array(p, "p").astype(float).ravel()
        cov = finite_array(covariates, "covariates", shape=(p.size, len(COVARIATES)))
        t = np.asarray(t)
        if t.shape != p.shape or not np.issubdtype(t.dtype, np.integer) or np.any(t < 0):
            raise ValueError("t must hold one non-negative integer timestep per sample")
        y = probability_array(np.asarray(y, dtype=float), "y").ravel()
        if y.shape != p.shape:
            raise ValueError(f"y must have shape {p.shape}, got {y.shape}")
        if not 0 < y.sum() < y.size:
            raise ValueError(f"y must contain both classes to fit a calibration map "
                             f"({int(y.sum())} positives of {y.size})")
        n_t = int(t.max()) + 1 if n_timesteps is None else int(n_timesteps)
        if n_t <= t.max():
            raise ValueError(f"n_timesteps must exceed every t, got {n_t}")
        self.centre_ = cov.mean(axis=0)
        self.scale_ = np.where(cov.std(axis=0) > 1e-12, cov.std(axis=0), 1.0)
        base, extra = _design(p, (cov - self.centre_) / self.scale_, t, n_t)
        # Timesteps absent from the data keep a zero indicator weight (no information).
        X = np.column_stack([np.ones(p.size), base, extra])
        k = X.shape[1]
        ridge = np.full(k, _RIDGE * p.size)
        ridge[:3] = 0.0

        def objective(theta):
            z = X @ theta
            loss = np.sum(np.logaddexp(0.0, z) - y * z) + 0.5 * np.dot(ridge * theta, theta)
            grad = X.T @ (expit(z) - y) + ridge * theta
            return loss, grad

        rate = y.mean()
        theta0 = np.zeros(k)
        theta0[0] = np.log(rate) - np.log1p(-rate)
        bounds = [(None, None), (0.0, None), (0.0, None)] + [(None, None)] * (k - 3)
        res = minimize(objective, theta0, jac=True, method="L-BFGS-B", bounds=bounds,
                       options={"maxiter": 2000, "ftol": 1e-12, "gtol": 1e-8})
        theta = res.x
        self.c_, self.a_, self.b_ = float(theta[0]), float(theta[1]), float(theta[2])
        self.weights_ = np.asarray(theta[3:], dtype=float)
        self.n_timesteps_ = n_t
        self.n_samples_ = int(p.size)
        return self

    def decision_function(self, p, covariates, t: int) -> np.ndarray:
        """Calibrated log-odds of raw p_uo values (clipped to 1) of regions at timestep t."""
        check_fitted(self, "c_")
        p = probability_array(np.minimum(np.asarray(p, dtype=float), 1.0), "p").ravel()
        cov = finite_array(covariates, "covariates", shape=(p.size, len(COVARIATES)))
        t = int(t)
        if not 0 <= t < self.n_timesteps_:
            raise ValueError(f"t must be in [0, {self.n_timesteps_ - 1}], got {t}")
        base, extra = _design(p, (cov - self.centre_) / self.scale_,
                              np.full(p.size, t), self.n_timesteps_)
        z = self.c_ + extra @ self.weights_
        # a = 0 (or b = 0) drops its feature exactly, so 0 * ln(eps) never enters.
        if self.a_:
            z = z + self.a_ * base[:, 0]
        if self.b_:
            z = z + self.b_ * base[:, 1]
        return z

    def predict(self, p, covariates, t: int) -> np.ndarray:
        """Calibrated p_uo in [0, 1] of each region."""
        return expit(self.decision_function(p, covariates, t))

    def to_dict(self) -> dict:
        """Learned state as plain JSON types."""
        check_fitted(self, "c_")
        return {"kind": "region-beta", "a": self.a_, "b": self.b_, "c": self.c_,
                "weights": self.weights_.tolist(), "centre": self.centre_.tolist(),
                "scale": self.scale_.tolist(), "n_timesteps": self.n_timesteps_,
                "n_samples": self.n_samples_}

    @classmethod
    def from_dict(cls, state: dict, name: str = "state") -> RegionUndetectedCalibrator:
        """Rebuild from :meth:`to_dict` output, every field checked (ValueError naming it)."""
        st.kind(state, name, "region-beta", "RegionUndetectedCalibrator.to_dict")
        cal = cls()
        cal.a_ = st.real(state, "a", name, minimum=0.0)
        cal.b_ = st.real(state, "b", name, minimum=0.0)
        cal.c_ = st.real(state, "c", name)
        cal.n_timesteps_ = st.whole(state, "n_timesteps", name, minimum=1)
        cal.n_samples_ = st.whole(state, "n_samples", name, minimum=1)
        k = len(COVARIATES)
        cal.weights_ = _reals(state, "weights", name, k + cal.n_timesteps_ - 1)
        cal.centre_ = _reals(state, "centre", name, k)
        cal.scale_ = _reals(state, "scale", name, k)
        if np.any(cal.scale_ <= 0):
            raise ValueError(f"{st.where(name, 'scale')} must hold positive numbers")
        return cal

    def __repr__(self) -> str:
        if hasattr(self, "c_"):
            return f"RegionUndetectedCalibrator(a={self.a_:.4g}, b={self.b_:.4g})"
        return "RegionUndetectedCalibrator()"


def _reals(state, key, name, length) -> np.ndarray:
    path = st.where(name, key)
    values = st.seq(st.field(state, key, name), path)
    if len(values) != length:
        raise ValueError(f"{path} must hold {length} numbers, got {len(values)}")
    return np.array([st._number(v, f"{path}[{i}]") for i, v in enumerate(values)], dtype=float)


def _shapes(state, name, log_area) -> list:
    """The ``shapes`` field of a ROQMap family (see :attr:`ROQMap.shapes_`); absent (files
    written before it existed): one shape per timestep, its median ln area, matched by area."""
    if "shapes" not in state:
        return [np.array([[a, np.nan]]) for a in log_area]
    path = st.where(name, "shapes")
    per_t = st.seq(state["shapes"], path, len(log_area))
    out = []
    for t, rows in enumerate(per_t):
        rpath = f"{path}[{t}]"
        rows = st.seq(rows, rpath)
        if not rows:
            raise ValueError(f"{rpath} must hold at least one shape")
        arr = np.empty((len(rows), 2))
        for i, row in enumerate(rows):
            row = st.seq(row, f"{rpath}[{i}]", 2)
            arr[i, 0] = st._number(row[0], f"{rpath}[{i}][0]")
            arr[i, 1] = np.nan if row[1] is None else st._number(row[1], f"{rpath}[{i}][1]")
        out.append(arr)
    return out


def _distinct(features) -> np.ndarray:
    """The distinct rows of (n, 2) shape features (to 1e-9), NaN (area only) kept."""
    f = np.round(np.asarray(features, dtype=float), 9)
    # np.unique tells NaNs apart: stand them in with +inf, then put them back.
    rows = np.unique(np.where(np.isnan(f), np.inf, f), axis=0)
    return np.where(np.isinf(rows), np.nan, rows)


#: Where a ROQ map came from (see :class:`ROQMap`).
SOURCES = ("own", "kept", "late-pooled", "family-pooled", "pooled", "identity")
#: Timesteps from which a family's "late-pooled" map pools (the predicted timesteps whose
#: occupancy differs little from one to the next, each with few positives of its own).
LATE_T = 2


def _folds(groups, n_folds: int = 5):
    """Fold of each sample: whole groups (drives) dealt round-robin; None for < 2 groups."""
    names = np.unique(groups)
    if names.size < 2:
        return None
    fold_of = {g: i % min(n_folds, names.size) for i, g in enumerate(names)}
    return np.array([fold_of[g] for g in groups])


def _cv_gain(q, y, groups, train_on, fit, enough, n_folds: int = 5):
    """How much a map lowers the Brier score of one (family, t) against the identity, in
    cross-validation with whole drives held out: (mean over folds, its standard error).

    ``train_on(held_out_groups) -> (q, y)`` gives the training data of a fold (the (family, t)
    itself, or a pool of several, without the held-out drives). A fold whose training data
    cannot be fitted predicts the composed ROQ unchanged (no gain).
    """
    fold = _folds(groups, n_folds)
    gains = []
    for k in np.unique(fold):
        rows = fold == k
        held = np.unique(groups[rows])
        tq, ty = train_on(held)
        base = float(np.mean((q[rows] - y[rows]) ** 2))
        if enough(ty):
            pred = fit(tq, ty).predict(np.clip(q[rows], 0.0, 1.0))
            gains.append(base - float(np.mean((pred - y[rows]) ** 2)))
        else:
            gains.append(0.0)
    gains = np.asarray(gains)
    se = float(gains.std(ddof=1) / np.sqrt(gains.size)) if gains.size > 1 else 0.0
    return float(gains.mean()), se


def identity_map() -> BetaCalibrator:
    """The beta map with a = b = 1, c = 0: ``mu(p) = p``."""
    cal = BetaCalibrator()
    cal.a_, cal.b_, cal.c_, cal.n_samples_ = 1.0, 1.0, 0.0, 1
    return cal


def _features(entry) -> np.ndarray:
    """(n, 2) shape features of a fit entry's regions (NaN compactness when only areas)."""
    f = np.asarray(entry[2], dtype=float)
    if f.ndim == 1:
        return np.column_stack([f, np.full(f.size, np.nan)])
    return f


class ROQMap:
    """Final monotone ROQ calibration: a beta map per region family and timestep.

    Attributes
    ----------
    maps_ : dict family -> list of BetaCalibrator, one per timestep
    log_area_ : dict family -> list of float
        Median ln area (m²) of the family's fitted regions, per timestep.
    shapes_ : dict family -> list of ndarray (k, 2)
        The distinct shapes (ln area, ln(perimeter² / area)) of the family's fitted regions,
        per timestep (second column NaN where the fit was given areas only, or for files
        written before shapes were saved: such a family is matched by area alone).
    source_ : dict family -> list of str
        Where each map came from: "own" (fitted on the (family, t) itself), "late-pooled"
        (on the family's timesteps >= 2), "family-pooled" (on all its timesteps), "pooled"
        (on everything), "kept" (the identity: no map beat it in cross-validation over
        drives) or "identity" (nothing to fit on).
    n_timesteps_ : int
    """

    def fit(self, samples: dict, n_timesteps: int, min_class_samples: int = 10) -> ROQMap:
        """Fit from ``{(family, t): (q, y, features[, groups])}``: composed ROQ, label, region
        shape (ln areas (n,), or :func:`~perception.calibration.families.shape_features`
        (n, 2)) and, optionally, the drive (sequence) of each sample as integers.

        With groups, each (family, t) takes the identity unless a map fitted on the family's
        own data (its own, the late-pooled over t >= 2, the family-pooled over every t) lowers
        the Brier score in cross-validation over drives (5 folds of whole drives, every
        candidate refitted without the held-out drives and judged on that (family, t) only)
        by more than one standard error over the folds; the largest such gain wins. Regions
        of one frame are strongly correlated, so the drives, not the regions, are the units.
        Where none of those maps can be fitted (too few samples of a class), and without
        groups: its own map when it has ``min_class_samples`` of each class, else the
        late-pooled, the family-pooled, the map pooled over every family, the identity.

        Returns
        -------
        self
        """
        families = sorted({f for f, _ in samples})
        if not families:
            raise ValueError("samples must hold at least one (family, t) entry")
        n_t = int(n_timesteps)

        def enough(y):
            return y.size >= 2 and min(y.sum(), y.size - y.sum()) >= min_class_samples

        def beta(q, y):
            return BetaCalibrator().fit(np.clip(q, 0.0, 1.0), y)

        def pool(keys):
            """Concatenated (q, y, groups) of ``keys`` (groups -1 where none were given)."""
            es = [samples[k] for k in keys]
            if not es:
                return np.zeros(0), np.zeros(0), np.zeros(0, dtype=int)
            return (np.concatenate([np.asarray(e[0], dtype=float) for e in es]),
                    np.concatenate([np.asarray(e[1], dtype=float) for e in es]),
                    np.concatenate([np.asarray(e[3]) if len(e) > 3
                                    else np.full(len(e[0]), -1) for e in es]))

        def pools_of(f, t):
            """Candidate pools of (f, t), simplest first: name -> keys."""
            mine = [(f, tt) for tt in range(n_t) if (f, tt) in samples]
            out = {"own": [(f, t)]}
            late = [k for k in mine if k[1] >= LATE_T]
            if t >= LATE_T and len(late) > 1:
                out["late-pooled"] = late
            if len(mine) > 1:
                out["family-pooled"] = mine
            if len(samples) > len(mine):
                out["pooled"] = list(samples)
            return out

        def candidates_of(f, t):
            """Pools the cross-validation may choose for (f, t) with data of its own: the
            family's own timesteps only (a map of every family's regions, tiles included,
            describes other shapes than f's; it stays the fallback where f has too little)."""
            return {k: v for k, v in pools_of(f, t).items() if k != "pooled"}

        fitted: dict = {}

        def fit_pool(name, keys):
            key = tuple(keys)
            if key not in fitted:
                q, y, _ = pool(keys)
                fitted[key] = beta(q, y) if enough(y) else None
            return fitted[key]

        self.maps_, self.log_area_, self.shapes_, self.source_ = {}, {}, {}, {}
        for f in families:
            mine = [samples[(f, t)] for t in range(n_t) if (f, t) in samples]
            feats = np.vstack([_features(e) for e in mine])
            maps, src, logs, shapes = [], [], [], []
            for t in range(n_t):
                entry = samples.get((f, t))
                ft = feats if entry is None else _features(entry)
                logs.append(float(np.median(ft[:, 0])))
                shapes.append(_distinct(ft))
                pools = pools_of(f, t) if entry is not None else {
                    k: v for k, v in pools_of(f, t).items() if k != "own"}
                has_groups = entry is not None and len(entry) > 3
                if has_groups and _folds(np.asarray(entry[3])) is not None and any(
                        fit_pool(k, v) is not None for k, v in candidates_of(f, t).items()):
                    name, m = self._choose(entry, candidates_of(f, t), pool, beta, enough,
                                           fit_pool)
                else:
                    name, m = "identity", None
                    for cand, keys in pools.items():
                        m = fit_pool(cand, keys)
                        if m is not None:
                            name = cand
                            break
                maps.append(identity_map() if m is None else m)
                src.append(name)
            self.maps_[f], self.source_[f] = maps, src
            self.log_area_[f], self.shapes_[f] = logs, shapes
        self.n_timesteps_ = n_t
        return self

    @staticmethod
    def _choose(entry, pools, pool, beta, enough, fit_pool):
        """The (source, map) a (family, t) with drives takes (identity: map None).

        A map replaces the identity only when its cross-validated gain in Brier score exceeds
        one standard error over the folds (the one-standard-error rule: with a handful of
        drives, a smaller gain is noise); among those, the largest gain wins.
        """
        q = np.asarray(entry[0], dtype=float)
        y = np.asarray(entry[1], dtype=float)
        groups = np.asarray(entry[3])
        best_gain, best_name, best_map = 0.0, "kept", None
        for name, keys in pools.items():
            if fit_pool(name, keys) is None:
                continue
            pq, py, pg = pool(keys)

            def train_on(held, pq=pq, py=py, pg=pg):
                keep = ~np.isin(pg, held)
                return pq[keep], py[keep]

            gain, se = _cv_gain(q, y, groups, train_on, beta, enough)
            if gain > se and gain > best_gain:
                best_gain, best_name, best_map = gain, name, fit_pool(name, keys)
        return best_name, best_map

    @property
    def families(self) -> tuple:
        """Names of the fitted families."""
        check_fitted(self, "maps_")
        return tuple(self.maps_)

    def family_of(self, regions: RegionSet, t: int) -> np.ndarray:
        """The family assigned to each region at timestep ``t``: the nearest by shape.

        Distance to a family: the least ``|d ln area| + |d ln(perimeter² / area)|``
        (:func:`~perception.calibration.families.shape_features`) to one of the shapes it was
        fitted on at ``t`` (nearest region, not the family's median: the braking corridor is
        as short as a step corridor); shapes known by area only (older files) are matched on
        the area term alone.
        """
        check_fitted(self, "maps_")
        feats = shape_features(regions)
        names = list(self.maps_)
        dist = np.empty((len(feats), len(names)))
        for j, f in enumerate(names):
            ref = self.shapes_[f][t]
            d = np.abs(feats[:, None, 0] - ref[None, :, 0])
            d = d + np.where(np.isnan(ref[None, :, 1]), 0.0,
                             np.abs(feats[:, None, 1] - ref[None, :, 1]))
            dist[:, j] = d.min(axis=1)
        return np.array(names, dtype=object)[np.argmin(dist, axis=1)]

    def predict(self, q, t: int, family=None, regions: RegionSet | None = None) -> np.ndarray:
        """Mapped ROQ of composed ROQ values ``q`` at timestep ``t``.

        Parameters
        ----------
        q : array_like (M,)
            Composed ROQ values in [0, 1].
        t : int
        family : str, optional
            Family whose map to use for every value. Default: assigned per region by area
            (needs ``regions``).
        regions : RegionSet, optional
            The regions of ``q`` (for the assignment by area).
        """
        check_fitted(self, "maps_")
        q = probability_array(q, "q").astype(float).ravel()
        if not 0 <= t < self.n_timesteps_:
            raise ValueError(f"t must be in [0, {self.n_timesteps_ - 1}], got {t}")
        if family is not None:
            if family not in self.maps_:
                raise ValueError(f"family must be one of {tuple(self.maps_)}, got {family!r}")
            return self.maps_[family][t].predict(q)
        if regions is None or len(regions) != q.size:
            raise ValueError("regions (one per value of q) are needed when family is None")
        out = np.empty(q.size)
        assigned = self.family_of(regions, t)
        for f in set(assigned):
            rows = assigned == f
            out[rows] = self.maps_[f][t].predict(q[rows])
        return out

    def to_dict(self) -> dict:
        """Learned state as plain JSON types."""
        check_fitted(self, "maps_")
        return {"kind": "roq-map", "n_timesteps": self.n_timesteps_,
                "families": {f: {"maps": [m.to_dict() for m in self.maps_[f]],
                                 "log_area": list(self.log_area_[f]),
                                 "shapes": [[[float(a), None if np.isnan(b) else float(b)]
                                             for a, b in ref] for ref in self.shapes_[f]],
                                 "source": list(self.source_[f])} for f in self.maps_}}

    @classmethod
    def from_dict(cls, state: dict, name: str = "state") -> ROQMap:
        """Rebuild from :meth:`to_dict` output, every field checked (ValueError naming it)."""
        st.kind(state, name, "roq-map", "ROQMap.to_dict")
        out = cls()
        n = out.n_timesteps_ = st.whole(state, "n_timesteps", name, minimum=1)
        fname = st.where(name, "families")
        fams = st.obj(st.field(state, "families", name), fname)
        if not fams:
            raise ValueError(f"{fname} must hold at least one family")
        out.maps_, out.log_area_, out.shapes_, out.source_ = {}, {}, {}, {}
        for f, entry in fams.items():
            path = st.where(fname, f)
            mpath = st.where(path, "maps")
            out.maps_[f] = [BetaCalibrator.from_dict(m, f"{mpath}[{t}]") for t, m in
                            enumerate(st.seq(st.field(entry, "maps", path), mpath, n))]
            out.log_area_[f] = _reals(entry, "log_area", path, n).tolist()
            out.shapes_[f] = _shapes(entry, path, out.log_area_[f])
            spath = st.where(path, "source")
            src = st.seq(st.field(entry, "source", path), spath, n)
            if any(s not in SOURCES for s in src):
                raise ValueError(f"{spath} holds an unknown source")
            out.source_[f] = list(src)
        return out

    def __repr__(self) -> str:
        if hasattr(self, "maps_"):
            return f"ROQMap(families={list(self.maps_)}, T={self.n_timesteps_})"
        return "ROQMap()"
