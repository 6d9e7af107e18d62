"""Overlap, undetected-object probability and the region occupancy query (docs/design.md §5).

The ROQ of a region R is

    p_occ(R) = 1 - (1 - p_uo(R)) * prod_k (1 - p_obj,k * p_overlap,k(R)),

the probability that at least one object, detected or not, occupies R, treating the undetected
mass and the detected objects as independent. ``p_overlap,k(R)`` is the probability that object k's
footprint meets R: its centre (Gaussian) lies in R grown by the footprint (a disc, a mixture
of discs for shape uncertainty, or an oriented box with an uncertain heading,
:mod:`perception.boxes`).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from shapely.geometry.base import BaseGeometry

from perception import prepared
from perception.boxes import BoxExtent, BoxGroup
from perception.classes import PEDESTRIAN
from perception.detection import Detection
from perception.gaussian import GaussianBatch
from perception.grid import BEVGrid
from perception.prepared import PreparedRegion
from perception.regions import (
    RegionSet,
    batch_mass,
    batch_masses,
    cell_sums,
    is_vertex_array,
    prepare_region,
)
from perception.validation import positive, probability


def as_region_set(region, name: str = "region") -> tuple[RegionSet, bool]:
    """A RegionSet of ``region`` (one geometry, a vertex array, a sequence of them or a
    RegionSet) and whether the caller passed a single region (to return a scalar)."""
    if isinstance(region, RegionSet):
        return region, False
    if isinstance(region, BaseGeometry | PreparedRegion) or is_vertex_array(region):
        return RegionSet.from_prepared([prepare_region(region, name)]), True
    if not isinstance(region, Sequence | np.ndarray) or isinstance(region, str):
        raise TypeError(f"{name} must be a shapely Polygon or MultiPolygon, a vertex array, a "
                        f"RegionSet or a sequence of polygons, got {type(region).__name__}")
    if len(region) == 0:
        raise ValueError(f"{name} must be a non-empty sequence of polygons")
    # Cache hits first (no argument names to format); anything else is validated, named.
    found = prepared.cached_many(region)
    return RegionSet.from_prepared(
        [f if f is not None else prepare_region(r, f"{name}[{i}]")
         for i, (r, f) in enumerate(zip(region, found))]), False


def check_detections(detections) -> list[Detection]:
    detections = list(detections)
    for i, d in enumerate(detections):
        if not isinstance(d, Detection):
            raise TypeError(f"detections[{i}] must be a Detection, got {type(d).__name__}")
    return detections


def footprint_groups(detections: Sequence[Detection], footprint_radius: float):
    """The detections grouped by footprint radius, whitened once per group.

    Returns
    -------
    list of (radius, index, weight, GaussianBatch or BoxGroup)
        ``index`` (n,) and ``weight`` (n,) say which detection each Gaussian of the batch is
        and with which probability it has that radius (1 without an Extent). Detections with
        a :class:`~perception.boxes.BoxExtent` form one last group with radius None and a
        :class:`~perception.boxes.BoxGroup` in place of the batch.
    """
    groups: dict[float, list[tuple[int, float]]] = {}
    boxed: list[int] = []
    for i, d in enumerate(detections):
        if d.extent is None:
            groups.setdefault(footprint_radius, []).append((i, 1.0))
        elif isinstance(d.extent, BoxExtent):
            boxed.append(i)
        else:
            for radius, weight in zip(d.extent.radii, d.extent.weights):
                groups.setdefault(radius, []).append((i, weight))
    out = []
    for radius, members in groups.items():
        idx = np.array([i for i, _ in members])
        weight = np.array([w for _, w in members])
        # Detection.cov already carries the eigenvalue floor: no second regularisation.
        # (np.array of the (2,) and (2, 2) arrays: np.stack's numbers at a quarter of its cost.)
        batch = GaussianBatch(np.array([detections[i].mean for i, _ in members], dtype=float),
                              np.array([detections[i].cov for i, _ in members], dtype=float))
        out.append((radius, idx, weight, batch))
    if boxed:
        idx = np.array(boxed)
        out.append((None, idx, np.ones(idx.size),
                    BoxGroup(np.array([detections[i].mean for i in boxed], dtype=float),
                             np.array([detections[i].cov for i in boxed], dtype=float),
                             [detections[i].extent for i in boxed])))
    return out


def _far_from_all(batch, regions, radius: float) -> bool:
    """Whether ``regions`` is a single region that no Gaussian's 6.5-sigma box comes near.

    Its masses are then exactly the zeros the kernel would return (no near edge, mean
    outside), and new geometry far from every object skips the costly dilation.
    """
    single = regions if isinstance(regions, PreparedRegion) else (
        regions.prepared[0] if len(regions) == 1 else None)
    if single is None:
        return False
    # The dilation lies within the bounds grown by radius / cos(pi/32) < 1.005 radius.
    x0, y0, x1, y1 = single.bounds
    grow = 1.01 * radius
    near = ((batch.lox <= x1 + grow) & (batch.hix >= x0 - grow)
            & (batch.loy <= y1 + grow) & (batch.hiy >= y0 - grow))
    return not near.any()


def _mass(batch, regions, radius: float | None) -> np.ndarray:
    """Masses (K, M) over the regions dilated by ``radius`` (a BoxGroup's overlaps for None)."""
    if radius is None:
        return batch.overlap(regions)
    if _far_from_all(batch, regions, radius):
        return np.zeros((len(batch), 1))
    return batch_mass(batch, regions.dilated(radius))


def _is_plain(groups, n_detections: int) -> bool:
    """One disc group holding every detection with weight 1 (the usual case)."""
    return (len(groups) == 1 and np.array_equal(groups[0][1], np.arange(n_detections))
            and np.all(groups[0][2] == 1.0))


def grouped_overlap(groups, n_detections: int, regions) -> np.ndarray:
    """p_overlap (K, M) from :func:`footprint_groups` over a RegionSet or a PreparedRegion."""
    if _is_plain(groups, n_detections):
        radius, _, _, batch = groups[0]
        return _mass(batch, regions, radius)
    return grouped_overlaps([(groups, n_detections, regions)])[0]


def grouped_overlaps(requests) -> list[np.ndarray]:
    """:func:`grouped_overlap` of each (groups, n_detections, regions), the Gaussian masses of
    all of them in one batched kernel call (:func:`perception.regions.batch_masses`): the same
    numbers, one pass of array operations for a frame's many small queries."""
    masses: list[list] = []
    units, where = [], []
    for r, (groups, _, regions) in enumerate(requests):
        row = []
        for g, (radius, _, _, batch) in enumerate(groups):
            if radius is None:
                row.append(batch.overlap(regions))
            elif _far_from_all(batch, regions, radius):
                row.append(np.zeros((len(batch), 1)))
            else:
                row.append(None)
                units.append((batch, regions.dilated(radius)))
                where.append((r, g))
        masses.append(row)
    for (r, g), mass in zip(where, batch_masses(units)):
        masses[r][g] = mass
    out = []
    for (groups, n_det, regions), row in zip(requests, masses):
        if _is_plain(groups, n_det):
            out.append(row[0])
            continue
        n_reg = 1 if isinstance(regions, PreparedRegion) else len(regions)
        total = np.zeros((n_det, n_reg))
        for (_, idx, weight, _), mass in zip(groups, row):
            np.add.at(total, idx, weight[:, None] * mass)
        out.append(np.clip(total, 0.0, 1.0))
    return out


def overlap_matrix(detections: Sequence[Detection], regions: RegionSet,
                   footprint_radius: float = 0.0) -> np.ndarray:
    """p_overlap for every detection and region, shape (K, M).

    A detection with an :class:`~perception.detection.Extent` uses its own radius distribution,
    one with a :class:`~perception.boxes.BoxExtent` its box; the others use
    ``footprint_radius``.
    """
    footprint_radius = positive(footprint_radius, "footprint_radius", allow_zero=True)
    if not isinstance(regions, RegionSet):
        regions, _ = as_region_set(regions, "regions")
    if len(detections) == 0:
        return np.zeros((0, len(regions)))
    return grouped_overlap(footprint_groups(detections, footprint_radius), len(detections),
                           regions)


def overlap_probability(detection: Detection, region, footprint_radius: float = 0.0) -> float:
    """Probability that the object's footprint meets ``region``.

    That is the probability that the centre, distributed as the detection's location Gaussian,
    lies in ``region`` dilated by the footprint (a disc of ``footprint_radius`` metres, or the
    detection's own :class:`~perception.detection.Extent` when it has one). Computed in closed
    form (Owen's T), accurate to about 1e-9 in absolute terms.

    For a :class:`~perception.boxes.BoxExtent` it is the probability that the box around the
    Gaussian centre, at its Gaussian heading, meets the region: exact (the mass of the exact
    Minkowski sum of the region with the box) for a fixed heading, and a quadrature over the
    heading otherwise, within about 1e-3 (:func:`perception.boxes.heading_nodes`).

    Parameters
    ----------
    detection : Detection
    region : shapely Polygon or MultiPolygon
        In ego metres; may extend beyond the grid.
    footprint_radius : float, default=0.0

    Returns
    -------
    float in [0, 1]
    """
    (detection,) = check_detections([detection])
    regions, _ = as_region_set(region)
    return float(overlap_matrix([detection], regions, footprint_radius)[0, 0])


def mask_union(grid: BEVGrid, detections: Sequence[Detection], t: int = 0,
               rows: tuple[int, int] | None = None) -> np.ndarray | None:
    """Bool (H, W): the cells inside some detection mask of timestep ``t`` (None for none).

    ``rows = (first, end)`` gives those rows only (shape (end - first, W)).

    Raises
    ------
    ValueError
        Naming the detection whose mask is missing or not of the grid's shape.
    """
    t = grid.check_t(t)
    band = slice(None) if rows is None else slice(*rows)
    union = None
    for i, d in enumerate(check_detections(detections)):
        if d.t != t:
            continue
        if d.mask is None or d.mask.shape != grid.shape:
            raise ValueError(f"detections[{i}] needs a mask of shape {grid.shape}")
        # One boolean assignment for the union, not one per mask (each scans the grid).
        mask = d.mask[band]
        union = mask.copy() if union is None else np.logical_or(union, mask, out=union)
    return union


def undetected_mass(grid: BEVGrid, detections: Sequence[Detection], t: int = 0,
                    rows: tuple[int, int] | None = None, union=False) -> np.ndarray:
    """Probabilities of timestep ``t`` with every detection mask of that timestep zeroed.

    ``rows = (first, end)`` gives those rows only (shape (end - first, W)); ``union``, the
    :func:`mask_union` of these detections when the caller has it.
    """
    t = grid.check_t(t)
    band = slice(None) if rows is None else slice(*rows)
    if union is False:
        union = mask_union(grid, detections, t, rows=rows)  # the masks' rows of the band only
    elif union is not None:
        union = union[band]
    free = np.array(grid.probs[t, band], dtype=np.float64)
    if union is not None:
        free[union] = 0.0
    return free


def undetected_probability(grid: BEVGrid, detections: Sequence[Detection], region, t: int = 0,
                           expected_size: float = PEDESTRIAN.expected_size, clip: bool = True):
    """Probability of undetected objects in ``region`` at timestep ``t``.

    ``p_uo(R) = sum of p_ij over cells of R outside every detection mask / S_exp`` (a cell is in
    R when its centre is). Detections of other timesteps are ignored.

    Parameters
    ----------
    grid : BEVGrid
    detections : sequence of Detection
        Those of timestep ``t`` must carry masks on this grid.
    region : shapely geometry, sequence of geometries, or RegionSet
    t : int, default=0
    expected_size : float, default=5.0
        S_exp in cells.
    clip : bool, default=True
        Clip to [0, 1] (the raw value is what calibration is fitted on).

    Returns
    -------
    float, or ndarray of shape (M,) for several regions.
    """
    if not isinstance(grid, BEVGrid):
        raise TypeError(f"grid must be a BEVGrid, got {type(grid).__name__}")
    expected_size = positive(expected_size, "expected_size")
    regions, single = as_region_set(region)
    p = cell_sums(grid, undetected_mass(grid, detections, t), regions) / expected_size
    if clip:
        p = np.minimum(p, 1.0)
    return float(p[0]) if single else p


def combine_occupancy(p_undetected, presence, overlap) -> np.ndarray:
    """The ROQ formula on arrays: p_uo (M,), clipped presence (K,), overlap (K, M) -> (M,)."""
    p_free_detected = np.prod(1.0 - presence[:, None] * overlap, axis=0)
    return 1.0 - (1.0 - p_undetected) * p_free_detected


def region_occupancy(region, detections: Sequence[Detection], p_undetected,
                     footprint_radius: float = 0.25):
    """Region occupancy query: probability that ``region`` is not free.

    Parameters
    ----------
    region : shapely geometry, sequence of geometries, or RegionSet
    detections : sequence of Detection
        Detected objects at the queried timestep; presence is clipped to [0, 1] here.
    p_undetected : float or array_like of shape (M,)
        Probability of undetected objects in each region, in [0, 1].
    footprint_radius : float, default=0.25
        Disc footprint radius (metres) for detections without an ``extent``.

    Returns
    -------
    float, or ndarray of shape (M,) for several regions.
    """
    detections = check_detections(detections)
    regions, single = as_region_set(region)
    p_uo = np.asarray(p_undetected, dtype=float)
    if p_uo.ndim == 0:
        p_uo = np.full(len(regions), probability(p_uo, "p_undetected"))
    elif p_uo.shape != (len(regions),):
        raise ValueError(
            f"p_undetected must be a scalar or have one value per region ({len(regions)}), "
            f"got shape {p_uo.shape}"
        )
    for v in p_uo:
        probability(v, "p_undetected")
    presence = np.array([d.presence_probability for d in detections])
    overlap = overlap_matrix(detections, regions, footprint_radius)
    p = combine_occupancy(p_uo, presence, overlap)
    return float(p[0]) if single else p
