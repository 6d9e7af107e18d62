"""Rendering known objects into BEV probability grids (for simulators and tests)."""

from __future__ import annotations

import numpy as np

from perception._validation import finite_array
from perception.grid import BEVGrid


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
    means = finite_array(means, "means").reshape(-1, 2)
    covs = finite_array(covs, "covs").reshape(-1, 2, 2)
    masses = finite_array(masses, "masses").reshape(-1)
    if not len(means) == len(covs) == len(masses):
        raise ValueError("means, covs and masses must have the same length")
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
