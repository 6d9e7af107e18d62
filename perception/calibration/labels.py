"""Ground-truth labels for calibration (docs/design.md §6.7): presence, location, undetected.

Per timestep of a logged frame, given the detections made on it:

* **Presence**: a detection is a true positive when its 99% mask covers at least one
  ground-truth occupied cell.
* **Location**: a true positive is matched to the ground-truth object, among those with an
  occupied cell inside its mask, whose centre is nearest the detection's mean. The detection's
  Gaussian is split into two 1-D marginals along the radial unit vector ``u = mean / |mean|``
  (distance from the ego) and its normal ``v`` (direction, as a tangential offset at the mean);
  ``q = Φ(((g - mean) · e) / σ_e)`` with ``σ_e² = eᵀ Σ e`` for each axis e.
* **Undetected**: a region's label is 1 when some ground-truth object touched by no detection
  mask has an occupied cell in the region (a cell is in a region when its centre is). Regions
  whose cells meet some detection mask are flagged, since the undetected calibration is fitted
  only on the others (method paper §4.2).

Occupied cells are attributed to the nearest ground-truth centre of their timestep, so objects
need no separate footprint rasters.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely
from scipy.special import ndtr

from perception.classes import PEDESTRIAN
from perception.detection import Detection
from perception.grid import BEVGrid
from perception.occupancy import undetected_probability
from perception.regions import RegionSet, cell_masks


@dataclass(frozen=True)
class TimestepLabels:
    """Labels of one timestep of one frame.

    Attributes
    ----------
    presence_raw : ndarray (K,)
        Raw (unclipped) presence of each detection.
    present : ndarray of bool (K,)
        Presence label of each detection.
    q_distance, q_direction : ndarray (K,)
        CDF of the matched ground-truth centre on the radial and tangential axis (NaN for
        false positives).
    z_distance, z_direction : ndarray (K,)
        The same as standardised errors ``(g - mean) · e / σ_e`` (NaN for false positives).
    undetected_raw : ndarray (M,)
        Raw p_uo of each region.
    undetected : ndarray of bool (M,)
        Undetected-object label of each region.
    region_free : ndarray of bool (M,)
        True where the region's cells meet no detection mask.
    """

    presence_raw: np.ndarray
    present: np.ndarray
    q_distance: np.ndarray
    q_direction: np.ndarray
    z_distance: np.ndarray
    z_direction: np.ndarray
    undetected_raw: np.ndarray
    undetected: np.ndarray
    region_free: np.ndarray


def axis_frame(mean) -> tuple[np.ndarray, np.ndarray]:
    """Radial unit vector at ``mean`` (away from the ego) and its left normal.

    A mean at the ego itself has no radial direction; the x axis is used there.
    """
    mean = np.asarray(mean, dtype=float)
    r = float(np.hypot(mean[0], mean[1]))
    u = mean / r if r > 1e-9 else np.array([1.0, 0.0])
    return u, np.array([-u[1], u[0]])


def axis_sds(detection: Detection) -> tuple[float, float]:
    """Standard deviations of a detection's location on the radial and tangential axes."""
    u, v = axis_frame(detection.mean)
    cov = detection.cov
    return float(np.sqrt(max(u @ cov @ u, 1e-24))), float(np.sqrt(max(v @ cov @ v, 1e-24)))


def _owners(grid: BEVGrid, cells: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """Index of the nearest ground-truth centre of each of the flat ``cells`` (occupied ones);
    -1 everywhere when there are no centres."""
    if len(centres) == 0:
        return np.full(cells.size, -1, dtype=np.int64)
    if cells.size == 0:
        return np.empty(0, dtype=np.int64)
    rows, cols = np.divmod(cells, grid.shape[1])
    xy = grid.to_metric(np.stack([rows, cols], axis=1).astype(float))
    d2 = ((xy[:, None, :] - centres[None, :, :]) ** 2).sum(axis=-1)
    return np.argmin(d2, axis=1)


def owner_map(grid: BEVGrid, occupied: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """Index of the nearest ground-truth centre of each occupied cell, as an (H, W) int map
    (-1 at free cells, and everywhere when there are no centres): the rule by which
    :func:`label_timestep` gives occupied cells to objects, for code that needs it per cell
    (the box-extent calibration's matching)."""
    occupied = np.asarray(occupied, dtype=bool)
    owner = np.full(occupied.shape, -1, dtype=np.int64)
    cells = np.flatnonzero(occupied)
    owner.flat[cells] = _owners(grid, cells, np.asarray(centres, dtype=float).reshape(-1, 2))
    return owner


def label_timestep(grid: BEVGrid, t: int, detections, gt_occupancy: np.ndarray,
                   gt_centres: np.ndarray, regions: RegionSet | None = None,
                   expected_size: float = PEDESTRIAN.expected_size,
                   region_cells: np.ndarray | None = None) -> TimestepLabels:
    """Labels of the detections and regions of one timestep (see module docstring).

    Parameters
    ----------
    grid : BEVGrid
        The probabilities the detections came from (for p_uo).
    t : int
        Timestep.
    detections : sequence of Detection
        Detections of timestep ``t``, each with a mask.
    gt_occupancy : ndarray of bool (H, W)
        Ground-truth occupied cells of timestep ``t``.
    gt_centres : ndarray (n, 2)
        Ground-truth object centres of timestep ``t``, ego metres.
    regions : RegionSet, optional
        Regions for the undetected labels (none when omitted).
    expected_size : float, default=5.0
        S_exp of p_uo.
    region_cells : ndarray of bool (M, H, W), optional
        ``cell_masks(grid, regions)``, when the caller reuses it across frames.

    Returns
    -------
    TimestepLabels
    """
    t = grid.check_t(t)
    detections = list(detections)
    occupied = np.asarray(gt_occupancy, dtype=bool)
    if occupied.shape != grid.shape:
        raise ValueError(f"gt_occupancy must have shape {grid.shape}, got {occupied.shape}")
    centres = np.asarray(gt_centres, dtype=float).reshape(-1, 2)
    # Everything below works on the occupied cells (flat indices) and the cells of the masks,
    # never on H×W (or M×H×W) arrays per detection or region: the owners of occupied cells,
    # the occupied cells inside each mask, the regions' cells gathered at the few cells that
    # matter.
    occ = np.flatnonzero(occupied)
    owner = _owners(grid, occ, centres)

    k = len(detections)
    present = np.zeros(k, dtype=bool)
    z = np.full((k, 2), np.nan)
    touched = np.zeros(len(centres), dtype=bool)
    union = np.zeros(grid.shape, dtype=bool)
    for i, d in enumerate(detections):
        if d.mask is None or d.mask.shape != grid.shape:
            raise ValueError(f"detections[{i}] needs a mask of shape {grid.shape}")
        union |= d.mask
        hit = np.unique(owner[d.mask.ravel()[occ]])
        hit = hit[hit >= 0]
        if hit.size == 0:
            continue
        present[i] = True
        touched[hit] = True
        g = centres[hit[np.argmin(((centres[hit] - d.mean) ** 2).sum(axis=1))]]
        u, v = axis_frame(d.mean)
        sd_r, sd_t = axis_sds(d)
        z[i] = ((g - d.mean) @ u / sd_r, (g - d.mean) @ v / sd_t)
    q = ndtr(z)

    if regions is None or len(regions) == 0:
        m = 0 if regions is None else len(regions)
        empty = np.zeros(m)
        return TimestepLabels(np.array([d.presence for d in detections], dtype=float), present,
                              q[:, 0], q[:, 1], z[:, 0], z[:, 1], empty,
                              np.zeros(m, dtype=bool), np.ones(m, dtype=bool))
    if region_cells is None:
        region_cells = cell_masks(grid, regions)
    flat_cells = region_cells.reshape(len(region_cells), -1)
    missed = occ[~touched[owner]] if len(centres) else occ[:0]
    undetected = flat_cells[:, missed].any(axis=1)
    free = ~flat_cells[:, np.flatnonzero(union)].any(axis=1)
    raw = np.atleast_1d(undetected_probability(grid, detections, regions, t, expected_size,
                                               clip=False))
    return TimestepLabels(np.array([d.presence for d in detections], dtype=float), present,
                          q[:, 0], q[:, 1], z[:, 0], z[:, 1], raw, undetected, free)


def touched_objects(grid: BEVGrid, detections, gt_occupancy: np.ndarray,
                    gt_centres: np.ndarray) -> np.ndarray:
    """Which ground-truth objects some detection mask touches (an occupied cell of theirs).

    The same rule as the undetected label of :func:`label_timestep`: occupied cells belong to
    the nearest ground-truth centre, and an object is detected when a detection mask covers
    one of its cells.

    Returns
    -------
    ndarray of bool (n,)
    """
    occupied = np.asarray(gt_occupancy, dtype=bool)
    if occupied.shape != grid.shape:
        raise ValueError(f"gt_occupancy must have shape {grid.shape}, got {occupied.shape}")
    centres = np.asarray(gt_centres, dtype=float).reshape(-1, 2)
    occ = np.flatnonzero(occupied)
    owner = _owners(grid, occ, centres)
    touched = np.zeros(len(centres), dtype=bool)
    for i, d in enumerate(detections):
        if d.mask is None or d.mask.shape != grid.shape:
            raise ValueError(f"detections[{i}] needs a mask of shape {grid.shape}")
        hit = owner[d.mask.ravel()[occ]]
        touched[hit[hit >= 0]] = True
    return touched


def discs_meet(regions: RegionSet, centres, radii) -> np.ndarray:
    """Whether some disc (centre, radius) meets each region (closed discs: distance <= radius).

    Parameters
    ----------
    regions : RegionSet
    centres : array_like (n, 2)
        Disc centres, ego metres.
    radii : array_like (n,) or float
        Disc radii, metres.

    Returns
    -------
    ndarray of bool (M,)
    """

    centres = np.asarray(centres, dtype=float).reshape(-1, 2)
    out = np.zeros(len(regions), dtype=bool)
    if len(centres) == 0:
        return out
    radii = np.broadcast_to(np.asarray(radii, dtype=float), (len(centres),))
    tree = shapely.STRtree(np.array(regions.geometries, dtype=object))
    pairs = tree.query(shapely.points(centres), predicate="dwithin", distance=radii)
    out[pairs[1]] = True
    return out
