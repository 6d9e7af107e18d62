"""The reference path the optimising planners follow, and the checks of their common inputs.

Both :func:`calperun_plan.speed.optimize_speed` and :func:`calperun_plan.mpc.plan_mpc` follow a
path densely sampled by arc length (:class:`ReferencePath`), plan N steps of the perception's
``dt`` (:func:`check_horizon`, :func:`check_dt`), start from a speed the limits can bring under
control within the horizon (:func:`check_initial_speed`), and are reached through the planner
registry with the same defaults (:func:`registry_path`, :func:`undetected_for_bound`).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
from scipy.spatial import cKDTree

from calperun_plan.cache import BoundedCache
from calperun_plan.conformal import check_guarantee
from calperun_plan.risk import check_bound, check_timing
from calperun_plan.trajectories import Trajectory, heading_change
from perception.validation import integer, positive


class ReferencePath:
    """A path densely sampled by arc length, extended straight at both ends.

    Between consecutive poses the path follows the constant-curvature arc through both
    positions whose heading turns by the poses' heading difference (the arcs the trajectory
    corridors sweep). Zero-length steps are dropped.

    Parameters
    ----------
    poses : array_like of shape (M, 3)
        (x, y, heading); ``M >= 1``. The arc length origin is the first pose.
    length : float
        Arc length the path must reach ahead of the first pose (extended straight along the
        last heading if the poses end earlier).
    spacing : float
        Largest distance between samples.
    back : float
        Straight extension behind the first pose.

    Attributes
    ----------
    s : ndarray (M,)
        Arc length of each sample (negative behind the first pose).
    xy : ndarray (M, 2)
    heading : ndarray (M,)
        Unwrapped tangent direction.
    """

    def __init__(self, poses, length: float, spacing: float = 0.2, back: float = 10.0):
        poses = np.asarray(poses, dtype=float)
        if poses.ndim != 2 or poses.shape[1] != 3 or len(poses) < 1:
            raise ValueError(f"path must have shape (M, 3), got {poses.shape}")
        if not np.all(np.isfinite(poses)):
            raise ValueError("path contains NaN or infinite values")
        xy, heading = [poses[0, :2]], [poses[0, 2]]
        for p0, p1 in zip(poses[:-1], poses[1:]):
            chord = p1[:2] - p0[:2]
            c = float(np.hypot(*chord))
            if c < 1e-9:
                continue
            half = 0.5 * float(heading_change(p0[2], p1[2]))  # the shorter way round
            arc = c if abs(half) < 1e-9 else c * half / np.sin(half)
            n = max(int(np.ceil(arc / spacing)), 1)
            f = np.arange(1, n + 1) / n
            start = np.arctan2(chord[1], chord[0]) - half
            if abs(half) < 1e-9:
                lengths = f * c
            else:
                lengths = arc * np.sin(f * half) / half
            direction = start + f * half
            xy.extend(np.stack([p0[0] + lengths * np.cos(direction),
                                p0[1] + lengths * np.sin(direction)], axis=1))
            heading.extend(start + 2 * f * half)
            if len(heading) == n + 1:  # first real step fixes the first pose's tangent
                heading[0] = start
        xy = np.array(xy, dtype=float)
        heading = np.unwrap(np.array(heading, dtype=float))
        s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))])
        if s[-1] < length:
            extra = length - s[-1] + spacing
            n = int(np.ceil(extra / spacing))
            d = np.arange(1, n + 1) * (extra / n)
            h = heading[-1]
            xy = np.vstack([xy, xy[-1] + d[:, None] * [np.cos(h), np.sin(h)]])
            heading = np.concatenate([heading, np.full(n, h)])
            s = np.concatenate([s, s[-1] + d])
        n = max(int(np.ceil(back / spacing)), 1)
        d = np.arange(n, 0, -1) * (back / n)
        h0 = heading[0]
        self.xy = np.vstack([xy[0] - d[:, None] * [np.cos(h0), np.sin(h0)], xy])
        self.heading = np.concatenate([np.full(n, h0), heading])
        self.s = np.concatenate([-d, s])
        seg = np.diff(self.s)
        self.curvature = np.abs(np.diff(self.heading)) / seg  # per segment
        self._ab = np.diff(self.xy, axis=0)
        self._len2 = np.maximum(np.einsum("ij,ij->i", self._ab, self._ab), 1e-300)
        self._max_seg = float(np.sqrt(self._len2.max()))
        self._tree = cKDTree(self.xy)

    @property
    def length(self) -> float:
        """Arc length ahead of the first pose."""
        return float(self.s[-1])

    def pose(self, s) -> np.ndarray:
        """Poses (x, y, heading) at arc lengths ``s`` (linear between samples)."""
        s = np.atleast_1d(np.asarray(s, dtype=float))
        return np.stack([np.interp(s, self.s, self.xy[:, 0]), np.interp(s, self.s, self.xy[:, 1]),
                         np.interp(s, self.s, self.heading)], axis=1)

    def max_curvature(self, s0, s1) -> np.ndarray:
        """Largest curvature of the segments meeting ``[s0, s1]`` (elementwise)."""
        s0 = np.atleast_1d(np.asarray(s0, dtype=float))
        s1 = np.atleast_1d(np.asarray(s1, dtype=float))
        # Segment j spans [s[j], s[j+1]]; it meets [a, b] iff s[j+1] >= a and s[j] <= b.
        lo = np.searchsorted(self.s[1:], s0, side="left")
        hi = np.searchsorted(self.s[:-1], s1, side="right")
        out = np.zeros(len(s0))
        for i in np.flatnonzero(hi > lo):
            out[i] = self.curvature[lo[i]:hi[i]].max()
        return out

    def project(self, points):
        """Closest point on the sampled path of each point.

        Exact: the nearest samples (a k-d tree) give a candidate segment and an upper bound on
        the distance; only points whose bound does not rule out the other segments are checked
        against every segment.

        Returns
        -------
        xi : ndarray (K,)
            Arc length of the closest point.
        q : ndarray (K, 2)
            The closest point.
        tangent, normal : ndarray (K, 2)
            Unit tangent and left normal of the segment it lies on.
        """
        p = np.asarray(points, dtype=float).reshape(-1, 2)
        a, ab, len2 = self.xy[:-1], self._ab, self._len2
        k = min(8, len(self.xy))
        dist, idx = self._tree.query(p, k=k)
        dist, idx = dist.reshape(len(p), k), idx.reshape(len(p), k)
        # Candidate segments: those ending at one of the k nearest samples.
        cand = np.concatenate([idx - 1, idx], axis=1).clip(0, len(a) - 1)
        j, best = self._closest(p, cand)
        # A segment not among the candidates has both ends at least the k-th nearest sample's
        # distance r away, so its points are at least sqrt(r² - (longest segment / 2)²) away.
        floor = np.sqrt(np.maximum(dist[:, -1] ** 2 - 0.25 * self._max_seg**2, 0.0))
        unsure = floor <= best
        if k < len(self.xy) and unsure.any():
            rows = np.flatnonzero(unsure)
            full = np.broadcast_to(np.arange(len(a)), (len(rows), len(a)))
            j[rows], _ = self._closest(p[rows], full)
        f = np.clip(np.einsum("ij,ij->i", p - a[j], ab[j]) / len2[j], 0.0, 1.0)
        q = a[j] + f[:, None] * ab[j]
        seg = np.sqrt(len2[j])
        tangent = ab[j] / seg[:, None]
        normal = np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)
        xi = self.s[j] + f * seg
        return xi, q, tangent, normal

    def _closest(self, p, cand):
        """Among candidate segments (K, C), the closest to each point and its distance."""
        a, ab, len2 = self.xy[:-1][cand], self._ab[cand], self._len2[cand]
        f = np.clip(np.einsum("kcd,kcd->kc", p[:, None, :] - a, ab) / len2, 0.0, 1.0)
        d2 = np.sum((p[:, None, :] - a - f[..., None] * ab) ** 2, axis=-1)
        pick = np.argmin(d2, axis=1)
        rows = np.arange(len(p))
        return cand[rows, pick].copy(), np.sqrt(d2[rows, pick])


_PATHS = BoundedCache(16)


def reference_path(poses, length: float, spacing: float = 0.2,
                   back: float = 10.0) -> ReferencePath:
    """:class:`ReferencePath` of ``poses``, reused across calls along the same path.

    The length is rounded up to a multiple of 10 m (the straight extension beyond what a call
    needs changes nothing it computes), so that successive frames share one path.
    """
    poses = np.asarray(poses, dtype=float)
    length = 10.0 * np.ceil(length / 10.0 + 1e-9)
    key = (poses.shape, np.round(poses, 12).tobytes(), float(length), float(spacing),
           float(back))
    return _PATHS.get(key, lambda: ReferencePath(poses, length, spacing, back))


# ---------------------------------------------------------------------------------------------
def path_poses(path, name: str = "path") -> tuple[np.ndarray, float | None, int | None]:
    """Poses of a path given as a :class:`Trajectory` or an (M, 3) array.

    Returns the poses, the default initial speed (the trajectory's first step speed; None for
    an array) and the trajectory's number of steps (None for an array).
    """
    if isinstance(path, Trajectory):
        return path.poses, float(path.step_lengths[0] / path.dt), path.n_steps
    if isinstance(path, str | bytes) or path is None:
        raise TypeError(f"{name} must be a Trajectory or an (M, 3) array of poses, got "
                        f"{type(path).__name__}")
    try:
        poses = np.asarray(path, dtype=float)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"{name} must be a Trajectory or an (M, 3) array of poses") from exc
    if poses.ndim != 2 or poses.shape[1] != 3 or len(poses) < 1:
        raise ValueError(f"{name} must be a Trajectory or an (M, 3) array of poses, got shape "
                         f"{poses.shape}")
    if not np.all(np.isfinite(poses)):
        raise ValueError(f"{name} contains NaN or infinite values")
    return poses, None, None


def check_horizon(horizon, perception, path_steps: int | None) -> int:
    """The number of steps N: ``horizon``, else the perception's predictions, else the path's.
    """
    if horizon is None:
        horizon = perception.n_timesteps - 1
        if horizon < 1:
            if path_steps is None:
                raise ValueError("horizon is required when the perception has one timestep "
                                 "and the path is a pose array")
            horizon = path_steps
    return integer(horizon, "horizon", minimum=1)


def check_dt(dt, perception, n_steps: int) -> float:
    """``dt`` (default: the perception's), which must equal ``perception.dt``: step k is
    compared with the perception's timestep k (:func:`calperun_plan.risk.check_timing`)."""
    dt = float(perception.dt) if dt is None else positive(dt, "dt")
    check_timing(perception, n_steps, dt, "union")
    return dt


def check_initial_speed(speed, name: str, limit: float, deceleration: float, n_steps: int,
                        dt: float) -> float:
    """A current speed >= 0 from which braking at ``deceleration`` reaches the speed ``limit``
    within the horizon.

    A plan must start from the given state, so an ego above the limit brakes until it is under
    it; a speed the horizon cannot bring under the limit is refused (it would also make the
    geometry the planners build grow with the speed instead of the horizon).
    """
    v = positive(speed, name, allow_zero=True)
    top = limit + deceleration * n_steps * dt
    if v > top:
        raise ValueError(f"{name} ({v:g} m/s) is above what braking at {deceleration:g} m/s² "
                         f"brings under the speed limit ({limit:g} m/s) within the horizon "
                         f"(at most {top:g} m/s)")
    return v


def speed_bounds(v0: float, limits, deceleration: float, times) -> np.ndarray:
    """Upper speed bound at ``times`` (s): the limits, raised where an ego starting above
    them cannot yet be under them braking at ``deceleration``."""
    return np.maximum(limits, v0 - deceleration * np.asarray(times, dtype=float))


# ---------------------------------------------------------------------------------------------
def straightest(candidates) -> Trajectory:
    """The non-braking candidate whose heading changes least (the lane), for planners that
    follow one path of a candidate set."""
    pool = [t for t in candidates.trajectories if not t.braking] or list(candidates.trajectories)
    return min(pool, key=lambda t: (abs(float(t.poses[-1, 2] - t.poses[0, 2])), -t.progress))


def registry_path(perception, candidates=None, path=None) -> tuple[Trajectory, int | None]:
    """The path a registry planner follows and its horizon.

    ``path`` if given, else the :func:`straightest` of ``candidates``, else a straight 10 m/s
    path over the perception's timesteps; the horizon is the candidates' number of steps
    (None without candidates: the planner takes the path's).
    """
    horizon = None
    if candidates is not None:
        horizon = candidates.n_steps
        if path is None:
            path = straightest(candidates)
    if path is None:
        dt = perception.dt
        n = max(perception.n_timesteps - 1, 1)
        path = Trajectory(np.column_stack([10.0 * dt * np.arange(n + 1), np.zeros((n + 1, 2))]),
                          dt)
    return path, horizon


def undetected_for_bound(settings, bound: str):
    """``settings`` with the undetected-object charge a registry ``bound`` asks for: "boole"
    (time-indexed events) turns the static charge into the per-step one."""
    if check_bound(bound) == "boole" and settings.undetected == "static":
        return replace(settings, undetected="per_step")
    return settings


def guaranteed_budget(guarantee, risk_budget: float, bound: str, planner: str):
    """The budget an optimiser plans under: ``risk_budget`` itself without a guarantee, else
    the internal budget a fitted :class:`calperun_plan.conformal.RiskGuarantee` certifies for
    it (None when it certifies none: the optimiser then brakes), with the reason.

    ``bound`` is the optimiser's undetected-object charge in the select planner's terms
    ("union" for static, "boole" for per step), checked against the guarantee's metadata, as
    is ``planner`` where the metadata records one.
    """
    if guarantee is None:
        return risk_budget, None

    g = check_guarantee(guarantee, None, bound)
    fitted = g.metadata.get("planner", planner)
    if fitted != planner:
        raise ValueError(f"guarantee was fitted for planner {fitted!r}, not {planner!r}")
    return g.internal_budget(risk_budget)
