"""Ego footprints, trajectories, trajectory sets and the corridors they sweep.

Poses are (x, y, heading) in the ego frame at t = 0 (x forward, y left, heading counter-clockwise
from +x), in metres and radians; the pose is the centre of the ego's rectangular footprint.
Headings may be given wrapped to any 2π range: between consecutive poses the ego turns by the
shorter way round (:func:`heading_change`), so a heading that jumps from +π to -π is a small turn,
not a spin.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import shapely
from shapely.geometry import Polygon

from calperun_plan.braking import straight_braking_poses
from perception.validation import integer, positive

#: Sub-steps per trajectory step when sweeping the footprint. The swept area is the union of
#: convex hulls of consecutive sub-step footprints; for the paper's sharpest turn (0.3 rad per
#: 5 m step) the outer corner's arc departs from its hull chord by under 5 mm.
SWEEP_SUBSTEPS = 8
#: The union of hulls has many nearly collinear vertices; corridors are simplified to this
#: tolerance (metres) and grown back by it, so the result still contains the exact sweep.
CORRIDOR_TOLERANCE = 0.01
#: Concave notches narrower than this (metres) are filled: they are artefacts of the union of
#: hulls, not features of a swept rectangle.
NOTCH_WIDTH = 0.1
#: Prefix corridors are the corridor clipped to the steps swept so far, each grown by this
#: margin (metres, bevelled corners). It exceeds the corridor's own distance from the exact
#: sweep (the tolerance, up to √2 of it at mitred corners), so the clip cuts across the
#: corridor ahead of the last step swept and leaves its sides alone.
PREFIX_MARGIN = 2 * CORRIDOR_TOLERANCE


@dataclass(frozen=True)
class Footprint:
    """Rectangular ego footprint centred on the pose.

    Parameters
    ----------
    length : float, default=4.5
        Along the heading, metres.
    width : float, default=2.0
        Across the heading, metres.
    """

    length: float = 4.5
    width: float = 2.0

    def __post_init__(self):
        for name in ("length", "width"):
            positive(getattr(self, name), name)

    @property
    def circumradius(self) -> float:
        """Distance from the centre to a corner."""
        return float(np.hypot(self.length / 2, self.width / 2))

    def corners(self, poses) -> np.ndarray:
        """Corner coordinates (..., 4, 2) of the footprint at each pose (..., 3)."""
        poses = np.asarray(poses, dtype=float)
        hl, hw = self.length / 2, self.width / 2
        local = np.array([[hl, hw], [-hl, hw], [-hl, -hw], [hl, -hw]])
        c, s = np.cos(poses[..., 2]), np.sin(poses[..., 2])
        x = poses[..., None, 0] + c[..., None] * local[:, 0] - s[..., None] * local[:, 1]
        y = poses[..., None, 1] + s[..., None] * local[:, 0] + c[..., None] * local[:, 1]
        return np.stack([x, y], axis=-1)

    def polygon(self, pose) -> Polygon:
        """The footprint at one pose as a shapely polygon."""
        return Polygon(self.corners(np.asarray(pose, dtype=float)))


@dataclass(frozen=True, eq=False)
class Trajectory:
    """Timed ego poses, one every ``dt`` seconds from t = 0.

    Parameters
    ----------
    poses : array_like of shape (N + 1, 3)
        (x, y, heading) at t = 0, dt, ..., N dt.
    dt : float
        Seconds between poses.
    name : str, optional
        Label for tables and plots.
    braking : bool, default=False
        Whether this is the set's emergency-braking trajectory (the planners' fallback).
    """

    poses: np.ndarray
    dt: float
    name: str = ""
    braking: bool = False
    _cache: dict = field(default_factory=dict, repr=False, compare=False)

    def __post_init__(self):
        poses = np.asarray(self.poses, dtype=float)
        if poses.ndim != 2 or poses.shape[1] != 3 or poses.shape[0] < 2:
            raise ValueError(f"poses must have shape (N+1, 3) with N >= 1, got {poses.shape}")
        if not np.all(np.isfinite(poses)):
            raise ValueError("poses contain NaN or infinite values")
        dt = positive(self.dt, "dt")
        poses.setflags(write=False)
        object.__setattr__(self, "poses", poses)
        object.__setattr__(self, "dt", dt)

    @property
    def n_steps(self) -> int:
        """Number of steps N (poses minus one)."""
        return len(self.poses) - 1

    @property
    def times(self) -> np.ndarray:
        """Time of each pose, seconds."""
        return np.arange(len(self.poses)) * self.dt

    @property
    def step_lengths(self) -> np.ndarray:
        """Chord length of each step, metres (N,)."""
        return np.hypot(*np.diff(self.poses[:, :2], axis=0).T)

    @property
    def arc_length(self) -> float:
        """Distance travelled, metres (sum of step chords)."""
        return float(self.step_lengths.sum())

    @property
    def progress(self) -> float:
        """Forward progress: x of the final pose (ego frame at t = 0), metres."""
        return float(self.poses[-1, 0])

    def step_corridors(self, footprint: Footprint) -> list[Polygon]:
        """Area swept by the footprint during each step k = 1..N (step k spans poses k-1, k)."""
        key = ("steps", footprint)
        if key not in self._cache:
            self._cache[key] = [
                _sweep(self.poses[k - 1], self.poses[k], footprint)
                for k in range(1, self.n_steps + 1)
            ]
        return list(self._cache[key])

    def prefix_corridors(self, footprint: Footprint) -> list[Polygon]:
        """Area swept during steps 1..k, for k = 1..N; the last one is :meth:`corridor`.

        The corridor is the union of the step corridors, simplified once; prefix k < N is the
        corridor clipped to steps 1..k, each grown by :data:`PREFIX_MARGIN`. The clipping
        regions grow with k, so the prefixes are nested (up to floating point): occupancy
        probabilities of consecutive prefixes never decrease and their differences are
        first-collision probabilities per step. Each prefix contains its steps; before the
        last, it lies within ``PREFIX_MARGIN`` of them, however many steps there are. (No
        prefix is simplified again from the one before: that grew each by up to a tolerance
        per step, tens of centimetres over the speed planner's stopping points.)
        """
        key = ("prefixes", footprint)
        if key not in self._cache:
            steps = self.step_corridors(footprint)
            corridor = (steps[0] if len(steps) == 1
                        else _simplify_outward(shapely.union_all(steps)))
            prefixes, reach = [], None
            for step in steps[:-1]:
                grown = shapely.buffer(step, PREFIX_MARGIN, join_style="bevel")
                reach = grown if reach is None else shapely.union(reach, grown)
                prefixes.append(shapely.intersection(corridor, reach))
            self._cache[key] = prefixes + [corridor]
        return list(self._cache[key])

    def corridor(self, footprint: Footprint) -> Polygon:
        """Union of the step corridors: everything the footprint touches from t = 0 to N dt."""
        return self.prefix_corridors(footprint)[-1]

    def __repr__(self) -> str:
        label = f"{self.name!r}, " if self.name else ""
        return (f"Trajectory({label}N={self.n_steps}, dt={self.dt}, "
                f"progress={self.progress:.1f} m{', braking' if self.braking else ''})")


def heading_change(h0, h1):
    """Signed turn from heading ``h0`` to ``h1`` the shorter way round, in [-π, π) radians.

    Headings are angles modulo 2π: 3.1 -> -3.1 rad is a turn of +0.083 rad, not -6.2 rad.
    """
    d = np.asarray(h1, dtype=float) - np.asarray(h0, dtype=float)
    # A change already inside [-π, π) is returned as it is: the wrap's arithmetic would move it
    # by an ulp, and corridors built from it would then differ at the vertex level.
    return np.where((d >= -np.pi) & (d < np.pi), d, (d + np.pi) % (2 * np.pi) - np.pi)


def _interpolate_step(p0: np.ndarray, p1: np.ndarray, fractions: np.ndarray) -> np.ndarray:
    """Poses along a constant-curvature arc from p0 to p1 (heading linear in the fraction).

    The heading change is unwrapped (:func:`heading_change`): a step never turns by π or more,
    so poses logged with headings wrapped at ±π sweep the same corridor as unwrapped ones.
    """
    dtheta = float(heading_change(p0[2], p1[2]))
    chord = p1[:2] - p0[:2]
    c = np.hypot(*chord)
    half = dtheta / 2
    # The chord of a constant-curvature arc at fraction f has direction start + f*dtheta/2 and
    # length s * sin(f*half)/half; anchoring the final chord at p1 fixes start and s.
    start = np.arctan2(chord[1], chord[0]) - half if c > 0 else p0[2]
    if abs(half) < 1e-9:
        lengths = fractions * c
    else:
        s = c * half / np.sin(half)
        lengths = s * np.sin(fractions * half) / half
    direction = start + fractions * half
    x = p0[0] + lengths * np.cos(direction)
    y = p0[1] + lengths * np.sin(direction)
    return np.stack([x, y, p0[2] + fractions * dtheta], axis=1)


def _sweep(p0, p1, footprint: Footprint) -> Polygon:
    poses = _interpolate_step(p0, p1, np.linspace(0.0, 1.0, SWEEP_SUBSTEPS + 1))
    corners = footprint.corners(poses)  # (S+1, 4, 2)
    pairs = np.concatenate([corners[:-1], corners[1:]], axis=1)  # (S, 8, 2)
    hulls = shapely.convex_hull(shapely.multipoints(pairs))
    return _simplify_outward(shapely.union_all(hulls))


def _simplify_outward(polygon):
    """Fewer vertices, still a superset.

    First a closing (grow, then shrink, by ``NOTCH_WIDTH``/2 with mitred corners) fills the
    hairline notches left where the outlines of overlapping hulls cross; it only adds area.
    Then Douglas-Peucker moves the boundary by about the tolerance, and growing by the
    tolerance (mitred corners) restores containment; where GEOS's topology-preserving
    simplification has moved a vertex farther, the growth is by that distance.
    """
    half = NOTCH_WIDTH / 2
    closed = shapely.buffer(shapely.buffer(polygon, half, join_style="mitre", mitre_limit=50.0),
                            -half, join_style="mitre", mitre_limit=50.0)
    if not closed.covers(polygon):
        closed = shapely.union(closed, polygon)
    polygon = closed
    simplified = shapely.simplify(polygon, CORRIDOR_TOLERANCE, preserve_topology=True)
    # Dropping collinear vertices moves nothing; then a nanometre of growth (for floating
    # point) is enough and repeated simplification does not inflate the corridor.
    snug = shapely.buffer(simplified, 1e-9, join_style="mitre")
    if snug.covers(polygon):
        return snug
    grown = shapely.buffer(simplified, CORRIDOR_TOLERANCE, join_style="mitre")
    if grown.covers(polygon):
        return grown
    vertices = shapely.points(shapely.get_coordinates(polygon))
    reach = float(np.max(shapely.distance(simplified, vertices)))
    return shapely.buffer(simplified, reach + 1e-9, join_style="mitre")


# ---------------------------------------------------------------------------------------------
def constant_turn_poses(speed: float, turn_rate: float, steps: int, dt: float,
                        start=(0.0, 0.0, 0.0)) -> np.ndarray:
    """Poses of constant speed and constant heading change per step (CTRV), (steps + 1, 3).

    ``turn_rate`` is in radians per step, as in the method paper's trajectory set.
    """
    poses = np.zeros((steps + 1, 3))
    poses[0] = start
    s = speed * dt
    for k in range(steps):
        x, y, th = poses[k]
        if abs(turn_rate) < 1e-12:
            poses[k + 1] = (x + s * np.cos(th), y + s * np.sin(th), th)
        else:
            r = s / turn_rate
            th1 = th + turn_rate
            poses[k + 1] = (x + r * (np.sin(th1) - np.sin(th)), y - r * (np.cos(th1) - np.cos(th)),
                            th1)
    return poses


def braking_distances(speed, deceleration, times) -> np.ndarray:
    """Distance travelled at each time when braking at constant deceleration to a stop.

    ``s(t) = v tc - a tc² / 2`` with ``tc = min(t, v / a)``: the ego slows down until it stands
    and then stays. This is the one braking law of the package; every planner's fallback uses it
    (along its own path).

    Parameters
    ----------
    speed : float
        Initial speed v, m/s, >= 0. The trajectories here drive forward (the candidate sets'
        speeds are >= 0, as is the speed planner's initial speed), so a negative (reversing)
        speed is refused: braking it "forward" would start away from the ego, and mirroring it
        backwards would claim a corridor behind the ego that no other candidate models.
    deceleration : float
        a > 0, m/s².
    times : array_like
        Times >= 0, seconds.

    Returns
    -------
    ndarray
        Distance along the heading at each time (same shape as ``times``), non-decreasing in
        time, 0 at t = 0 and at most ``v² / (2a)``.

    Raises
    ------
    TypeError
        For a non-numeric speed or deceleration.
    ValueError
        For a negative or non-finite speed, a deceleration <= 0, or negative or non-finite
        times.
    """
    v = positive(speed, "speed", allow_zero=True)
    a = positive(deceleration, "deceleration")
    t = np.asarray(times, dtype=float)
    if not np.all(np.isfinite(t)) or np.any(t < 0):
        raise ValueError(f"times must be finite and >= 0, got {t}")
    tc = np.minimum(t, v / a)
    # Written as tc (v - a tc / 2): both factors are >= 0 for tc <= v / a, so s >= 0 exactly.
    return tc * (v - 0.5 * a * tc)


def braking_poses(speed, deceleration, steps, dt, start=(0.0, 0.0, 0.0)) -> np.ndarray:
    """Straight-line poses (steps + 1, 3) braking from ``speed`` at ``deceleration`` to a stop.

    The ego keeps the heading of ``start`` (default the origin, heading +x); pose 0 is
    ``start``. See :func:`braking_distances` for the law and why negative speeds are refused.
    """
    steps = integer(steps, "steps", minimum=1)
    dt = positive(dt, "dt")
    start = np.asarray(start, dtype=float)
    if start.shape != (3,) or not np.all(np.isfinite(start)):
        raise ValueError(f"start must be a finite pose (x, y, heading), got {start}")

    v = positive(speed, "speed", allow_zero=True)
    a = positive(deceleration, "deceleration")
    return straight_braking_poses(start, v, a, steps, dt)


#: The method paper's per-step turn rates: -0.3 to 0.3 rad in steps of 0.025 (25 values).
PAPER_TURN_RATES = tuple(np.round(np.arange(-12, 13) * 0.025, 10))


def trajectory_set(speeds=(10.0,), turn_rates=PAPER_TURN_RATES, steps: int = 4,
                   dt: float = 0.5, *, initial_speed: float | None = None,
                   braking_deceleration: float = 6.0) -> list[Trajectory]:
    """Constant-turn-rate trajectories for every (speed, turn rate), plus a braking one.

    Parameters
    ----------
    speeds : sequence of float
        Constant speeds, m/s (>= 0).
    turn_rates : sequence of float
        Heading change per step, radians.
    steps : int, default=4
    dt : float, default=0.5
    initial_speed : float, optional
        Speed the braking trajectory starts from, >= 0 (default: the largest speed).
    braking_deceleration : float, default=6.0
        m/s², a firm but not emergency-limit stop.

    Returns
    -------
    list of Trajectory
        The constant-turn trajectories in order of speed then turn rate, and last the braking
        trajectory (``braking=True``).
    """
    speeds = np.atleast_1d(np.asarray(speeds, dtype=float))
    turn_rates = np.atleast_1d(np.asarray(turn_rates, dtype=float))
    if speeds.size == 0 or np.any(~np.isfinite(speeds)) or np.any(speeds < 0):
        raise ValueError(f"speeds must be a non-empty set of finite values >= 0, got {speeds}")
    if turn_rates.size == 0 or np.any(~np.isfinite(turn_rates)):
        raise ValueError(f"turn_rates must be a non-empty set of finite values, got {turn_rates}")
    steps = integer(steps, "steps", minimum=1)
    dt = positive(dt, "dt")
    braking_deceleration = positive(braking_deceleration, "braking_deceleration")
    out = [
        Trajectory(constant_turn_poses(v, w, steps, dt), dt, name=f"v={v:g} w={w:+.3f}")
        for v in speeds
        for w in turn_rates
    ]
    v0 = (float(speeds.max()) if initial_speed is None
          else positive(initial_speed, "initial_speed", allow_zero=True))
    out.append(Trajectory(braking_poses(v0, braking_deceleration, steps, dt), dt,
                          name="braking", braking=True))
    return out


def paper_trajectories(include_braking: bool = True) -> list[Trajectory]:
    """The method paper's 25 trajectories (4 steps of 0.5 s at 10 m/s, turn rates
    -0.3..0.3 rad per step in steps of 0.025, mirrored about the x axis), plus a braking one."""
    out = trajectory_set((10.0,), PAPER_TURN_RATES, steps=4, dt=0.5)
    return out if include_braking else out[:-1]
