"""Rendering known objects into BEV probability grids (for simulators and tests)."""

from __future__ import annotations

import numpy as np
from scipy.special import ndtr

from perception.grid import BEVGrid
from perception.validation import finite_array, positive


def render_gaussian_blobs(means, covs, masses, shape=(200, 200), resolution: float = 0.5,
                          origin=(99.5, 99.5)) -> np.ndarray:
    """Sum of Gaussian blobs sampled at cell centres, as a probability grid.

    Blob k adds ``masses[k] * pdf_k(cell centre) * cell_area`` to each cell, so its values sum
    to about ``masses[k]`` (in cells; a pedestrian with presence 1 has mass S_exp = 5).

    Parameters
    ----------
    means : array_like (K, 2)
        Blob centres in ego metres.
    covs : array_like (K, 2, 2)
        Blob covariances in square metres.
    masses : array_like (K,)
        Total probability mass of each blob, in cells.
    shape, resolution, origin :
        Grid geometry (see :class:`perception.BEVGrid`).

    Returns
    -------
    ndarray of shape ``shape``

    Raises
    ------
    ValueError
        If a cell would exceed probability 1 (reduce the mass or widen the blob).
    """
    means, covs, masses = _blobs(means, covs, masses)
    grid = BEVGrid(np.zeros((1, *shape)), resolution, origin)
    xx, yy = np.meshgrid(grid.row_x(), grid.col_y(), indexing="ij")
    out = np.zeros(shape)
    for mu, cov, mass in zip(means, covs, masses):
        inv = np.linalg.inv(cov)
        d0, d1 = xx - mu[0], yy - mu[1]
        maha = inv[0, 0] * d0 * d0 + 2 * inv[0, 1] * d0 * d1 + inv[1, 1] * d1 * d1
        pdf = np.exp(-0.5 * maha) / (2 * np.pi * np.sqrt(np.linalg.det(cov)))
        out += mass * pdf * grid.cell_area
    if out.max() > 1.0:
        raise ValueError(f"rendered probabilities exceed 1 (max {out.max():.3f})")
    return out


def _blobs(means, covs, masses):
    """Blob means (K, 2), covariances (K, 2, 2) and masses (K,), checked."""
    means = finite_array(means, "means").reshape(-1, 2)
    covs = finite_array(covs, "covs").reshape(-1, 2, 2)
    masses = finite_array(masses, "masses").reshape(-1)
    if not len(means) == len(covs) == len(masses):
        raise ValueError("means, covs and masses must have the same length")
    return means, covs, masses


#: Patch half-sizes (cells) blobs are rounded up to, so that blobs of similar size are
#: evaluated together in one vectorised step.
PATCH_HALF_SIZES = (2, 4, 6, 9, 13, 19, 28, 40)


def gaussian_patches(means_rc, covs_cells, shape, t: int = 0, *, n_sd: float = 4.0,
                     max_half: int = 40):
    """Gaussian blobs evaluated on square patches around their means, grouped by patch size.

    Each blob is evaluated only on the cells within ``n_sd`` standard deviations (of its wider
    axis) of its mean, rounded up to one of :data:`PATCH_HALF_SIZES` and capped at
    ``max_half``, instead of on the whole grid.

    Parameters
    ----------
    means_rc : ndarray (K, 2)
        Fractional (row, col) cell coordinates of the means.
    covs_cells : ndarray (K, 2, 2)
        Covariances in cell units (row, col).
    shape : tuple of int
        Grid shape (H, W).
    t : int or ndarray of int (K,), default=0
        Timestep (of every blob, or of each); flat indices address a (T, H, W) array at ``t``.
    n_sd : float, default=4.0
        Patch half-size in standard deviations.
    max_half : int, default=40
        Largest patch half-size in cells.

    Yields
    ------
    sel : ndarray of int (n,)
        Which blobs this group holds.
    idx : ndarray of int (n, P, P)
        Flat index ``t * H * W + row * W + col`` of each patch cell, -1 where off the grid.
    density : ndarray (n, P, P)
        The Gaussian pdf at the cell centres (cell units, so it sums to about 1 per blob).
    peak_shape : ndarray (n, P, P)
        ``exp(-maha² / 2)``: 1 at the mean.
    """
    h, w = shape
    means_rc = np.asarray(means_rc, dtype=float).reshape(-1, 2)
    covs_cells = np.asarray(covs_cells, dtype=float).reshape(-1, 2, 2)
    if len(means_rc) == 0:
        return
    sd_max = np.sqrt(np.maximum(covs_cells[:, 0, 0], covs_cells[:, 1, 1]))
    halves = np.clip(np.ceil(n_sd * sd_max), 1, max_half)
    buckets = np.array(PATCH_HALF_SIZES)
    pos = np.minimum(np.searchsorted(buckets, halves), len(buckets) - 1)
    halves = np.minimum(np.maximum(buckets[pos], halves), max_half).astype(np.int64)
    for half in np.unique(halves):
        sel = np.flatnonzero(halves == half)
        rc, c = means_rc[sel], covs_cells[sel]
        a, b, d = c[:, 0, 0], c[:, 0, 1], c[:, 1, 1]
        det = a * d - b * b
        off = np.arange(-half, half + 1)
        base = np.rint(rc).astype(np.int64)
        rows = base[:, 0, None] + off
        cols = base[:, 1, None] + off
        d0 = (rows - rc[:, 0, None])[:, :, None]
        d1 = (cols - rc[:, 1, None])[:, None, :]
        maha = (d[:, None, None] * d0 * d0 - 2 * b[:, None, None] * d0 * d1
                + a[:, None, None] * d1 * d1) / det[:, None, None]
        peak_shape = np.exp(-0.5 * maha)
        density = peak_shape / (2 * np.pi * np.sqrt(det))[:, None, None]
        inside = (((rows >= 0) & (rows < h))[:, :, None]
                  & ((cols >= 0) & (cols < w))[:, None, :])
        t0 = t if np.ndim(t) == 0 else np.asarray(t)[sel][:, None, None]
        idx = np.where(inside, t0 * h * w + rows[:, :, None] * w + cols[:, None, :], -1)
        yield sel, idx, density, peak_shape


def render_gaussian_intensity(means, covs, masses, shape=(200, 200), resolution: float = 0.5,
                              origin=(99.5, 99.5), n_sd: float = 4.0) -> np.ndarray:
    """Sum of Gaussian blobs like :func:`render_gaussian_blobs`, rendered on local patches.

    The same ``masses[k] * pdf_k(cell centre) * cell_area`` per cell, but each blob only
    within ``n_sd`` standard deviations of its mean (the rest, under 0.05% of its mass for
    ``n_sd = 4``, is dropped), and with no bound at 1: the result is an intensity, which the
    simulator turns into probabilities with ``1 - exp(-intensity)``.

    Parameters
    ----------
    means : array_like (K, 2)
        Blob centres in ego metres.
    covs : array_like (K, 2, 2)
        Blob covariances in square metres.
    masses : array_like (K,)
        Total mass of each blob, in cells (non-negative).
    shape, resolution, origin :
        Grid geometry (see :class:`perception.BEVGrid`).
    n_sd : float, default=4.0
        Patch half-size in standard deviations.

    Returns
    -------
    ndarray of shape ``shape``
    """
    means, covs, masses = _blobs(means, covs, masses)
    if np.any(masses < 0):
        raise ValueError("masses must be >= 0")
    grid = BEVGrid(np.zeros((1, *shape)), resolution, origin)
    size = shape[0] * shape[1]
    out = np.zeros(size)
    for sel, idx, density, _ in gaussian_patches(grid.to_cell(means),
                                                 grid.cov_to_cells(covs), shape, n_sd=n_sd):
        ok = idx >= 0
        vals = density * masses[sel, None, None]
        out += np.bincount(idx[ok], weights=vals[ok], minlength=size)
    return out.reshape(shape)


def box_patches(means_rc, headings, lengths, widths, blur, shape, t: int = 0, *,
                n_sd: float = 4.0):
    """Oriented boxes blurred by isotropic Gaussians, on square patches around their centres.

    A ``length`` x ``width`` box convolved with an isotropic Gaussian of standard deviation
    ``blur`` is separable in the box's own axes: at offset (u, v) from its centre along and
    across its long axis the value is ``[Φ((l/2 - u)/σ) - Φ((-l/2 - u)/σ)] ·
    [Φ((w/2 - v)/σ) - Φ((-w/2 - v)/σ)]``, in [0, 1] (1 deep inside a box much larger than its
    blur). All lengths are in cells; a heading is the angle in the metric (x, y) frame, which
    is the (row, col) frame turned by π, so the box looks the same in both.

    Parameters
    ----------
    means_rc : ndarray (K, 2)
        Fractional (row, col) of the box centres.
    headings : ndarray (K,)
        Long-axis directions, radians (metric frame).
    lengths, widths : ndarray (K,)
        Box sides, cells (> 0).
    blur : ndarray (K,)
        Gaussian standard deviation, cells (> 0).
    shape : tuple of int
        Grid shape (H, W).
    t : int or ndarray of int (K,), default=0
        Timestep (of every box, or of each); flat indices address a (T, H, W) array at ``t``.
    n_sd : float, default=4.0
        The patch reaches ``n_sd`` blur deviations beyond the box's corners.

    Yields
    ------
    sel : ndarray of int (n,)
        Which boxes this group holds.
    idx : ndarray of int (n, P, P)
        Flat index of each patch cell, -1 where off the grid.
    coverage : ndarray (n, P, P)
        The blurred box at the cell centres.
    """

    h, w = shape
    means_rc = np.asarray(means_rc, dtype=float).reshape(-1, 2)
    if len(means_rc) == 0:
        return
    headings = np.broadcast_to(np.asarray(headings, dtype=float), len(means_rc))
    lengths = np.broadcast_to(np.asarray(lengths, dtype=float), len(means_rc))
    widths = np.broadcast_to(np.asarray(widths, dtype=float), len(means_rc))
    blur = np.broadcast_to(np.asarray(blur, dtype=float), len(means_rc))
    reach = 0.5 * np.hypot(lengths, widths) + n_sd * blur
    # Patch half-sizes rounded up to even cells: a few groups, little wasted area.
    halves = (2 * np.ceil(reach / 2)).astype(np.int64)
    for half in np.unique(halves):
        sel = np.flatnonzero(halves == half)
        rc = means_rc[sel]
        off = np.arange(-half, half + 1)
        base = np.rint(rc).astype(np.int64)
        rows = base[:, 0, None] + off
        cols = base[:, 1, None] + off
        dr = (rows - rc[:, 0, None])[:, :, None]
        dc = (cols - rc[:, 1, None])[:, None, :]
        c = np.cos(headings[sel])[:, None, None]
        s = np.sin(headings[sel])[:, None, None]
        u = dr * c + dc * s
        v = -dr * s + dc * c
        sd = blur[sel][:, None, None]
        hl = 0.5 * lengths[sel][:, None, None]
        hw = 0.5 * widths[sel][:, None, None]
        cover = ((ndtr((hl - u) / sd) - ndtr((-hl - u) / sd))
                 * (ndtr((hw - v) / sd) - ndtr((-hw - v) / sd)))
        inside = (((rows >= 0) & (rows < h))[:, :, None]
                  & ((cols >= 0) & (cols < w))[:, None, :])
        t0 = t if np.ndim(t) == 0 else np.asarray(t)[sel][:, None, None]
        idx = np.where(inside, t0 * h * w + rows[:, :, None] * w + cols[:, None, :], -1)
        yield sel, idx, cover


def render_boxes(centres, headings, lengths, widths, peaks, blur, shape=(200, 200),
                 resolution: float = 0.5, origin=(99.5, 99.5)) -> np.ndarray:
    """Blurred oriented boxes as a probability grid, overlapping boxes as independent sources.

    Box k occupies each cell with probability ``peaks[k] * coverage_k`` (the blurred box of
    :func:`box_patches`), and the cell's probability is ``1 - Π_k (1 - peaks[k] coverage_k)``,
    in [0, 1] without clipping.

    Parameters
    ----------
    centres : array_like (K, 2)
        Box centres in ego metres.
    headings : array_like (K,)
        Long-axis directions, radians from the x axis towards y.
    lengths, widths : array_like (K,)
        Sides, metres (> 0).
    peaks : array_like (K,)
        Probability deep inside each box, in [0, 1).
    blur : float
        Standard deviation of the blur, metres (> 0).
    shape, resolution, origin :
        Grid geometry (see :class:`perception.BEVGrid`).

    Returns
    -------
    ndarray of shape ``shape``

    Raises
    ------
    ValueError
        On non-finite values, mismatched lengths, non-positive sides or blur, or a peak
        outside [0, 1).
    """

    centres = finite_array(centres, "centres").reshape(-1, 2)
    headings = finite_array(headings, "headings").reshape(-1)
    lengths = finite_array(lengths, "lengths").reshape(-1)
    widths = finite_array(widths, "widths").reshape(-1)
    peaks = finite_array(peaks, "peaks").reshape(-1)
    if not len(centres) == len(headings) == len(lengths) == len(widths) == len(peaks):
        raise ValueError("centres, headings, lengths, widths and peaks must have the same length")
    for name, arr in (("lengths", lengths), ("widths", widths)):
        if np.any(arr <= 0):
            raise ValueError(f"{name} must be > 0")
    if np.any(peaks < 0) or np.any(peaks >= 1):
        raise ValueError("peaks must lie in [0, 1)")
    blur = positive(blur, "blur")
    grid = BEVGrid(np.zeros((1, *shape)), resolution, origin)
    size = shape[0] * shape[1]
    log_free = np.zeros(size)
    for sel, idx, cover in box_patches(grid.to_cell(centres), headings, lengths / resolution,
                                       widths / resolution, blur / resolution, shape):
        ok = idx >= 0
        log_free += np.bincount(idx[ok], weights=np.log1p(-(cover * peaks[sel, None, None])[ok]),
                                minlength=size)
    return -np.expm1(log_free).reshape(shape)
