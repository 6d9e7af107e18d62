"""Regions (shapely polygons in ego metres) and the two integrals the ROQ needs over them.

* :func:`cell_sums` — the sum of a per-cell quantity over the cells whose centres lie in each
  region (used for undetected-object mass). A scanline with signed edge crossings against a
  row-wise prefix sum: no per-cell point-in-polygon test, no sorting.
* :func:`gaussian_mass` — the probability mass of 2-D Gaussians inside each region, in closed
  form: after whitening, the standard normal mass of a polygon is a signed sum over its edges of
  triangle masses, and the mass of a right triangle with a vertex at the origin is
  ``atan(a) / 2π - T(h, a)`` with Owen's T function (exact up to floating point).

Both work on a :class:`RegionSet`, which extracts the edges once so that the same corridors can be
queried against every frame. Each region's preparation (validation, edges, dilation by a
footprint, grid crossings) is cached on its coordinates (:mod:`perception.prepared`), so a fresh
polygon equal to an earlier one costs a lookup; location covariances go through the one
validation and eigenvalue floor of :mod:`perception.gaussian`.
"""

from __future__ import annotations

import numbers
import threading
from collections import OrderedDict
from collections.abc import Sequence

import numpy as np
import shapely
from scipy.special import ndtr, owens_t
from shapely.geometry import MultiPolygon, Polygon
from shapely.geometry.base import BaseGeometry

from perception import prepared
from perception.gaussian import OWENS_T_RANGE, GaussianBatch, regularise_covariances
from perception.grid import BEVGrid
from perception.prepared import PreparedRegion, oriented_edges
from perception.validation import finite_array

#: Arc segments per quarter circle when a region is dilated by a disc footprint.
DILATION_QUAD_SEGS = 8


#: Largest coordinate magnitude accepted in a region, metres. Far beyond any ego-frame scene,
#: and small enough that no product of coordinates overflows and float64 still resolves
#: micrometres.
MAX_COORDINATE = 1e9


def is_vertex_array(value) -> bool:
    """Whether ``value`` looks like one (N, 2) vertex array rather than a list of regions."""
    if isinstance(value, np.ndarray):
        return value.dtype != object
    if isinstance(value, Sequence) and len(value) > 0:
        first = value[0]
        return (isinstance(first, Sequence | np.ndarray) and not isinstance(first, str)
                and len(first) == 2 and all(isinstance(v, numbers.Real) for v in first))
    return False


def as_region(region, name: str = "region") -> BaseGeometry:
    """Validate a region: a non-empty, valid shapely (Multi)Polygon, or an (N, 2) vertex array.

    Raises
    ------
    TypeError
        Naming ``name`` when the region is neither a shapely geometry nor a vertex array.
    ValueError
        Naming ``name`` when the region is empty, invalid, of zero area, not polygonal, or has
        coordinates beyond ``MAX_COORDINATE``.
    """
    if isinstance(region, BaseGeometry):
        geom = region
    elif is_vertex_array(region):
        try:
            coords = np.asarray(region, dtype=float)
        except (TypeError, ValueError) as exc:
            raise TypeError(f"{name} must be a shapely Polygon or an (N, 2) vertex array") from exc
        if coords.ndim != 2 or coords.shape[1] != 2 or len(coords) < 3:
            raise ValueError(f"{name} as vertices must have shape (N>=3, 2), got {coords.shape}")
        if not np.all(np.isfinite(coords)):
            raise ValueError(f"{name} vertices contain NaN or infinite values")
        if np.max(np.abs(coords)) > MAX_COORDINATE:
            raise ValueError(f"{name} has coordinates beyond {MAX_COORDINATE:g} m")
        geom = Polygon(coords)
    else:
        raise TypeError(f"{name} must be a shapely Polygon or MultiPolygon or an (N, 2) vertex "
                        f"array, got {type(region).__name__}")
    if not isinstance(geom, Polygon | MultiPolygon):
        raise ValueError(f"{name} must be a Polygon or MultiPolygon, got {geom.geom_type}")
    if geom.is_empty:
        raise ValueError(f"{name} is empty")
    coords = shapely.get_coordinates(geom)
    if not np.all(np.isfinite(coords)):
        raise ValueError(f"{name} has NaN or infinite coordinates")
    if np.max(np.abs(coords)) > MAX_COORDINATE:
        raise ValueError(f"{name} has coordinates beyond {MAX_COORDINATE:g} m")
    if not geom.is_valid:
        raise ValueError(f"{name} is invalid: {shapely.is_valid_reason(geom)}")
    if geom.area <= 0:
        raise ValueError(f"{name} has zero area")
    return geom


def as_regions(regions, name: str = "region") -> np.ndarray:
    """:func:`as_region`'s checks of many shapely geometries in one vectorised pass.

    Returns the geometries as an object array; a geometry that fails is handed to
    :func:`as_region` (as ``"{name} {i}"``) for its error, so the messages are the same.
    """
    geoms = np.asarray(regions, dtype=object)
    if geoms.ndim != 1 or not all(isinstance(g, BaseGeometry) for g in geoms):
        for i, g in enumerate(np.ravel(geoms)):
            as_region(g, f"{name} {i}")
        raise TypeError(f"{name}s must be a 1-D sequence of shapely geometries")
    coords, owner = shapely.get_coordinates(geoms, return_index=True)
    bad = ~np.all(np.isfinite(coords) & (np.abs(coords) <= MAX_COORDINATE), axis=1)
    ok = (np.isin(shapely.get_type_id(geoms), (3, 6))  # Polygon, MultiPolygon
          & ~shapely.is_empty(geoms) & shapely.is_valid(geoms) & (shapely.area(geoms) > 0))
    ok[owner[bad]] = False
    for i in np.flatnonzero(~ok):
        as_region(geoms[i], f"{name} {i}")  # raises, naming what is wrong
    return geoms


def prepare_region(region, name: str = "region") -> PreparedRegion:
    """A validated region's cached :class:`~perception.prepared.PreparedRegion`.

    A shapely geometry equal (by value) to one prepared before is a lookup; anything else is
    validated with :func:`as_region`, prepared and remembered.
    """
    if isinstance(region, PreparedRegion):
        return region
    if isinstance(region, BaseGeometry):
        found = prepared.cached(region)
        if found is not None:
            return found
    geom = as_region(region, name)
    found = prepared.cached(geom)
    if found is not None:
        return found
    return prepared.remember(geom, PreparedRegion(geom))


_SETS: OrderedDict[tuple, RegionSet] = OrderedDict()
_SETS_LOCK = threading.Lock()
_SETS_SIZE = 64


class RegionSet:
    """A batch of validated regions with their edges extracted once.

    Building one from polygons prepared before (equal coordinates, even as new objects) costs a
    cache lookup per region and a concatenation.

    Parameters
    ----------
    regions : shapely geometry, (N, 2) vertex array, or sequence of them
        Polygons or MultiPolygons in ego metres (holes allowed).

    Attributes
    ----------
    geometries : tuple of shapely geometries
        Validated and prepared for fast point queries.
    flat_edges : ndarray of shape (E, 4)
        All edges (x1, y1, x2, y2), exteriors counter-clockwise and holes clockwise.
    flat_region : ndarray of int, shape (E,)
        Region index of each edge.
    edge_boxes : ndarray of shape (E, 4)
        (x_min, x_max, y_min, y_max) of each edge.
    bounds : ndarray of shape (M, 4)
        (x_min, y_min, x_max, y_max) of each region.
    """

    def __init__(self, regions):
        if isinstance(regions, RegionSet):
            self._init(regions.prepared)
            return
        if isinstance(regions, BaseGeometry | PreparedRegion) or is_vertex_array(regions):
            regions = [regions]
        if not isinstance(regions, Sequence | np.ndarray) or isinstance(regions, str):
            raise TypeError("regions must be a shapely geometry, a vertex array or a sequence of "
                            f"them, got {type(regions).__name__}")
        if len(regions) == 0:
            raise ValueError("regions must be a non-empty sequence of polygons")
        self._init(tuple(prepare_region(r, f"regions[{i}]") for i, r in enumerate(regions)))

    @classmethod
    def from_prepared(cls, regions: Sequence[PreparedRegion]) -> RegionSet:
        """A RegionSet of already prepared regions (no validation).

        Sets of several regions are remembered (a small LRU on the regions' identities), so
        a list of the same polygons queried again reuses its dilations and grid crossings.
        """
        regions = tuple(regions)
        if len(regions) == 1:
            out = cls.__new__(cls)
            out._init(regions)
            return out
        with _SETS_LOCK:
            out = _SETS.get(regions)
            if out is not None:
                _SETS.move_to_end(regions)
                return out
        out = cls.__new__(cls)
        out._init(regions)
        with _SETS_LOCK:
            out = _SETS.setdefault(regions, out)
            while len(_SETS) > _SETS_SIZE:
                _SETS.popitem(last=False)
        return out

    def _init(self, regions: list[PreparedRegion]) -> None:
        self.prepared = tuple(regions)
        self.geometries = tuple(p.geometry for p in regions)
        self._dilated: dict[float, RegionSet] = {}
        self._crossings: dict[tuple, tuple] = {}
        self._arrays: tuple | None = None

    def _concatenated(self) -> tuple:
        """(flat_edges, edge_boxes, bounds, flat_region, geometry array, first edge and edge
        count of each region, edge boxes by column), built on first use."""
        if self._arrays is None:
            regions = self.prepared
            if len(regions) == 1:
                edges, boxes = regions[0].edges, regions[0].edge_boxes
                bounds = regions[0].bounds[None]
            else:
                edges = np.concatenate([p.edges for p in regions])
                boxes = np.concatenate([p.edge_boxes for p in regions])
                bounds = np.stack([p.bounds for p in regions])
            counts = np.array([len(p.edges) for p in regions], dtype=np.int64)
            flat_region = np.repeat(np.arange(len(regions)), counts)
            self._arrays = (edges, boxes, bounds, flat_region,
                            np.array(self.geometries, dtype=object),
                            np.cumsum(counts) - counts, counts,
                            np.ascontiguousarray(boxes.T))
        return self._arrays

    @property
    def flat_edges(self) -> np.ndarray:
        return self._concatenated()[0]

    @property
    def edge_boxes(self) -> np.ndarray:
        return self._concatenated()[1]

    @property
    def bounds(self) -> np.ndarray:
        return self._concatenated()[2]

    @property
    def flat_region(self) -> np.ndarray:
        return self._concatenated()[3]

    @property
    def _geometry_array(self) -> np.ndarray:
        return self._concatenated()[4]

    def __len__(self) -> int:
        return len(self.geometries)

    def dilated(self, radius: float) -> RegionSet:
        """The regions grown by a disc of ``radius`` metres (cached per radius and region).

        Straight parts of the boundary are offset exactly; each round corner is replaced by the
        polygon that *circumscribes* its arc (tangent lines at least every pi/16 of turning,
        ``DILATION_QUAD_SEGS`` per quarter turn), so the result contains the exact Minkowski
        sum and exceeds it by at most ``radius * (1/cos(pi/32) - 1)`` (0.5% of the radius),
        near corners only. Building it costs a few milliseconds per new polygon; it is kept
        with the region's preparation, so equal polygons pay once.
        """
        radius = float(radius)
        if radius < 0 or not np.isfinite(radius):
            raise ValueError(f"footprint_radius must be a finite value >= 0, got {radius}")
        if radius == 0.0:
            return self
        found = self._dilated.get(radius)
        if found is None:
            found = RegionSet.from_prepared([p.dilated(radius) for p in self.prepared])
            self._dilated[radius] = found
        return found

    def row_span(self, grid) -> tuple[int, int]:
        """(first, end) of the grid rows the regions' edges cross (0, 0 for none): the rows a
        cell sum reads, so prefix sums are needed there only."""
        key = ("span", grid.shape, grid.resolution, grid.origin)
        found = self._crossings.get(key)
        if found is None:
            row = self.grid_crossings(grid)[1]
            found = self._crossings[key] = _span(row)
        return found

    def grid_crossings(self, grid):
        """(region, row, column count, sign) of every edge crossing ``grid``'s row lines."""
        key = (grid.shape, grid.resolution, grid.origin)
        found = self._crossings.get(key)
        if found is None:
            parts = [p.crossings(grid) for p in self.prepared]
            counts = [len(part[0]) for part in parts]
            region = np.repeat(np.arange(len(parts)), counts)
            found = (region, *(np.concatenate([part[i] for part in parts]) for i in range(3)))
            self._crossings[key] = found
        return found


def dilate(geom: BaseGeometry, radius: float) -> BaseGeometry:
    """The decomposition P ⊕ B = P ∪ (outer half-band of every edge) ∪ (fan at every convex
    vertex), each band an exact rectangle and each fan the polygon circumscribing its arc.

    Points outside P within ``radius`` of the boundary are within it of an edge (its outer
    band) or of a convex vertex (its fan); near a concave vertex the bands already cover them.
    """
    edges = oriented_edges(geom)  # region on the left of every edge
    d = edges[:, 2:] - edges[:, :2]
    length = np.hypot(d[:, 0], d[:, 1])
    edges, d, length = edges[length > 0], d[length > 0], length[length > 0]
    outward = np.stack([d[:, 1], -d[:, 0]], axis=1) / length[:, None]
    p, q = edges[:, :2], edges[:, 2:]
    pieces = list(shapely.polygons(np.stack([p, q, q + radius * outward, p + radius * outward],
                                            axis=1)))
    # Edge i ends where edge j = nxt[i] starts (same ring).
    starts = {tuple(pt): i for i, pt in enumerate(p.tolist())}
    nxt = np.array([starts.get(tuple(end), -1) for end in q.tolist()], dtype=np.int64)
    i = np.flatnonzero(nxt >= 0)
    j = nxt[i]
    turn = np.arctan2(d[i, 0] * d[j, 1] - d[i, 1] * d[j, 0],
                      d[i, 0] * d[j, 0] + d[i, 1] * d[j, 1])
    convex = turn > 0  # concave or straight: the bands cover it
    i, j, turn = i[convex], j[convex], turn[convex]
    if i.size:
        # All fans at once: fan f has m_f apexes, between its two radius-r end points.
        step = np.pi / (2 * DILATION_QUAD_SEGS)
        m = np.ceil(turn / step).astype(np.int64)
        delta = turn / m
        theta0 = np.arctan2(outward[i, 1], outward[i, 0])
        fan = np.repeat(np.arange(i.size), m)
        k = np.arange(fan.size) - np.repeat(np.cumsum(m) - m, m)
        mids = theta0[fan] + (k + 0.5) * delta[fan]
        end = q[i]
        apexes = end[fan] + (radius / np.cos(delta / 2))[fan, None] * np.stack(
            [np.cos(mids), np.sin(mids)], 1)
        n_pts = m + 3
        first = np.cumsum(n_pts) - n_pts
        coords = np.empty((int(n_pts.sum()), 2))
        coords[first] = end
        coords[first + 1] = end + radius * outward[i]
        coords[np.repeat(first + 2, m) + k] = apexes
        coords[first + 2 + m] = end + radius * outward[j]
        rings = shapely.linearrings(coords, indices=np.repeat(np.arange(i.size), n_pts))
        pieces.extend(shapely.polygons(rings))
    grown = shapely.union_all([geom, *pieces])
    # Drop the collinear points where bands meet fans (moves the boundary by < 1e-10 m).
    return shapely.simplify(grown, 1e-10, preserve_topology=True)


def row_crossings(grid, edges: np.ndarray):
    """Signed crossings of edges (E, 4) with the grid's row centre lines x = x_i.

    Row i is crossed by an edge when min(x1, x2) <= x_i < max(x1, x2) (half-open, so a vertex
    on a row line is counted once). Each edge crosses a contiguous range of rows, found in O(1),
    so the work is proportional to the number of crossings, not rows × edges.

    Returns
    -------
    row : ndarray of int
    y : ndarray of float
        y coordinate of each crossing.
    sign : ndarray of float
        +1 for edges running towards +x, -1 otherwise. For a point on a row line, the winding
        number of the region is the signed count of crossings at larger y.
    """
    e = edges
    x1, y1, x2, y2 = e[:, 0], e[:, 1], e[:, 2], e[:, 3]
    res, r0 = grid.resolution, grid.origin[0]
    lo, hi = np.minimum(x1, x2), np.maximum(x1, x2)
    n_rows = grid.shape[0]
    # x_i >= lo  <=>  i <= r0 - lo/res ;  x_i < hi  <=>  i > r0 - hi/res. Clipped as floats
    # first, so that an extreme resolution (lo/res = ±inf) cannot overflow the integer cast.
    first = np.clip(np.floor(r0 - hi / res) + 1, 0, n_rows).astype(np.int64)
    last = np.clip(np.floor(r0 - lo / res), -1, n_rows - 1).astype(np.int64)
    count = np.maximum(last - first + 1, 0)
    edge = np.repeat(np.arange(len(e)), count)
    starts = np.cumsum(count) - count
    row = first[edge] + (np.arange(edge.size) - starts[edge])
    xe = (r0 - row) * res
    y = y1[edge] + (xe - x1[edge]) * (y2[edge] - y1[edge]) / (x2[edge] - x1[edge])
    sign = np.where(x2[edge] > x1[edge], 1.0, -1.0)
    return row, y, sign


def _span(row: np.ndarray) -> tuple[int, int]:
    return (int(row.min()), int(row.max()) + 1) if row.size else (0, 0)


def cell_sums(grid, values: np.ndarray | None, regions: RegionSet,
              prefix: np.ndarray | None = None) -> np.ndarray:
    """Sum of ``values`` (H, W) over the cells whose centres lie inside each region.

    Parameters
    ----------
    grid : BEVGrid
        Supplies the geometry.
    values : ndarray of shape (H, W)
        Per-cell quantity; cells outside the grid contribute nothing. May be None when
        ``prefix`` is given.
    regions : RegionSet
        Its crossings with ``grid`` are computed once and kept.
    prefix : ndarray of shape (H, W + 1), optional
        ``prefix_sums(values)``, when the caller reuses it across queries.

    Returns
    -------
    ndarray of shape (M,)
    """
    if prefix is None:
        # Only the rows the regions cross are read: their prefix sums, the same numbers.
        lo, hi = regions.row_span(grid)
        prefix = np.zeros((grid.shape[0], grid.shape[1] + 1))
        np.cumsum(np.asarray(values[lo:hi], dtype=np.float64), axis=1, out=prefix[lo:hi, 1:])
    m, row, cols, sign = regions.grid_crossings(grid)
    contributions = sign * prefix[row, cols]
    out = np.bincount(m, weights=contributions, minlength=len(regions))
    # Each closed ring crosses a row an even number of times; tiny negative totals are rounding.
    return np.maximum(out, 0.0)


def prepared_cell_sum(grid, prefix: np.ndarray, region: PreparedRegion,
                      crossings: tuple | None = None) -> float:
    """:func:`cell_sums` of one prepared region against row-wise prefix sums (``crossings``:
    ``region.crossings(grid)`` when the caller has them)."""
    sign, flat = (region.crossings(grid) if crossings is None else crossings)[2:4]
    return max(float(sign @ prefix.ravel().take(flat)), 0.0)


def prefix_sums(values: np.ndarray) -> np.ndarray:
    """Row-wise prefix sums with a leading zero column: ``P[i, J] = sum(values[i, :J])``."""
    v = np.asarray(values, dtype=np.float64)
    out = np.zeros((v.shape[0], v.shape[1] + 1))
    np.cumsum(v, axis=1, out=out[:, 1:])
    return out


def cell_masks(grid, regions: RegionSet) -> np.ndarray:
    """Bool masks (M, H, W) of the cells whose centres lie inside each region."""
    h, w = grid.shape
    diff = np.zeros((len(regions), h, w + 1))
    m, row, cols, sign = regions.grid_crossings(grid)
    np.add.at(diff, (m, row, cols), sign)
    # Winding number of column j = signed crossings with J > j, a reversed cumulative sum.
    winding = np.cumsum(diff[..., :0:-1], axis=-1)[..., ::-1]
    return np.rint(winding) != 0


#: The masks :func:`cell_masks_on` built last, by (grid geometry, the regions' WKB).
_LAST_MASKS: dict = {}
_LAST_MASKS_LOCK = threading.Lock()


def cell_masks_on(grid_key: tuple, regions: RegionSet) -> np.ndarray:
    """:func:`cell_masks` of ``regions`` on the grid ``grid_key = (shape, resolution, origin)``,
    kept for the last grid and regions asked (by value): the tasks of one evaluation or fit in a
    worker process build them once, not once per task."""
    key = (grid_key, tuple(g.wkb for g in regions.geometries))
    with _LAST_MASKS_LOCK:
        cells = _LAST_MASKS.get(key)
    if cells is None:
        shape, resolution, origin = grid_key
        cells = cell_masks(BEVGrid(np.zeros((1, *shape), dtype=np.float32), resolution, origin),
                           regions)
        with _LAST_MASKS_LOCK:
            _LAST_MASKS.clear()
            _LAST_MASKS[key] = cells
    return cells


def cell_mask(grid, region) -> np.ndarray:
    """Bool mask (H, W) of the cells whose centres lie inside ``region``."""
    return cell_masks(grid, RegionSet(region))[0]


def gaussian_mass(means, covs, regions: RegionSet) -> np.ndarray:
    """Probability that x ~ N(mean_k, cov_k) lies in region m, for all k and m.

    After whitening (x -> L^-1 (x - mean)), the mass of a polygon is the winding number of the
    origin minus, per edge, sign * [T(h, tb/h) - T(h, ta/h)] with Owen's T, h the distance from
    the origin to the edge's line and ta, tb the positions of the end points along it from the
    foot of the perpendicular. (Each edge spans the triangle (0, a, b), whose mass is
    sign * [G(tb/h) - G(ta/h)] with G(s) = atan(s)/2π - T(h, s); the atan terms sum to the
    winding number.) Edges farther than 6.5 whitened units from the mean contribute below 4e-10
    each and are skipped, so the cost grows with the edges near each object, not with all of
    them.

    Parameters
    ----------
    means : array_like of shape (K, 2)
    covs : array_like of shape (K, 2, 2)
        Symmetric positive semi-definite. Singular ones (point masses, Gaussians on a segment)
        get the eigenvalue floor of :mod:`perception.gaussian`, which changes a mass by at most
        about 4e-7 and keeps every value well defined.
    regions : RegionSet

    Returns
    -------
    ndarray of shape (K, M)
        Exact up to floating point and the skipped far edges (absolute error below 1e-7).

    Raises
    ------
    TypeError, ValueError
        Naming ``means``, ``covs`` or ``regions``.
    """
    if not isinstance(regions, RegionSet):
        raise TypeError(f"regions must be a RegionSet, got {type(regions).__name__}")
    means = finite_array(means, "means")
    if means.ndim == 1:
        means = means.reshape(1, -1)
    if means.ndim != 2 or means.shape[1] != 2:
        raise ValueError(f"means must have shape Kx2, got {means.shape}")
    covs = regularise_covariances(covs, "covs")
    if covs.ndim == 2:
        covs = covs[None]
    if covs.shape[0] != means.shape[0]:
        raise ValueError(f"covs must hold one covariance per mean ({len(means)}), "
                         f"got {covs.shape[0]}")
    return batch_mass(GaussianBatch(means, covs), regions)


def batch_mass(batch: GaussianBatch, regions) -> np.ndarray:
    """Masses (K, M) of prepared Gaussians over a RegionSet (the kernel of :func:`gaussian_mass`).

    ``regions`` may also be a single :class:`~perception.prepared.PreparedRegion` (M = 1).
    """
    return batch_masses([(batch, regions)])[0]


def batch_masses(pairs) -> list[np.ndarray]:
    """:func:`batch_mass` of each (GaussianBatch, regions) pair, with one Owen's T pass.

    The near edges of every pair are found pair by pair, then the whitening and Owen's T terms
    of all of them are evaluated in one set of array operations (the per-call overhead of a
    dozen small queries, such as a frame's risk tables over several timesteps and perception
    methods, is paid once). Every term is computed element by element and summed per
    (object, region) in the same order as one pair alone, so the masses are the same numbers
    :func:`batch_mass` gives for each pair.

    Parameters
    ----------
    pairs : sequence of (GaussianBatch, RegionSet or PreparedRegion)

    Returns
    -------
    list of ndarray
        The (K, M) masses of each pair, in order.
    """
    out: list = [None] * len(pairs)
    pending = []  # (pair, winding, k, edge region per near pair or None, n_reg)
    edge_parts, param_parts = [], []
    for p, (batch, regions) in enumerate(pairs):
        if isinstance(regions, PreparedRegion):
            n_reg, edges, boxes, edge_region = 1, regions.edges, regions.edge_boxes, None
            winding = shapely.contains_xy(regions.geometry, batch.mux, batch.muy)[:, None]
        else:
            n_reg, edges, boxes = len(regions), regions.flat_edges, regions.edge_boxes
            edge_region = regions.flat_region if n_reg > 1 else None
            winding = shapely.contains_xy(regions._geometry_array[:, None], batch.mux,
                                          batch.muy).T
        if len(batch.mux) == 0:
            out[p] = np.zeros((0, n_reg))
            continue
        k, j = _near_edges(batch, regions, n_reg, boxes)
        if k.size == 0:
            out[p] = winding.astype(float)
            continue
        pending.append((p, winding, k, None if edge_region is None else edge_region[j], n_reg))
        edge_parts.append(edges[j])
        param_parts.append(batch.params[k])
    if not pending:
        return out
    e = edge_parts[0] if len(edge_parts) == 1 else np.concatenate(edge_parts)
    params = param_parts[0] if len(param_parts) == 1 else np.concatenate(param_parts)
    mux, muy, i00, i11, r10 = params.T
    a0 = (e[:, 0] - mux) * i00
    a1 = (e[:, 1] - muy) * i11 - a0 * r10
    b0 = (e[:, 2] - mux) * i00
    b1 = (e[:, 3] - muy) * i11 - b0 * r10
    t_terms = _owens_t_edge_terms(a0, a1, b0, b1)
    start = 0
    for p, winding, k, region_of, n_reg in pending:
        terms = t_terms[start:start + k.size]
        start += k.size
        n_obj = winding.shape[0]
        if region_of is None:
            t_sum = np.bincount(k, weights=terms, minlength=n_obj)[:, None]
        else:
            t_sum = np.bincount(k * n_reg + region_of, weights=terms,
                                minlength=n_obj * n_reg).reshape(n_obj, n_reg)
        out[p] = np.clip(winding - t_sum, 0.0, 1.0)
    return out


def _near_edges(batch: GaussianBatch, regions, n_reg: int, boxes: np.ndarray):
    """(object, edge) index pairs whose edge box meets the object's 6.5-sigma box, in
    row-major order (objects, then edges), as ``np.nonzero`` of the dense test gives them.

    With a RegionSet of several regions, the edges of the regions whose bounds meet an
    object's box are the only candidates (an edge lies within its region's bounds): corridors
    around the ego with objects away from them leave about one (object, edge) pair in eight to
    test. Where most regions are near most objects (objects in the corridors' fan), expanding
    the candidates costs more than the dense test of every pair, which is then used instead;
    both give the same pairs in the same order.
    """
    if n_reg > 1 and isinstance(regions, RegionSet):
        b = regions.bounds
        region_near = ((b[:, 0] <= batch.hix[:, None]) & (b[:, 2] >= batch.lox[:, None])
                       & (b[:, 1] <= batch.hiy[:, None]) & (b[:, 3] >= batch.loy[:, None]))
        kk, mm = np.nonzero(region_near)
        first, count = regions._concatenated()[5:7]
        c = count[mm]
        n_candidates = int(c.sum())
        # Measured costs: about 4 dense (object, edge) tests per expanded candidate, plus a
        # fixed cost of the expansion worth some 3000 dense tests.
        if 4 * n_candidates + 3000 < len(batch.mux) * len(boxes):
            # Each near (object, region) pair expands to that region's edges, in edge order.
            k = np.repeat(kk, c)
            j = np.repeat(first[mm] - (np.cumsum(c) - c), c) + np.arange(n_candidates)
            bx = boxes[j]
            keep = ((bx[:, 0] <= batch.hix[k]) & (bx[:, 1] >= batch.lox[k])
                    & (bx[:, 2] <= batch.hiy[k]) & (bx[:, 3] >= batch.loy[k]))
            return k[keep], j[keep]
        columns = regions._concatenated()[7]
    else:
        columns = boxes.T
    # Edges whose bounding box meets each object's 6.5-sigma ellipse box (in place: one
    # (K, E) array for the four tests).
    near = columns[0] <= batch.hix[:, None]
    near &= columns[1] >= batch.lox[:, None]
    near &= columns[2] <= batch.hiy[:, None]
    near &= columns[3] >= batch.loy[:, None]
    return np.nonzero(near)


def _owens_t_edge_terms(a0, a1, b0, b1) -> np.ndarray:
    """sign(a x b) * [T(h, tb/h) - T(h, ta/h)] for whitened edges (a, b), 0 for far edges."""
    d0, d1 = b0 - a0, b1 - a1
    len2 = d0 * d0 + d1 * d1
    cross = a0 * b1 - a1 * b0
    # Positions of a and b along the edge from the foot, times its length (each from its own
    # end point: deriving tb from ta cancels catastrophically when b is next to the origin).
    ta_l = a0 * d0 + a1 * d1
    tb_l = b0 * d0 + b1 * d1
    foot_inside = (ta_l < 0) & (tb_l > 0)
    r2 = OWENS_T_RANGE**2
    close = np.where(foot_inside, cross * cross < r2 * len2,
                     np.minimum(a0 * a0 + a1 * a1, b0 * b0 + b1 * b1) < r2)
    close &= (len2 > 0) & (cross != 0)
    out = np.zeros(len(a0))
    i = np.flatnonzero(close)
    c, ll = cross[i], np.sqrt(len2[i])
    abs_c = np.abs(c)
    h = abs_c / ll
    # Both end points in one call (the work is per element; the call overhead is not).
    both = _owens_t(np.concatenate([h, h]),
                    np.concatenate([tb_l[i], ta_l[i]]) / np.concatenate([abs_c, abs_c]))
    out[i] = np.sign(c) * (both[:i.size] - both[i.size:])
    return out


def _owens_t(h: np.ndarray, a: np.ndarray) -> np.ndarray:
    """Owen's T(h, a) for h >= 0, accurate also for |a| >> 1 with small h.

    scipy's ``owens_t`` loses about 1e-7 when h is tiny and |a| huge (a mean next to an edge
    of a long segment). For |a| > 1 the identity
    T(h, a) = [Phi(h) Q(a h) + Phi(a h) Q(h)] / 2 - T(a h, 1/a), with Q = 1 - Phi,
    moves the work to |a| < 1, where it is accurate; T is odd in a.
    """
    abs_a = np.abs(a)
    out = np.empty_like(h)
    small = abs_a <= 1.0
    big = ~small
    hb, ab = h[big], abs_a[big]
    ah = ab * hb
    n_small, n_big = h.size - hb.size, hb.size
    # One call of each special function for both branches (element by element: the numbers
    # are those of separate calls).
    t = owens_t(np.concatenate([h[small], ah]), np.concatenate([abs_a[small], 1.0 / ab]))
    phi = ndtr(np.concatenate([hb, -ah, ah, -hb]))
    out[small] = t[:n_small]
    out[big] = (0.5 * (phi[:n_big] * phi[n_big:2 * n_big]
                       + phi[2 * n_big:3 * n_big] * phi[3 * n_big:]) - t[n_small:])
    return np.sign(a) * out
