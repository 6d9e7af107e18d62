"""Regions (shapely polygons in ego metres) and the two integrals the ROQ needs over them.

* :func:`cell_sums` — the sum of a per-cell quantity over the cells whose centres lie in each
  region (used for undetected-object mass). A scanline with signed edge crossings against a
  row-wise prefix sum: no per-cell point-in-polygon test, no sorting.
* :func:`gaussian_mass` — the probability mass of 2-D Gaussians inside each region, in closed
  form: after whitening, the standard normal mass of a polygon is a signed sum over its edges of
  triangle masses, and the mass of a right triangle with a vertex at the origin is
  ``atan(a) / 2π - T(h, a)`` with Owen's T function (exact up to floating point).

Both work on a :class:`RegionSet`, which extracts the edges once so that the same corridors can be
queried against every frame.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence

import numpy as np
import shapely
from scipy.special import ndtr, owens_t
from shapely.geometry import MultiPolygon, Polygon
from shapely.geometry.base import BaseGeometry
from shapely.geometry.polygon import orient

#: Arc segments per quarter circle when a region is dilated by a disc footprint.
DILATION_QUAD_SEGS = 8


def as_region(region, name: str = "region") -> BaseGeometry:
    """Validate a region: a non-empty, valid shapely (Multi)Polygon, or an (N, 2) vertex array.

    Raises
    ------
    ValueError
        Naming ``name`` when the region is empty, invalid, of zero area or not polygonal.
    """
    if isinstance(region, BaseGeometry):
        geom = region
    else:
        try:
            coords = np.asarray(region, dtype=float)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{name} must be a shapely Polygon or an (N, 2) vertex array") from exc
        if coords.ndim != 2 or coords.shape[1] != 2 or len(coords) < 3:
            raise ValueError(f"{name} as vertices must have shape (N>=3, 2), got {coords.shape}")
        if not np.all(np.isfinite(coords)):
            raise ValueError(f"{name} vertices contain NaN or infinite values")
        geom = Polygon(coords)
    if not isinstance(geom, Polygon | MultiPolygon):
        raise ValueError(f"{name} must be a Polygon or MultiPolygon, got {geom.geom_type}")
    if geom.is_empty:
        raise ValueError(f"{name} is empty")
    if not np.all(np.isfinite(shapely.get_coordinates(geom))):
        raise ValueError(f"{name} has NaN or infinite coordinates")
    if not geom.is_valid:
        raise ValueError(f"{name} is invalid: {shapely.is_valid_reason(geom)}")
    if geom.area <= 0:
        raise ValueError(f"{name} has zero area")
    return geom


def _oriented_edges(geom: BaseGeometry) -> np.ndarray:
    """Edges (E, 4) = (x1, y1, x2, y2), exteriors counter-clockwise and holes clockwise."""
    parts = geom.geoms if isinstance(geom, MultiPolygon) else [geom]
    edges = []
    for part in parts:
        part = orient(part, sign=1.0)
        for ring in [part.exterior, *part.interiors]:
            xy = np.asarray(ring.coords)
            edges.append(np.hstack([xy[:-1], xy[1:]]))
    return np.vstack(edges)


class RegionSet:
    """A batch of validated regions with their edges extracted once.

    Parameters
    ----------
    regions : shapely geometry or sequence of them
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
            regions = regions.geometries
        if isinstance(regions, BaseGeometry):
            regions = [regions]
        elif isinstance(regions, np.ndarray) and regions.dtype != object:
            regions = [regions]
        if not isinstance(regions, Sequence | np.ndarray) or len(regions) == 0:
            raise ValueError("regions must be a non-empty sequence of polygons")
        self.geometries = tuple(as_region(r, f"regions[{i}]") for i, r in enumerate(regions))
        edge_lists = [_oriented_edges(g) for g in self.geometries]
        self.flat_edges = np.vstack(edge_lists)
        fe = self.flat_edges
        self.edge_boxes = np.stack([np.minimum(fe[:, 0], fe[:, 2]), np.maximum(fe[:, 0], fe[:, 2]),
                                    np.minimum(fe[:, 1], fe[:, 3]), np.maximum(fe[:, 1], fe[:, 3])],
                                   axis=1)
        for g in self.geometries:
            shapely.prepare(g)
        self.flat_region = np.repeat(np.arange(len(edge_lists)), [len(e) for e in edge_lists])
        self.bounds = np.array([g.bounds for g in self.geometries], dtype=float)
        self._dilated: dict[float, RegionSet] = {}

    def __len__(self) -> int:
        return len(self.geometries)

    def dilated(self, radius: float) -> RegionSet:
        """The regions grown by a disc of ``radius`` metres (cached per radius).

        Straight parts of the boundary are offset exactly; each round corner is replaced by the
        polygon that *circumscribes* its arc (tangent lines at least every pi/16 of turning,
        ``DILATION_QUAD_SEGS`` per quarter turn), so the result contains the exact Minkowski
        sum and exceeds it by at most ``radius * (1/cos(pi/32) - 1)`` (0.5% of the radius),
        near corners only. Building it costs a few milliseconds per polygon: reuse the set.
        """
        radius = float(radius)
        if radius < 0 or not np.isfinite(radius):
            raise ValueError(f"footprint_radius must be a finite value >= 0, got {radius}")
        if radius == 0.0:
            return self
        if radius not in self._dilated:
            grown = [_dilate_cached(shapely.to_wkb(g), radius) for g in self.geometries]
            self._dilated[radius] = RegionSet(grown)
        return self._dilated[radius]


@functools.lru_cache(maxsize=1024)
def _dilate_cached(wkb: bytes, radius: float) -> BaseGeometry:
    """:func:`_dilate` memoised on the exact geometry, for regions queried again and again."""
    return _dilate(shapely.from_wkb(wkb), radius)


def _dilate(geom: BaseGeometry, radius: float) -> BaseGeometry:
    """The decomposition P ⊕ B = P ∪ (outer half-band of every edge) ∪ (fan at every convex
    vertex), each band an exact rectangle and each fan the polygon circumscribing its arc.

    Points outside P within ``radius`` of the boundary are within it of an edge (its outer
    band) or of a convex vertex (its fan); near a concave vertex the bands already cover them.
    """
    edges = _oriented_edges(geom)  # region on the left of every edge
    d = edges[:, 2:] - edges[:, :2]
    length = np.hypot(d[:, 0], d[:, 1])
    edges, d, length = edges[length > 0], d[length > 0], length[length > 0]
    outward = np.stack([d[:, 1], -d[:, 0]], axis=1) / length[:, None]
    p, q = edges[:, :2], edges[:, 2:]
    pieces = list(shapely.polygons(np.stack([p, q, q + radius * outward, p + radius * outward],
                                            axis=1)))
    # Edge i ends where edge nxt[i] starts (same ring).
    starts = {tuple(pt): i for i, pt in enumerate(p)}
    step = np.pi / (2 * DILATION_QUAD_SEGS)
    for i, end in enumerate(q):
        j = starts.get(tuple(end))
        if j is None:
            continue
        turn = np.arctan2(d[i, 0] * d[j, 1] - d[i, 1] * d[j, 0], d[i] @ d[j])
        if turn <= 0:  # concave or straight: the bands cover it
            continue
        m = int(np.ceil(turn / step))
        delta = turn / m
        theta0 = np.arctan2(outward[i, 1], outward[i, 0])
        mids = theta0 + (np.arange(m) + 0.5) * delta
        apexes = end + radius / np.cos(delta / 2) * np.stack([np.cos(mids), np.sin(mids)], 1)
        fan = np.vstack([end, end + radius * outward[i], apexes, end + radius * outward[j]])
        pieces.append(Polygon(fan))
    grown = shapely.union_all([geom, *pieces])
    # Drop the collinear points where bands meet fans (moves the boundary by < 1e-10 m).
    return shapely.simplify(grown, 1e-10, preserve_topology=True)


def _crossings(grid, regions: RegionSet):
    """Signed crossings of every region edge with the grid's row centre lines x = x_i.

    Row i is crossed by an edge when min(x1, x2) <= x_i < max(x1, x2) (half-open, so a vertex
    on a row line is counted once). Each edge crosses a contiguous range of rows, found in O(1),
    so the work is proportional to the number of crossings, not rows × edges.

    Returns
    -------
    region, row : ndarray of int
    y : ndarray of float
        y coordinate of each crossing.
    sign : ndarray of float
        +1 for edges running towards +x, -1 otherwise. For a point on a row line, the winding
        number of the region is the signed count of crossings at larger y.
    """
    e = regions.flat_edges
    x1, y1, x2, y2 = e[:, 0], e[:, 1], e[:, 2], e[:, 3]
    res, r0 = grid.resolution, grid.origin[0]
    lo, hi = np.minimum(x1, x2), np.maximum(x1, x2)
    # x_i >= lo  <=>  i <= r0 - lo/res ;  x_i < hi  <=>  i > r0 - hi/res
    first = np.maximum(np.floor(r0 - hi / res) + 1, 0).astype(np.int64)
    last = np.minimum(np.floor(r0 - lo / res), grid.shape[0] - 1).astype(np.int64)
    count = np.maximum(last - first + 1, 0)
    edge = np.repeat(np.arange(len(e)), count)
    starts = np.cumsum(count) - count
    row = first[edge] + (np.arange(edge.size) - starts[edge])
    xe = (r0 - row) * res
    y = y1[edge] + (xe - x1[edge]) * (y2[edge] - y1[edge]) / (x2[edge] - x1[edge])
    sign = np.where(x2[edge] > x1[edge], 1.0, -1.0)
    return regions.flat_region[edge], row, y, sign


def _column_counts(grid, y: np.ndarray) -> np.ndarray:
    """Number of columns whose centre has y_j >= y (columns 0..J-1)."""
    j = np.floor(grid.origin[1] - y / grid.resolution) + 1
    return np.clip(j, 0, grid.shape[1]).astype(np.int64)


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
    prefix : ndarray of shape (H, W + 1), optional
        ``prefix_sums(values)``, when the caller reuses it across queries.

    Returns
    -------
    ndarray of shape (M,)
    """
    if prefix is None:
        prefix = prefix_sums(values)
    m, row, y, sign = _crossings(grid, regions)
    contributions = sign * prefix[row, _column_counts(grid, y)]
    out = np.bincount(m, weights=contributions, minlength=len(regions))
    # Each closed ring crosses a row an even number of times; tiny negative totals are rounding.
    return np.maximum(out, 0.0)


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
    m, row, y, sign = _crossings(grid, regions)
    np.add.at(diff, (m, row, _column_counts(grid, y)), sign)
    # Winding number of column j = signed crossings with J > j, a reversed cumulative sum.
    winding = np.cumsum(diff[..., :0:-1], axis=-1)[..., ::-1]
    return np.rint(winding) != 0


def cell_mask(grid, region) -> np.ndarray:
    """Bool mask (H, W) of the cells whose centres lie inside ``region``."""
    return cell_masks(grid, RegionSet(region))[0]


def _cholesky_2x2(covs: np.ndarray):
    a = covs[:, 0, 0]
    l00 = np.sqrt(a)
    l10 = covs[:, 1, 0] / l00
    l11 = np.sqrt(np.maximum(covs[:, 1, 1] - l10 * l10, 0.0))
    return l00, l10, l11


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
    means : ndarray of shape (K, 2)
    covs : ndarray of shape (K, 2, 2)
        Positive semi-definite; a jitter of 1e-12 m² keeps degenerate (point-mass) Gaussians
        well defined.
    regions : RegionSet

    Returns
    -------
    ndarray of shape (K, M)
        Exact up to floating point and the skipped far edges (absolute error below 1e-7).
    """
    means = np.asarray(means, dtype=float).reshape(-1, 2)
    covs = np.asarray(covs, dtype=float).reshape(-1, 2, 2) + 1e-12 * np.eye(2)
    n_obj, n_reg = len(means), len(regions)
    if n_obj == 0:
        return np.zeros((0, n_reg))
    l00, l10, l11 = _cholesky_2x2(covs)
    # A tiny fixed offset (in whitened units) keeps a mean that sits exactly on an edge or vertex
    # (easy to hit with round numbers) off it, so the winding number is unambiguous.
    mu = means.copy()
    mu[:, 0] += l00 * _ORIGIN_NUDGE[0]
    mu[:, 1] += l10 * _ORIGIN_NUDGE[0] + l11 * _ORIGIN_NUDGE[1]

    winding = np.zeros((n_obj, n_reg))
    for m, geom in enumerate(regions.geometries):
        winding[:, m] = shapely.contains_xy(geom, mu[:, 0], mu[:, 1])

    # Edges whose bounding box meets each object's 6.5-sigma ellipse box.
    reach = _OWENS_T_RANGE * np.sqrt(np.stack([covs[:, 0, 0], covs[:, 1, 1]], axis=1))
    eb = regions.edge_boxes
    near = (
        (eb[None, :, 0] <= mu[:, None, 0] + reach[:, None, 0])
        & (eb[None, :, 1] >= mu[:, None, 0] - reach[:, None, 0])
        & (eb[None, :, 2] <= mu[:, None, 1] + reach[:, None, 1])
        & (eb[None, :, 3] >= mu[:, None, 1] - reach[:, None, 1])
    )
    k, j = np.nonzero(near)
    e = regions.flat_edges[j]
    z = []
    for x, y in ((e[:, 0], e[:, 1]), (e[:, 2], e[:, 3])):
        z0 = (x - mu[k, 0]) / l00[k]
        z.append((z0, (y - mu[k, 1] - l10[k] * z0) / l11[k]))
    (a0, a1), (b0, b1) = z
    t_terms = _owens_t_edge_terms(a0, a1, b0, b1)
    t_sum = np.bincount(k * n_reg + regions.flat_region[j], weights=t_terms,
                        minlength=n_obj * n_reg).reshape(n_obj, n_reg)
    return np.clip(winding - t_sum, 0.0, 1.0)


_ORIGIN_NUDGE = (1.2345e-10, 2.3456e-10)
#: Edges whose nearest point is farther than this (whitened units) from the origin drop out of
#: the Owen's T sum: along such an edge the integrand of T is below exp(-d²/2) / (2π (1+x²)),
#: so its term is below exp(-d²/2) / 2 < 4e-10.
_OWENS_T_RANGE = 6.5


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
    r2 = _OWENS_T_RANGE**2
    close = np.where(foot_inside, cross * cross < r2 * len2,
                     np.minimum(a0 * a0 + a1 * a1, b0 * b0 + b1 * b1) < r2)
    close &= (len2 > 0) & (cross != 0)
    out = np.zeros(len(a0))
    i = np.flatnonzero(close)
    c, ll = cross[i], np.sqrt(len2[i])
    abs_c = np.abs(c)
    h = abs_c / ll
    out[i] = np.sign(c) * (_owens_t(h, tb_l[i] / abs_c) - _owens_t(h, ta_l[i] / abs_c))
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
    out[small] = owens_t(h[small], abs_a[small])
    hb, ab = h[~small], abs_a[~small]
    ah = ab * hb
    out[~small] = 0.5 * (ndtr(hb) * ndtr(-ah) + ndtr(ah) * ndtr(-hb)) - owens_t(ah, 1.0 / ab)
    return np.sign(a) * out
