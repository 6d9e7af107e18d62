"""Location covariances: the one validation and regularisation every Gaussian mass goes through.

A 2-D location covariance is accepted when it is finite, symmetric up to a relative 1e-9 (it is
then replaced by its symmetric part) and positive semi-definite up to a relative 1e-10. Its
smallest eigenvalue is then raised, where needed, to the floor

    lambda_min >= COV_FLOOR * max(1 m², lambda_max),     COV_FLOOR = 1e-12,

that is, a standard deviation of at least 1e-6 × max(1 m, the largest one). A singular
covariance (a point mass, or a Gaussian on a line segment) thereby becomes a Gaussian of the
same principal axes, one micron (relative) thick. Its mass over any polygon differs from the
exact degenerate mass by at most about ``0.4 × 1e-6`` divided by the sine of the angle at
which the line crosses an edge (the thickness in units of the largest standard deviation, times
the density along the line), and by far less where the line does not pass next to a vertex; a
line lying along an edge is half inside (the closed polygon holds all of the degenerate mass);
float64 cannot resolve a thinner Gaussian next to a unit-scale one (the smaller eigenvalue of a
matrix with entries ~s is only known to ~1e-16 s).

Applied where a :class:`~perception.detection.Detection` is built (so ``Detection.cov`` always
satisfies the floor and ``numpy.linalg.cholesky`` succeeds on it) and in the public functions
that take raw covariances (:func:`perception.regions.gaussian_mass`). All arithmetic is done on
the matrix divided by its largest entry, so huge covariances neither overflow nor lose the
floor; entries beyond ``MAX_VARIANCE`` (1e30 m²) are refused with a ``ValueError``.
"""

from __future__ import annotations

import math

import numpy as np

from perception.validation import finite_array

#: Relative floor on the smallest eigenvalue of a location covariance (see the module notes).
COV_FLOOR = 1e-12
#: Tolerated relative asymmetry |b - b'| / max|entry| before a covariance is refused.
SYMMETRY_TOL = 1e-9
#: Tolerated relative negative eigenvalue before a covariance is refused as not PSD.
PSD_TOL = 1e-10
#: Largest accepted variance or covariance entry, m² (a standard deviation of 1e15 m): beyond
#: it, whitened polygons underflow and masses could no longer be computed to 1e-9.
MAX_VARIANCE = 1e30


def _eigen(a, b, c):
    """Eigenvalues (larger, smaller) and the angle of the larger one's axis, elementwise."""
    half = 0.5 * (a - c)
    r = np.hypot(half, b)
    mid = 0.5 * (a + c)
    return mid + r, mid - r, 0.5 * np.arctan2(b, half)


def regularise_covariances(covs, name: str = "cov") -> np.ndarray:
    """Validate location covariances and apply the eigenvalue floor (vectorised).

    Parameters
    ----------
    covs : array_like of shape (2, 2) or (K, 2, 2)
        Covariances in square metres.
    name : str, default="cov"
        Argument name used in error messages.

    Returns
    -------
    ndarray of the input's shape
        Exactly symmetric covariances whose smallest eigenvalue is at least
        ``COV_FLOOR * max(1, largest eigenvalue)``. A covariance that already satisfies the
        floor is returned unchanged (apart from symmetrisation).

    Raises
    ------
    TypeError
        When ``covs`` is not numeric.
    ValueError
        Naming ``name`` when a covariance has the wrong shape, is not finite, not symmetric
        or not positive semi-definite.
    """
    arr = finite_array(covs, name)
    if arr.ndim not in (2, 3) or arr.shape[-2:] != (2, 2):
        raise ValueError(f"{name} must have shape 2x2 or Kx2x2, got {arr.shape}")
    flat = arr.reshape(-1, 2, 2)
    a, b, b2, c = flat[:, 0, 0], flat[:, 0, 1], flat[:, 1, 0], flat[:, 1, 1]
    scale = np.max(np.abs(flat.reshape(-1, 4)), axis=1) if len(flat) else np.zeros(0)
    if np.any(scale > MAX_VARIANCE):
        raise ValueError(f"{name} has entries beyond {MAX_VARIANCE:g} m² "
                         f"(a standard deviation of 1e15 m), got {flat[np.argmax(scale)].tolist()}")
    unit = np.where(scale > 0, scale, 1.0)
    an, bn, b2n, cn = a / unit, b / unit, b2 / unit, c / unit
    bad = np.abs(bn - b2n) > SYMMETRY_TOL
    if np.any(bad):
        raise ValueError(f"{name} must be symmetric, got {flat[np.argmax(bad)].tolist()}")
    bn = 0.5 * (bn + b2n)
    big, small, theta = _eigen(an, bn, cn)
    bad = (small < -PSD_TOL) | (an < -PSD_TOL) | (cn < -PSD_TOL)
    if np.any(bad):
        raise ValueError(
            f"{name} must be positive semi-definite, got {flat[np.argmax(bad)].tolist()}")
    # The floor COV_FLOOR * max(1 m², lambda_max), in m² (not in the scaled units: for a
    # subnormal scale, 1 / scale overflows and the floored matrix came out NaN).
    big_m2 = big * unit
    floor = COV_FLOOR * np.maximum(1.0, big_m2)
    low = small * unit < floor
    out = np.empty_like(flat)
    out[:, 0, 0], out[:, 1, 1] = a, c
    out[:, 0, 1] = out[:, 1, 0] = 0.5 * (b + b2)  # exactly b when already symmetric
    if np.any(low):
        i = np.flatnonzero(low)
        lam1 = np.maximum(big_m2[i], floor[i])
        lam2 = floor[i]
        cs, sn = np.cos(theta[i]), np.sin(theta[i])
        out[i, 0, 0] = lam1 * cs * cs + lam2 * sn * sn
        out[i, 1, 1] = lam1 * sn * sn + lam2 * cs * cs
        out[i, 0, 1] = out[i, 1, 0] = (lam1 - lam2) * sn * cs
    return out.reshape(arr.shape)


def regularise_covariance(cov, name: str = "cov") -> np.ndarray:
    """:func:`regularise_covariances` for one 2x2 matrix, with a fast path for the usual case.

    A finite, symmetric covariance whose smallest eigenvalue is well above the floor (every
    covariance a mixture fit produces) is checked in scalar arithmetic and returned as is;
    anything else goes through the vectorised function, so there is one rule.
    """
    if isinstance(cov, np.ndarray) and cov.shape == (2, 2) and cov.dtype == np.float64:
        a, b, b2, c = cov[0, 0], cov[0, 1], cov[1, 0], cov[1, 1]
        a, b, b2, c = float(a), float(b), float(b2), float(c)
        if all(map(math.isfinite, (a, b, b2, c))) and b == b2 and a > 0 and c > 0:
            scale = max(a, c, abs(b))
            if scale > MAX_VARIANCE:
                return regularise_covariances(cov, name)  # raises, naming the argument
            an, bn, cn = a / scale, b / scale, c / scale
            # det / (a + c) is at most the smaller eigenvalue (the larger is below a + c <= 2
            # in these units), so passing this test, with a margin of 4 for rounding, means
            # the floor cannot bind.
            if (an * cn - bn * bn) / (an + cn) > 4 * COV_FLOOR * max(1.0 / scale, 2.0):
                return cov
    return regularise_covariances(cov, name)


def cholesky_2x2(covs: np.ndarray):
    """Lower Cholesky factors (l00, l10, l11) of regularised covariances (K, 2, 2).

    The second diagonal is computed as sqrt(det / a) on the matrix scaled by its largest
    entry, which neither overflows nor cancels below the floor.
    """
    a, b, c = covs[:, 0, 0], covs[:, 0, 1], covs[:, 1, 1]
    scale = np.maximum(np.maximum(a, c), np.abs(b))
    an, bn, cn = a / scale, b / scale, c / scale
    det = np.maximum(an * cn - bn * bn, 0.0)
    l00 = np.sqrt(a)
    l10 = b / l00
    l11 = np.sqrt(det / an) * np.sqrt(scale)
    return l00, l10, l11


#: Edges whose nearest point is farther than this (whitened units) from the origin drop out of
#: the Owen's T sum: along such an edge the integrand of T is below exp(-d²/2) / (2π (1+x²)),
#: so its term is below exp(-d²/2) / 2 < 4e-10.
OWENS_T_RANGE = 6.5
#: A tiny fixed offset (whitened units) that keeps a mean sitting exactly on an edge or vertex
#: (easy to hit with round numbers) off it, so the winding number is unambiguous.
ORIGIN_NUDGE = (1.2345e-10, 2.3456e-10)


class GaussianBatch:
    """K regularised Gaussians whitened once, for mass queries over many regions.

    Parameters
    ----------
    means : ndarray of shape (K, 2)
    covs : ndarray of shape (K, 2, 2)
        Already regularised (:func:`regularise_covariances`, or ``Detection.cov``).

    Attributes
    ----------
    mux, muy : ndarray of shape (K,)
        Means nudged by ``ORIGIN_NUDGE`` whitened units.
    params : ndarray of shape (K, 5)
        (mux, muy, 1/l00, 1/l11, l10/l11) with L the Cholesky factor: the whitened point of
        (x, y) is z0 = (x - mux) / l00, z1 = (y - muy) / l11 - z0 * l10 / l11.
    lox, hix, loy, hiy : ndarray of shape (K,)
        The box of each Gaussian's 6.5-sigma ellipse.
    """

    __slots__ = ("mux", "muy", "params", "lox", "hix", "loy", "hiy")

    def __init__(self, means: np.ndarray, covs: np.ndarray):
        means = np.asarray(means, dtype=float).reshape(-1, 2)
        covs = np.asarray(covs, dtype=float).reshape(-1, 2, 2)
        l00, l10, l11 = cholesky_2x2(covs)
        mux = means[:, 0] + l00 * ORIGIN_NUDGE[0]
        muy = means[:, 1] + l10 * ORIGIN_NUDGE[0] + l11 * ORIGIN_NUDGE[1]
        self.params = np.stack([mux, muy, 1.0 / l00, 1.0 / l11, l10 / l11], axis=1)
        self.mux, self.muy = mux, muy
        rx = OWENS_T_RANGE * np.sqrt(covs[:, 0, 0])
        ry = OWENS_T_RANGE * np.sqrt(covs[:, 1, 1])
        self.lox, self.hix, self.loy, self.hiy = mux - rx, mux + rx, muy - ry, muy + ry

    def __len__(self) -> int:
        return len(self.mux)
