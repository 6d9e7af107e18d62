"""Areas an ego footprint sweeps along planned poses, built in batches for the optimisers' claims.

The optimisers re-evaluate their claimed risk for every plan they return, and the undetected
part of that claim needs the area the plan sweeps (:mod:`calperun_plan.tube` needs the nested
areas swept to stopping points). :meth:`calperun_plan.trajectories.Trajectory.step_corridors`
builds each step's area on its own and simplifies it; here the same construction (between
poses the footprint follows the constant-curvature arc; consecutive sub-step footprints are
joined by their convex hull) is done for all steps at once, and the union is simplified once
and grown back so that it still contains the hulls, plus a margin for the arc's departure from
its chords (under 5 mm for 0.3 rad per step with 8 sub-steps, see
:data:`calperun_plan.trajectories.SWEEP_SUBSTEPS`).
"""

from __future__ import annotations

import numpy as np
import shapely

from calperun_plan.trajectories import SWEEP_SUBSTEPS, Footprint

#: Scale of the approximation, metres: sub-steps are chosen so that the hulls leave the sweep
#: by at most a quarter of it (the areas are grown by that departure), and the simplification
#: moves the boundary by at most another quarter (grown back, checked).
SWEEP_MARGIN = 0.01


def _substeps(poses, footprint: Footprint) -> np.ndarray:
    """Sub-steps per step so that each sub-step's corner arcs depart from their chords by at
    most a quarter of :data:`SWEEP_MARGIN`.

    A corner travelling an arc of length ``l`` while the heading turns by ``theta`` departs
    from the chord by its sagitta, at most ``l theta / 8``; over m sub-steps that is
    ``l theta / (8 m²)``. A step without turning needs one (a translated rectangle sweeps the
    hull of its two positions exactly).
    """
    d = np.diff(np.asarray(poses, dtype=float), axis=0)
    theta = np.abs(d[:, 2])
    length = np.hypot(d[:, 0], d[:, 1]) + theta * footprint.circumradius
    m = np.ceil(np.sqrt(length * theta / (8 * SWEEP_MARGIN / 4)))
    return np.clip(m, 1, 64).astype(int)


def substep_poses(poses, substeps: int = SWEEP_SUBSTEPS) -> np.ndarray:
    """Poses along every step's constant-curvature arc, (N, substeps + 1, 3)."""
    poses = np.asarray(poses, dtype=float)
    p0, p1 = poses[:-1], poses[1:]
    f = np.linspace(0.0, 1.0, substeps + 1)[None, :]
    dtheta = (p1[:, 2] - p0[:, 2])[:, None]
    chord = p1[:, :2] - p0[:, :2]
    c = np.hypot(chord[:, 0], chord[:, 1])[:, None]
    half = dtheta / 2
    start = np.where(c > 0, np.arctan2(chord[:, 1], chord[:, 0])[:, None] - half,
                     p0[:, 2][:, None])
    straight = np.abs(half) < 1e-9
    safe = np.where(straight, 1.0, half)
    s = c * safe / np.sin(safe)
    lengths = np.where(straight, f * c, s * np.sin(f * safe) / safe)
    direction = start + f * half
    x = p0[:, 0][:, None] + lengths * np.cos(direction)
    y = p0[:, 1][:, None] + lengths * np.sin(direction)
    return np.stack([x, y, p0[:, 2][:, None] + f * dtheta], axis=-1)


def step_hulls(poses, footprint: Footprint) -> list:
    """Per step, the convex hulls of consecutive sub-step footprints (as many sub-steps as
    :func:`_substeps` asks for)."""
    poses = np.asarray(poses, dtype=float)
    m = _substeps(poses, footprint)
    out = []
    for count in np.unique(m):
        idx = np.flatnonzero(m == count)
        sub = substep_poses(poses[np.concatenate([idx, idx + 1])].reshape(2, -1, 3)
                            .transpose(1, 0, 2).reshape(-1, 3), int(count))[::2]
        corners = footprint.corners(sub)  # (n, count + 1, 4, 2)
        pairs = np.concatenate([corners[:, :-1], corners[:, 1:]], axis=2)
        for k, row in zip(idx, shapely.convex_hull(shapely.multipoints(pairs))):
            out.append((k, row))
    out.sort(key=lambda kv: kv[0])
    return [row for _, row in out]


def departure(poses, footprint: Footprint) -> float:
    """Largest distance by which the sweep can leave the hulls of :func:`step_hulls`."""
    d = np.diff(np.asarray(poses, dtype=float), axis=0)
    theta = np.abs(d[:, 2])
    length = np.hypot(d[:, 0], d[:, 1]) + theta * footprint.circumradius
    m = _substeps(poses, footprint)
    return float(np.max(length * theta / (8 * m**2), initial=0.0))


def _grow(region, gap: float):
    """A simpler polygon containing ``region`` grown by ``gap`` (the hulls' departure from the
    sweep): simplified to a quarter of the margin and grown back, checked, else plain grown."""
    return _grow_many([region], gap)[0]


def _grow_many(regions, gap: float) -> list:
    """:func:`_grow` of each region, every step one vectorised shapely call over all of them.

    The same construction element by element (the same GEOS operations on the same inputs),
    so the results are identical; only the Python loop around them is gone, and the
    containment checks run on prepared geometries.
    """
    tol = SWEEP_MARGIN / 4
    regions = np.asarray(list(regions), dtype=object)
    targets = regions if gap <= 0 else shapely.buffer(regions, gap, join_style="mitre")
    simple = shapely.simplify(regions, tol, preserve_topology=True)
    out = np.empty(len(regions), dtype=object)
    todo = np.arange(len(regions))
    for grow in (gap + 1e-9, gap + tol):
        if todo.size == 0:
            break
        grown = shapely.buffer(simple[todo], grow, join_style="mitre")
        ok = _covers(grown, targets[todo])
        out[todo[ok]] = grown[ok]
        todo = todo[~ok]
    if todo.size:
        out[todo] = shapely.buffer(regions[todo], gap + 1e-9, join_style="mitre")
    return list(out)


def _covers(outer, inner) -> np.ndarray:
    """``shapely.covers(outer, inner)`` element-wise, skipping the check where it must fail.

    A region covers another only if its area is at least the other's. Computed areas are off
    by rounding only (far below ``1e-9`` of the squared extent), so a larger deficit decides
    ``False`` without the check; the rest are checked on prepared geometries.
    """
    bounds = shapely.bounds(inner)
    extent = (bounds[:, 2] - bounds[:, 0]) + (bounds[:, 3] - bounds[:, 1])
    possible = shapely.area(outer) >= shapely.area(inner) - 1e-9 * (extent**2 + 1.0)
    out = np.zeros(len(outer), dtype=bool)
    if possible.any():
        shapely.prepare(outer[possible])
        out[possible] = shapely.covers(outer[possible], inner[possible])
    return out


def swept_steps(poses, footprint: Footprint, hulls=None) -> list:
    """The area swept in each step k = 1..N (``hulls``: :func:`step_hulls` of the poses, if
    already built)."""
    gap = departure(poses, footprint)
    hulls = step_hulls(poses, footprint) if hulls is None else hulls
    return _grow_many([shapely.union_all(row) for row in hulls], gap)


def swept_union(poses, footprint: Footprint, hulls=None):
    """The area swept from the first pose to the last (``hulls`` as for
    :func:`swept_steps`)."""
    hulls = step_hulls(poses, footprint) if hulls is None else hulls
    return _grow(shapely.union_all(np.concatenate(hulls)), departure(poses, footprint))


def swept_prefixes(poses, footprint: Footprint) -> list:
    """The footprint at the first pose, then the area swept to each later pose (nested)."""
    hulls = step_hulls(poses, footprint)
    out = [footprint.polygon(np.asarray(poses, dtype=float)[0])]
    region = None
    for row in hulls:
        step = shapely.union_all(row)
        region = step if region is None else shapely.union(region, step)
        out.append(region)
    # Each contains its own sweep; nesting after the simplification is not needed (a later
    # area contains the sweep to every earlier pose).
    gap = departure(poses, footprint)
    return [out[0]] + _grow_many(out[1:], gap)
