"""Compiled kernel of the location mixture fit (optional: needs numba).

:func:`perception.detect.fit_weighted_gmm` runs its k-means initialisation and EM in numpy by
default; on the few hundred cells and ten-odd components of a grid, each numpy step costs more
in call overhead than in arithmetic. When numba is installed, the detector runs the same
algorithm here, compiled, one pass over the samples per step and no (samples × components)
temporaries. The arithmetic is the numpy path's, formula for formula; only the order of some
sums differs (numpy's BLAS products and pairwise sums against sequential loops), so the fits
agree to rounding (the tests hold both paths to 1e-9).

Importing this module compiles nothing: :func:`fit` compiles on its first call (cached on disk
where numba can write its cache).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from numba.core import types
from numba.extending import intrinsic

_EPS = float(np.finfo(np.float64).eps)
_LOG_2PI = math.log(2.0 * math.pi)
#: As perception.detect._LOG_RESP_FLOOR: log-responsibilities below it count as zero.
_LOG_RESP_FLOOR = -700.0


@intrinsic
def _fma(typingctx, a, b, c):  # pragma: no cover - compiled
    """``a * b + c`` rounded once (LLVM's fma)."""
    sig = types.float64(types.float64, types.float64, types.float64)

    def codegen(context, builder, signature, args):
        return builder.fma(*args)

    return sig, codegen


@njit(cache=True)
def _kmeans_labels(x0, x1, w, c0, c1, max_iter):  # pragma: no cover - compiled
    """perception.detect._weighted_kmeans_labels: Lloyd's algorithm, weighted, from the
    centres (c0, c1), updated in place; hard labels."""
    n, k = x0.size, c0.size
    labels = np.zeros(n, dtype=np.int64)
    ca0, ca1, ca2 = np.empty(k), np.empty(k), np.empty(k)
    mass, s0, s1 = np.empty(k), np.empty(k), np.empty(k)
    for it in range(max_iter):
        for j in range(k):
            ca0[j] = c0[j] * -2.0
            ca1[j] = c1[j] * -2.0
            ca2[j] = c0[j] * c0[j] + c1[j] * c1[j]
        changed = it == 0
        for i in range(n):
            best = 0
            best_d = _fma(1.0, ca2[0], _fma(x1[i], ca1[0], x0[i] * ca0[0]))
            for j in range(1, k):
                # As the numpy path's product [x0, x1, 1] @ [-2 c0, -2 c1, |c|²] through
                # OpenBLAS (fused multiply-adds in this order): cells equidistant from two
                # centres are common on a grid, and the rounding decides their cluster.
                d = _fma(1.0, ca2[j], _fma(x1[i], ca1[j], x0[i] * ca0[j]))
                if d < best_d:  # the first of equal distances, as argmin
                    best_d, best = d, j
            if best != labels[i]:
                changed = True
            labels[i] = best
        if not changed:
            break
        mass[:], s0[:], s1[:] = 0.0, 0.0, 0.0
        for i in range(n):
            j = labels[i]
            mass[j] += w[i]
            s0[j] += w[i] * x0[i]
            s1[j] += w[i] * x1[i]
        for j in range(k):
            if mass[j] > 0:  # an empty cluster keeps its centre
                c0[j] = s0[j] / mass[j]
                c1[j] = s1[j] / mass[j]
    return labels


@njit(cache=True)
def _terms(sums, reg_covar, nk, m0, m1, a, b, c):  # pragma: no cover - compiled
    """perception.detect._moment_terms into the given arrays; False for a component whose
    covariance is not positive definite (perception.detect._check_terms)."""
    ok = True
    for j in range(sums.shape[0]):
        nk[j] = sums[j, 5] + 10 * _EPS
        m0[j] = sums[j, 3] / nk[j]
        m1[j] = sums[j, 4] / nk[j]
        a[j] = sums[j, 0] / nk[j] - m0[j] * m0[j] + reg_covar
        b[j] = sums[j, 1] / nk[j] - m0[j] * m1[j]
        c[j] = sums[j, 2] / nk[j] - m1[j] * m1[j] + reg_covar
        if not (a[j] > 0 and a[j] * c[j] - b[j] ** 2 > 0):
            ok = False
    return ok


@njit(cache=True)
def _fit(x0, x1, w, c0, c1, reg_covar, tol, max_iter):  # pragma: no cover - compiled
    n, k = x0.size, c0.size
    total = 0.0
    for i in range(n):
        total += w[i]
    labels = _kmeans_labels(x0, x1, w, c0.copy(), c1.copy(), 300)
    # Features (x0², x0 x1, x1², x0, x1, 1) of each sample, as perception.detect._features.
    feats = np.empty((n, 6))
    for i in range(n):
        feats[i, 0] = x0[i] * x0[i]
        feats[i, 1] = x0[i] * x1[i]
        feats[i, 2] = x1[i] * x1[i]
        feats[i, 3] = x0[i]
        feats[i, 4] = x1[i]
        feats[i, 5] = 1.0
    sums = np.zeros((k, 6))
    for i in range(n):
        for f in range(6):
            sums[labels[i], f] += feats[i, f] * w[i]
    nk, m0, m1 = np.empty(k), np.empty(k), np.empty(k)
    a, b, c = np.empty(k), np.empty(k), np.empty(k)
    weights = np.empty(k)
    if not _terms(sums, reg_covar, nk, m0, m1, a, b, c):
        return weights, m0, m1, a, b, c, 0, False, -np.inf, False
    for j in range(k):
        weights[j] = nk[j] / total
        m0[j], m1[j] = c0[j], c1[j]  # the EM starts from the initial means
    coeffs = np.empty((k, 6))
    lp = np.empty(k)
    # Responsibilities below 2**-(55 + log2 k) of the best (about e^-41 for ten components)
    # are left out: all k of them together stay below half an ulp of the normaliser (>= 1),
    # which they cannot change, and skipping their exp is most of the E-step's time.
    cut = max(_LOG_RESP_FLOOR, -(55.0 + math.log2(k)) * math.log(2.0))
    lower_bound = -np.inf
    converged = False
    n_iter = 0
    for n_iter in range(1, max_iter + 1):  # noqa: B007
        prev = lower_bound
        # perception.detect._coefficients
        for j in range(k):
            det = a[j] * c[j] - b[j] * b[j]
            p00, p01, p11 = c[j] / det, -b[j] / det, a[j] / det
            q0, q1 = p00 * m0[j] + p01 * m1[j], p01 * m0[j] + p11 * m1[j]
            coeffs[j, 0], coeffs[j, 1], coeffs[j, 2] = -0.5 * p00, -p01, -0.5 * p11
            coeffs[j, 3], coeffs[j, 4] = q0, q1
            coeffs[j, 5] = (math.log(weights[j]) - _LOG_2PI - 0.5 * math.log(det)
                            - 0.5 * (m0[j] * q0 + m1[j] * q1))
        # perception.detect._EStep
        sums[:, :] = 0.0
        log_likelihood = 0.0
        for i in range(n):
            top = -np.inf
            for j in range(k):
                v = coeffs[j, 0] * feats[i, 0]
                for f in range(1, 6):
                    v = _fma(coeffs[j, f], feats[i, f], v)
                lp[j] = v
                if v > top:
                    top = v
            norm = 0.0
            for j in range(k):
                d = lp[j] - top
                lp[j] = math.exp(d) if d >= cut else 0.0
                norm += lp[j]
            scale = w[i] / norm
            for j in range(k):
                r = lp[j]
                if r != 0.0:
                    for f in range(6):
                        sums[j, f] += r * (feats[i, f] * scale)
            log_likelihood += w[i] * (math.log(norm) + top)
        if not _terms(sums, reg_covar, nk, m0, m1, a, b, c):
            return weights, m0, m1, a, b, c, n_iter, False, lower_bound, False
        total_nk = 0.0
        for j in range(k):
            total_nk += nk[j]
        for j in range(k):
            weights[j] = nk[j] / total_nk
        lower_bound = log_likelihood / total
        if abs(lower_bound - prev) < tol:
            converged = True
            break
    return weights, m0, m1, a, b, c, n_iter, converged, lower_bound, True


def fit(Xc: np.ndarray, w: np.ndarray, means0: np.ndarray, reg_covar: float, tol: float,
        max_iter: int):
    """The k-means initialisation and EM of :func:`perception.detect.fit_weighted_gmm` on
    centred samples ``Xc`` (N, 2), weights ``w`` (N,) and centred initial means (K, 2).

    Returns
    -------
    tuple
        ``(weights, m0, m1, a, b, c, n_iter, converged, lower_bound, ok)``: the components'
        weights, means and covariance entries ``[[a, b], [b, c]]`` (centred coordinates);
        ``ok`` is False when some covariance is not positive definite.
    """
    x0 = np.ascontiguousarray(Xc[:, 0], dtype=np.float64)
    x1 = np.ascontiguousarray(Xc[:, 1], dtype=np.float64)
    c0 = np.ascontiguousarray(means0[:, 0], dtype=np.float64)
    c1 = np.ascontiguousarray(means0[:, 1], dtype=np.float64)
    return _fit(x0, x1, np.ascontiguousarray(w, dtype=np.float64), c0, c1, float(reg_covar),
                float(tol), int(max_iter))
