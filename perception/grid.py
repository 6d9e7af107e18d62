"""BEV probability grids and their ego-frame geometry.

Conventions (DESIGN §3): arrays are ``probs[..., row, col]``; the ego sits at the fractional cell
coordinate ``origin`` (FIERY: (99.5, 99.5), between the four centre cells of a 200×200 grid); x
points forward and y to the left (ISO 8855), both in metres. Row index decreases as x grows and
column index decreases as y grows, so the centre of cell ``(i, j)`` is at

    x = (origin_row - i) * resolution,    y = (origin_col - j) * resolution.
"""

from __future__ import annotations

import numpy as np

from perception.validation import finite_array, index, positive, probability_array


class BEVGrid:
    """Probabilistic BEV segmentation with its metric geometry.

    Parameters
    ----------
    probs : array_like of shape (H, W) or (T, H, W)
        Per-cell probability that an object overlaps the cell, for the current frame (t = 0)
        and optionally future timesteps. Values must be finite and in [0, 1].
    resolution : float, default=0.5
        Cell side in metres.
    origin : tuple of float, default=(99.5, 99.5)
        Fractional (row, col) cell coordinate of the ego-frame origin.

    Attributes
    ----------
    probs : ndarray of shape (T, H, W)
        The probabilities, always with a leading time axis.

    Examples
    --------
    >>> import numpy as np
    >>> grid = BEVGrid(np.zeros((200, 200)))
    >>> grid.to_metric([[99, 99]])
    array([[0.25, 0.25]])
    """

    def __init__(self, probs, resolution: float = 0.5, origin=(99.5, 99.5)):
        arr = probability_array(probs, "probs", ndim=(2, 3))
        if arr.ndim == 2:
            arr = arr[None]
        if 0 in arr.shape:
            raise ValueError(f"probs must not be empty, got shape {arr.shape}")
        self.probs = arr
        self.resolution = positive(resolution, "resolution")
        self.origin = tuple(finite_array(origin, "origin", shape=(2,)).tolist())

    # ----------------------------------------------------------------------------------------
    @property
    def n_timesteps(self) -> int:
        """Number of timesteps T (1 for a single frame)."""
        return self.probs.shape[0]

    @property
    def shape(self) -> tuple[int, int]:
        """Spatial shape (H, W)."""
        return self.probs.shape[1], self.probs.shape[2]

    @property
    def cell_area(self) -> float:
        """Area of one cell in square metres."""
        return self.resolution**2

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """Metric bounds ``(x_min, x_max, y_min, y_max)`` of the grid's outer cell edges."""
        h, w = self.shape
        r0, c0 = self.origin
        res = self.resolution
        return ((r0 - h + 0.5) * res, (r0 + 0.5) * res, (c0 - w + 0.5) * res, (c0 + 0.5) * res)

    def frame(self, t: int = 0) -> np.ndarray:
        """Return the H×W probabilities of timestep ``t``."""
        return self.probs[self.check_t(t)]

    def check_t(self, t) -> int:
        """Validate a timestep index, raising ``ValueError`` naming ``t``."""
        return index(t, "t", self.n_timesteps)

    # ----------------------------------------------------------------------------------------
    def row_x(self) -> np.ndarray:
        """x coordinate (metres) of each row's cell centres, shape (H,)."""
        return (self.origin[0] - np.arange(self.shape[0])) * self.resolution

    def col_y(self) -> np.ndarray:
        """y coordinate (metres) of each column's cell centres, shape (W,)."""
        return (self.origin[1] - np.arange(self.shape[1])) * self.resolution

    def to_cell(self, points) -> np.ndarray:
        """Map ego-frame points (..., 2) in metres to fractional (row, col) coordinates."""
        p = finite_array(points, "points")
        if p.ndim == 0 or p.shape[-1] != 2:
            raise ValueError(f"points must have a last axis of size 2, got shape {p.shape}")
        rc = np.empty_like(p)
        rc[..., 0] = self.origin[0] - p[..., 0] / self.resolution
        rc[..., 1] = self.origin[1] - p[..., 1] / self.resolution
        return rc

    def to_metric(self, cells) -> np.ndarray:
        """Map fractional (row, col) coordinates (..., 2) to ego-frame metres (x, y)."""
        c = finite_array(cells, "cells")
        if c.ndim == 0 or c.shape[-1] != 2:
            raise ValueError(f"cells must have a last axis of size 2, got shape {c.shape}")
        xy = np.empty_like(c)
        xy[..., 0] = (self.origin[0] - c[..., 0]) * self.resolution
        xy[..., 1] = (self.origin[1] - c[..., 1]) * self.resolution
        return xy

    def cell_index(self, points) -> tuple[np.ndarray, np.ndarray]:
        """Integer (row, col) of the cells containing ``points`` and a mask of those on the grid.

        Returns
        -------
        cells : ndarray of int, shape (..., 2)
        inside : ndarray of bool, shape (...)
        """
        rc = np.floor(self.to_cell(points) + 0.5).astype(np.int64)
        h, w = self.shape
        inside = (rc[..., 0] >= 0) & (rc[..., 0] < h) & (rc[..., 1] >= 0) & (rc[..., 1] < w)
        return rc, inside

    def cov_to_metric(self, cov_cells) -> np.ndarray:
        """Convert covariances (..., 2, 2) from cell units to square metres.

        Both axes flip sign between cells and metres, so the cross term keeps its sign.
        """
        return np.asarray(cov_cells, dtype=float) * self.resolution**2

    def cov_to_cells(self, cov_metric) -> np.ndarray:
        """Convert covariances (..., 2, 2) from square metres to cell units."""
        return np.asarray(cov_metric, dtype=float) / self.resolution**2

    def __repr__(self) -> str:
        t, h, w = self.probs.shape
        return f"BEVGrid(T={t}, H={h}, W={w}, resolution={self.resolution}, origin={self.origin})"
