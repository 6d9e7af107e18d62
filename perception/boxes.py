"""Oriented-box footprints with heading uncertainty, and their exact overlap probability.

A vehicle's footprint is a ``length`` x ``width`` rectangle centred on the object's centre and
turned by ``heading`` (radians, from the ego x axis towards y). The probability that the box
around a Gaussian centre meets a region R is, for a fixed heading, the Gaussian mass of the
Minkowski sum R ⊕ (−B) of R with the reflected box. The box is centrally symmetric (−B = B), and

    R ⊕ B = R ∪ ⋃_edges (edge ⊕ B),

because a point r + b outside R reaches R along the segment towards r, crossing R's boundary at
r + s b with s b in B (B is convex and holds the origin). Each ``edge ⊕ B`` is convex: the hull
of the edge's end points moved by the box's four corners. So the sum is a union of convex
hulls, built by shapely, exact for concave regions and holes alike; its Gaussian mass is the
exact Owen's-T polygon mass of :mod:`perception.regions`. Consecutive edges whose hull lies in
R can share one piece, the hull of their vertices moved by the corners (:func:`covered_runs`):
the overlap query builds its sums that way, for all quadrature headings at once
(:func:`box_dilations`).

An uncertain heading, θ ~ N(heading, heading_sd²), is integrated by quadrature over θ
(:func:`heading_nodes`): Gauss-Hermite for small standard deviations, and, where the Gaussian
spreads over a sizeable part of the box's period π, the periodic midpoint rule over one period
against the wrapped normal density.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import shapely
from shapely.geometry import Polygon
from shapely.geometry.polygon import orient

from perception.cache import BoundedCache
from perception.gaussian import GaussianBatch
from perception.prepared import PreparedRegion, oriented_edges
from perception.regions import batch_mass
from perception.validation import positive, real_number

#: Largest heading standard deviation (radians, about 8.6°) integrated by Gauss-Hermite; wider
#: ones use the periodic rule.
GAUSS_HERMITE_MAX_SD = 0.15

#: Nodes of the periodic rule over one period (π) of the box's heading.
PERIODIC_NODES = 64

#: The overlap query leaves out the quadrature's smallest weights while they add up to at most
#: this (and spreads their weight over the others): the overlap lies in [0, 1], so this moves
#: it by at most twice as much, far below the quadrature's own error (see
#: :func:`gauss_hermite_nodes`), and it halves the nodes of the periodic rule just above
#: ``GAUSS_HERMITE_MAX_SD`` (64 -> 32 at sd = 0.16), whose far nodes carry almost no weight.
DROPPED_WEIGHT = 1e-6

#: From this many headings on, :func:`box_dilations` builds its pieces from runs of the
#: boundary (:func:`covered_runs`) rather than one per edge.
RUNS_FROM_NODES = 4


@dataclass(frozen=True)
class BoxExtent:
    """An oriented-box footprint with a Gaussian heading, in ego metres and radians.

    Parameters
    ----------
    length, width : float
        Side lengths in metres (> 0); ``length`` runs along ``heading``.
    heading : float
        Direction of the box's long axis, radians from the ego x axis towards y. The box is
        symmetric, so ``heading`` and ``heading + π`` give the same footprint.
    heading_sd : float, default=0.0
        Standard deviation of the heading, radians (>= 0).

    Notes
    -----
    For code written for disc footprints, ``radii``/``weights`` describe the circumscribed
    disc (a conservative stand-in); the ROQ uses the box itself.
    """

    length: float
    width: float
    heading: float
    heading_sd: float = 0.0

    def __post_init__(self):
        object.__setattr__(self, "length", positive(self.length, "length"))
        object.__setattr__(self, "width", positive(self.width, "width"))
        object.__setattr__(self, "heading", real_number(self.heading, "heading"))
        object.__setattr__(self, "heading_sd",
                           positive(self.heading_sd, "heading_sd", allow_zero=True))

    @property
    def circumscribed_radius(self) -> float:
        """Radius of the smallest disc about the centre holding the box (half the diagonal)."""
        return 0.5 * math.hypot(self.length, self.width)

    @property
    def inscribed_radius(self) -> float:
        """Radius of the largest disc about the centre inside the box."""
        return 0.5 * min(self.length, self.width)

    @property
    def radii(self) -> tuple[float, ...]:
        """The circumscribed disc, for code that only knows disc footprints."""
        return (self.circumscribed_radius,)

    @property
    def weights(self) -> tuple[float, ...]:
        return (1.0,)

    def corners(self, heading: float | None = None) -> np.ndarray:
        """The box's four corners (4, 2) about the origin, counter-clockwise."""
        theta = self.heading if heading is None else heading
        return box_corners(self.length, self.width, theta)

    def polygon(self, centre=(0.0, 0.0), heading: float | None = None) -> Polygon:
        """The footprint as a shapely polygon around ``centre``."""
        return Polygon(self.corners(heading) + np.asarray(centre, dtype=float))

    def heading_nodes(self) -> tuple[np.ndarray, np.ndarray]:
        """Quadrature headings and weights for this box; see :func:`heading_nodes`."""
        return heading_nodes(self.heading, self.heading_sd)


def box_corners(length: float, width: float, heading: float) -> np.ndarray:
    """Corners (4, 2) of a centred ``length`` x ``width`` box turned by ``heading``."""
    c, s = math.cos(heading), math.sin(heading)
    half = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]], dtype=float) * [length / 2, width / 2]
    return half @ np.array([[c, s], [-s, c]])


def box_corners_many(lengths, widths, headings) -> np.ndarray:
    """Corners (..., 4, 2) of centred boxes, counter-clockwise; :func:`box_corners` of each
    element of the broadcast ``lengths``, ``widths``, ``headings``."""
    lengths, widths, headings = np.broadcast_arrays(np.asarray(lengths, dtype=float),
                                                    np.asarray(widths, dtype=float),
                                                    np.asarray(headings, dtype=float))
    signs = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]], dtype=float)
    hx = signs[:, 0] * lengths[..., None] / 2  # (..., 4)
    hy = signs[:, 1] * widths[..., None] / 2
    c, s = np.cos(headings)[..., None], np.sin(headings)[..., None]
    return np.stack([c * hx - s * hy, s * hx + c * hy], axis=-1)


def box_support(length, width, heading, directions, spread=0.0) -> np.ndarray:
    """How far a centred box reaches along unit directions, worst case over a heading interval.

    For a fixed heading θ the support function of the ``length`` x ``width`` box along a unit
    vector d is ``h(d; θ) = |d·u| L/2 + |d·v| W/2`` (u, v the box's axes). With the heading
    anywhere in ``[heading - spread, heading + spread]`` this returns ``max_θ h(d; θ)``, in
    closed form: writing α = angle(d) − θ, h = (L/2)|cos α| + (W/2)|sin α| peaks at the
    half diagonal R when d points at a corner (α ≡ ±atan(W/L) mod π) and, between two such
    corner directions, has no interior maximum (it falls to a face normal and rises again).
    So the maximum is R if the interval of α holds a corner direction, else the larger of its
    two end values.

    Parameters
    ----------
    length, width, heading : float or array_like
        Broadcast against ``directions[..., 0]``.
    directions : array_like of shape (..., 2)
        Unit vectors.
    spread : float or array_like, default=0.0
        Half-width of the heading interval, radians (>= 0); 0 gives the exact ``h(d; θ)``.

    Returns
    -------
    ndarray of shape ``directions.shape[:-1]`` (broadcast)
    """
    d = np.asarray(directions, dtype=float)
    a, b = np.asarray(length, dtype=float) / 2, np.asarray(width, dtype=float) / 2
    theta, spread = np.asarray(heading, dtype=float), np.asarray(spread, dtype=float)

    def h(angle):
        return a * np.abs(np.cos(angle)) + b * np.abs(np.sin(angle))

    alpha = np.arctan2(d[..., 1], d[..., 0]) - theta
    lo, hi = alpha - spread, alpha + spread
    out = np.maximum(h(lo), h(hi))
    beta = np.arctan2(b, a)
    corner = np.zeros(np.broadcast(out, beta).shape, dtype=bool)
    for target in (beta, -beta):
        first = target + np.pi * np.ceil((lo - target) / np.pi)  # first corner direction >= lo
        corner |= first <= hi
    return np.where(corner, np.hypot(a, b), out)


def boxes_meet(regions, centres, lengths, widths, headings) -> np.ndarray:
    """Whether oriented boxes meet regions, exactly (touching counts), vectorised.

    Parameters
    ----------
    regions : shapely geometry or array_like of geometries (n,)
        One region for all boxes, or one per box.
    centres : array_like of shape (n, 2)
    lengths, widths, headings : float or array_like (n,)
        The boxes (:class:`BoxExtent` fields), broadcast over the n boxes.

    Returns
    -------
    ndarray of bool, shape (n,)

    Notes
    -----
    A box lies within its circumscribed disc and holds its inscribed disc, so a region farther
    from the centre than the half diagonal misses it and one within the inscribed radius meets
    it; shapely intersects only the boxes in between.
    """
    centres = np.asarray(centres, dtype=float).reshape(-1, 2)
    n = len(centres)
    lengths, widths, headings = (np.broadcast_to(np.asarray(v, dtype=float), (n,))
                                 for v in (lengths, widths, headings))
    if n == 0:
        return np.zeros(0, dtype=bool)
    dist = shapely.distance(regions, shapely.points(centres))
    dist = np.broadcast_to(dist, (n,))
    out = dist <= 0.5 * np.minimum(lengths, widths)
    maybe = np.flatnonzero(~out & (dist <= 0.5 * np.hypot(lengths, widths)))
    if len(maybe):
        corners = (box_corners_many(lengths[maybe], widths[maybe], headings[maybe])
                   + centres[maybe, None, :])
        if isinstance(regions, shapely.Geometry):
            region = regions
        else:
            region = np.broadcast_to(np.asarray(regions, dtype=object), (n,))[maybe]
        out = out.copy()
        out[maybe] = shapely.intersects(region, shapely.polygons(corners))
    return out


def gauss_hermite_nodes(heading_sd: float) -> int:
    """Gauss-Hermite node count for a heading standard deviation (radians): ``ceil(3 + 80 sd)``.

    4 nodes at 0.01 rad, 11 at 0.1, 15 at 0.15. The n-node rule integrates polynomials of
    degree 2n - 1 exactly, with remainder ``sd^(2n) n! / (2n)! f^(2n)(ξ)`` for a smooth
    overlap f(θ). But f has kinks: its first derivative jumps where a side of the box turns
    parallel to an edge of the region, so the error decays only algebraically there. This
    count keeps it below 1e-3 (worst 9e-4, a thin corridor beside the car's long side at
    sd = 0.15) against an 800-node periodic reference over headings 0.05-0.6 rad in the
    thin, far and concave regions of the tests; expect errors of that order near such
    alignments and far smaller elsewhere.
    """
    return int(math.ceil(3.0 + 80.0 * heading_sd))


def heading_nodes(heading: float, heading_sd: float) -> tuple[np.ndarray, np.ndarray]:
    """Headings and weights that integrate a π-periodic function of θ ~ N(heading, sd²).

    Parameters
    ----------
    heading : float
    heading_sd : float
        0 gives the single node ``heading``; up to :data:`GAUSS_HERMITE_MAX_SD`, the
        Gauss-Hermite rule of :func:`gauss_hermite_nodes` nodes; beyond, the midpoint rule with
        :data:`PERIODIC_NODES` nodes over one period against the wrapped normal density
        (spectrally accurate for smooth periodic integrands, second order across the kinks of
        :func:`gauss_hermite_nodes`; at sd > 0.15 the wrapped density is smooth on the node
        spacing π/64, and the error stayed below 4e-4 in the same check).

    Returns
    -------
    angles, weights : ndarray
        Weights are positive and sum to 1.
    """
    heading = real_number(heading, "heading")
    heading_sd = positive(heading_sd, "heading_sd", allow_zero=True)
    if heading_sd == 0.0:
        return np.array([heading]), np.array([1.0])
    if heading_sd <= GAUSS_HERMITE_MAX_SD:
        x, w = np.polynomial.hermite_e.hermegauss(gauss_hermite_nodes(heading_sd))
        return heading + heading_sd * x, w / w.sum()
    n = PERIODIC_NODES
    offsets = (np.arange(n) + 0.5) * (np.pi / n) - np.pi / 2
    # Wrapped normal density on a period of π: the images within 8 sd carry all the mass.
    k = np.arange(-int(8 * heading_sd / np.pi) - 2, int(8 * heading_sd / np.pi) + 3)
    z = (offsets[:, None] + np.pi * k[None, :]) / heading_sd
    density = np.exp(-0.5 * z * z).sum(axis=1)
    return heading + offsets, density / density.sum()


def query_nodes(angles, weights, dropped: float = DROPPED_WEIGHT):
    """The nodes the overlap query uses: :func:`heading_nodes` less its smallest weights
    while they add up to at most ``dropped``, the rest rescaled to sum to 1.

    For an integrand f in [0, 1] the result moves by at most ``2 * dropped``.
    """
    angles, weights = np.asarray(angles, dtype=float), np.asarray(weights, dtype=float)
    order = np.argsort(weights, kind="stable")
    drop = order[np.cumsum(weights[order]) <= dropped]
    if len(drop) == 0:
        return angles, weights
    keep = np.setdiff1d(np.arange(len(weights)), drop)
    return angles[keep], weights[keep] / weights[keep].sum()


def box_dilation(geometry, length: float, width: float, heading: float):
    """The Minkowski sum of a region with the centred box turned by ``heading`` (exact).

    The union of the region and, per edge, the convex hull of the edge's end points moved by
    the box's corners (see the module notes). Collinear points left where pieces meet are
    dropped (moving the boundary by under 1e-10 m).
    """
    edges = oriented_edges(geometry)
    corners = box_corners(length, width, heading)
    pts = np.concatenate([edges[:, None, :2] + corners[None], edges[:, None, 2:] + corners[None]],
                         axis=1)  # (E, 8, 2)
    hulls = shapely.convex_hull(shapely.multipoints(
        pts.reshape(-1, 2), indices=np.repeat(np.arange(len(edges)), 8)))
    grown = shapely.union_all([geometry, *np.atleast_1d(hulls)])
    return shapely.simplify(grown, 1e-10, preserve_topology=True)


def covered_runs(geometry) -> list[np.ndarray]:
    """The region's boundary as runs of consecutive vertices whose convex hull lies in it.

    Each ring (interior on the left: exteriors counter-clockwise, holes clockwise) is cut at
    its reflex vertices, so every run turns one way, towards the interior; a run whose hull
    the region does not cover (a convex chain that meets another part of the boundary) is
    halved until it is. A run of two vertices is one edge, always covered.

    Returns
    -------
    list of ndarray (n_i, 2)
    """
    parts = geometry.geoms if geometry.geom_type == "MultiPolygon" else [geometry]
    runs = []
    for part in parts:
        part = orient(part, sign=1.0)
        for ring in [part.exterior, *part.interiors]:
            v = shapely.get_coordinates(ring)[:-1]
            e = np.roll(v, -1, axis=0) - v
            before = np.roll(e, 1, axis=0)
            # Turn at vertex i, from edge i - 1 to edge i; <= 0 is reflex (or straight).
            turn = before[:, 0] * e[:, 1] - before[:, 1] * e[:, 0]
            reflex = np.flatnonzero(turn <= 0)
            start = int(reflex[0]) if len(reflex) else 0
            order = np.r_[np.arange(start, len(v)), np.arange(0, start), start]
            run = [order[0]]
            for i in order[1:]:
                run.append(i)
                if turn[i] <= 0 or len(run) == len(order):
                    runs.append(v[run])
                    run = [i]
    out, stack = [], runs
    while stack:
        run = stack.pop()
        if len(run) <= 2 or geometry.covers(shapely.convex_hull(shapely.linestrings(run))):
            out.append(run)
        else:
            half = len(run) // 2
            stack += [run[:half + 1], run[half:]]
    return out


def box_dilations(geometry, length: float, width: float, headings) -> np.ndarray:
    """:func:`box_dilation` of one region at many headings, in a few vectorised shapely calls.

    With the boundary cut into runs whose hulls lie in the region (:func:`covered_runs`),

        R ⊕ B = R ∪ ⋃_runs (hull(run) ⊕ B),  hull(run) ⊕ B = hull(run's vertices ⊕ corners),

    exactly (each run's hull lies in R, and covers the run's edges, whose sums with B make up
    R ⊕ B with R; see the module notes): fewer and larger convex pieces than one per edge,
    and one union per heading. Below :data:`RUNS_FROM_NODES` headings each edge is its own
    run (finding the runs would cost more than it saves).

    Returns
    -------
    ndarray of shapely geometries, shape (len(headings),)
    """
    headings = np.atleast_1d(np.asarray(headings, dtype=float))
    if len(headings) >= RUNS_FROM_NODES:
        runs = covered_runs(geometry)
    else:  # too few unions to repay finding the runs: one piece per edge, as box_dilation
        runs = list(oriented_edges(geometry).reshape(-1, 2, 2))
    corners = box_corners_many(length, width, headings)  # (n, 4, 2)
    n, n_r = len(headings), len(runs)
    vertices = np.concatenate(runs)  # (V, 2)
    pts = vertices[None, :, None, :] + corners[:, None, :, :]  # (n, V, 4, 2)
    run_of = np.repeat(np.arange(n_r), 4 * np.array([len(r) for r in runs]))
    # Hulls of point sets held as line strings: one coordinate sequence per hull rather than
    # one point geometry per coordinate (the same hull, built faster).
    hulls = shapely.convex_hull(shapely.linestrings(
        pts.reshape(-1, 2), indices=(np.arange(n)[:, None] * n_r + run_of[None]).ravel()))
    pieces = np.concatenate([np.full((n, 1), geometry, dtype=object), hulls.reshape(n, n_r)],
                            axis=1)
    grown = shapely.union_all(pieces, axis=1)
    # As box_dilation: collinear points left where pieces meet are dropped (< 1e-10 m).
    return shapely.simplify(grown, 1e-10, preserve_topology=True)


#: Box sums by (region, box, heading or headings, window): a Perception queried again with
#: the same regions reuses them (None: nothing of the region near the window).
_CACHE = BoundedCache(4096)


def box_dilated(region: PreparedRegion, length: float, width: float, heading: float,
                window: tuple[float, float, float, float] | None = None
                ) -> PreparedRegion | None:
    """:func:`box_dilation` of a prepared region, prepared and kept (a bounded LRU).

    With ``window`` (x_min, y_min, x_max, y_max), the region is first clipped to the window
    grown by the box's half diagonal: the sum is then exact inside the window (any point
    there that the box reaches from R, it reaches from R's part within a half diagonal), and
    building it costs the edges near the object only. None when nothing of the region is
    left. The key is the region's identity, the box's exact numbers and the window, so a
    Perception queried again with the same regions reuses every quadrature node's sum.
    """

    def build():
        geometry = _clipped(region, length, width, window)
        if geometry is None:
            return None
        return PreparedRegion(box_dilation(geometry, length, width, heading))

    return _CACHE.get((region, length, width, heading, window), build)


def box_dilated_nodes(region: PreparedRegion, length: float, width: float, headings,
                      window: tuple[float, float, float, float] | None = None):
    """:func:`box_dilated` at every heading of a quadrature at once: the sums (one per
    heading) as :class:`GrownNodes`, or None when nothing of the region is left near
    ``window``.

    Kept in the same bounded LRU as :func:`box_dilated`, keyed on the region's identity, the
    box, the headings and the window.
    """
    headings = tuple(float(h) for h in np.atleast_1d(headings))

    def build():
        geometry = _clipped(region, length, width, window)
        if geometry is None:
            return None
        return GrownNodes(box_dilations(geometry, length, width, headings))

    return _CACHE.get(("nodes", region, length, width, headings, window), build)


class GrownNodes:
    """The Minkowski sums of one region at every quadrature node, as the flat edge arrays
    :func:`perception.regions.batch_mass` reads from a RegionSet (edges oriented the same
    way: exteriors counter-clockwise, holes clockwise), built in a few vectorised shapely calls
    instead of one :class:`PreparedRegion` per node (which was a third of a box query)."""

    __slots__ = ("flat_edges", "edge_boxes", "flat_region", "_geometry_array")

    def __init__(self, geometries):
        geoms = shapely.orient_polygons(np.asarray(geometries, dtype=object))
        rings, ring_of = shapely.get_rings(geoms, return_index=True)
        xy, point_of = shapely.get_coordinates(rings, return_index=True)
        inside = point_of[1:] == point_of[:-1]  # consecutive vertices of one ring: an edge
        e = np.hstack([xy[:-1][inside], xy[1:][inside]])
        self.flat_edges = e
        self.edge_boxes = np.stack([np.minimum(e[:, 0], e[:, 2]), np.maximum(e[:, 0], e[:, 2]),
                                    np.minimum(e[:, 1], e[:, 3]), np.maximum(e[:, 1], e[:, 3])],
                                   axis=1)
        self.flat_region = ring_of[point_of[:-1][inside]]
        shapely.prepare(geoms)
        self._geometry_array = geoms

    def __len__(self) -> int:
        return len(self._geometry_array)


def _clipped(region: PreparedRegion, length: float, width: float, window):
    """The region's geometry clipped to ``window`` grown by the box's half diagonal (see
    :func:`box_dilated`), or None when no area is left."""
    geometry = region.geometry
    if window is not None:
        grow = 0.5 * math.hypot(length, width) * 1.001
        x0, y0, x1, y1 = window
        rx0, ry0, rx1, ry1 = region.bounds
        if not (rx0 >= x0 - grow and ry0 >= y0 - grow and rx1 <= x1 + grow
                and ry1 <= y1 + grow):
            geometry = shapely.clip_by_rect(geometry, x0 - grow, y0 - grow, x1 + grow,
                                            y1 + grow)
    if geometry.is_empty or geometry.area <= 0:
        return None
    # Clipping may leave slivers of lower dimension in a collection: keep the polygons.
    if geometry.geom_type == "GeometryCollection":
        geometry = shapely.union_all([g for g in geometry.geoms
                                      if g.geom_type in ("Polygon", "MultiPolygon")])
    return geometry


class BoxGroup:
    """Detections with box footprints, whitened once, for overlap queries over many regions.

    Parameters
    ----------
    means : ndarray (K, 2)
    covs : ndarray (K, 2, 2)
        Regularised centre covariances (``Detection.cov``).
    boxes : sequence of BoxExtent
    """

    def __init__(self, means, covs, boxes):
        self.batch = GaussianBatch(means, covs)
        self.boxes = list(boxes)
        self.nodes = [query_nodes(*b.heading_nodes()) for b in self.boxes]
        self._single = [GaussianBatch(m, c) for m, c in zip(np.asarray(means).reshape(-1, 2),
                                                              np.asarray(covs).reshape(-1, 2, 2))]

    def __len__(self) -> int:
        return len(self.boxes)

    def overlap(self, regions) -> np.ndarray:
        """p_overlap (K, M) of each box detection with each region.

        ``regions`` is a :class:`~perception.regions.RegionSet` or one PreparedRegion. A region
        farther than the box's half diagonal from a Gaussian's 6.5-sigma box gets 0 without
        building its Minkowski sum (the kernel would return 0 there too, up to 4e-10 an edge),
        and the others are clipped near that box before their sums are built
        (:func:`box_dilated_nodes`): the sums are exact inside it, and the Gaussian puts at
        most 4 Φ(-6.5) = 1.6e-10 of its mass outside. The sums of all quadrature nodes of one
        detection and region are built together (:func:`box_dilations`) and integrated in one
        mass call; the nodes are :func:`query_nodes` (the smallest weights, at most
        :data:`DROPPED_WEIGHT` in all, left out).
        """

        prepared = [regions] if isinstance(regions, PreparedRegion) else list(regions.prepared)
        bounds = np.stack([p.bounds for p in prepared])
        b = self.batch
        out = np.zeros((len(self.boxes), len(prepared)))
        for k, box in enumerate(self.boxes):
            grow = 1.01 * box.circumscribed_radius
            near = np.flatnonzero((b.lox[k] <= bounds[:, 2] + grow)
                                  & (b.hix[k] >= bounds[:, 0] - grow)
                                  & (b.loy[k] <= bounds[:, 3] + grow)
                                  & (b.hiy[k] >= bounds[:, 1] - grow))
            angles, weights = self.nodes[k]
            window = (float(b.lox[k]), float(b.loy[k]), float(b.hix[k]), float(b.hiy[k]))
            for m in near:
                # Every quadrature node's sum at once (one union per node, one mass call).
                grown = box_dilated_nodes(prepared[m], box.length, box.width, angles, window)
                if grown is not None:
                    out[k, m] = float(batch_mass(self._single[k], grown)[0] @ weights)
        return np.clip(out, 0.0, 1.0)
