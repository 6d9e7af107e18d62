"""The detection of ``perception.detect`` before its EM was restructured: the baseline.

A verbatim copy of the previous pipeline (peak finding, stratified samples, connected support,
k-means initialisation, the sample-major EM, masks, presence, boxes), docstrings dropped, kept
so that the benchmarks can time the previous code against the library's in one process and
compare their detections. The settings are checked by the library's ``_detect_options``; the
helpers this refactor left unchanged (box moments, centre frames) are imported.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from scipy import ndimage

from perception.detect import (
    _centre_frames,
    _detect_options,
    _em_settings,
    box_from_blob,
    mahalanobis_threshold,
)
from perception.detection import Detection
from perception.grid import BEVGrid
from perception.validation import finite_array

_EPS = np.finfo(np.float64).eps
_LOG_2PI = np.log(2.0 * np.pi)


class _Fit(NamedTuple):
    weights: np.ndarray
    means: np.ndarray
    covariances: np.ndarray
    n_iter: int
    converged: bool
    lower_bound: float


def detect_timesteps(grid: BEVGrid, centres=None, timesteps=None, **settings):
    """The previous ``perception.detect.detect_timesteps``."""
    options = _detect_options(grid, **settings)
    ts = range(grid.n_timesteps) if timesteps is None else [grid.check_t(t) for t in timesteps]
    heat = None if centres is None else _centre_frames(centres, grid)
    return [_detect_checked(grid, t, None if heat is None else heat[t], options) for t in ts]


def _find_centres(h: np.ndarray, threshold: float, merge_plateaus: bool = True) -> np.ndarray:
    height, width = h.shape
    cand = np.flatnonzero(h >= threshold)
    if cand.size == 0:
        return np.empty((0, 2))
    rows, cols = np.divmod(cand, width)
    # Clamping neighbours at the border repeats the cell itself, which acts like -inf padding.
    r_nb = [np.clip(rows + d, 0, height - 1) for d in (-1, 0, 1)]
    c_nb = [np.clip(cols + d, 0, width - 1) for d in (-1, 0, 1)]
    neighbourhood = np.max([h[r, c] for r in r_nb for c in c_nb], axis=0)
    keep = h[rows, cols] >= neighbourhood
    peaks = np.stack([rows[keep], cols[keep]], axis=1).astype(float)
    if not merge_plateaus or len(peaks) < 2:
        return peaks
    return _merge_adjacent(peaks)


def _merge_adjacent(peaks: np.ndarray) -> np.ndarray:
    rows, cols = peaks[:, 0].astype(np.int64), peaks[:, 1].astype(np.int64)
    r0, c0 = rows.min(), cols.min()
    on = np.zeros((rows.max() - r0 + 1, cols.max() - c0 + 1), dtype=bool)
    on[rows - r0, cols - c0] = True
    labels, n = ndimage.label(on, structure=np.ones((3, 3), dtype=bool))
    if n == len(peaks):  # every peak on its own: no plateau
        return peaks
    lab = labels[rows - r0, cols - c0] - 1
    size = np.bincount(lab, minlength=n)
    centroids = np.stack([np.bincount(lab, weights=peaks[:, 0], minlength=n),
                          np.bincount(lab, weights=peaks[:, 1], minlength=n)], axis=1)
    centroids /= size[:, None]
    # Peaks come in row-major order; keep the groups in the order of their first cell.
    first = np.unique(lab, return_index=True)[1]
    return centroids[lab[np.sort(first)]]


def _features(X: np.ndarray) -> np.ndarray:
    x0, x1 = X[:, 0], X[:, 1]
    return np.stack([x0 * x0, x0 * x1, x1 * x1, x0, x1, np.ones_like(x0)], axis=1)


def _moments_from_sums(sums: np.ndarray, reg_covar: float):
    nk = sums[:, 5] + 10 * _EPS
    m0, m1 = sums[:, 3] / nk, sums[:, 4] / nk
    covs = np.empty((len(nk), 2, 2))
    covs[:, 0, 0] = sums[:, 0] / nk - m0 * m0 + reg_covar
    covs[:, 0, 1] = covs[:, 1, 0] = sums[:, 1] / nk - m0 * m1
    covs[:, 1, 1] = sums[:, 2] / nk - m1 * m1 + reg_covar
    return nk, np.stack([m0, m1], axis=1), covs


def _log_density_coefficients(weights, means, covs) -> np.ndarray:
    a, b, c = covs[:, 0, 0], covs[:, 0, 1], covs[:, 1, 1]
    det = a * c - b * b
    p00, p01, p11 = c / det, -b / det, a / det  # precision matrix
    m0, m1 = means[:, 0], means[:, 1]
    q0, q1 = p00 * m0 + p01 * m1, p01 * m0 + p11 * m1
    const = np.log(weights) - _LOG_2PI - 0.5 * np.log(det) - 0.5 * (m0 * q0 + m1 * q1)
    return np.stack([-0.5 * p00, -p01, -0.5 * p11, q0, q1, const])


#: Most entries of one (samples × components) block in the EM and k-means steps. A grid with
#: thousands of peaks (noise) would otherwise need N × K arrays of gigabytes.
_BLOCK = 1 << 22


def _row_chunks(n: int, k: int) -> list[slice]:
    if n * k <= _BLOCK:
        return [slice(None)]
    step = max(1, _BLOCK // k)
    return [slice(i, min(i + step, n)) for i in range(0, n, step)]


def _weighted_kmeans_labels(X, w, centres, max_iter=300, chunks=(slice(None),)):
    k = len(centres)
    centres = centres.copy()
    wx = w[:, None] * X
    labels = None
    for _ in range(max_iter):
        # argmin_k |x - c_k|² = argmin_k (|c_k|² - 2 x.c_k)
        sq = (centres * centres).sum(axis=1)
        new = np.concatenate([(sq - 2.0 * (X[rows] @ centres.T)).argmin(axis=1)
                              for rows in chunks])
        if labels is not None and np.array_equal(new, labels):
            break
        labels = new
        mass = np.bincount(labels, weights=w, minlength=k)
        filled = mass > 0
        sums = np.stack([np.bincount(labels, weights=wx[:, 0], minlength=k),
                         np.bincount(labels, weights=wx[:, 1], minlength=k)], axis=1)
        centres[filled] = sums[filled] / mass[filled, None]
    return labels


def fit_weighted_gmm(X, sample_weight, means_init, *, reg_covar: float = 1e-6,
                     tol: float = 1e-3, max_iter: int = 100, resp_init=None) -> _Fit:
    tol, max_iter, reg_covar = _em_settings(tol, max_iter, reg_covar)
    X = finite_array(X, "X", shape=(None, 2))
    w = finite_array(sample_weight, "sample_weight", shape=(len(X),))
    means_init = finite_array(means_init, "means_init", shape=(None, 2))
    n_components = len(means_init)
    if len(X) == 0 or n_components == 0:
        raise ValueError(f"X and means_init must hold at least one row, got {len(X)} samples "
                         f"and {n_components} initial means")
    if np.any(w < 0) or not w.max() > 0:
        raise ValueError("sample_weight must be non-negative with a positive sum")
    if w.max() > 2.0**500:
        # EM depends on relative weights only; an exact power-of-two rescale keeps the
        # weighted moments finite (samples_per_unit near the float maximum).
        w = np.ldexp(w, -int(np.frexp(w.max())[1]))
    # EM is translation invariant; centring keeps the moment formulas well conditioned.
    total = w.sum()
    shift = (w @ X) / total
    Xc = X - shift
    F = _features(Xc)
    Fw = F * w[:, None]
    chunks = _row_chunks(len(X), n_components)
    if resp_init is None:
        labels = _weighted_kmeans_labels(Xc, w, means_init - shift, chunks=chunks)
        sums = np.zeros((n_components, 6))
        for rows in chunks:
            resp = np.zeros((len(labels[rows]), n_components))
            resp[np.arange(len(resp)), labels[rows]] = 1.0
            sums += resp.T @ Fw[rows]
    else:
        resp = finite_array(resp_init, "resp_init", shape=(len(X), n_components))
        sums = resp.T @ Fw
    nk, _, covs = _moments_from_sums(sums, reg_covar)
    _check_covariances(covs)
    weights = nk / total
    means = means_init - shift

    lower_bound = -np.inf
    converged = False
    n_iter = 0
    for n_iter in range(1, max_iter + 1):  # noqa: B007 - n_iter is reported after the loop
        prev = lower_bound
        coeffs = _log_density_coefficients(weights, means, covs)
        sums = np.zeros((n_components, 6))
        log_likelihood = 0.0
        for rows in chunks:
            log_prob = F[rows] @ coeffs
            top = log_prob.max(axis=1, keepdims=True)
            resp = np.exp(log_prob - top)
            norm = resp.sum(axis=1, keepdims=True)
            resp /= norm
            log_norm = np.log(norm[:, 0]) + top[:, 0]
            sums += resp.T @ Fw[rows]
            log_likelihood += np.dot(w[rows], log_norm)
        nk, means, covs = _moments_from_sums(sums, reg_covar)
        _check_covariances(covs)
        weights = nk / nk.sum()
        lower_bound = float(log_likelihood / total)
        if abs(lower_bound - prev) < tol:
            converged = True
            break
    return _Fit(weights, means + shift, covs, n_iter, converged, lower_bound)


def _check_covariances(covs: np.ndarray) -> None:
    det = covs[:, 0, 0] * covs[:, 1, 1] - covs[:, 0, 1] ** 2
    if not (np.all(covs[:, 0, 0] > 0) and np.all(det > 0)):
        raise ValueError("the mixture fit failed: some component has an ill-defined (singular) "
                         "covariance; increase reg_covar")


def stratified_samples(probs, samples_per_unit: float = 100):
    p = np.asarray(probs)
    # A prefilter below 0.5/m (with margin for float32 inputs), then exact counts in float64.
    idx = np.flatnonzero(p > 0.5 / samples_per_unit * (1 - 1e-6))
    counts = np.rint(p.ravel()[idx].astype(np.float64) * samples_per_unit)
    keep = counts >= 1
    idx, counts = idx[keep], counts[keep]
    rows, cols = np.divmod(idx, p.shape[1])
    return np.stack([rows, cols], axis=1).astype(np.float64), counts


def connected_to_centres(cells: np.ndarray, shape, centres: np.ndarray) -> np.ndarray:
    rows, cols = cells[:, 0].astype(np.int64), cells[:, 1].astype(np.int64)
    r0, c0 = rows.min(), cols.min()
    sampled = np.zeros((rows.max() - r0 + 1, cols.max() - c0 + 1), dtype=bool)
    sampled[rows - r0, cols - c0] = True
    labels, _ = ndimage.label(sampled, structure=np.ones((3, 3), dtype=bool))
    seeds = []
    for dr in (-1, 0, 1):
        for dc in (-1, 0, 1):
            sr = np.rint(centres[:, 0]).astype(np.int64) + dr - r0
            sc = np.rint(centres[:, 1]).astype(np.int64) + dc - c0
            ok = (sr >= 0) & (sr < sampled.shape[0]) & (sc >= 0) & (sc < sampled.shape[1])
            seeds.append(labels[sr[ok], sc[ok]])
    keep = np.unique(np.concatenate(seeds))
    return np.isin(labels[rows - r0, cols - c0], keep[keep > 0])


def gaussian_cell_mask(shape, mean, cov, threshold: float) -> np.ndarray:
    height, width = shape
    mask = np.zeros(shape, dtype=bool)
    half_r = np.sqrt(threshold * cov[0, 0])
    half_c = np.sqrt(threshold * cov[1, 1])
    r0 = max(int(np.ceil(mean[0] - half_r)), 0)
    r1 = min(int(np.floor(mean[0] + half_r)), height - 1)
    c0 = max(int(np.ceil(mean[1] - half_c)), 0)
    c1 = min(int(np.floor(mean[1] + half_c)), width - 1)
    if r0 > r1 or c0 > c1:
        return mask
    d0 = np.arange(r0, r1 + 1)[:, None] - mean[0]
    d1 = np.arange(c0, c1 + 1)[None, :] - mean[1]
    a, b, c = cov[0, 0], cov[0, 1], cov[1, 1]
    maha = (c * d0 * d0 - 2.0 * b * d0 * d1 + a * d1 * d1) / (a * c - b * b)
    mask[r0 : r1 + 1, c0 : c1 + 1] = maha <= threshold
    return mask


def _detect_checked(grid: BEVGrid, t: int, heat, options: dict) -> list[Detection]:
    cls = options["cls"]
    probs = grid.probs[t]
    if heat is None:
        if cls.centre_smoothing > 0:
            heat = ndimage.gaussian_filter(np.asarray(probs, dtype=np.float64),
                                           cls.centre_smoothing / grid.resolution,
                                           mode="constant")
        else:
            heat = probs

    # The heatmap is checked: the frame's centres once per frame, the grid's probabilities
    # when the grid was made.
    peaks = _find_centres(np.asarray(heat), options["centre_threshold"])
    if len(peaks) == 0:
        return []
    cells, counts = stratified_samples(probs, options["samples_per_unit"])
    if counts.size and options["support"] == "connected":
        keep = connected_to_centres(cells, grid.shape, peaks)
        cells, counts = cells[keep], counts[keep]
    if counts.size == 0:
        return []
    fit = fit_weighted_gmm(cells, counts, peaks, reg_covar=options["reg_covar"],
                           tol=options["tol"], max_iter=options["max_iter"])
    threshold = mahalanobis_threshold(options["mask_mass"])
    means_m = grid.to_metric(fit.means)
    covs_m = grid.cov_to_metric(fit.covariances)
    expected_size = options["expected_size"]
    detections = []
    for k in range(len(peaks)):
        mask = gaussian_cell_mask(grid.shape, fit.means[k], fit.covariances[k], threshold)
        mass = float(probs[mask].sum(dtype=np.float64))
        extent = None
        if cls.footprint == "box":
            extent = box_from_blob(covs_m[k], mass, grid.resolution, options["box_blur"])
        detections.append(Detection._from_fit(means_m[k], covs_m[k], mass / expected_size, mask,
                                              t, extent, cls.name))
    return detections
