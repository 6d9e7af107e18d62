"""`Perception`: one frame's perception result, the only thing a planner sees.

It answers three questions per timestep t (0 = now, t > 0 = predicted):

* ``objects(t)`` — the detected objects (location Gaussian, presence, mask, extent);
* ``undetected(region, t)`` — the probability of objects the detector missed in a region;
* ``occupancy(region, t)`` — the region occupancy query (ROQ), the probability the region is
  not free.

Build one from a BEV grid with :func:`perceive` (one object class per grid), or directly from
detections with :meth:`Perception.from_detections` (for planners tested on synthetic worlds);
:meth:`Perception.merge` combines the Perceptions of several classes into one.
"""

from __future__ import annotations

import dataclasses
import threading
import weakref
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from shapely.geometry.base import BaseGeometry

from perception.classes import PEDESTRIAN, ObjectClass
from perception.classes import object_class as as_object_class
from perception.detect import detect_timesteps
from perception.detection import PEDESTRIAN_RADIUS, Detection, Extent
from perception.grid import BEVGrid
from perception.occupancy import (
    as_region_set,
    check_detections,
    combine_occupancy,
    footprint_groups,
    grouped_overlap,
    grouped_overlaps,
    undetected_mass,
)
from perception.prepared import PreparedRegion
from perception.prepared import cached as cached_region
from perception.regions import RegionSet, cell_sums, prepared_cell_sum
from perception.validation import index, positive


class GridUndetected:
    """Undetected-object probability read from a grid: mass outside detection masks / S_exp.

    Parameters
    ----------
    grid : BEVGrid
    detections_per_timestep : sequence of sequences of Detection
        Detections whose masks are excluded, one list per timestep of ``grid``.
    expected_size : float, default=5.0
        S_exp in cells.
    transform : callable, optional
        Maps an array of raw (unclipped) p_uo values to probabilities, e.g. a fitted
        calibration map. Without it the raw value is clipped to [0, 1].
    """

    def __init__(self, grid: BEVGrid, detections_per_timestep,
                 expected_size: float = PEDESTRIAN.expected_size,
                 transform: Callable[[np.ndarray], np.ndarray] | None = None):
        if not isinstance(grid, BEVGrid):
            raise TypeError(f"grid must be a BEVGrid, got {type(grid).__name__}")
        self.grid = grid
        self.detections_per_timestep = [check_detections(d) for d in detections_per_timestep]
        if len(self.detections_per_timestep) != grid.n_timesteps:
            raise ValueError(
                f"detections_per_timestep must hold one list per timestep of the grid "
                f"({grid.n_timesteps}), got {len(self.detections_per_timestep)}")
        self.expected_size = positive(expected_size, "expected_size")
        self.transform = transform
        self._prefix: dict[int, _RowPrefix] = _shared_prefix(self)

    def _masks(self) -> list[list[int]]:
        return [[id(d.mask) for d in dets] for dets in self.detections_per_timestep]

    def share_prefix(self, other: GridUndetected) -> bool:
        """Use the prefix sums of ``other`` when it has the same undetected mass: the same grid
        object and the same detection mask objects per timestep (a calibrated copy of a
        perception, which changes presences and p_uo maps but not the masks). Returns whether
        it does."""
        if (isinstance(other, GridUndetected) and other.grid is self.grid
                and other._masks() == self._masks()):
            self._prefix = other._prefix
            return True
        return False

    def _prefix_sums(self, t, span: tuple[int, int]) -> np.ndarray:
        """Row-wise prefix sums of timestep ``t``'s undetected mass, filled for rows
        ``span = (first, end)`` at least (other rows may still be zeros)."""
        found = self._prefix.get(t)
        if found is None:
            t = self.grid.check_t(t)
            found = self._prefix.setdefault(
                t, _RowPrefix(self.grid, self.detections_per_timestep[t], t))
        return found.rows(span)

    def single_raw(self, region: PreparedRegion, t: int = 0) -> float:
        """Unclipped p_uo of one prepared region at timestep ``t``."""
        crossings = region.crossings(self.grid)
        prefix = self._prefix_sums(t, crossings[4])
        return prepared_cell_sum(self.grid, prefix, region, crossings) / self.expected_size

    def raw(self, regions: RegionSet, t: int = 0) -> np.ndarray:
        """Unclipped p_uo of each region at timestep ``t``."""
        if len(regions) == 1:  # one prepared region: its cached crossings, no concatenation
            return np.array([self.single_raw(regions.prepared[0], t)])
        prefix = self._prefix_sums(t, regions.row_span(self.grid))
        return cell_sums(self.grid, None, regions, prefix=prefix) / self.expected_size

    def many(self, regions: RegionSet, t: int = 0) -> np.ndarray:
        """p_uo in [0, 1] for each region."""
        raw = self.raw(regions, t)
        if self.transform is None:
            return np.minimum(raw, 1.0)
        return np.asarray(self.transform(raw), dtype=float)

    def __call__(self, region, t: int = 0) -> float:
        regions, _ = as_region_set(region)
        return float(self.many(regions, t)[0])


class _RowPrefix:
    """Row-wise prefix sums of one timestep's undetected mass (:func:`undetected_mass`),
    computed row band by row band as queries need them.

    A cell sum reads the prefix sums of the rows its region's edges cross only (corridors
    ahead of the ego cross half of the grid), and each row's sums depend on that row alone, so
    filling the rows asked for gives the same numbers as the whole array at a fraction of the
    work.
    """

    __slots__ = ("grid", "detections", "t", "values", "done", "spans", "_lock")

    def __init__(self, grid: BEVGrid, detections, t: int):
        self.grid, self.detections, self.t = grid, detections, t
        h, w = grid.shape
        self.values = np.zeros((h, w + 1))
        self.done = np.zeros(h, dtype=bool)
        self.spans: set = set()  # spans known to be filled: one set lookup per later query
        self._lock = threading.Lock()

    def rows(self, span: tuple[int, int]) -> np.ndarray:
        """The (H, W + 1) prefix array with rows ``span[0]..span[1]-1`` filled."""
        if span in self.spans:
            return self.values
        first, end = span
        with self._lock:
            todo = first + np.flatnonzero(~self.done[first:end])
            if todo.size:
                a, b = int(todo[0]), int(todo[-1]) + 1
                free = undetected_mass(self.grid, self.detections, self.t, rows=(a, b))
                np.cumsum(free, axis=1, out=self.values[a:b, 1:])
                self.done[a:b] = True
            self.spans.add(span)
        return self.values


# The latest GridUndetected, weakly: a calibrated copy of a perception (same grid, same
# detection masks, other presences) has the same undetected mass, so it shares its prefix sums
# instead of computing them again (the uncal and obj-cal perceptions of a frame).
_LATEST: list = [None]


def _shared_prefix(new: GridUndetected) -> dict:
    """The prefix-sum cache of the latest GridUndetected when ``new`` has its mass, else {}."""
    ref = _LATEST[0]
    old = None if ref is None else ref()
    _LATEST[0] = weakref.ref(new)
    if (old is not None and old.grid is new.grid and old.expected_size == new.expected_size
            and old._masks() == new._masks()):
        # Same mask objects (ids compared while both are alive): the same cells are zeroed.
        _LATEST[0] = ref
        return old._prefix
    return {}


@dataclass(frozen=True)
class OccupancyQuery:
    """Everything behind the ROQ of a batch of regions at one timestep.

    Attributes
    ----------
    undetected : ndarray (M,)
        p_uo of each region.
    presence : ndarray (K,)
        Clipped presence of each detected object.
    overlap : ndarray (K, M)
        Probability that object k's footprint meets region m.
    """

    undetected: np.ndarray
    presence: np.ndarray
    overlap: np.ndarray

    @property
    def detected(self) -> np.ndarray:
        """Probability that some detected object occupies each region, (M,)."""
        return 1.0 - np.prod(1.0 - self.presence[:, None] * self.overlap, axis=0)

    @property
    def occupancy(self) -> np.ndarray:
        """The ROQ of each region, (M,)."""
        return combine_occupancy(self.undetected, self.presence, self.overlap)


class Perception:
    """One frame's perception: detected objects per timestep and undetected-object mass.

    Parameters
    ----------
    detections_per_timestep : sequence of sequences of Detection
        Element t lists the detections at timestep t (each with ``d.t == t``).
    undetected : callable, optional
        ``(region, t) -> p_uo`` in [0, 1]; an object with a ``many(regions, t)`` method is
        queried in batches. Default: no undetected objects (p_uo = 0).
    dt : float, default=0.5
        Seconds between timesteps.
    footprint_radius : float, default=0.25
        Disc footprint (metres) of detections that carry no ``extent``.
    grid : BEVGrid, optional
        The grid the detections came from, when there is one.
    object_class : ObjectClass or str, optional
        The class this Perception is about (:func:`perceive` sets it); None for detections of
        any class.
    """

    def __init__(self, detections_per_timestep, undetected=None, *, dt: float = 0.5,
                 footprint_radius: float = PEDESTRIAN_RADIUS, grid: BEVGrid | None = None,
                 object_class: ObjectClass | str | None = None):
        if isinstance(detections_per_timestep, Detection) or not isinstance(
            detections_per_timestep, Sequence
        ):
            raise ValueError("detections_per_timestep must be a list of detection lists")
        if len(detections_per_timestep) == 0:
            raise ValueError("detections_per_timestep must hold at least one timestep")
        per_t = []
        for t, dets in enumerate(detections_per_timestep):
            if isinstance(dets, Detection):
                raise ValueError(
                    f"detections_per_timestep[{t}] must be a list of Detection, got a Detection"
                )
            dets = check_detections(dets)
            for i, d in enumerate(dets):
                if d.t != t:
                    raise ValueError(
                        f"detections_per_timestep[{t}][{i}] has t={d.t}, expected {t}"
                    )
            per_t.append(dets)
        if undetected is not None and not callable(undetected):
            raise ValueError("undetected must be a callable (region, t) -> probability")
        self._detections = per_t
        self._undetected = undetected
        self.dt = positive(dt, "dt")
        self.footprint_radius = positive(footprint_radius, "footprint_radius", allow_zero=True)
        self.grid = grid
        self.object_class = None if object_class is None else as_object_class(object_class).name
        self._parts: tuple[Perception, ...] = ()
        self._prepared: dict[int, tuple] = {}
        # Per timestep: the ROQ of each region queried one by one, and (for an undetected
        # model that is asked region by region) the overlaps of the batched ones.
        self._roq: list[dict[PreparedRegion, float]] = [{} for _ in per_t]
        self._overlaps: dict[int, dict] = {}

    @classmethod
    def from_detections(cls, detections_per_timestep, undetected=None, *, dt: float = 0.5,
                        footprint_radius: float = PEDESTRIAN_RADIUS,
                        object_class: ObjectClass | str | None = None) -> Perception:
        """A Perception from known detections, e.g. a synthetic world for planner tests."""
        return cls(detections_per_timestep, undetected, dt=dt, footprint_radius=footprint_radius,
                   object_class=object_class)

    # ----------------------------------------------------------------------------------------
    @property
    def n_timesteps(self) -> int:
        """Number of timesteps (current frame plus predictions)."""
        return len(self._detections)

    def check_t(self, t) -> int:
        """Validate a timestep index, raising ``ValueError`` naming ``t``."""
        return index(t, "t", self.n_timesteps)

    @property
    def parts(self) -> tuple[Perception, ...]:
        """The per-class Perceptions a :meth:`merge` combined (empty for any other)."""
        return self._parts

    @classmethod
    def merge(cls, perceptions: Sequence[Perception]) -> Perception:
        """One Perception over several object classes, each class independent of the others.

        ``objects(t)`` lists every class's detections; ``undetected`` and ``occupancy``
        combine the classes as independent, ``1 - prod_c (1 - p_c)``, which is what the ROQ
        of all detections together with the combined undetected probability gives.

        Parameters
        ----------
        perceptions : sequence of Perception
            One per class (a class may appear more than once: they are combined all the same),
            with equal ``n_timesteps`` and ``dt``. A detection without an ``extent`` keeps its
            own Perception's ``footprint_radius`` (as an explicit disc extent where the radii
            differ).

        Returns
        -------
        Perception
            Its ``grid`` is None and ``parts`` holds ``perceptions``.

        Raises
        ------
        TypeError
            When ``perceptions`` is not a sequence of Perception (naming the element).
        ValueError
            When it is empty or the timesteps or ``dt`` differ.
        """
        if isinstance(perceptions, Perception) or not isinstance(perceptions, Sequence):
            raise TypeError("perceptions must be a sequence of Perception, "
                            f"got {type(perceptions).__name__}")
        perceptions = list(perceptions)
        if not perceptions:
            raise ValueError("perceptions must hold at least one Perception")
        for i, p in enumerate(perceptions):
            if not isinstance(p, Perception):
                raise TypeError(f"perceptions[{i}] must be a Perception, got {type(p).__name__}")
        first = perceptions[0]
        for i, p in enumerate(perceptions[1:], 1):
            if p.n_timesteps != first.n_timesteps:
                raise ValueError(f"perceptions[{i}] has {p.n_timesteps} timesteps, "
                                 f"perceptions[0] has {first.n_timesteps}")
            if p.dt != first.dt:
                raise ValueError(f"perceptions[{i}] has dt={p.dt}, perceptions[0] has "
                                 f"dt={first.dt}")
        radius = first.footprint_radius
        per_t = []
        for t in range(first.n_timesteps):
            dets = []
            for p in perceptions:
                for d in p._detections[t]:
                    if d.extent is None and p.footprint_radius != radius:
                        d = dataclasses.replace(d, extent=Extent.disc(p.footprint_radius))
                    dets.append(d)
            per_t.append(dets)
        merged = cls(per_t, _MergedUndetected(perceptions), dt=first.dt,
                     footprint_radius=radius)
        merged._parts = tuple(perceptions)
        return merged

    def objects(self, t: int = 0, object_class: ObjectClass | str | None = None
                ) -> list[Detection]:
        """Detected objects at timestep ``t``, all or those of ``object_class`` only.

        Raises
        ------
        ValueError
            Naming ``object_class`` when it is a string that names no known class.
        """
        dets = self._detections[self.check_t(t)]
        if object_class is None:
            return list(dets)
        name = as_object_class(object_class).name
        return [d for d in dets if d.object_class == name]

    def undetected(self, region, t: int = 0,
                   object_class: ObjectClass | str | None = None):
        """Probability of undetected objects in ``region`` (a float, or an array for many).

        With ``object_class``, the undetected probability of that class alone: on a merged
        Perception the combination of its parts of that class, on any other the Perception's
        own value when its class matches.

        Raises
        ------
        ValueError
            Naming ``object_class`` when this Perception holds no such class.
        """
        if object_class is not None:
            name = as_object_class(object_class).name
            if self._parts:
                parts = [p for p in self._parts if name in p.classes]
                if not parts:
                    raise ValueError(f"object_class {name!r} is not among this Perception's "
                                     f"classes {self.classes}")
                if len(parts) > 1:
                    return Perception.merge(parts).undetected(region, t)
                return parts[0].undetected(region, t, object_class=name)
            if self.object_class is not None and name != self.object_class:
                raise ValueError(f"object_class {name!r} is not among this Perception's "
                                 f"classes {self.classes}")
        regions, single = as_region_set(region)
        p = self._undetected_many(regions, self.check_t(t))
        return float(p[0]) if single else p

    @property
    def classes(self) -> tuple[str, ...]:
        """Names of the classes this Perception covers (its parts' for a merged one; its
        detections' when it was built without an ``object_class``)."""
        if self._parts:
            return tuple(dict.fromkeys(c for p in self._parts for c in p.classes))
        if self.object_class is not None:
            return (self.object_class,)
        return tuple(sorted({d.object_class for dets in self._detections for d in dets}))

    def occupancy(self, region, t: int = 0):
        """Region occupancy query: probability that ``region`` is not free at timestep ``t``.

        Parameters
        ----------
        region : shapely geometry, (N, 2) vertex array, sequence of them, or RegionSet
            Each polygon's preparation (validation, edges, dilation by the footprint, grid
            crossings) is cached on its coordinates, so fresh polygons equal to earlier ones
            cost a lookup (a list of them seen before is found whole). Polygons queried one by
            one on the previous Perception are computed together, in one batched call, when
            the first of them is asked here; a single polygon's answer is kept on this
            Perception, so asking it again is a lookup.
        t : int, default=0

        Returns
        -------
        float, or ndarray of shape (M,) for several regions.
        """
        prep = _single_region(region)
        if prep is None:
            regions, single = as_region_set(region)
            if not single:
                return self.query(regions, t).occupancy
            prep = regions.prepared[0]
        if type(t) is not int or not 0 <= t < len(self._roq):  # the usual int: no call
            t = self.check_t(t)
        # A region asked before on this Perception (or computed with its cohort): a lookup.
        found = self._roq[t].get(prep)
        if found is None:
            found = self._single_occupancy(prep, t)
        _RECENT.record(self, prep)
        return found

    def _single_occupancy(self, region: PreparedRegion, t: int) -> float:
        """The ROQ of one prepared region, kept for later calls, batching the planner's loop.

        Regions queried one by one on the previous Perception (a planner's corridors, rebuilt
        each frame) are computed together in one batched call the first time one of them is
        asked here, and kept on this Perception: the answers are the numbers of the batched
        path (equal to those of the region alone to rounding), the cost is that of one batched
        query. Any other region is computed on its own.
        """
        memo = self._roq[t]
        presence, groups = self._groups(t)
        cohort = _RECENT.cohort(self)
        if cohort is not None and region in cohort[0]:
            order, regions = cohort
            overlap = (grouped_overlap(groups, len(presence), regions) if groups
                       else np.zeros((0, len(regions))))
            if _batchable(self._undetected):
                roq = combine_occupancy(self._undetected_many(regions, t), presence, overlap)
                for r, p in zip(order, roq.tolist()):
                    memo.setdefault(r, p)
                return memo[region]
            # An undetected model asked region by region: batch the overlaps only.
            kept = self._overlaps.setdefault(t, {})
            for i, r in enumerate(order):
                kept.setdefault(r, overlap[:, i])
        overlap = self._overlaps.get(t, {}).get(region)
        if overlap is None:
            overlap = grouped_overlap(groups, len(presence), region)[:, 0] if groups \
                else np.zeros(0)
        p_uo = self._single_undetected(region, t)
        # np.prod's reduction without its Python wrapper.
        p_free_detected = float(np.multiply.reduce(1.0 - presence * overlap)) \
            if len(overlap) else 1.0
        return memo.setdefault(region, 1.0 - (1.0 - p_uo) * p_free_detected)

    def _single_undetected(self, region: PreparedRegion, t: int) -> float:
        """p_uo of one prepared region: :meth:`_undetected_many` without building a RegionSet
        for a plain grid's undetected mass (the same arithmetic, so the same number)."""
        und = self._undetected
        if type(und) is GridUndetected and und.transform is None:
            p = und.single_raw(region, t)
            if p >= 0.0:  # np.minimum(raw, 1.0) of GridUndetected.many, on a float
                return min(p, 1.0)
        return float(self._undetected_many(RegionSet.from_prepared([region]), t)[0])

    def query(self, region, t: int = 0) -> OccupancyQuery:
        """The terms of the ROQ for a batch of regions (undetected, presence, overlap)."""
        regions, t, presence, groups = self._query_terms(region, t)
        if groups:
            overlap = grouped_overlap(groups, len(presence), regions)
        else:
            overlap = np.zeros((0, len(regions)))
        return OccupancyQuery(self._undetected_many(regions, t), presence, overlap)

    def _query_terms(self, region, t):
        """The first step of every batched query (:meth:`query`, :func:`query_many`): the
        region set, the checked timestep, and that timestep's presences and footprint
        groups."""
        regions, _ = as_region_set(region)
        t = self.check_t(t)
        presence, groups = self._groups(t)
        return regions, t, presence, groups

    def _groups(self, t: int):
        """Presence and whitened footprint groups of timestep ``t``, computed once."""
        found = self._prepared.get(t)
        if found is None:
            dets = self._detections[t]
            presence = np.array([d.presence_probability for d in dets], dtype=float)
            groups = footprint_groups(dets, self.footprint_radius) if dets else []
            found = self._prepared[t] = (presence, groups)
        return found

    def _undetected_many(self, regions: RegionSet, t: int) -> np.ndarray:
        if self._undetected is None:
            return np.zeros(len(regions))
        if hasattr(self._undetected, "many"):
            p = np.asarray(self._undetected.many(regions, t), dtype=float)
        else:
            p = np.array([self._undetected(g, t) for g in regions.geometries], dtype=float)
        if p.shape == (1,) and 0.0 <= p[0] <= 1.0:
            return p
        if p.shape != (len(regions),) or not np.all((p >= 0) & (p <= 1)):
            raise ValueError(f"undetected returned values outside [0, 1] or of bad shape: {p}")
        return p

    def __repr__(self) -> str:
        counts = [len(d) for d in self._detections]
        return f"Perception(T={self.n_timesteps}, objects per timestep={counts}, dt={self.dt})"


def _single_region(region) -> PreparedRegion | None:
    """The cached preparation of a single shapely polygon seen before, else None (a new
    polygon, a vertex array, a sequence or a RegionSet take the general path)."""
    if isinstance(region, PreparedRegion):
        return region
    if isinstance(region, BaseGeometry):
        return cached_region(region)
    return None


def query_many(requests) -> list[OccupancyQuery]:
    """The :meth:`Perception.query` of each (perception, region, t), batched.

    The Gaussian masses of every request (every timestep and every Perception among them)
    are integrated in one kernel pass (:func:`perception.occupancy.grouped_overlaps`), which
    for a frame's dozen small queries costs much less than as many calls; each result holds
    the same numbers :meth:`Perception.query` gives. A perception whose class answers
    ``query`` in its own way (such as a region-calibrated one) is asked through it.

    Parameters
    ----------
    requests : sequence of (Perception, region, int)
        ``region`` as :meth:`Perception.query` takes it (a RegionSet, a geometry or a sequence
        of them).

    Returns
    -------
    list of OccupancyQuery
        In the order of ``requests``.
    """
    out: list = [None] * len(requests)
    pending = []
    for i, (per, region, t) in enumerate(requests):
        if not isinstance(per, Perception) or type(per).query is not Perception.query:
            out[i] = per.query(region, t)
            continue
        pending.append((i, per, *per._query_terms(region, t)))
    overlaps = iter(grouped_overlaps([(groups, len(presence), regions)
                                      for _, _, regions, _, presence, groups in pending
                                      if groups]))
    for i, per, regions, t, presence, groups in pending:
        overlap = next(overlaps) if groups else np.zeros((0, len(regions)))
        out[i] = OccupancyQuery(per._undetected_many(regions, t), presence, overlap)
    return out


def _batchable(undetected) -> bool:
    """Whether ``undetected`` answers a batch of regions in one call, each value the one it
    gives the region alone (a grid's mass, calibrated or not, or a merge of such), so that a
    cohort of regions can be asked together."""
    if undetected is None or isinstance(undetected, GridUndetected):
        return True
    if type(undetected) is _MergedUndetected:
        return all(_batchable(p._undetected) for p in undetected.perceptions)
    return False


class _MergedUndetected:
    """The undetected probability of independent classes: ``1 - prod_c (1 - p_uo,c)``."""

    def __init__(self, perceptions: Sequence[Perception]):
        self.perceptions = tuple(perceptions)

    def many(self, regions: RegionSet, t: int = 0) -> np.ndarray:
        free = np.ones(len(regions))
        for p in self.perceptions:
            free *= 1.0 - p._undetected_many(regions, t)
        return 1.0 - free

    def __call__(self, region, t: int = 0) -> float:
        regions, _ = as_region_set(region)
        return float(self.many(regions, t)[0])


class _RecentSingles:
    """The regions queried one by one on the latest Perception and on the one before it.

    The latest Perception is held by a weak reference, so this keeps no grid alive.
    """

    MAX = 256

    def __init__(self):
        self._lock = threading.Lock()
        self._owner = None  # weakref.ref to the latest Perception
        self._current: dict[PreparedRegion, None] = {}
        self._previous: tuple[dict, RegionSet] | None = None

    def _is_owner(self, per: Perception) -> bool:
        return self._owner is not None and self._owner() is per

    def record(self, per: Perception, region: PreparedRegion) -> None:
        with self._lock:
            if not self._is_owner(per):
                if self._current:
                    keys = dict(self._current)
                    self._previous = (keys, RegionSet.from_prepared(list(keys)))
                self._owner, self._current = weakref.ref(per), {}
            if len(self._current) < self.MAX:
                self._current[region] = None

    def cohort(self, per: Perception):
        """(regions, their RegionSet) queried singly on the Perception before ``per``."""
        with self._lock:
            if self._is_owner(per) or not self._current:
                return self._previous
            return self._current, RegionSet.from_prepared(list(self._current))


_RECENT = _RecentSingles()


def perceive(grid, centres=None, *, object_class: ObjectClass | str = PEDESTRIAN,
             centre_threshold: float | None = None, samples_per_unit: float = 100,
             expected_size: float | None = None, mask_mass: float = 0.99,
             support: str = "connected", dt: float = 0.5,
             footprint_radius: float = PEDESTRIAN_RADIUS, **em_settings) -> Perception:
    """Uncalibrated perception of a BEV segmentation: detect every timestep, keep p_uo.

    Parameters
    ----------
    grid : BEVGrid or array_like of shape (H, W) or (T, H, W)
        One class's segmentation.
    centres : array_like, optional
        Centre heatmap of the same shape as ``grid.probs``.
    object_class : ObjectClass or str, default=PEDESTRIAN
        The class of the grid's objects: supplies the defaults of ``centre_threshold`` and
        ``expected_size``, tags every detection, and for ``VEHICLE`` gives each detection an
        oriented-box extent estimated from its blob (:func:`perception.detect.box_from_blob`).
    centre_threshold, expected_size : float, optional
        As in :func:`perception.detect_objects`; None takes the class's values (pedestrians:
        0.1 and 5 cells; vehicles: 0.1 and 34 cells).
    samples_per_unit, mask_mass, support :
        As in :func:`perception.detect_objects`.
    dt : float, default=0.5
        Seconds between timesteps.
    footprint_radius : float, default=0.25
        Disc footprint in metres of each detection without an extent.
    **em_settings
        ``tol``, ``max_iter``, ``reg_covar`` of the mixture fit, and ``box_blur`` of the box
        estimate.

    Returns
    -------
    Perception

    Raises
    ------
    ValueError
        Naming ``object_class`` for an unknown class name.
    """
    cls = as_object_class(object_class)
    if centre_threshold is None:
        centre_threshold = cls.centre_threshold
    if expected_size is None:
        expected_size = cls.expected_size
    if not isinstance(grid, BEVGrid):
        grid = BEVGrid(grid)
    per_t = detect_timesteps(grid, centres, centre_threshold=centre_threshold,
                             samples_per_unit=samples_per_unit, expected_size=expected_size,
                             mask_mass=mask_mass, support=support, object_class=cls,
                             **em_settings)
    undetected = GridUndetected(grid, per_t, expected_size)
    return Perception(per_t, undetected, dt=dt, footprint_radius=footprint_radius, grid=grid,
                      object_class=cls)
