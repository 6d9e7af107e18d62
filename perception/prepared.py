"""Prepared regions: the per-geometry work of a region occupancy query, done once and cached.

Preparing a region — validating it, orienting its rings, extracting its edges, dilating it by a
footprint and rasterising it against a grid's rows — costs far more than querying it. Shapely
geometries are immutable and hashable (by value: two polygons with identical coordinates are
equal), so the preparation is memoised in a bounded LRU keyed on the geometry itself: a planner
that builds fresh polygons with the same coordinates every frame pays for a hash and a lookup.

Each :class:`PreparedRegion` lazily holds its dilation per footprint radius and its row
crossings per grid geometry; entries are immutable once built, so sharing them is safe.
"""

from __future__ import annotations

import operator
import threading
from collections import OrderedDict

import numpy as np
import shapely
from shapely.geometry import MultiPolygon
from shapely.geometry.base import BaseGeometry
from shapely.geometry.polygon import orient

#: Prepared regions kept by :func:`prepare_region` (least recently used dropped first).
CACHE_SIZE = 1024
#: Lists of regions kept by :func:`cached_many` as a whole.
LIST_CACHE_SIZE = 64


def oriented_edges(geom: BaseGeometry) -> np.ndarray:
    """Edges (E, 4) = (x1, y1, x2, y2), exteriors counter-clockwise and holes clockwise."""
    parts = geom.geoms if isinstance(geom, MultiPolygon) else [geom]
    edges = []
    for part in parts:
        part = orient(part, sign=1.0)
        for ring in [part.exterior, *part.interiors]:
            xy = shapely.get_coordinates(ring)
            edges.append(np.hstack([xy[:-1], xy[1:]]))
    return np.vstack(edges)


class PreparedRegion:
    """One validated region with its edges, bounds and (lazily) dilations and row crossings.

    Build through :func:`prepare_region`, which caches; the constructor trusts ``geometry`` to
    be valid (see :func:`perception.regions.as_region`).

    Attributes
    ----------
    geometry : shapely Polygon or MultiPolygon
        Prepared for fast point queries.
    edges : ndarray of shape (E, 4)
        (x1, y1, x2, y2), exteriors counter-clockwise and holes clockwise.
    edge_boxes : ndarray of shape (E, 4)
        (x_min, x_max, y_min, y_max) of each edge.
    bounds : ndarray of shape (4,)
        (x_min, y_min, x_max, y_max).
    """

    __slots__ = ("geometry", "edges", "edge_boxes", "bounds", "_dilated", "_crossings",
                 "_lock")



    def __init__(self, geometry: BaseGeometry):
        shapely.prepare(geometry)
        self.geometry = geometry
        e = oriented_edges(geometry)
        self.edges = e
        self.edge_boxes = np.stack([np.minimum(e[:, 0], e[:, 2]), np.maximum(e[:, 0], e[:, 2]),
                                    np.minimum(e[:, 1], e[:, 3]), np.maximum(e[:, 1], e[:, 3])],
                                   axis=1)
        self.bounds = np.array(geometry.bounds, dtype=float)
        self._dilated: dict[float, PreparedRegion] = {}
        self._crossings: dict[tuple, tuple] = {}
        self._lock = threading.Lock()

    # Prepared regions travel to worker processes (a calibrator's region family, a Dask task):
    # the lock and the lazily filled caches stay behind and are rebuilt there.
    def __getstate__(self):
        return {"geometry": self.geometry}

    def __setstate__(self, state):
        self.__init__(state["geometry"])

    def dilated(self, radius: float) -> PreparedRegion:
        """The region grown by a disc of ``radius`` metres (>= 0, validated by the caller)."""
        if radius == 0.0:
            return self
        grown = self._dilated.get(radius)
        if grown is None:
            from perception.regions import dilate  # regions imports this module

            grown = PreparedRegion(dilate(self.geometry, radius))
            with self._lock:
                grown = self._dilated.setdefault(radius, grown)
        return grown

    def crossings(self, grid) -> tuple:
        """(row, column count, sign, flat index, row span) of the region's crossings with row
        lines; the span is (first, end) of the rows crossed, (0, 0) for none.

        ``cell sum = sum(sign * prefix[row, column count])`` for row-wise prefix sums; see
        :func:`perception.regions.row_crossings`.
        """
        key = (grid.shape, grid.resolution, grid.origin)
        found = self._crossings.get(key)
        if found is None:
            from perception.regions import row_crossings

            row, y, sign = row_crossings(grid, self.edges)
            j = np.floor(grid.origin[1] - y / grid.resolution) + 1
            cols = np.clip(j, 0, grid.shape[1]).astype(np.int64)
            # Flat indices into the (H, W + 1) prefix array: one take instead of 2-D indexing;
            # and the rows read, so that prefix sums are needed there only.
            span = (int(row.min()), int(row.max()) + 1) if row.size else (0, 0)
            found = (row, cols, sign, row * (grid.shape[1] + 1) + cols, span)
            with self._lock:
                found = self._crossings.setdefault(key, found)
        return found


# Keyed on a hash of the geometry's coordinates -> [(geometry, prepared), ...]; equality of the
# geometries decides within a bucket. The coordinates of a whole list come out of shapely in one
# call, which costs less than hashing each geometry (shapely's hash writes its WKB); recency
# bookkeeping works on the int.
_CACHE: OrderedDict[int, list[tuple[BaseGeometry, PreparedRegion]]] = OrderedDict()
_CACHE_LOCK = threading.Lock()
# Whole lists found by :func:`cached_many`: list key -> (geometries, their preparations).
_LISTS: OrderedDict[int, tuple[tuple, tuple]] = OrderedDict()


def _key(geometry: BaseGeometry) -> int:
    return hash(shapely.get_coordinates(geometry).tobytes())


def _coordinates(geometries) -> tuple[np.ndarray, np.ndarray]:
    """Every coordinate of ``geometries`` in one array, and each geometry's count of them."""
    xy, owner = shapely.get_coordinates(np.asarray(geometries, dtype=object),
                                        return_index=True)
    return xy, np.bincount(owner, minlength=len(geometries))


def _keys(geometries, coords=None) -> list[int]:
    """``[_key(g) for g in geometries]`` with one coordinate extraction for all of them
    (``coords``: their :func:`_coordinates`, if taken already)."""
    xy, counts = _coordinates(geometries) if coords is None else coords
    ends = np.cumsum(counts) * xy.itemsize * 2
    raw = xy.tobytes()
    starts = np.concatenate([[0], ends[:-1]])
    return [hash(raw[a:b]) for a, b in zip(starts.tolist(), ends.tolist())]


def _list_key(geometries, coords=None) -> int:
    """The key of a whole list: a hash of every coordinate and each geometry's count of them,
    in order (``coords`` as in :func:`_keys`)."""
    xy, counts = _coordinates(geometries) if coords is None else coords
    return hash((xy.tobytes(), counts.tobytes()))


def _list_keys(geometries) -> tuple[int, list[int]]:
    """(:func:`_list_key`, :func:`_keys`) of ``geometries``, one coordinate extraction."""
    coords = _coordinates(geometries)
    return _list_key(geometries, coords), _keys(geometries, coords)


def _lookup(key: int, geometry: BaseGeometry) -> PreparedRegion | None:
    with _CACHE_LOCK:
        return _lookup_locked(key, geometry)


def _lookup_locked(key: int, geometry: BaseGeometry) -> PreparedRegion | None:
    bucket = _CACHE.get(key)
    if bucket is None:
        return None
    for geom, prepared in bucket:
        if geom == geometry:
            _CACHE.move_to_end(key)
            return prepared
    return None


def cached(geometry: BaseGeometry) -> PreparedRegion | None:
    """The cached preparation of ``geometry`` (equal by value), or None."""
    try:
        key = _key(geometry)
    except TypeError:  # not a geometry
        return None
    return _lookup(key, geometry)


def cached_many(geometries) -> list[PreparedRegion | None]:
    """:func:`cached` of each item of a sequence (None for items that are no geometry).

    A list of geometries whose items were all found before, in the same order (equal by value,
    even as new objects), is remembered as a whole: asked again, it costs one coordinate
    extraction, one hash and one equality test per item.
    """
    items = list(geometries)
    if not items:
        return []
    if all(isinstance(g, BaseGeometry) for g in items):
        coords = _coordinates(items)
        key = _list_key(items, coords)
        with _CACHE_LOCK:
            known = _LISTS.get(key)
            if known is not None:
                _LISTS.move_to_end(key)
        if known is not None and len(known[0]) == len(items) and all(
                map(operator.eq, items, known[0])):
            return list(known[1])
        keys = _keys(items, coords)
        with _CACHE_LOCK:  # once for the list
            out = [_lookup_locked(k, g) for k, g in zip(keys, items)]
            if None not in out:
                _LISTS[key] = (tuple(items), tuple(out))
                while len(_LISTS) > LIST_CACHE_SIZE:
                    _LISTS.popitem(last=False)
        return out
    shapes = [i for i, g in enumerate(items) if isinstance(g, BaseGeometry)]
    out = [None] * len(items)
    if shapes:
        keys = _keys([items[i] for i in shapes])
        with _CACHE_LOCK:  # once for the list
            for i, key in zip(shapes, keys):
                out[i] = _lookup_locked(key, items[i])
    return out


def remember(geometry: BaseGeometry, prepared: PreparedRegion) -> PreparedRegion:
    """Store ``prepared`` as the preparation of ``geometry``, evicting the oldest if full."""
    try:
        key = _key(geometry)
    except TypeError:
        return prepared
    with _CACHE_LOCK:
        bucket = _CACHE.setdefault(key, [])
        for geom, known in bucket:
            if geom == geometry:
                prepared = known
                break
        else:
            bucket.append((geometry, prepared))
        _CACHE.move_to_end(key)
        while len(_CACHE) > CACHE_SIZE:
            _CACHE.popitem(last=False)
    return prepared


def clear_cache() -> None:
    """Forget every prepared region (e.g. to measure the cost of new geometry)."""
    with _CACHE_LOCK:
        _CACHE.clear()
        _LISTS.clear()
