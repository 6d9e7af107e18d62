"""Calibration of oriented-box extents: length, width and heading spread of box detections.

A box detection's extent (:func:`perception.detect.box_from_blob`) is read off the blob's
second moments: the sides assume a uniform box blurred by a known amount, and the heading's
standard deviation is a heuristic. Both are corrected here, per timestep, from validation
ground truth (``Frame.gt_boxes``) matched to the true-positive detections:

* **Sizes.** ``log L_true = a + b log L_est`` by least squares, separately for length and
  width (a linear map of the logarithms: calibrated sides stay positive without clipping, and
  a pure scale bias is ``b = 1``). It is the regression of the truth on the estimate, so it
  predicts the expected true size given the blob (a prediction never fitted on the truth).
* **Heading spread.** The heading error, wrapped to (−π/2, π/2] because a box is the same
  turned by π, is modelled as a wrapped normal of period π with standard deviation
  ``k σ_raw`` (σ_raw the detection's own ``heading_sd``); ``k`` is the maximum-likelihood scale.
  Calibrated spreads are capped at :data:`perception.detect.MAX_HEADING_SD` (2 rad), where the
  wrapped normal is uniform over the period within 1e-4: a wider one is the same distribution.

A timestep with fewer than ``min_samples`` matched detections uses the map fitted on all
timesteps together (recorded in :attr:`BoxExtentCalibrator.pooled_`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize_scalar

from perception.boxes import BoxExtent
from perception.calibration import state as st
from perception.calibration.labels import owner_map
from perception.detect import MAX_HEADING_SD
from perception.grid import BEVGrid

#: Images of the wrapped normal summed on each side (period π; ample for sd <= 2 rad).
_WRAPS = 4
#: Smallest raw heading spread the scale multiplies (a blob always gives more).
_MIN_SD = 1e-6


def wrap_heading(angle) -> np.ndarray:
    """Angles modulo π, in (−π/2, π/2] (the heading error of a box, front and back alike)."""
    a = np.asarray(angle, dtype=float)
    return np.pi / 2 - np.mod(np.pi / 2 - a, np.pi)


@dataclass
class BoxSamples:
    """Matched (estimate, truth) pairs of box detections at one timestep, 1-D arrays."""

    length: np.ndarray
    width: np.ndarray
    heading: np.ndarray
    heading_sd: np.ndarray
    true_length: np.ndarray
    true_width: np.ndarray
    true_heading: np.ndarray

    @classmethod
    def empty(cls) -> BoxSamples:
        return cls(*(np.zeros(0) for _ in range(7)))

    @classmethod
    def concatenate(cls, parts) -> BoxSamples:
        parts = list(parts)
        if not parts:
            return cls.empty()
        return cls(*(np.concatenate([getattr(p, f) for p in parts])
                     for f in ("length", "width", "heading", "heading_sd", "true_length",
                               "true_width", "true_heading")))

    def __len__(self) -> int:
        return int(self.length.size)


def matched_objects(grid: BEVGrid, detections, gt_occupancy, gt_centres) -> np.ndarray:
    """The ground-truth object each detection is matched to, -1 for a false positive.

    The rule of :func:`perception.calibration.labels.label_timestep`: occupied cells belong to
    the nearest ground-truth centre; among the objects with a cell inside a detection's mask,
    the one whose centre is nearest the detection's mean.

    Returns
    -------
    ndarray of int (K,)
    """
    occupied = np.asarray(gt_occupancy, dtype=bool)
    centres = np.asarray(gt_centres, dtype=float).reshape(-1, 2)
    owner = owner_map(grid, occupied, centres)
    out = np.full(len(detections), -1, dtype=np.int64)
    for i, d in enumerate(detections):
        if d.mask is None or d.mask.shape != grid.shape:
            raise ValueError(f"detections[{i}] needs a mask of shape {grid.shape}")
        hit = np.unique(owner[d.mask & occupied])
        hit = hit[hit >= 0]
        if hit.size:
            out[i] = hit[np.argmin(((centres[hit] - d.mean) ** 2).sum(axis=1))]
    return out


def box_samples(grid: BEVGrid, detections, gt_occupancy, gt_centres, gt_boxes) -> BoxSamples:
    """The matched pairs of one timestep: box detections that hit a ground-truth object.

    Parameters
    ----------
    grid : BEVGrid
    detections : sequence of Detection
        Raw detections of the timestep, with masks; those without a BoxExtent are skipped.
    gt_occupancy : ndarray of bool (H, W)
    gt_centres : ndarray (n, 2)
    gt_boxes : ndarray (n, 3)
        Rows (heading, length, width) of the ground-truth objects (``Frame.gt_boxes[t]``).
    """
    match = matched_objects(grid, detections, gt_occupancy, gt_centres)
    keep = [i for i, d in enumerate(detections)
            if match[i] >= 0 and isinstance(d.extent, BoxExtent)]
    if not keep:
        return BoxSamples.empty()
    ext = [detections[i].extent for i in keep]
    truth = np.asarray(gt_boxes, dtype=float).reshape(-1, 3)[match[keep]]
    return BoxSamples(np.array([e.length for e in ext]), np.array([e.width for e in ext]),
                      np.array([e.heading for e in ext]), np.array([e.heading_sd for e in ext]),
                      truth[:, 1].copy(), truth[:, 2].copy(), truth[:, 0].copy())


def _log_linear(est, true) -> tuple[float, float]:
    """(a, b) of ``log true = a + b log est`` by least squares; b = 1 for a constant estimate."""
    x, y = np.log(est), np.log(true)
    dx = x - x.mean()
    sxx = float(dx @ dx)
    if sxx <= 1e-12 * max(1.0, x.size):
        return float(np.mean(y - x)), 1.0
    b = float(dx @ (y - y.mean())) / sxx
    return float(y.mean() - b * x.mean()), b


def wrapped_normal_logpdf(error, sd) -> np.ndarray:
    """Log density of the wrapped normal of period π at ``error`` (radians), per element."""
    e = np.asarray(error, dtype=float)[..., None] + np.pi * np.arange(-_WRAPS, _WRAPS + 1)
    s = np.asarray(sd, dtype=float)[..., None]
    z = e / s
    return (np.logaddexp.reduce(-0.5 * z**2, axis=-1) - np.log(s[..., 0])
            - 0.5 * np.log(2 * np.pi))


def heading_scale(error, sd_raw) -> float:
    """Maximum-likelihood k of ``error ~ wrapped N(0, (k sd_raw)²)`` (period π).

    The spread used is ``min(k sd_raw, MAX_HEADING_SD)``, as the calibrated extents use it.
    """
    error = wrap_heading(error)
    sd_raw = np.maximum(np.asarray(sd_raw, dtype=float), _MIN_SD)

    def nll(log_k):
        sd = np.minimum(np.exp(log_k) * sd_raw, MAX_HEADING_SD)
        return -float(np.sum(wrapped_normal_logpdf(error, sd)))

    # The spread saturates at the cap, so k beyond MAX_HEADING_SD / min(sd_raw) changes
    # nothing; 1e-4 is far below any blob's resolution.
    hi = np.log(max(MAX_HEADING_SD / float(sd_raw.min()), 1.0)) + 1e-9
    res = minimize_scalar(nll, bounds=(np.log(1e-4), hi), method="bounded",
                          options={"xatol": 1e-10})
    return float(np.exp(res.x))


class BoxExtentCalibrator:
    """Per-timestep maps of box length, width and heading spread (see module docstring).

    Parameters
    ----------
    min_samples : int, default=20
        Fewest matched detections for a per-timestep map; below it the pooled map is used.

    Attributes
    ----------
    length_, width_ : list of (a, b), one per timestep
        ``calibrated = exp(a) * estimate ** b``.
    heading_scale_ : list of float, one per timestep
        k: calibrated ``heading_sd = min(k * heading_sd, MAX_HEADING_SD)``.
    n_samples_ : list of int
        Matched detections per timestep.
    pooled_ : list of bool
        Which timesteps use the pooled map.
    """

    def __init__(self, min_samples: int = 20):
        self.min_samples = min_samples

    def fit(self, samples) -> BoxExtentCalibrator:
        """Fit on one :class:`BoxSamples` per timestep.

        Raises
        ------
        ValueError
            When there are no timesteps, or fewer than two matched detections in all.
        """
        samples = list(samples)
        if not samples:
            raise ValueError("samples must hold one BoxSamples per timestep, got none")
        pooled = BoxSamples.concatenate(samples)
        if len(pooled) < 2:
            raise ValueError(f"the validation frames hold {len(pooled)} box detection(s) "
                             "matched to ground-truth boxes; cannot calibrate box extents "
                             "(at least two are needed)")
        pooled_map = _fit_one(pooled)
        self.length_, self.width_, self.heading_scale_ = [], [], []
        self.n_samples_, self.pooled_ = [], []
        for s in samples:
            use_pooled = len(s) < self.min_samples
            length, width, k = pooled_map if use_pooled else _fit_one(s)
            self.length_.append(length)
            self.width_.append(width)
            self.heading_scale_.append(k)
            self.n_samples_.append(len(s))
            self.pooled_.append(use_pooled)
        return self

    @property
    def n_timesteps_(self) -> int:
        return len(self.length_)

    def calibrate(self, extents, t: int) -> list[BoxExtent]:
        """Calibrated copies of the BoxExtents of timestep ``t`` (one vectorised pass)."""
        extents = list(extents)
        if not extents:
            return []
        (al, bl), (aw, bw), k = self.length_[t], self.width_[t], self.heading_scale_[t]
        length = np.exp(al) * np.array([e.length for e in extents]) ** bl
        width = np.exp(aw) * np.array([e.width for e in extents]) ** bw
        sd = np.minimum(k * np.maximum([e.heading_sd for e in extents], _MIN_SD),
                        MAX_HEADING_SD)
        return [BoxExtent(float(a), float(b), e.heading, float(s))
                for a, b, e, s in zip(length, width, extents, sd)]

    def to_dict(self) -> dict:
        return {"kind": "box-extent", "min_samples": int(self.min_samples),
                "maps": [{"length": list(map(float, lt)), "width": list(map(float, wt)),
                          "heading_scale": float(k), "n_samples": int(n), "pooled": bool(p)}
                         for lt, wt, k, n, p in zip(self.length_, self.width_,
                                                    self.heading_scale_, self.n_samples_,
                                                    self.pooled_)]}

    @classmethod
    def from_dict(cls, state, name: str = "state", n_timesteps: int | None = None
                  ) -> BoxExtentCalibrator:
        """Rebuild from :meth:`to_dict`, every field checked (ValueError naming its path)."""
        st.kind(state, name, "box-extent", "BoxExtentCalibrator.to_dict")
        cal = cls(st.whole(state, "min_samples", name, minimum=1))
        path = st.where(name, "maps")
        maps = st.seq(st.field(state, "maps", name), path, n_timesteps)
        if not maps:
            raise ValueError(f"{path} must hold at least one timestep")
        cal.length_, cal.width_, cal.heading_scale_ = [], [], []
        cal.n_samples_, cal.pooled_ = [], []
        for t, m in enumerate(maps):
            here = f"{path}[{t}]"
            for what in ("length", "width"):
                pair = st.seq(st.field(m, what, here), st.where(here, what), 2)
                ab = [st.real({i: v}, i, st.where(here, what)) for i, v in enumerate(pair)]
                getattr(cal, f"{what}_").append(tuple(ab))
            cal.heading_scale_.append(st.real(m, "heading_scale", here, minimum=0.0,
                                              strict=True))
            cal.n_samples_.append(st.whole(m, "n_samples", here, minimum=0))
            pooled = st.field(m, "pooled", here)
            if not isinstance(pooled, bool):
                raise ValueError(f"{st.where(here, 'pooled')} must be true or false, "
                                 f"got {pooled!r}")
            cal.pooled_.append(pooled)
        return cal


def _fit_one(s: BoxSamples):
    return (_log_linear(s.length, s.true_length), _log_linear(s.width, s.true_width),
            heading_scale(s.true_heading - s.heading, s.heading_sd))
