"""From a probabilistic BEV segmentation to detected objects (paper §4.1, docs/design.md §4).

Pipeline per timestep:

1. **Centres**: FIERY-style peak finding on a centre heatmap, or on the segmentation itself:
   values below ``centre_threshold`` are discarded and a cell is a centre when it equals the
   maximum of its 3×3 neighbourhood. The number of centres is the number of mixture components.
2. **Location**: a Gaussian mixture fitted to stratified samples, where cell (i, j) contributes
   ``round(m * p_ij)`` copies of its centre. Duplicating a point c times is the same as weighting
   it by c, so :func:`fit_weighted_gmm` runs EM on the cells with integer weights. It mirrors
   scikit-learn's ``GaussianMixture(covariance_type="full")`` step for step (k-means
   initialisation, ``reg_covar``, ``tol`` on the change of the mean log-likelihood), so it
   gives the same fit as ``GaussianMixture`` on the duplicated samples, at a fraction of the cost.
   One numerical difference: a responsibility below e^-700 of a sample's best component counts
   as zero (:data:`_LOG_RESP_FLOOR`; it changes no fit by more than rounding). With numba
   installed and switched on (opt-in: :func:`perception.compiled.use_compiled_fit`,
   ``CALPERUN_NUMBA=1``) the k-means and EM run compiled (:mod:`perception.detect_numba`),
   with the same results to rounding.
3. **Mask and presence**: the cells whose centres lie inside a component's ``mask_mass``
   iso-contour (Mahalanobis² <= chi²₂ quantile) form its mask; the presence score is the sum of
   the probabilities in the mask divided by the expected object size in cells.
4. **Box** (classes with box footprints, e.g. vehicles): the heading, length and width of an
   oriented box from the second moments of the component's mass (:func:`box_from_blob`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from perception.boxes import BoxExtent
from perception.classes import PEDESTRIAN
from perception.classes import object_class as as_object_class
from perception.compiled import compiled_kernel as _compiled_kernel
from perception.detection import Detection
from perception.grid import BEVGrid, as_numpy
from perception.validation import finite_array, integer, positive, probability, real_number

_EPS = np.finfo(np.float64).eps
_LOG_2PI = np.log(2.0 * np.pi)


def mahalanobis_threshold(mask_mass: float) -> float:
    """Squared Mahalanobis radius of the 2-D Gaussian iso-contour holding ``mask_mass``.

    For two degrees of freedom the chi-square quantile has the closed form ``-2 ln(1 - q)``
    (9.21 for q = 0.99).
    """
    return -2.0 * np.log1p(-mask_mass)


def _em_settings(tol, max_iter, reg_covar) -> tuple[float, int, float]:
    """Check the EM settings as scikit-learn does: ``tol >= 0``, ``max_iter >= 1``,
    ``reg_covar >= 0``, each finite."""
    return (positive(tol, "tol", allow_zero=True), integer(max_iter, "max_iter", minimum=1),
            positive(reg_covar, "reg_covar", allow_zero=True))


def find_centres(heatmap, threshold: float = 0.1, merge_plateaus: bool = True) -> np.ndarray:
    """FIERY-style peak finding: cells >= ``threshold`` equal to their 3×3 neighbourhood max.

    Parameters
    ----------
    heatmap : array_like or torch.Tensor of shape (H, W)
        Centre heatmap (or the segmentation itself): finite real values.
    threshold : float, default=0.1
        Cells below this value are never centres.
    merge_plateaus : bool, default=True
        Max-pool suppression keeps every cell of a plateau of equal maxima (saturated outputs
        at 1.0, or a symmetric blob centred between cells), which would split one object into
        several components. With this flag, 8-connected tied peaks become one centre at their
        centroid; set it to False for FIERY's exact behaviour.

    Returns
    -------
    ndarray of float, shape (n, 2)
        (row, col) of each centre, in row-major order of their first cell.
    """
    h = np.asarray(as_numpy(heatmap, "heatmap"))
    if h.dtype.kind not in "fiu":
        raise TypeError(f"heatmap must hold real numbers, got dtype {h.dtype}")
    h = finite_array(h, "heatmap", ndim=2, dtype=None)
    return _find_centres(h, real_number(threshold, "threshold"), merge_plateaus)


def _find_centres(h: np.ndarray, threshold: float, merge_plateaus: bool = True) -> np.ndarray:
    """:func:`find_centres` of a checked (H, W) array of finite reals."""
    width = h.shape[1]
    cand = np.flatnonzero(h >= threshold)
    if cand.size == 0:
        return np.empty((0, 2))
    rows, cols = np.divmod(cand, width)
    # Neighbours beyond the border repeat the border cell (edge padding: the same as clamping
    # their indices), which never exceeds the cell's own neighbourhood maximum.
    padded = np.empty((h.shape[0] + 2, width + 2), dtype=h.dtype)  # np.pad(h, 1, "edge")
    padded[1:-1, 1:-1] = h
    padded[0, 1:-1], padded[-1, 1:-1] = h[0], h[-1]
    padded[:, 0], padded[:, -1] = padded[:, 1], padded[:, -2]
    centre = (rows + 1) * (width + 2) + cols + 1
    flat = padded.ravel()
    value = flat[centre]
    keep = np.ones(cand.size, dtype=bool)
    for d in (-width - 3, -width - 2, -width - 1, -1, 1, width + 1, width + 2, width + 3):
        keep &= value >= flat[centre + d]
    peaks = np.stack([rows[keep], cols[keep]], axis=1).astype(float)
    if not merge_plateaus or len(peaks) < 2:
        return peaks
    return _merge_adjacent(peaks)


#: Up to this many peaks, :func:`_merge_adjacent` tests the pairs (an array of n² bools).
_FEW_PEAKS = 256


def _merge_adjacent(peaks: np.ndarray) -> np.ndarray:
    """Replace each 8-connected group of peak cells by its centroid.

    Two adjacent peaks are always tied (each is >= the other), so the groups are the plateaus
    of equal maxima. Labelling the peak cells on their bounding box and averaging per label
    costs memory linear in the grid, even when every cell is a peak (a saturated or flat grid).
    """
    rows, cols = peaks[:, 0].astype(np.int64), peaks[:, 1].astype(np.int64)
    if len(peaks) <= _FEW_PEAKS:
        # Few peaks: test the pairs directly (labelling their bounding box, often the whole
        # grid, costs more); with no two peaks adjacent every group is a single peak.
        near = ((np.abs(rows[:, None] - rows[None]) <= 1)
                & (np.abs(cols[:, None] - cols[None]) <= 1))
        if np.count_nonzero(near) == len(peaks):  # only the diagonal
            return peaks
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


@dataclass(frozen=True)
class GMMFit:
    """Result of :func:`fit_weighted_gmm`, in the coordinates of the samples.

    Attributes
    ----------
    weights : ndarray (K,)
    means : ndarray (K, 2)
    covariances : ndarray (K, 2, 2)
    n_iter : int
    converged : bool
    lower_bound : float
        Weighted mean log-likelihood per sample at the last E-step (scikit-learn's
        ``lower_bound_``).
    """

    weights: np.ndarray
    means: np.ndarray
    covariances: np.ndarray
    n_iter: int
    converged: bool
    lower_bound: float

    def score(self, X, sample_weight=None) -> float:
        """Weighted mean log-likelihood of ``X`` under the mixture (scikit-learn's ``score``)."""
        X = np.asarray(X, dtype=float)
        w = np.ones(len(X)) if sample_weight is None else np.asarray(sample_weight, dtype=float)
        shift = (w @ X) / w.sum()  # centred, as in the fit, for well-conditioned features
        coeffs = _log_density_coefficients(self.weights, self.means - shift, self.covariances)
        log_prob = _features(X - shift) @ coeffs
        top = log_prob.max(axis=1)
        log_norm = top + np.log(np.exp(log_prob - top[:, None]).sum(axis=1))
        return float(np.dot(w, log_norm) / w.sum())


def _features(X: np.ndarray) -> np.ndarray:
    """Quadratic features (x0², x0·x1, x1², x0, x1, 1) of each sample, shape (N, 6).

    Both EM steps are linear in them: weighted moments are ``resp.T @ (w * F)`` and each
    component's log-density is ``F @ coefficients``, one matrix product per step.
    """
    x0, x1 = X[:, 0], X[:, 1]
    return np.stack([x0 * x0, x0 * x1, x1 * x1, x0, x1, np.ones_like(x0)], axis=1)


def _moment_terms(sums: np.ndarray, reg_covar: float):
    """Weights (unnormalised), means and covariance entries from feature sums (K, 6).

    Matches scikit-learn's ``_estimate_gaussian_parameters`` (``nk + 10 * eps``). Returns
    ``(nk, m0, m1, a, b, c)``, each of shape (K,), the covariances being ``[[a, b], [b, c]]``:
    the EM loop works on these columns and builds the (K, 2, 2) matrices once, at the end.
    """
    nk = sums[:, 5] + 10 * _EPS
    m0, m1 = sums[:, 3] / nk, sums[:, 4] / nk
    a = sums[:, 0] / nk - m0 * m0 + reg_covar
    b = sums[:, 1] / nk - m0 * m1
    c = sums[:, 2] / nk - m1 * m1 + reg_covar
    return nk, m0, m1, a, b, c


def _covariance_matrices(a, b, c) -> np.ndarray:
    """The (K, 2, 2) matrices ``[[a, b], [b, c]]``."""
    covs = np.empty((len(a), 2, 2))
    covs[:, 0, 0], covs[:, 1, 1] = a, c
    covs[:, 0, 1] = covs[:, 1, 0] = b
    return covs


def _coefficients(weights, m0, m1, a, b, c) -> np.ndarray:
    """Coefficients C (K, 6) with ``C @ F.T = log(weight_k) + log N(x | mean_k, cov_k)``, for
    the covariances ``[[a, b], [b, c]]``."""
    det = a * c - b * b
    p00, p01, p11 = c / det, -b / det, a / det  # precision matrix
    q0, q1 = p00 * m0 + p01 * m1, p01 * m0 + p11 * m1
    const = np.log(weights) - _LOG_2PI - 0.5 * np.log(det) - 0.5 * (m0 * q0 + m1 * q1)
    return np.stack([-0.5 * p00, -p01, -0.5 * p11, q0, q1, const], axis=1)


def _log_density_coefficients(weights, means, covs) -> np.ndarray:
    """Coefficients C (6, K) with ``F @ C = log(weight_k) + log N(x | mean_k, cov_k)``."""
    return _coefficients(weights, means[:, 0], means[:, 1], covs[:, 0, 0], covs[:, 0, 1],
                         covs[:, 1, 1]).T


#: Most entries of one (samples × components) block in the EM and k-means steps. A grid with
#: thousands of peaks (noise) would otherwise need N × K arrays of gigabytes.
_BLOCK = 1 << 22


def _row_chunks(n: int, k: int) -> list[slice]:
    """Row slices whose (rows × k) blocks stay under ``_BLOCK`` entries (one slice if small,
    so ordinary grids take exactly the unblocked arithmetic)."""
    if n * k <= _BLOCK:
        return [slice(None)]
    step = max(1, _BLOCK // k)
    return [slice(i, min(i + step, n)) for i in range(0, n, step)]


def _weighted_kmeans_labels(X, w, centres, max_iter=300, chunks=(slice(None),)):
    """Lloyd's algorithm on weighted points from the given centres; returns hard labels.

    An empty cluster keeps its centre.
    """
    k = len(centres)
    x0, x1 = w * X[:, 0], w * X[:, 1]
    # |c_k|² - 2 x.c_k as one product [x0, x1, 1] @ [-2 c_k0, -2 c_k1, |c_k|²]: scaling by -2
    # is exact, so each entry is rounded exactly as |c_k|² - 2.0 * (x @ c_k) would be.
    xa = np.concatenate([X, np.ones((len(X), 1))], axis=1)
    width = max(len(range(*rows.indices(len(X)))) for rows in chunks)
    buffer = np.empty((width, k))  # reused: fresh N × K temporaries cost page faults
    c0, c1 = centres[:, 0].copy(), centres[:, 1].copy()
    ca = np.empty((3, k))
    labels = None
    for _ in range(max_iter):
        # argmin_k |x - c_k|² = argmin_k (|c_k|² - 2 x.c_k)
        np.multiply(c0, -2.0, out=ca[0])
        np.multiply(c1, -2.0, out=ca[1])
        np.add(c0 * c0, c1 * c1, out=ca[2])
        parts = []
        for rows in chunks:
            xr = xa[rows]
            dist = buffer[: len(xr)]
            np.matmul(xr, ca, out=dist)
            parts.append(dist.argmin(axis=1))
        new = parts[0] if len(parts) == 1 else np.concatenate(parts)
        if labels is not None and np.array_equal(new, labels):
            break
        labels = new
        mass = np.bincount(labels, weights=w, minlength=k)
        filled = mass > 0  # an empty cluster keeps its centre
        np.divide(np.bincount(labels, weights=x0, minlength=k), mass, out=c0, where=filled)
        np.divide(np.bincount(labels, weights=x1, minlength=k), mass, out=c1, where=filled)
    return labels


#: Log-responsibilities (relative to a sample's best component) below this count as zero.
#: ``exp`` of them is below 1e-304, negligible next to the best component's 1, and numpy's
#: vectorised ``exp`` falls back to a scalar loop, 10-100 times slower, for any result near
#: or below the smallest normal float (2.2e-308): in a grid most (sample, component) pairs
#: are that far apart.
_LOG_RESP_FLOOR = -700.0


class _EStep:
    """The E-step and the sums of the following M-step, with buffers kept across iterations.

    The quadratic features are held as rows ``FT`` (6, N) and the log-density coefficients as
    rows (K, 6), so the (K, N) block of log-probabilities is reduced over its first axis
    (whole rows at a time, fast for the few components of a grid). The responsibilities are
    never normalised in place: the normalisation goes into the sample weights (an N-vector),
    which costs N operations instead of K × N.
    """

    def __init__(self, FT: np.ndarray, w: np.ndarray, n_components: int, chunks):
        self.FT, self.w, self.chunks = FT, w, chunks
        width = max(len(range(*rows.indices(FT.shape[1]))) for rows in chunks)
        # Reused buffers: fresh K × N temporaries every iteration cost page faults.
        self.log_prob = np.empty((n_components, width))
        self.keep = np.empty((n_components, width), dtype=bool)
        self.scaled = np.empty((6, width))

    def __call__(self, coeffs: np.ndarray):
        """Feature sums (K, 6) weighted by responsibilities and weights, and the weighted
        log-likelihood, for coefficients (K, 6)."""
        sums = np.zeros((len(coeffs), 6))
        log_likelihood = 0.0
        for rows in self.chunks:
            ft, wr = self.FT[:, rows], self.w[rows]
            n = ft.shape[1]
            lp, keep, scaled = self.log_prob[:, :n], self.keep[:, :n], self.scaled[:, :n]
            np.matmul(coeffs, ft, out=lp)
            top = lp.max(axis=0)
            np.subtract(lp, top, out=lp)
            np.greater_equal(lp, _LOG_RESP_FLOOR, out=keep)
            np.maximum(lp, _LOG_RESP_FLOOR, out=lp)
            np.exp(lp, out=lp)
            np.multiply(lp, keep, out=lp)  # unnormalised responsibilities
            norm = lp.sum(axis=0)
            np.multiply(ft, wr / norm, out=scaled)
            sums += lp @ scaled.T
            log_likelihood += np.dot(wr, np.log(norm) + top)
        return sums, log_likelihood


def fit_weighted_gmm(X, sample_weight, means_init, *, reg_covar: float = 1e-6,
                     tol: float = 1e-3, max_iter: int = 100, resp_init=None) -> GMMFit:
    """Full-covariance 2-D Gaussian mixture by EM on weighted samples.

    Equivalent to ``sklearn.mixture.GaussianMixture(n_components=K, means_init=means_init,
    reg_covar=reg_covar, tol=tol, max_iter=max_iter)`` fitted on ``X`` with each row repeated
    ``sample_weight`` times, except that the k-means used for the initial weights and
    covariances starts at ``means_init`` instead of k-means++ seeds (so the fit is deterministic).

    Parameters
    ----------
    X : ndarray of shape (N, 2)
    sample_weight : ndarray of shape (N,)
        Non-negative multiplicities (need not be integers).
    means_init : ndarray of shape (K, 2)
    reg_covar, tol, max_iter : float, float, int
        As in scikit-learn: ``reg_covar >= 0``, ``tol >= 0`` (on the change of the mean
        log-likelihood), ``max_iter >= 1``.
    resp_init : ndarray of shape (N, K), optional
        Initial responsibilities; overrides the k-means initialisation (used to reproduce a
        scikit-learn run exactly in tests).

    Returns
    -------
    GMMFit

    Raises
    ------
    ValueError
        For a bad setting (each named), or when a component's covariance is singular (possible
        only with ``reg_covar = 0``).
    TypeError
        For a non-integer ``max_iter`` or non-numeric settings.

    Notes
    -----
    Each step costs O(N K) time; memory stays O(N + K) plus one block of at most 2²² sample ×
    component entries, so even a noise grid with thousands of peaks fits in memory (slowly:
    about a minute for the 1141 peaks of a 100×100 uniform-noise grid on one core).
    """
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
    resp = None
    if resp_init is not None:
        resp = finite_array(resp_init, "resp_init", shape=(len(X), n_components))
    return _fit_checked(X, w, means_init, reg_covar, tol, max_iter, resp)


def _fit_checked(X, w, means_init, reg_covar, tol, max_iter, resp_init=None) -> GMMFit:
    """:func:`fit_weighted_gmm` on checked arguments (the detector's own samples)."""
    n_components = len(means_init)
    if w.max() > 2.0**500:
        # EM depends on relative weights only; an exact power-of-two rescale keeps the
        # weighted moments finite (samples_per_unit near the float maximum).
        w = np.ldexp(w, -int(np.frexp(w.max())[1]))
    # EM is translation invariant; centring keeps the moment formulas well conditioned.
    total = w.sum()
    shift = (w @ X) / total
    Xc = X - shift
    kernel = _compiled_kernel() if resp_init is None else None
    if kernel is not None:
        weights, m0, m1, a, b, c, n_iter, converged, lower_bound, ok = kernel.fit(
            Xc, w, means_init - shift, reg_covar, tol, max_iter)
        if not ok:
            _check_terms(a, b, c)  # raises
        means = np.stack([m0, m1], axis=1) + shift
        return GMMFit(weights, means, _covariance_matrices(a, b, c), int(n_iter),
                      bool(converged), float(lower_bound))
    FT = _features(Xc).T.copy()  # (6, N): rows of features, see _EStep
    chunks = _row_chunks(len(X), n_components)
    if resp_init is None:
        labels = _weighted_kmeans_labels(Xc, w, means_init - shift, chunks=chunks)
        # Hard responsibilities: per-component sums of the weighted features.
        FwT = FT * w
        sums = np.stack([np.bincount(labels, weights=f, minlength=n_components) for f in FwT],
                        axis=1)
    else:
        sums = resp_init.T @ (FT * w).T
    nk, _, _, a, b, c = _moment_terms(sums, reg_covar)
    _check_terms(a, b, c)
    weights = nk / total
    means = means_init - shift
    m0, m1 = means[:, 0], means[:, 1]

    e_step = _EStep(FT, w, n_components, chunks)
    lower_bound = -np.inf
    converged = False
    n_iter = 0
    for n_iter in range(1, max_iter + 1):  # noqa: B007 - n_iter is reported after the loop
        prev = lower_bound
        sums, log_likelihood = e_step(_coefficients(weights, m0, m1, a, b, c))
        nk, m0, m1, a, b, c = _moment_terms(sums, reg_covar)
        _check_terms(a, b, c)
        weights = nk / nk.sum()
        lower_bound = float(log_likelihood / total)
        if abs(lower_bound - prev) < tol:
            converged = True
            break
    means = np.stack([m0, m1], axis=1) + shift
    return GMMFit(weights, means, _covariance_matrices(a, b, c), n_iter, converged, lower_bound)


def _check_terms(a, b, c) -> None:
    """Refuse a component whose covariance ``[[a, b], [b, c]]`` is not positive definite
    (scikit-learn's "ill-defined empirical covariance"): with ``reg_covar = 0`` a component on
    a single cell or a line of cells has none, and its density would be NaN."""
    det = a * c - b**2
    if not (np.all(a > 0) and np.all(det > 0)):
        raise ValueError("the mixture fit failed: some component has an ill-defined (singular) "
                         "covariance; increase reg_covar")


def stratified_samples(probs, samples_per_unit: float = 100):
    """Cells and their sample counts ``round(m * p)`` for the location mixture.

    Returns
    -------
    cells : ndarray of float, shape (N, 2)
        (row, col) of cells with a count of at least one.
    counts : ndarray of float, shape (N,)
    """
    p = np.asarray(probs)
    # A prefilter below 0.5/m (with margin for float32 inputs), then exact counts in float64.
    idx = np.flatnonzero(p > 0.5 / samples_per_unit * (1 - 1e-6))
    counts = np.rint(p.ravel()[idx].astype(np.float64) * samples_per_unit)
    keep = counts >= 1
    idx, counts = idx[keep], counts[keep]
    rows, cols = np.divmod(idx, p.shape[1])
    return np.stack([rows, cols], axis=1).astype(np.float64), counts


#: Which sampled cells the mixture is fitted on (see :func:`detect_objects`).
SUPPORTS = ("connected", "all")


def connected_to_centres(cells: np.ndarray, shape, centres: np.ndarray) -> np.ndarray:
    """Which sampled cells are 8-connected, through sampled cells, to a cell next to a centre.

    Parameters
    ----------
    cells : ndarray of shape (N, 2)
        (row, col) of the sampled cells.
    shape : tuple
        Grid shape (H, W).
    centres : ndarray of shape (K, 2)
        Fractional (row, col) of the centres; the cells within one cell of each count as seeds
        (a centre from a separate heatmap need not sit on a sampled cell).

    Returns
    -------
    ndarray of bool, shape (N,)
    """
    rows, cols = cells[:, 0].astype(np.int64), cells[:, 1].astype(np.int64)
    r0, c0 = rows.min(), cols.min()
    sampled = np.zeros((rows.max() - r0 + 1, cols.max() - c0 + 1), dtype=bool)
    sampled[rows - r0, cols - c0] = True
    labels, n_labels = ndimage.label(sampled, structure=np.ones((3, 3), dtype=bool))
    # The cells within one cell of each centre, clipped to the sampled box.
    offsets = np.array([-1, 0, 1])
    sr = (np.rint(centres[:, 0]).astype(np.int64) - r0)[:, None, None] + offsets[None, :, None]
    sc = (np.rint(centres[:, 1]).astype(np.int64) - c0)[:, None, None] + offsets[None, None, :]
    sr, sc = np.broadcast_arrays(sr, sc)
    ok = (sr >= 0) & (sr < sampled.shape[0]) & (sc >= 0) & (sc < sampled.shape[1])
    seeded = np.zeros(n_labels + 1, dtype=bool)
    seeded[labels[sr[ok], sc[ok]]] = True
    seeded[0] = False  # background
    return seeded[labels[rows - r0, cols - c0]]


def gaussian_cell_mask(shape, mean, cov, threshold: float) -> np.ndarray:
    """Bool mask of the cells whose centres satisfy Mahalanobis² <= ``threshold`` (cell units)."""
    mask = np.zeros(shape, dtype=bool)
    box = _gaussian_cell_box(shape, mean, cov, threshold)
    if box is not None:
        r0, r1, c0, c1, inside = box
        mask[r0:r1, c0:c1] = inside
    return mask


def _gaussian_cell_box(shape, mean, cov, threshold: float):
    """:func:`gaussian_cell_mask` on the bounding box of the ellipse only.

    Returns ``(r0, r1, c0, c1, inside)``, the box ``[r0:r1, c0:c1]`` and the mask on it, or
    None when the ellipse holds no cell centre of the grid.
    """
    height, width = shape
    m0, m1 = float(mean[0]), float(mean[1])
    a, b, c = float(cov[0, 0]), float(cov[0, 1]), float(cov[1, 1])
    half_r = math.sqrt(threshold * a)
    half_c = math.sqrt(threshold * c)
    r0 = max(math.ceil(m0 - half_r), 0)
    r1 = min(math.floor(m0 + half_r), height - 1)
    c0 = max(math.ceil(m1 - half_c), 0)
    c1 = min(math.floor(m1 + half_c), width - 1)
    if r0 > r1 or c0 > c1:
        return None
    d0 = np.arange(r0, r1 + 1)[:, None] - m0
    d1 = np.arange(c0, c1 + 1)[None, :] - m1
    maha = (c * d0 * d0 - 2.0 * b * d0 * d1 + a * d1 * d1) / (a * c - b * b)
    return r0, r1 + 1, c0, c1 + 1, maha <= threshold


#: Most entries of the stacked ellipse boxes of :func:`_gaussian_cell_boxes` (beyond: one
#: ellipse at a time).
_BOX_BLOCK = 1 << 20


def _gaussian_cell_boxes(shape, means, covs, threshold: float) -> list:
    """:func:`_gaussian_cell_box` of K ellipses, computed together on their boxes padded to
    the largest (the same arithmetic, element by element, so the same masks)."""
    height, width = shape
    m0, m1 = means[:, 0], means[:, 1]
    a, b, c = covs[:, 0, 0], covs[:, 0, 1], covs[:, 1, 1]
    half_r, half_c = np.sqrt(threshold * a), np.sqrt(threshold * c)
    if not (np.all(np.isfinite(half_r)) and np.all(np.isfinite(half_c))
            and np.all(np.isfinite(means))):
        # Let the scalar version raise for what it cannot handle.
        return [_gaussian_cell_box(shape, mu, cov, threshold) for mu, cov in zip(means, covs)]
    r0 = np.maximum(np.ceil(m0 - half_r), 0).astype(np.int64)
    r1 = np.minimum(np.floor(m0 + half_r), height - 1).astype(np.int64)
    c0 = np.maximum(np.ceil(m1 - half_c), 0).astype(np.int64)
    c1 = np.minimum(np.floor(m1 + half_c), width - 1).astype(np.int64)
    rows, cols = r1 - r0 + 1, c1 - c0 + 1
    n_rows, n_cols = max(int(rows.max()), 1), max(int(cols.max()), 1)
    if len(means) * n_rows * n_cols > _BOX_BLOCK:
        return [_gaussian_cell_box(shape, mu, cov, threshold) for mu, cov in zip(means, covs)]
    d0 = (r0[:, None] + np.arange(n_rows))[:, :, None] - m0[:, None, None]
    d1 = (c0[:, None] + np.arange(n_cols))[:, None, :] - m1[:, None, None]
    a, b, c = a[:, None, None], b[:, None, None], c[:, None, None]
    inside = (c * d0 * d0 - 2.0 * b * d0 * d1 + a * d1 * d1) / (a * c - b * b) <= threshold
    return [None if h <= 0 or w <= 0 else (i0, i0 + h, j0, j0 + w, inside[k, :h, :w])
            for k, (i0, j0, h, w) in enumerate(zip(r0.tolist(), c0.tolist(), rows.tolist(),
                                                   cols.tolist()))]


#: Largest heading standard deviation reported for a box (radians). A round blob says nothing
#: about the heading; at 2 rad the wrapped normal over the period π is uniform within 1e-4.
MAX_HEADING_SD = 2.0


def box_from_blob(cov, mass: float, resolution: float, blur_sd: float = 0.0) -> BoxExtent:
    """An oriented box from the second moments of a blob's mass.

    A uniform box of side L has variance L²/12 along that side. The blob is taken to be the
    box, blurred by an isotropic Gaussian of ``blur_sd`` metres and binned into cells of
    ``resolution`` metres (each cell holding the mass over its area), so each eigenvalue λ of
    the mass covariance is ``L²/12 + blur_sd² + resolution²/12`` (the last term Sheppard's
    binning correction), and ``L = sqrt(12 (λ - blur_sd²) - resolution²)``. Sides come out no
    smaller than one cell (what a grid can resolve).

    The heading is the axis of the larger eigenvalue, in (-π/2, π/2]: a blob's moments cannot
    tell front from back. Its standard deviation is the asymptotic one of the principal axis
    of n samples of a 2-D distribution, ``sqrt(λ1 λ2 / n) / (λ1 - λ2)`` with the blob's mass
    (in cells) as n, capped at :data:`MAX_HEADING_SD`: a heuristic that grows as the blob
    turns round and is for the calibration to correct.

    Parameters
    ----------
    cov : ndarray of shape (2, 2)
        Mass covariance in square metres (the fitted component's covariance).
    mass : float
        The blob's mass in cells (> 0).
    resolution : float
        Cell side in metres.
    blur_sd : float, default=0.0
        Standard deviation of the blur the segmentation adds to a footprint, metres.

    Returns
    -------
    BoxExtent
    """
    evals, evecs = np.linalg.eigh(np.asarray(cov, dtype=float))
    lam2, lam1 = float(evals[0]), float(evals[1])
    axis = evecs[:, 1]
    heading = float(np.arctan2(axis[1], axis[0]))
    if heading <= -np.pi / 2:
        heading += np.pi
    elif heading > np.pi / 2:
        heading -= np.pi

    def side(lam):
        return float(np.sqrt(max(12.0 * (lam - blur_sd**2) - resolution**2, resolution**2)))

    gap = lam1 - lam2
    n = max(float(mass), 1.0)
    sd = MAX_HEADING_SD if gap <= 0 else min(np.sqrt(lam1 * lam2 / n) / gap, MAX_HEADING_SD)
    return BoxExtent(side(lam1), side(lam2), heading, sd)


def detect_objects(grid: BEVGrid, t: int = 0, centres=None, *, centre_threshold: float = 0.1,
                   samples_per_unit: float = 100, expected_size: float = PEDESTRIAN.expected_size,
                   mask_mass: float = 0.99, support: str = "connected", tol: float = 1e-3,
                   max_iter: int = 100, reg_covar: float = 1e-6,
                   object_class="pedestrian", box_blur: float = 0.0) -> list[Detection]:
    """Detect objects in one timestep of a BEV segmentation.

    Parameters
    ----------
    grid : BEVGrid
        The segmentation.
    t : int, default=0
        Timestep to detect in.
    centres : array_like or torch.Tensor of shape (H, W) or (T, H, W), optional
        Centre heatmap (e.g. FIERY's centerness). Without it, peaks of the segmentation are used.
    centre_threshold : float, default=0.1
        Peaks below this value are discarded.
    samples_per_unit : float, default=100
        m in ``round(m * p_ij)``: cells below 0.5/m contribute no sample.
    expected_size : float, default=5.0
        S_exp, the expected number of cells one object covers (pedestrians: 5).
    mask_mass : float, default=0.99
        Probability mass of the iso-contour that defines each detection's mask.
    support : {"connected", "all"}, default="connected"
        Sampled cells the mixture is fitted on. "all" is the method paper's choice: every cell
        with ``round(m p) >= 1``. Faint blobs with no centre of their own (a missed object's
        trace, a future blob spreading out) then get absorbed by some component and inflate
        it (on the simulator's default frames, 6% of detections at t = 0 and 41% at t = 4 had
        a standard deviation above 3 m). "connected" keeps only the cells 8-connected, through
        sampled cells, to a centre; the rest stays outside every mask and counts towards the
        undetected probability, where it belongs.
    tol, max_iter, reg_covar : float, int, float
        EM settings, scikit-learn's defaults: ``tol >= 0``, an integer ``max_iter >= 1``,
        ``reg_covar >= 0``.
    object_class : ObjectClass or str, default="pedestrian"
        Class of the grid's objects: each detection carries its name, a class with box
        footprints (``perception.VEHICLE``) gets a :class:`~perception.boxes.BoxExtent` per
        detection from :func:`box_from_blob`, and without ``centres`` the peaks are found on
        the segmentation smoothed by the class's ``centre_smoothing``. The sizes above are not
        taken from it (see :func:`perception.perceive`, which does).
    box_blur : float, default=0.0
        Blur (standard deviation, metres) the segmentation adds to a footprint, removed from
        the box sizes.

    Returns
    -------
    list of Detection
        One per centre, with mean/cov in ego metres, raw presence and 99% mask. An all-zero grid
        gives an empty list.
    """
    options = _detect_options(grid, centre_threshold, samples_per_unit, expected_size,
                              mask_mass, support, tol, max_iter, reg_covar, object_class,
                              box_blur)
    t = grid.check_t(t)
    heat = None if centres is None else _centre_frames(centres, grid)[t]
    return _detect_checked(grid, t, heat, options)


def detect_timesteps(grid: BEVGrid, centres=None, timesteps=None,
                     **settings) -> list[list[Detection]]:
    """:func:`detect_objects` at several timesteps of one grid, checking everything once.

    Parameters
    ----------
    grid : BEVGrid
    centres : array_like or torch.Tensor of shape (T, H, W) (or (H, W) for one timestep),
        optional
        Centre heatmap of every timestep of ``grid``; it is validated once, not per timestep.
    timesteps : sequence of int, optional
        Timesteps to detect in (default: all, in order).
    **settings
        The keyword settings of :func:`detect_objects`.

    Returns
    -------
    list of list of Detection
        ``[detect_objects(grid, t, centres, **settings) for t in timesteps]``.
    """
    options = _detect_options(grid, **settings)
    ts = range(grid.n_timesteps) if timesteps is None else [grid.check_t(t) for t in timesteps]
    heat = None if centres is None else _centre_frames(centres, grid)
    return [_detect_checked(grid, t, None if heat is None else heat[t], options) for t in ts]


def _detect_options(grid, centre_threshold: float = 0.1, samples_per_unit: float = 100,
                    expected_size: float = PEDESTRIAN.expected_size, mask_mass: float = 0.99,
                    support: str = "connected", tol: float = 1e-3, max_iter: int = 100,
                    reg_covar: float = 1e-6, object_class="pedestrian",
                    box_blur: float = 0.0) -> dict:
    """The checked settings of :func:`detect_objects` (each bad one named)."""
    if not isinstance(grid, BEVGrid):
        raise ValueError(f"grid must be a BEVGrid, got {type(grid).__name__}")
    centre_threshold = positive(centre_threshold, "centre_threshold")
    samples_per_unit = positive(samples_per_unit, "samples_per_unit")
    expected_size = positive(expected_size, "expected_size")
    mask_mass = probability(mask_mass, "mask_mass")
    if not 0.0 < mask_mass < 1.0:
        raise ValueError(f"mask_mass must lie in (0, 1), got {mask_mass}")
    if support not in SUPPORTS:
        raise ValueError(f"support must be one of {SUPPORTS}, got {support!r}")
    tol, max_iter, reg_covar = _em_settings(tol, max_iter, reg_covar)
    return {"centre_threshold": centre_threshold, "samples_per_unit": samples_per_unit,
            "expected_size": expected_size, "mask_mass": mask_mass, "support": support,
            "tol": tol, "max_iter": max_iter, "reg_covar": reg_covar,
            "cls": as_object_class(object_class),
            "box_blur": positive(box_blur, "box_blur", allow_zero=True)}


def _detect_checked(grid: BEVGrid, t: int, heat, options: dict) -> list[Detection]:
    """:func:`detect_objects` on checked settings and a checked (H, W) heatmap (or None)."""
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
    # Finite cells, counts >= 1, finite peaks and checked settings: no need to check again.
    fit = _fit_checked(cells, counts, peaks, options["reg_covar"], options["tol"],
                       options["max_iter"])
    threshold = mahalanobis_threshold(options["mask_mass"])
    means_m = grid.to_metric(fit.means)
    covs_m = grid.cov_to_metric(fit.covariances)
    expected_size = options["expected_size"]
    detections = []
    boxes = _gaussian_cell_boxes(grid.shape, fit.means, fit.covariances, threshold)
    for k, box in enumerate(boxes):
        mask = np.zeros(grid.shape, dtype=bool)
        mass = 0.0
        if box is not None:
            r0, r1, c0, c1, inside = box
            mask[r0:r1, c0:c1] = inside
            # The cells of probs[mask] in the same (row-major) order: the same sum.
            mass = float(probs[r0:r1, c0:c1][inside].sum(dtype=np.float64))
        extent = None
        if cls.footprint == "box":
            extent = box_from_blob(covs_m[k], mass, grid.resolution, options["box_blur"])
        detections.append(Detection._from_fit(means_m[k], covs_m[k], mass / expected_size, mask,
                                              t, extent, cls.name))
    return detections


def _centre_frames(centres, grid: BEVGrid) -> np.ndarray:
    """The centre heatmap of every timestep of ``grid``, checked: (T, H, W) finite reals."""
    if isinstance(centres, BEVGrid):
        centres = centres.probs
    heat = finite_array(as_numpy(centres, "centres"), "centres", ndim=(2, 3))
    if heat.ndim == 2:
        heat = heat[None]
    if heat.shape != grid.probs.shape:
        raise ValueError(
            f"centres must match probs in shape ({grid.probs.shape}, or H×W for one frame), "
            f"got {heat.shape}"
        )
    return heat
