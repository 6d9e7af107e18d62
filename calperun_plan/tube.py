"""The undetected-object tube: risk of the corridor swept along a path, as a function of how far.

Undetected objects are not tracked, so the optimisers cannot allocate risk to them per object:
they charge ``p_uo`` of the corridor the ego sweeps. Along a path that corridor is nested (it
only grows with the distance driven), so its risk is a non-decreasing function of the arc
length. :func:`undetected_tube` computes it at stopping points (one batched region query per
charged timestep over the nested corridors, a :class:`perception.regions.RegionSet` whose
geometry is cached across frames) and :class:`UndetectedTube` bounds it in between: the corridor
to ``s`` lies inside the corridor to the next stopping point, so knots shifted back by one
spacing give a piecewise-linear function above it. Convex majorants of that function enter the
convex programs (:func:`calperun_plan.chance.anchored_majorant`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely

from calperun_plan.cache import BoundedCache
from calperun_plan.chance import Majorant, anchored_majorant
from calperun_plan.swept import swept_prefixes, swept_steps
from calperun_plan.trajectories import Footprint
from perception.prepared import PreparedRegion
from perception.regions import RegionSet, as_regions

_CORRIDORS = BoundedCache(32)


def stop_corridors(poses: np.ndarray, footprint: Footprint, cache: BoundedCache | None = None):
    """Corridors swept from the first pose to each pose (the footprint at the first pose
    first), as polygons and as a :class:`perception.RegionSet`.

    Cached on the poses and footprint (in ``cache``, default a module-wide one of 32
    entries): successive frames planned along the same path reuse the geometry and the
    RegionSet's dilations by object footprints; only the perception's answer is new. A
    planner whose stopping points move every frame passes a cache of its own, so that it does
    not evict the entries of one whose points repeat.
    """
    poses = np.asarray(poses, dtype=float)
    key = (np.round(poses, 9).tobytes(), footprint)

    def build():
        regions = swept_prefixes(poses, footprint)
        return regions, corridor_set(regions)

    return (_CORRIDORS if cache is None else cache).get(key, build)


def corridor_set(regions) -> RegionSet:
    """A :class:`perception.RegionSet` of corridors built here, checked all at once.

    The checks of :func:`perception.regions.as_region` (polygonal, non-empty, finite
    coordinates within range, valid, positive area) in one vectorised pass
    (:func:`perception.regions.as_regions`), naming a failing corridor. The
    corridors are not put in the shared prepared-region cache: the MPC's are new every frame
    and would only push out entries that repeat (the speed planner's are kept with their
    RegionSet by :func:`stop_corridors`).
    """
    geoms = as_regions(regions, "corridor")
    return RegionSet.from_prepared([PreparedRegion(g) for g in geoms])


@dataclass(frozen=True, eq=False)
class UndetectedTube:
    """Undetected-object risk of the corridor swept along a path to each stopping point.

    Attributes
    ----------
    stops : ndarray (S,)
        Arc lengths of the stopping points; the corridor starts at ``stops[0]``.
    step : float
        Spacing of the stopping points.
    timesteps : tuple of int
        The perception timesteps charged (sorted, distinct).
    values : ndarray (len(timesteps), S)
        ``p_uo`` of the corridor to each stopping point at each timestep (non-decreasing).
    regions : tuple of shapely geometries
        The corridors (the footprint at ``stops[0]`` first).
    """

    stops: np.ndarray
    step: float
    timesteps: tuple
    values: np.ndarray
    regions: tuple

    @property
    def knots(self) -> np.ndarray:
        """Knots of the bound: the stopping points moved back by one spacing."""
        return self.stops - self.step

    def row(self, t: int) -> np.ndarray:
        """The values at timestep ``t`` (one of :attr:`timesteps`)."""
        return self.values[self.timesteps.index(t)]

    def bound(self, s, t: int):
        """Upper bound on ``p_uo`` at timestep ``t`` of the corridor from ``stops[0]`` to ``s``
        (``s`` at most the last stopping point)."""
        return np.interp(s, self.knots, self.row(t))

    def majorant(self, anchor: float, t: int) -> Majorant:
        """Convex majorant of :meth:`bound` at timestep ``t``, exact at ``anchor``."""
        return anchored_majorant(self.knots, self.row(t), anchor)

    def corridor_to(self, path, s: float, footprint: Footprint):
        """Area swept along ``path`` from ``stops[0]`` to ``s``: the corridor to the last
        stopping point before ``s`` joined with the sweep from there (both contain the exact
        sweep)."""
        j = int(np.clip(np.searchsorted(self.stops, s, side="right") - 1, 0, len(self.stops) - 1))
        base = self.regions[j]
        if s - self.stops[j] <= 1e-9:
            return base
        return shapely.union(base, swept_steps(path.pose([self.stops[j], s]), footprint)[0])


def undetected_tube(perception, path, start: float, length: float, footprint: Footprint,
                    timesteps, spacing: float, points: int, margin: float = 0.1,
                    cache: BoundedCache | None = None) -> UndetectedTube | None:
    """The tube along ``path`` from arc length ``start`` over ``length`` metres (and one
    spacing more), or None when the perception has no undetected mass anywhere near it.

    Parameters
    ----------
    perception : Perception
    path : ReferencePath
    start, length : float
    footprint : Footprint
    timesteps : iterable of int
        Perception timesteps to charge.
    spacing : float
        Spacing of the stopping points, widened so that there are at most ``points`` of them
        over ``length``.
    points : int
    margin : float
        Extra width of the region checked for any undetected mass at all.
    cache : BoundedCache, optional
        Where the corridors are kept (see :func:`stop_corridors`).
    """
    step = max(spacing, (length + 1e-9) / (points - 1))
    stops = np.arange(start, start + length + 2 * step, step)
    timesteps = tuple(sorted({int(t) for t in timesteps}))
    # p_uo only grows with the region, so one query of a region around everything the ego
    # can sweep (the path to the last stop, grown by the footprint's circumradius) tells
    # whether there is any undetected mass to charge (a box around it: any superset will do).
    pts = path.pose(np.linspace(stops[0], stops[-1], 4 * len(stops)))[:, :2]
    grow = footprint.circumradius + margin
    around = shapely.box(*(pts.min(axis=0) - grow), *(pts.max(axis=0) + grow))
    if all(float(perception.undetected(around, t)) == 0.0 for t in timesteps):
        return None
    regions, region_set = stop_corridors(path.pose(stops), footprint, cache)
    # Nested corridors: monotone up to rounding, which the running maximum removes.
    values = np.stack([np.maximum.accumulate(np.asarray(perception.undetected(region_set, t),
                                                        dtype=float)) for t in timesteps])
    return UndetectedTube(stops, float(step), timesteps, values, tuple(regions))


def step_undetected(perception, poses, footprint: Footprint) -> np.ndarray:
    """``p_uo`` of the area swept in each step k = 1..N at timestep k (the last one held),
    (N,): the per-step undetected-object charge every planner claims for ``"per_step"``."""
    last = perception.n_timesteps - 1
    return np.array([float(perception.undetected(region, min(k, last)))
                     for k, region in enumerate(swept_steps(poses, footprint), start=1)])
