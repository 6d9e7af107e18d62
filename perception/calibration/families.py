"""Region families the ROQ is calibrated on: the planner's corridors, step boxes, grid tiles.

A calibration map is only calibrated on the kind of region it was fitted on. A planner asks
about the corridors its candidate trajectories sweep and about the ego footprint at each step,
not about 10×20 m tiles, so the ROQ calibration (:mod:`perception.calibration.roq`) is fitted
on a family of each kind. The families are built here geometrically, without importing the
planning package, from the method paper's trajectory set: 25 constant-turn trajectories of
4 steps of 0.5 s at 10 m/s (turn rates -0.3..0.3 rad per step in steps of 0.025) and one
braking trajectory (6 m/s² from 10 m/s), with a 4.5×2 m ego footprint centred on the pose.

* ``"corridors"`` — the area each trajectory's footprint sweeps from t = 0 to the last pose
  (the same regions at every timestep);
* ``"boxes"`` — the footprint at pose k of each trajectory, asked at timestep t = k (at t = 0,
  and beyond the last pose, the footprint at the nearest pose: pose 1, or the last);
* ``"steps"`` — the area each trajectory's footprint sweeps during step k (poses k-1 to k),
  asked at timestep t = k (at t = 0, step 1): the regions of the planner's time-indexed
  (Boole) bound;
* ``"tiles"`` — copies of the paper's 10×20 m box tiling the grid
  (:func:`perception.calibration.region_tiles`).

The swept corridor is the union of the convex hulls of consecutive sub-step footprints, as in
the planning package (there it is also simplified outward by 1 cm; the difference is far below
a grid cell).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely
from shapely.geometry import Polygon, box

from perception.regions import RegionSet, as_region
from perception.validation import index, integer, positive

#: Names of the default families, in the order :func:`default_families` returns them.
FAMILY_NAMES = ("corridors", "boxes", "steps", "tiles")
#: The method paper's per-step turn rates, radians.
PAPER_TURN_RATES = tuple(np.round(np.arange(-12, 13) * 0.025, 10))
#: Sub-steps per step when sweeping the footprint.
SWEEP_SUBSTEPS = 8


def default_region():
    """The paper's safety-critical region: 20 m ahead of the ego, 10 m wide (x in [0, 20],
    y in [-5, 5])."""
    return box(0.0, -5.0, 20.0, 5.0)


def region_tiles(extent=(-50.0, 50.0, -50.0, 50.0), length: float = 20.0,
                 width: float = 10.0) -> list:
    """Copies of the 10×20 m box tiling a grid: every lattice box lying wholly inside it.

    The lattice is anchored on :func:`default_region` (x from 0 in steps of ``length``, y from
    -5 in steps of ``width``), so the paper's box is one of the tiles.

    Parameters
    ----------
    extent : (x_min, x_max, y_min, y_max), default=(-50, 50, -50, 50)
        Metric bounds, e.g. :attr:`perception.BEVGrid.extent`.
    length, width : float, default=20, 10
        Tile size along x and y, metres.

    Returns
    -------
    list of shapely Polygon
    """
    x_min, x_max, y_min, y_max = (float(v) for v in extent)
    length, width = positive(length, "length"), positive(width, "width")
    y_anchor = -width / 2
    xs = np.arange(np.ceil(x_min / length), np.floor(x_max / length)) * length
    ys = y_anchor + np.arange(np.ceil((y_min - y_anchor) / width),
                              np.floor((y_max - y_anchor) / width)) * width
    return [box(x, y, x + length, y + width) for x in xs for y in ys
            if x + length <= x_max + 1e-9 and y + width <= y_max + 1e-9]


def turn_poses(speed: float, turn_rate: float, steps: int = 4, dt: float = 0.5) -> np.ndarray:
    """Poses (x, y, heading) of constant speed and heading change per step, (steps + 1, 3)."""
    poses = np.zeros((steps + 1, 3))
    s = speed * dt
    for k in range(steps):
        x, y, th = poses[k]
        if abs(turn_rate) < 1e-12:
            poses[k + 1] = (x + s * np.cos(th), y + s * np.sin(th), th)
        else:
            r = s / turn_rate
            th1 = th + turn_rate
            poses[k + 1] = (x + r * (np.sin(th1) - np.sin(th)),
                            y - r * (np.cos(th1) - np.cos(th)), th1)
    return poses


def braking_poses(speed: float = 10.0, deceleration: float = 6.0, steps: int = 4,
                  dt: float = 0.5) -> np.ndarray:
    """Straight-line poses braking from ``speed`` at ``deceleration`` to a stop, (steps + 1, 3)."""
    t = np.arange(steps + 1) * dt
    tc = np.minimum(t, speed / deceleration)
    x = speed * tc - 0.5 * deceleration * tc ** 2
    return np.stack([x, np.zeros_like(x), np.zeros_like(x)], axis=1)


def paper_poses(include_braking: bool = True) -> list[np.ndarray]:
    """Poses of the method paper's 25 trajectories (and the braking one), each (5, 3)."""
    out = [turn_poses(10.0, w) for w in PAPER_TURN_RATES]
    if include_braking:
        out.append(braking_poses())
    return out


def footprint(pose, length: float = 4.5, width: float = 2.0) -> Polygon:
    """The ego's rectangular footprint centred on ``pose`` = (x, y, heading)."""
    x, y, th = (float(v) for v in pose)
    hl, hw = length / 2, width / 2
    c, s = np.cos(th), np.sin(th)
    local = np.array([[hl, hw], [-hl, hw], [-hl, -hw], [hl, -hw]])
    return Polygon(np.column_stack([x + c * local[:, 0] - s * local[:, 1],
                                    y + s * local[:, 0] + c * local[:, 1]]))


def swept_corridor(poses, length: float = 4.5, width: float = 2.0) -> Polygon:
    """The area the footprint sweeps along ``poses`` (N + 1, 3), interpolated at constant turn."""
    poses = np.asarray(poses, dtype=float)
    hulls = []
    for p0, p1 in zip(poses[:-1], poses[1:]):
        f = np.linspace(0.0, 1.0, SWEEP_SUBSTEPS + 1)
        # Constant-turn interpolation: the chord direction is the mean heading of the step.
        dth = p1[2] - p0[2]
        chord = np.hypot(*(p1[:2] - p0[:2]))
        if abs(dth) < 1e-12:
            lengths = f * chord
        else:
            lengths = chord * np.sin(f * dth / 2) / np.sin(dth / 2)
        heading = p0[2] + f * dth / 2
        sub = np.column_stack([p0[0] + lengths * np.cos(heading),
                               p0[1] + lengths * np.sin(heading), p0[2] + f * dth])
        boxes = [np.asarray(footprint(p, length, width).exterior.coords)[:4] for p in sub]
        for a, b in zip(boxes[:-1], boxes[1:]):
            hulls.append(shapely.convex_hull(shapely.multipoints(np.vstack([a, b]))))
    return shapely.union_all(hulls)


def corridor_family(include_braking: bool = True) -> list[Polygon]:
    """Swept corridors of the paper's 25 trajectories (and braking), one polygon each."""
    return [swept_corridor(p) for p in paper_poses(include_braking)]


def step_boxes(k: int, include_braking: bool = True) -> list[Polygon]:
    """Footprints at pose ``k`` (0..4) of the paper's trajectories (and braking)."""
    k = index(k, "k", 5)
    return [footprint(p[k]) for p in paper_poses(include_braking)]


def step_corridors(k: int, include_braking: bool = True) -> list[Polygon]:
    """Areas swept during step ``k`` (1..4, poses k-1 to k) of the paper's trajectories."""
    k = integer(k, "k", minimum=1, maximum=4)
    return [swept_corridor(p[k - 1:k + 1]) for p in paper_poses(include_braking)]


@dataclass(frozen=True)
class RegionFamily:
    """A named family of regions, one RegionSet per timestep.

    Parameters
    ----------
    name : str
        Family name, e.g. ``"corridors"``; the ROQ maps are fitted per family and timestep.
    per_timestep : tuple of RegionSet
        Regions asked at each timestep; a single entry is used at every timestep.
    """

    name: str
    per_timestep: tuple

    def __post_init__(self):
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"name must be a non-empty string, got {self.name!r}")
        sets = tuple(self.per_timestep)
        if not sets:
            raise ValueError("per_timestep must hold at least one region set")
        checked = []
        for t, s in enumerate(sets):
            if not isinstance(s, RegionSet):
                geoms = [s] if not isinstance(s, list | tuple) else list(s)
                s = RegionSet([as_region(g, f"per_timestep[{t}]") for g in geoms])
            if len(s) == 0:
                raise ValueError(f"per_timestep[{t}] holds no region")
            checked.append(s)
        object.__setattr__(self, "per_timestep", tuple(checked))

    @classmethod
    def constant(cls, name: str, regions) -> RegionFamily:
        """The same regions at every timestep."""
        return cls(name, (regions,))

    def at(self, t: int) -> RegionSet:
        """The regions asked at timestep ``t`` (the last entry beyond the list)."""
        t = integer(t, "t", minimum=0)
        return self.per_timestep[min(t, len(self.per_timestep) - 1)]


def default_families(extent=(-50.0, 50.0, -50.0, 50.0), n_timesteps: int = 5) -> list:
    """The corridors, step boxes and tiles of the module docstring, as RegionFamily objects.

    Parameters
    ----------
    extent : (x_min, x_max, y_min, y_max), default=(-50, 50, -50, 50)
        Grid bounds for the tiles (:attr:`perception.BEVGrid.extent`).
    n_timesteps : int, default=5
        Timesteps the box family is built for.

    Returns
    -------
    list of RegionFamily
    """

    n_timesteps = integer(n_timesteps, "n_timesteps", minimum=1)
    boxes = tuple(RegionSet(step_boxes(min(max(t, 1), 4))) for t in range(n_timesteps))
    steps = tuple(RegionSet(step_corridors(min(max(t, 1), 4))) for t in range(n_timesteps))
    return [RegionFamily.constant("corridors", RegionSet(corridor_family())),
            RegionFamily("boxes", boxes), RegionFamily("steps", steps),
            RegionFamily.constant("tiles", RegionSet(region_tiles(extent)))]


def check_families(families) -> list:
    """A list of RegionFamily with distinct names (TypeError / ValueError naming ``families``)."""
    if isinstance(families, RegionFamily):
        families = [families]
    if not isinstance(families, list | tuple) or not families:
        raise TypeError("families must be a non-empty list of RegionFamily")
    for i, f in enumerate(families):
        if not isinstance(f, RegionFamily):
            raise TypeError(f"families[{i}] must be a RegionFamily, got {type(f).__name__}")
    names = [f.name for f in families]
    if len(set(names)) != len(names):
        raise ValueError(f"families must have distinct names, got {names}")
    return list(families)


def median_log_area(regions: RegionSet) -> float:
    """Median of ln(area in m²) over a RegionSet."""
    areas = shapely.area(np.array(regions.geometries, dtype=object))
    return float(np.median(np.log(np.maximum(areas, 1e-12))))


def shape_features(regions: RegionSet) -> np.ndarray:
    """(M, 2) shape of each region: ln area (m²) and ln(perimeter² / area).

    The second is scale-free: about 2.9 for a 2:1 rectangle (the paper's tiles, the ego
    footprint), 3.3 for a step corridor, 4 for a 25 m swept corridor. A queried region is
    matched to the family whose fitted regions' median features are nearest
    (:meth:`perception.calibration.ROQMap.family_of`): area alone puts the step corridors
    (19 m²) as near the boxes (9 m²) as the corridors (50 m²).
    """
    geoms = np.array(regions.geometries, dtype=object)
    area = np.maximum(shapely.area(geoms), 1e-12)
    perimeter = shapely.length(geoms)
    return np.column_stack([np.log(area), np.log(np.maximum(perimeter ** 2 / area, 1e-12))])

