"""Convex speed profile along a fixed path under a chance constraint (cvxpy + clarabel).

:func:`optimize_speed` chooses the ego's arc positions ``s_1 .. s_N`` along a reference path to
maximise progress (and comfort) under kinematic limits and

    P(collision with any object, detected or not, in steps 1..N) <= risk_budget.

**Reduction to a convex program.** Boole's inequality splits the collision probability into
*events* (see :mod:`calperun_plan.chance`): for every detected object and step, a halfspace of
the object's location Gaussian that contains the ego footprint (grown by the object's radius)
wherever the ego can be; events of one tracked object with the same direction in its standard
normal coordinates are nested and count once. Each object-step gets one of these halfspaces:

* ``ahead``: ``d'(x - m) <= G(s_k)``, where ``d`` is the path's tangent ``t`` at the object's
  projection on the path (or ``t`` rotated by up to ±75°, whichever lets the ego get farthest;
  see ``_ahead_directions``), and ``G(s)`` the farthest any point of the grown footprint gets
  along ``d`` while the ego drives from 0 to ``s`` (computed exactly from the footprint's
  corners on a fine grid of the path, so the halfspace contains every footprint up to ``s``
  on any path). Its chance constraint is ``G(s_k) + sigma_d y <= 0`` with risk ``p * Q(y)``:
  the tightening ``y`` is a decision variable, so the optimiser allocates risk over objects
  and steps. On a straight path with ``d = t``, ``G(s) = s - mu_proj + L/2 + r`` and the
  constraint reads ``s_k <= mu_proj - L/2 - r - sigma_proj y``.
* constant events that do not depend on the speed profile, charged to the budget as fixed
  risk: ``lateral`` (the object is beside the swept tube: a slab of +-6.5 sd along ``t``
  and the ego's largest extent towards the object within it), ``behind`` (behind every
  footprint the ego can reach), ``out_of_reach`` (beyond the farthest reachable footprint), and
  ``ignored`` (charged its whole presence probability). Constant events are admitted cheapest
  first while together they cost at most ``clear_fraction`` of the budget; every other
  object-step gets an ``ahead`` constraint. Objects of low presence are also tried *ignored*
  as a whole (a second solve, the plan with more progress is kept): an object whose presence
  is below the risk it would otherwise need is ignored only through the allocation.
* ``terminal_braking``: the last step's ahead constraints also hold at the point where the
  ego would stop braking at the deceleration limit (a constraint, not part of the claim).

Convexity: ``Q`` is convex and decreasing for ``y >= 0``, and the risks enter through the convex,
conservative piecewise-linear bound :class:`~calperun_plan.chance.TailBound` (chords above
``Q``), with ``0 <= y <= y_max``. ``G`` (on curved paths) and the undetected-object risk of the
corridor are monotone functions of arc length known on a grid; they enter through convex
majorants anchored at the current solution (:func:`~calperun_plan.chance.anchored_majorant`),
re-anchored a few times (majorisation-minimisation, which never loses progress). On a straight
path ``G`` is linear and one solve suffices.

Undetected objects: ``settings.undetected = "static"`` charges ``p_uo`` of the corridor swept up
to ``s_N`` at timestep 0 (exact for a static field of undetected objects, such as
:class:`perception.sampling.PoissonUndetected`); ``"per_step"`` charges, for each step k,
``p_uo`` of the corridor swept up to ``s_k`` at timestep k (a Boole bound for time-varying
undetected mass). The corridor risk is precomputed at stopping points every
``undetected_spacing`` metres; between them it is bounded by the value at the next point.

After solving, the claimed risk is re-evaluated exactly for the chosen profile (true ``Q``, true
``G``, the undetected risk of the plan's own corridor). If it exceeds the budget (or the solver
fails, or the budget cannot be met), the plan is a braking profile along the path with
``status="fallback"`` and the risk it carries.

Horizon and timing: step k is compared with the perception's timestep k, so ``dt`` must equal
``perception.dt``; for steps beyond the perception's last timestep the last prediction is held
(``plan.info["held_steps"]`` lists them). The path is extended straight beyond its last pose
(and behind its first) so that the profile is never capped by the path's length.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import cvxpy as cp
import numpy as np
import shapely
from scipy import sparse
from shapely.geometry import LineString

from calperun_plan.chance import (
    TailBound,
    anchored_majorant,
    check_budget,
    direction_key,
    inverse_tail,
    object_steps,
    tail,
    unit_label,
    z_direction,
)
from calperun_plan.plan import Plan, Risk
from calperun_plan.risk import check_bound
from calperun_plan.trajectories import Footprint, Trajectory
from perception.regions import RegionSet
from perception.validation import positive

UNDETECTED_MODES = ("static", "per_step")
#: Constant events, in the order they are preferred at equal cost.
CONSTANT_MODES = ("out_of_reach", "lateral", "behind", "ignored")


@dataclass(frozen=True)
class SpeedLimits:
    """Kinematic limits of the speed profile.

    Parameters
    ----------
    speed : float, default=10.0
        Speed limit, m/s.
    acceleration : float, default=2.5
        Largest acceleration, m/s².
    deceleration : float, default=6.0
        Largest braking deceleration (positive), m/s²; also the fallback's.

    The profile's speeds are step means, ``v_k = (s_k - s_{k-1}) / dt``; accelerations are
    their differences over dt (over dt / 2 from the current speed to the first step's mean).
    jerk : float or None, default=15.0
        Largest change of acceleration between steps, m/s³ (None: unlimited). The first step's
        acceleration is not tied to the (unknown) current one.
    lateral_acceleration : float, default=3.0
        ``v² κ`` limit, m/s². Applied with the largest curvature of the stretch of path the
        ego can reach during the step (conservative and convex).
    """

    speed: float = 10.0
    acceleration: float = 2.5
    deceleration: float = 6.0
    jerk: float | None = 15.0
    lateral_acceleration: float = 3.0

    def __post_init__(self):
        for name in ("speed", "acceleration", "deceleration", "lateral_acceleration"):
            positive(getattr(self, name), f"limits.{name}")
        if self.jerk is not None:
            positive(self.jerk, "limits.jerk")


@dataclass(frozen=True)
class SpeedSettings:
    """How :func:`optimize_speed` builds and solves its program.

    Parameters
    ----------
    footprint : Footprint
        Ego footprint (default 4.5 × 2.0 m), centred on the pose.
    undetected : {"static", "per_step"}, default="static"
        How undetected objects are charged (see the module docstring).
    clear_fraction : float, default=0.1
        Share of the budget that constant events (objects beside, behind or out of reach of
        the path, or ignored) may take in total.
    ignore_fraction : float, default=0.5
        Constrained objects whose presence probabilities add up to at most this share of the
        budget (lowest first) are also tried *ignored*, charged their whole presence; the plan
        with more progress is kept (one more solve when there are such objects).
    tail : TailBound
        Piecewise-linear bound of the Gaussian tail (breakpoints, largest tightening).
    path_spacing : float, default=0.2
        Grid spacing along the path, metres (footprint geometry, projections).
    undetected_spacing : float, default=1.0
        Spacing of the stopping points at which the corridor's undetected risk is computed,
        widened so that there are at most ``undetected_points`` of them. The bound between
        stopping points costs up to about two spacings of progress when undetected objects
        are what stops the ego.
    undetected_points : int, default=60
    slab_sigmas : float, default=6.5
        Half-width, in standard deviations along the path, of the slab used by ``lateral``
        events (its two tails cost ``2 Q(6.5) = 8e-11``).
    progress_weight : float, default=0.1
        Reward of the mean position over steps, relative to the final position's.
    acceleration_weight, jerk_weight : float
        Comfort penalties on the sum of squared accelerations and jerks (times dt).
    max_iterations : int, default=4
        Majorisation-minimisation passes (re-anchoring the majorants at the solution).
    terminal_braking : bool, default=True
        The last step's ahead constraints also hold where the ego would stop braking at the
        deceleration limit from its final speed, so that the plan does not end in a state
        from which a collision just after the horizon is unavoidable. This is a constraint
        only; the claimed risk covers steps 1..N.
    solver_tolerance : float, default=1e-8
        Clarabel's gap and feasibility tolerances.
    solver_max_iter : int, default=200
    """

    footprint: Footprint = field(default_factory=Footprint)
    undetected: str = "static"
    clear_fraction: float = 0.1
    ignore_fraction: float = 0.5
    tail: TailBound = field(default_factory=TailBound)
    path_spacing: float = 0.2
    undetected_spacing: float = 1.0
    undetected_points: int = 60
    slab_sigmas: float = 6.5
    progress_weight: float = 0.1
    acceleration_weight: float = 0.01
    jerk_weight: float = 0.001
    max_iterations: int = 4
    terminal_braking: bool = True
    solver_tolerance: float = 1e-8
    solver_max_iter: int = 200

    def __post_init__(self):
        if not isinstance(self.footprint, Footprint):
            raise ValueError("settings.footprint must be a Footprint")
        if self.undetected not in UNDETECTED_MODES:
            raise ValueError(f"settings.undetected must be one of {UNDETECTED_MODES}, "
                             f"got {self.undetected!r}")
        for name in ("clear_fraction", "ignore_fraction"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and np.isfinite(v) and 0 <= v < 1):
                raise ValueError(f"settings.{name} must lie in [0, 1), got {v!r}")
        if not isinstance(self.tail, TailBound):
            raise ValueError("settings.tail must be a TailBound")
        if not isinstance(self.terminal_braking, bool):
            raise ValueError("settings.terminal_braking must be a bool")
        for name in ("path_spacing", "undetected_spacing", "slab_sigmas", "solver_tolerance"):
            positive(getattr(self, name), f"settings.{name}")
        for name in ("progress_weight", "acceleration_weight", "jerk_weight"):
            positive(getattr(self, name), f"settings.{name}", allow_zero=True)
        for name in ("max_iterations", "solver_max_iter", "undetected_points"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"settings.{name} must be a positive integer, got {v!r}")


# ---------------------------------------------------------------------------------------------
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
            half = 0.5 * (p1[2] - p0[2])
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
        s0, s1 = np.atleast_1d(s0), np.atleast_1d(s1)
        out = np.zeros(len(s0))
        for i, (a, b) in enumerate(zip(s0, s1)):
            m = (self.s[1:] >= a) & (self.s[:-1] <= b)
            out[i] = self.curvature[m].max() if m.any() else 0.0
        return out

    def project(self, points):
        """Closest point on the sampled path of each point.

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
        a, b = self.xy[:-1], self.xy[1:]
        ab = b - a
        len2 = np.einsum("ij,ij->i", ab, ab)
        f = np.clip(np.einsum("kij,ij->ki", p[:, None, :] - a[None], ab) / len2, 0.0, 1.0)
        closest = a[None] + f[..., None] * ab[None]
        d2 = np.sum((p[:, None, :] - closest) ** 2, axis=-1)
        j = np.argmin(d2, axis=1)
        rows = np.arange(len(p))
        q = closest[rows, j]
        tangent = ab[j] / np.sqrt(len2[j])[:, None]
        normal = np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)
        xi = self.s[j] + f[rows, j] * np.sqrt(len2[j])
        return xi, q, tangent, normal


# ---------------------------------------------------------------------------------------------
@dataclass
class _Pair:
    """One object at one step, with the functions its events need."""

    unit: object
    step: int
    presence: float
    mode: str = "ahead"
    candidate: str = "ahead"  # cheapest constant event, before admission
    terms: list = field(default_factory=list)  # constant mode: [(key, c)], risk Q(c) each
    const_cost: float = np.inf
    obj: object = None  # the ObjectStep
    tangent: np.ndarray | None = None  # path tangent at the object's projection
    direction: np.ndarray | None = None  # ahead mode: the halfspace's direction d
    # ahead mode: collision ⊆ {u'z >= c(s)}, c(s) = (offset - G(s)) / sigma
    sigma: float = 1.0
    offset: float = 0.0
    ahead_key: tuple = ()
    g_grid: np.ndarray | None = None  # G on the profile grid (running max, margin included)


class _Frame:
    """Everything about one planning problem that does not depend on the speed profile."""

    def __init__(self, perception, path_poses, n_steps, dt, v0, limits: SpeedLimits,
                 settings: SpeedSettings, budget):
        self.n, self.dt, self.v0 = n_steps, dt, v0
        self.limits, self.settings, self.budget = limits, settings, budget
        fp = settings.footprint
        h = settings.path_spacing
        # Reachable arc range per step (speed limit only, then with the curvature limit).
        smin, smax = self._reach(np.full(n_steps, limits.speed))
        braking = limits.speed**2 / (2 * limits.deceleration)
        self.path = ReferencePath(path_poses, smax[-1] + braking + 2 * fp.length + 2 * h, h,
                                  back=fp.length + 10.0)
        start = np.concatenate([[0.0], smin[:-1]])
        kappa = self.path.max_curvature(start, smax)
        with np.errstate(divide="ignore"):
            vlat = np.sqrt(limits.lateral_acceleration / kappa)
        self.vlim = np.minimum(limits.speed, vlat)
        self.smin, self.smax = self._reach(self.vlim)
        self.reach = float(self.smax[-1])
        # Profile grid [0, reach + braking distance] and the footprint's corners along it.
        top = self.reach + float(self.vlim.max()) ** 2 / (2 * limits.deceleration) + 1.0
        m = max(int(np.ceil(top / h)), 1)
        self.grid = np.linspace(0.0, top, m + 1)
        self.grid_poses = self.path.pose(self.grid)
        self.corners = fp.corners(self.grid_poses)  # (M, 4, 2)
        kmax = float(self.path.curvature.max()) if len(self.path.curvature) else 0.0
        step = self.grid[1] - self.grid[0]
        # Linear interpolation between grid points of a corner's projection errs by at most
        # step² / 8 times its second derivative, below kappa (1 + kappa rho) for a corner at
        # distance rho from the pose.
        self.margin = step**2 / 8 * kmax * (1 + kmax * fp.circumradius) + 1e-9
        self.kmax = kmax
        self.objects, self.held = object_steps(perception, n_steps)
        self.ignorable: set = set()
        self.pairs = self._pairs()
        self.undetected = self._undetected(perception)

    # -- kinematics ------------------------------------------------------------------------
    def _reach(self, vlim):
        dt, lim = self.dt, self.limits
        vmin, vmax = self.v0, self.v0
        smin, smax = np.zeros(self.n), np.zeros(self.n)
        a, b = 0.0, 0.0
        for k in range(self.n):
            h = dt / 2 if k == 0 else dt  # mean speeds: the first is half a step away
            vmax = min(vlim[k], vmax + lim.acceleration * h)
            vmin = max(0.0, vmin - lim.deceleration * h)
            a, b = a + vmin * dt, b + max(vmax, vmin) * dt
            smin[k], smax[k] = a, b
        return smin, smax

    # -- detected objects ------------------------------------------------------------------
    def _pairs(self) -> list[_Pair]:
        objs = self.objects
        if not objs:
            return []
        means = np.stack([o.mean for o in objs])
        _, q, tangent, normal = self.path.project(means)
        eta_all = np.einsum("ij,ij->i", normal, means - q)
        normal = normal * np.where(eta_all < 0, -1.0, 1.0)[:, None]  # towards the object
        slab = self.settings.slab_sigmas
        radii = np.array([o.radius for o in objs])
        # Footprint corners along each object's tangent and normal, for every grid pose:
        # (K, M, 4), relative to the object's projection q.
        along = (np.einsum("mcd,kd->kmc", self.corners, tangent)
                 - np.einsum("kd,kd->k", q, tangent)[:, None, None])
        across = (np.einsum("mcd,kd->kmc", self.corners, normal)
                  - np.einsum("kd,kd->k", q, normal)[:, None, None])
        hi_all = along.max(axis=2) + (radii + self.margin)[:, None]
        lo_all = along.min(axis=2) - (radii + self.margin)[:, None]
        across_max = across.max(axis=2) + (radii + self.margin)[:, None]
        g_all = np.maximum.accumulate(hi_all, axis=1)
        pairs = []
        for i, o in enumerate(objs):
            t, n = tangent[i], normal[i]
            eta = abs(float(eta_all[i]))
            sig_t, u_t = z_direction(o.chol, t)
            sig_n, u_n = z_direction(o.chol, n)
            off_t = float(t @ (o.mean - q[i]))
            hi, lo, g = hi_all[i], lo_all[i], g_all[i]
            kk = o.step - 1
            reach = self.smax[kk]
            if kk == self.n - 1 and self.settings.terminal_braking:
                # The last step's constraints extend to the stop after the horizon.
                reach += self.vlim[kk] ** 2 / (2 * self.limits.deceleration)
            reach_idx = int(np.searchsorted(self.grid, reach - 1e-12))
            reach_idx = min(reach_idx, len(self.grid) - 1)
            p = o.presence
            pair = _Pair(o.unit, o.step, p, obj=o, tangent=t)
            # Constant events; c is the standardised threshold of {u'z >= c}.
            options = {
                "out_of_reach": [(("ahead",) + direction_key(-u_t),
                                  (off_t - g[reach_idx]) / sig_t)],
                "behind": [(("behind",) + direction_key(u_t),
                            (lo[: reach_idx + 1].min() - off_t) / sig_t)],
            }
            a_slab = slab * sig_t
            reachable = slice(0, reach_idx + 1)
            window = (lo[reachable] <= off_t + a_slab) & (hi[reachable] >= off_t - a_slab)
            # Grow the window by one grid point each side: the footprint moves continuously.
            window = np.convolve(window, np.ones(3), mode="same") > 0
            lat_terms = [(("slab-",) + direction_key(-u_t), slab), (("slab+",) + direction_key(u_t),
                                                                    slab)]
            if window.any():
                lmax = across_max[i, : reach_idx + 1][window].max()
                lat_terms.append((("lateral",) + direction_key(-u_n), (eta - lmax) / sig_n))
            options["lateral"] = lat_terms
            best, best_cost = None, np.inf
            for mode in CONSTANT_MODES[:-1]:
                cost = p * float(sum(tail(c) for _, c in options[mode]))
                if cost < best_cost - 1e-300:
                    best, best_cost = mode, cost
            if p <= best_cost:
                best, best_cost = "ignored", p
            options["ignored"] = []
            pair.mode = best
            pair.terms = options[best]
            pair.const_cost = best_cost
            pairs.append(pair)
        self._assign_constant_modes(pairs)
        # An object's out-of-reach events are the ahead events at the step's reach: for an
        # object that has ahead constraints anyway they are usually nested with them (same
        # direction), so they join them rather than being charged on their own.
        constrained = {p.unit for p in pairs if p.mode == "ahead"}
        for p in pairs:
            if p.mode == "out_of_reach" and p.unit in constrained:
                p.mode = "ahead"
        self._ahead_directions(pairs)
        # Objects that may be ignored instead (tried by optimize_speed): constrained ones of
        # low presence, cheapest first, together within ignore_fraction of the budget.
        cap = self.settings.ignore_fraction * self.budget
        pmax: dict = {}
        for p in pairs:
            if p.mode == "ahead":
                pmax[p.unit] = max(pmax.get(p.unit, 0.0), p.presence)
        spent = 0.0
        for unit, pu in sorted(pmax.items(), key=lambda kv: kv[1]):
            if spent + pu <= cap:
                spent += pu
                self.ignorable.add(unit)
        return pairs

    def _ahead_directions(self, pairs):
        """The halfspace direction of each ahead constraint.

        Candidates are the path tangent at the projection of the object's first ahead
        detection rotated by up to ±75°; each object-step keeps the candidate that lets the ego
        get farthest at that step (with the tightening for the whole budget), the unrotated
        tangent on ties. Object-steps of one tracked object that keep the same candidate share
        a direction, so their events stay nested (one risk for all of them when the
        covariances are proportional). Every candidate gives a valid bound.
        """
        units: dict = {}
        for i, p in enumerate(pairs):
            if p.mode == "ahead":
                units.setdefault(p.unit, []).append(i)
        angles = np.deg2rad([0, 15, -15, 30, -30, 45, -45, 60, -60, 75, -75])
        tb = self.settings.tail
        flat = self.corners.reshape(-1, 2)
        for members in units.values():
            t = pairs[members[0]].tangent
            c, s_ = np.cos(angles), np.sin(angles)
            dirs = np.stack([c * t[0] - s_ * t[1], s_ * t[0] + c * t[1]], axis=1)  # (C, 2)
            # Farthest corner along each direction, per grid point, then its running max.
            reach = np.maximum.accumulate((flat @ dirs.T).reshape(len(self.grid), 4, -1)
                                          .max(axis=1), axis=0)  # (M, C)
            for i in members:
                p = pairs[i]
                o = p.obj
                x = min(0.5, self.budget / max(o.presence, 1e-300))
                y = min(float(inverse_tail(x)), tb.y_max)
                best, best_cap = 0, -np.inf
                for j, d in enumerate(dirs):
                    sig, _ = z_direction(o.chol, d)
                    limit = float(d @ o.mean) - o.radius - self.margin - sig * y
                    idx = int(np.searchsorted(reach[:, j], limit, side="right")) - 1
                    cap = min(self.grid[idx] if idx >= 0 else -1.0, self.smax[o.step - 1])
                    if cap > best_cap + 1e-9:
                        best, best_cap = j, cap
                d = dirs[best]
                sig, u = z_direction(o.chol, d)
                # collision ⊆ {d'(x - m) <= G(s)}, G = farthest grown footprint along d.
                p.g_grid = reach[:, best] - float(d @ o.mean) + o.radius + self.margin
                p.sigma, p.offset, p.ahead_key = sig, 0.0, direction_key(-u)
                p.direction = d

    def _assign_constant_modes(self, pairs):
        """Admit constant events, cheapest object-step first, while all admitted events
        together cost at most ``clear_fraction`` of the budget; the rest become ahead
        constraints. Nested events of a group cost what its most expensive member costs, so a
        member adds only the increase of its group's cost."""
        cap = self.settings.clear_fraction * self.budget
        order = sorted((i for i, p in enumerate(pairs) if p.mode != "ahead"),
                       key=lambda i: pairs[i].const_cost)
        for p in pairs:
            p.candidate, p.mode = p.mode, "ahead"
        spent = 0.0
        groups: dict = {}
        for i in order:
            p = pairs[i]
            key = (p.unit, p.candidate, tuple(k for k, _ in p.terms))
            members = groups.get(key, [])
            old = _group_cost([pairs[j] for j in members], p.candidate)
            new = _group_cost([pairs[j] for j in members] + [p], p.candidate)
            if spent + new - old <= cap:
                spent += new - old
                groups[key] = members + [i]
                p.mode = p.candidate

    # -- undetected objects ----------------------------------------------------------------
    def _undetected(self, perception):
        """Undetected risk of the corridor to each stopping point, per charged timestep."""
        n_max = self.settings.undetected_points
        step = max(self.settings.undetected_spacing, (self.reach + 1e-9) / (n_max - 1))
        stops = np.arange(0.0, self.reach + 2 * step, step)
        fp = self.settings.footprint
        if self.settings.undetected == "static":
            timesteps = [0]
        else:
            timesteps = [min(k, perception.n_timesteps - 1) for k in range(1, self.n + 1)]
        # p_uo only grows with the region, so one query of a region around everything the
        # ego can sweep (the path to the last stop, grown by the footprint's circumradius)
        # tells whether there is any undetected mass to charge.
        pts = self.path.pose(np.linspace(0.0, stops[-1], 4 * len(stops)))[:, :2]
        reachable = LineString(pts).buffer(fp.circumradius + 0.1)
        if all(float(perception.undetected(reachable, t)) == 0.0 for t in set(timesteps)):
            return None
        regions, region_set = stop_corridors(self.path.pose(stops), fp)
        values = {}
        for t in sorted(set(timesteps)):
            u = np.asarray(perception.undetected(region_set, t), dtype=float)
            values[t] = np.maximum.accumulate(u)  # nested corridors: monotone up to rounding
        # Between stopping points the risk is at most the next point's: knots shifted by one
        # spacing give a piecewise-linear function above it.
        return {"knots": stops - step, "timesteps": timesteps, "values": values, "step": step,
                "stops": stops, "regions": regions}

    def corridor_to(self, s: float):
        """Area swept from arc length 0 to ``s``: the corridor to the last stopping point
        before ``s`` joined with the sweep from there (both contain the exact sweep)."""
        und, fp = self.undetected, self.settings.footprint
        j = int(np.clip(np.searchsorted(und["stops"], s, side="right") - 1, 0,
                        len(und["stops"]) - 1))
        base = und["regions"][j]
        if s - und["stops"][j] <= 1e-9:
            return base
        step = Trajectory(self.path.pose([und["stops"][j], s]), 1.0).step_corridors(fp)[0]
        return shapely.union(base, step)

    def bounded_undetected(self, s: float, t: int) -> float:
        """The knots' bound on the undetected risk of the corridor to ``s`` at timestep t."""
        und = self.undetected
        return float(np.interp(s, und["knots"], und["values"][t]))


def _group_cost(members, mode) -> float:
    """Risk of the union of nested constant events: p_max times, per term direction, the tail
    of the smallest threshold."""
    if not members:
        return 0.0
    pmax = max(p.presence for p in members)
    if mode == "ignored":
        return pmax
    n_terms = len(members[0].terms)
    cost = pmax * sum(float(tail(min(p.terms[j][1] for p in members))) for j in range(n_terms))
    return min(cost, 1.0)


_CORRIDORS: dict = {}


def stop_corridors(poses: np.ndarray, footprint: Footprint):
    """Corridors swept from the first pose to each pose (the footprint at the first pose
    first), as polygons and as a :class:`perception.RegionSet`.

    Cached on the poses and footprint: successive frames planned along the same path reuse
    the geometry and the RegionSet's dilations by object footprints (the costly part of an
    undetected-object query); only the perception's answer is new.
    """
    key = (np.round(poses, 9).tobytes(), footprint)
    if key not in _CORRIDORS:
        if len(_CORRIDORS) >= 32:
            _CORRIDORS.pop(next(iter(_CORRIDORS)))
        traj = Trajectory(poses, 1.0)
        regions = [footprint.polygon(poses[0])] + traj.prefix_corridors(footprint)
        _CORRIDORS[key] = (regions, RegionSet(regions))
    return _CORRIDORS[key]


def _constant_groups(pairs):
    """Groups of nested constant events: (cost, member indices)."""
    buckets: dict = {}
    for i, p in enumerate(pairs):
        if p.mode == "ahead":
            continue
        key = (p.unit, p.mode, tuple(k for k, _ in p.terms))
        buckets.setdefault(key, []).append(i)
    return [(_group_cost([pairs[i] for i in members], key[1]), members)
            for key, members in buckets.items()]


def _ahead_groups(pairs):
    buckets: dict = {}
    for i, p in enumerate(pairs):
        if p.mode == "ahead":
            buckets.setdefault((p.unit, p.ahead_key), []).append(i)
    return list(buckets.values())


# ---------------------------------------------------------------------------------------------
class _Program:
    """The parametrised convex program (compiled once per size, re-solved with new data).

    Constraint rows have a fixed sparse layout: row ``k * G + g`` holds group g's ahead
    constraint at step k (if it has one there; otherwise the row's coefficients are zero), so
    it touches only ``s_k``, ``y_g`` and the braking distance ``b``. The parameters are
    coefficient vectors on that layout (DPP: compiled once, re-solved by updating them), which
    keeps the solver's matrices as sparse as the problem.
    """

    def __init__(self, n, dt, n_groups, n_und, tail_bound: TailBound):
        self.shape = (n, n_groups, n_und)
        n_rows = n * n_groups
        self.s = cp.Variable(n)
        self.y = cp.Variable(n_groups)
        self.r = cp.Variable(n_groups)
        self.u = cp.Variable(n_und)
        self.b = cp.Variable(nonneg=True)  # braking distance from the last step's speed
        P = {}
        P["v0"] = cp.Parameter()
        P["vlim"] = cp.Parameter(n, nonneg=True)
        P["acc"] = cp.Parameter(nonneg=True)
        P["dec"] = cp.Parameter(nonneg=True)
        P["jerk"] = cp.Parameter(nonneg=True)
        for side in ("lo", "hi"):
            P[f"a_{side}"] = cp.Parameter(n_rows)  # majorant slope on s_k
            P[f"B_{side}"] = cp.Parameter(n_rows, nonneg=True)  # ... on b (last step)
            P[f"c_{side}"] = cp.Parameter(n_rows)
            P[f"m_{side}"] = cp.Parameter(n_und)  # undetected majorant slope
            P[f"cu_{side}"] = cp.Parameter(n_und)
        P["sig"] = cp.Parameter(n_rows, nonneg=True)
        P["pg"] = cp.Parameter(n_groups, nonneg=True)
        P["budget"] = cp.Parameter()
        P["w_all"] = cp.Parameter(nonneg=True)
        P["w_acc"] = cp.Parameter(nonneg=True)
        P["w_jerk"] = cp.Parameter(nonneg=True)
        n_lines = len(tail_bound.breakpoints) - 1
        P["la"] = cp.Parameter(n_lines)
        P["lb"] = cp.Parameter(n_lines)
        P["ylo"] = cp.Parameter(n_groups, nonneg=True)
        self.params = P
        s, y, r, u, b = self.s, self.y, self.r, self.u, self.b
        diff = np.eye(n) - np.eye(n, k=-1)
        v = (diff @ s) / dt
        # Accelerations as variables so that the comfort terms stay DPP (weight x convex).
        acc = cp.Variable(n)
        self.acc = acc
        # Fixed selections: s_k and y_g for every row (k, g).
        s_rows = sparse.kron(sparse.eye(n), np.ones((n_groups, 1))).tocsr() @ s
        y_rows = sparse.kron(np.ones((n, 1)), sparse.eye(n_groups)).tocsr() @ y
        # Undetected charge: of s_N (static) or of each s_k (per step).
        s_und = s[n - 1:] if n_und == 1 else s
        # Risks are in units of the budget (r, u and the lines scaled by 1 / budget), so the
        # solver's absolute tolerances are relative to the budget however small it is.
        cons = [
            # v_k is step k's mean speed; from the current (instantaneous) speed v0 the
            # first step's mean is reached in half a step.
            acc[0] == (v[0] - P["v0"]) / (dt / 2),
            v >= 0, v <= P["vlim"],
            acc <= P["acc"], acc >= -P["dec"],
            y >= P["ylo"], y <= tail_bound.y_max,
            cp.reshape(r, (n_groups, 1), order="C") @ np.ones((1, n_lines))
            >= np.ones((n_groups, 1)) @ cp.reshape(P["la"], (1, n_lines), order="C")
            + cp.reshape(y, (n_groups, 1), order="C") @ cp.reshape(P["lb"], (1, n_lines),
                                                                   order="C"),
            2 * P["dec"] * b >= cp.square(v[n - 1]),
            P["pg"] @ r + cp.sum(u) <= P["budget"],
        ]
        for side in ("lo", "hi"):
            cons.append(cp.multiply(P[f"a_{side}"], s_rows) + P[f"B_{side}"] * b
                        + cp.multiply(P["sig"], y_rows) + P[f"c_{side}"] <= 0)
            cons.append(u >= cp.multiply(P[f"m_{side}"], s_und) + P[f"cu_{side}"])
        comfort = P["w_acc"] * cp.sum_squares(acc) * dt
        if n > 1:
            cons.append(acc[1:] == (v[1:] - v[:-1]) / dt)
            jerk = (acc[1:] - acc[:-1]) / dt
            cons += [jerk <= P["jerk"], jerk >= -P["jerk"]]
            comfort = comfort + P["w_jerk"] * cp.sum_squares(jerk) * dt
        objective = cp.Minimize(-s[n - 1] - P["w_all"] * cp.sum(s) / n + comfort)
        self.problem = cp.Problem(objective, cons)

    def solve(self, values: dict, tol: float, max_iter: int):
        for name, v in values.items():
            self.params[name].value = v
        self.problem.solve(solver=cp.CLARABEL, tol_gap_abs=tol, tol_gap_rel=tol, tol_feas=tol,
                           max_iter=max_iter)
        return self.problem


_PROGRAMS: dict = {}


def _program(n, dt, n_groups, n_und, tail_bound) -> _Program:
    key = (n, round(dt, 12), n_groups, n_und, tail_bound)
    if key not in _PROGRAMS:
        if len(_PROGRAMS) >= 32:
            _PROGRAMS.pop(next(iter(_PROGRAMS)))
        _PROGRAMS[key] = _Program(n, dt, n_groups, n_und, tail_bound)
    return _PROGRAMS[key]


def _capacity(n: int, minimum: int) -> int:
    """Round a size up to a power of two (so programs are reused across frames)."""
    return max(minimum, 1 << max(int(n) - 1, 0).bit_length())


# ---------------------------------------------------------------------------------------------
class _Evaluator:
    """Claimed risk of a given profile: exact tails of the chosen events, exact corridor p_uo."""

    def __init__(self, frame: _Frame, perception):
        self.f = frame
        self.perception = perception

    def g_at(self, pair: _Pair, s: float) -> float:
        return float(np.interp(s, self.f.grid, pair.g_grid))

    def detected(self, s):
        """(groups, per-(unit, step) risk) for the profile ``s`` (N,)."""
        f = self.f
        pairs = f.pairs
        groups = []
        for cost, members in _constant_groups(pairs):
            mode = pairs[members[0]].mode
            groups.append({"mode": mode, "members": members, "risk": cost})
        for members in _ahead_groups(pairs):
            c = [(pairs[i].offset - self.g_at(pairs[i], s[pairs[i].step - 1])) / pairs[i].sigma
                 for i in members]
            pmax = max(pairs[i].presence for i in members)
            groups.append({"mode": "ahead", "members": members,
                           "risk": min(1.0, pmax * float(tail(min(c)))),
                           "binding": members[int(np.argmin(c))]})
        return groups

    def undetected(self, trajectory: Trajectory, s: np.ndarray):
        """(total, per step) undetected risk of the plan (poses ``trajectory``, arc
        positions ``s``)."""
        f = self.f
        n = f.n
        if f.undetected is None:
            return 0.0, np.zeros(n)
        fp = f.settings.footprint
        if f.settings.undetected == "static":
            # Two valid bounds on p_uo of the swept area: the corridor to s_N built from the
            # stopping points' corridors, and the knots' bound; the smaller is claimed. Per
            # step: first-contact shares from the knots' bound, scaled to the claim.
            exact = float(self.perception.undetected(f.corridor_to(float(s[-1])), 0))
            knots = np.array([f.bounded_undetected(x, 0) for x in np.concatenate([[0.0], s])])
            knots = np.maximum.accumulate(knots)
            total = min(exact, float(knots[-1]))
            shares = np.diff(knots)
            shares[0] += knots[0]
            return total, shares * (total / knots[-1] if knots[-1] > 0 else 0.0)
        per = np.zeros(n)
        for k, region in enumerate(trajectory.step_corridors(fp), start=1):
            t = min(k, self.perception.n_timesteps - 1)
            per[k - 1] = min(float(self.perception.undetected(region, t)),
                             f.bounded_undetected(float(s[k - 1]), t))
        return float(per.sum()), per


# ---------------------------------------------------------------------------------------------
def optimize_speed(perception, path, risk_budget, horizon: int | None = None,
                   dt: float | None = None, limits: SpeedLimits | None = None, *,
                   initial_speed: float | None = None,
                   settings: SpeedSettings | None = None) -> Plan:
    """Fastest speed profile along ``path`` whose collision probability meets ``risk_budget``.

    Parameters
    ----------
    perception : Perception
        One frame's perception (detected objects per timestep, undetected-object mass).
    path : Trajectory or array_like of shape (M, 3)
        The reference path (its poses; its timing is ignored except for the default initial
        speed). Extended straight beyond its ends.
    risk_budget : float
        Largest allowed probability of at least one collision over the horizon, in (0, 1).
    horizon : int, optional
        Number of steps N (default: ``perception.n_timesteps - 1``, or the path's number of
        steps when the perception has a single timestep).
    dt : float, optional
        Step length, seconds; must equal ``perception.dt`` (the default).
    limits : SpeedLimits, optional
        Kinematic limits (defaults: 10 m/s, 2.5 / 6 m/s², 15 m/s³, 3 m/s² lateral).
    initial_speed : float, optional
        Current speed along the path, m/s (default: the path's first step speed when it is a
        Trajectory; required for a pose array).
    settings : SpeedSettings, optional

    Returns
    -------
    Plan
        ``trajectory`` (poses on the path at ``s_0 = 0, s_1 .. s_N``), ``risk`` (the claimed
        risk, re-evaluated exactly for the profile, with ``bound="allocation"`` and the
        allocation: ``units``, ``delta`` (units × N risk per object and step, a nested group's
        risk at its binding step), ``modes``, ``undetected``, ``allocated`` (what the optimiser
        charged with the piecewise-linear tail bound), ``groups``), ``status`` ("ok", or
        "fallback" for the braking profile), and ``info``: ``solver_status``, ``iterations``
        (clarabel's, summed over passes), ``solve_time`` (clarabel's), ``solve_wall_time``
        (the cvxpy calls), ``solves`` (their number), ``setup_time``, ``total_time``,
        ``mm_iterations``, ``violation``
        (largest kinematic constraint violation), ``risk_violation`` (claim above budget),
        ``arc_positions``, ``speeds``, ``accelerations``, ``speed_limits``, ``held_steps``,
        ``modes`` and, for a fallback, ``fallback_reason``.

    Raises
    ------
    ValueError
        For a budget outside (0, 1), NaN or badly shaped inputs, a dt different from the
        perception's, or bad settings. Solver failures never raise: they give the fallback.
    """
    t_start = time.perf_counter()
    budget = check_budget(risk_budget)
    limits = SpeedLimits() if limits is None else limits
    settings = SpeedSettings() if settings is None else settings
    if not isinstance(limits, SpeedLimits):
        raise ValueError(f"limits must be SpeedLimits, got {type(limits).__name__}")
    if not isinstance(settings, SpeedSettings):
        raise ValueError(f"settings must be SpeedSettings, got {type(settings).__name__}")
    if isinstance(path, Trajectory):
        poses = path.poses
        default_v0 = float(path.step_lengths[0] / path.dt)
        path_steps = path.n_steps
    else:
        poses = np.asarray(path, dtype=float) if _numeric(path) else None
        if poses is None or poses.ndim != 2 or poses.shape[1] != 3 or len(poses) < 1:
            raise ValueError("path must be a Trajectory or an (M, 3) array of poses")
        if not np.all(np.isfinite(poses)):
            raise ValueError("path contains NaN or infinite values")
        default_v0, path_steps = None, None
    n_steps = _horizon(horizon, perception, path_steps)
    dt = _check_dt(dt, perception)
    if initial_speed is None:
        if default_v0 is None:
            raise ValueError("initial_speed is required when path is a pose array")
        initial_speed = default_v0
    v0 = positive(initial_speed, "initial_speed", allow_zero=True)

    frame = _Frame(perception, poses, n_steps, dt, v0, limits, settings, budget)
    evaluator = _Evaluator(frame, perception)
    info = {"planner": "speed", "held_steps": frame.held, "n_object_steps": len(frame.pairs),
            "setup_time": time.perf_counter() - t_start}

    result = _solve(frame, budget, info)
    if frame.ignorable:
        # Try ignoring the low-presence objects (charging their presence) against keeping
        # them constrained; keep whichever plan makes more progress.
        saved = [(p.mode, p.terms) for p in frame.pairs]
        for p in frame.pairs:
            if p.unit in frame.ignorable and p.mode == "ahead":
                p.mode, p.terms = "ignored", []
        alt_info: dict = {}
        alt = _solve(frame, budget, alt_info)
        info["iterations"] += alt_info["iterations"]
        info["solve_time"] += alt_info["solve_time"]
        info["solve_wall_time"] = info.get("solve_wall_time", 0.0) + alt_info.get(
            "solve_wall_time", 0.0)
        info["solves"] = info.get("solves", 0) + alt_info.get("solves", 0)
        if alt is not None and (result is None or alt[2] > result[2] + 1e-9):
            result = alt
            for key in ("solver_status", "mm_iterations", "constant_risk"):
                info[key] = alt_info[key]
            info.pop("fallback_reason", None)
            info["ignored"] = sorted(unit_label(u) for u in frame.ignorable)
        else:
            for p, (mode, terms) in zip(frame.pairs, saved):
                p.mode, p.terms = mode, terms
    info["modes"] = _mode_counts(frame.pairs)
    if result is None:
        s = _braking_profile(frame)
        plan = _make_plan(frame, evaluator, s, budget, "fallback", info, allocated=None)
    else:
        s, allocated, _ = result
        plan = _make_plan(frame, evaluator, s, budget, "ok", info, allocated)
        if plan.risk.total > budget * (1 + 1e-9):
            info["fallback_reason"] = (f"claimed risk {plan.risk.total:.3g} exceeds the budget "
                                       "after the final re-evaluation")
            plan = _make_plan(frame, evaluator, _braking_profile(frame), budget, "fallback",
                              info, allocated=None)
    plan.info["total_time"] = time.perf_counter() - t_start
    return plan


def _numeric(x) -> bool:
    try:
        np.asarray(x, dtype=float)
    except (TypeError, ValueError):
        return False
    return True


def _horizon(horizon, perception, path_steps) -> int:
    if horizon is None:
        horizon = perception.n_timesteps - 1
        if horizon < 1:
            if path_steps is None:
                raise ValueError("horizon is required when the perception has one timestep "
                                 "and the path is a pose array")
            horizon = path_steps
    if isinstance(horizon, bool) or not isinstance(horizon, int | np.integer) or horizon < 1:
        raise ValueError(f"horizon must be a positive integer, got {horizon!r}")
    return int(horizon)


def _check_dt(dt, perception) -> float:
    if dt is None:
        return float(perception.dt)
    dt = positive(dt, "dt")
    if not np.isclose(dt, perception.dt, rtol=1e-9, atol=1e-12):
        raise ValueError(f"dt ({dt} s) must equal the perception's dt ({perception.dt} s): "
                         "step k is compared with the perception's timestep k")
    return dt


def _mode_counts(pairs) -> dict:
    out: dict = {}
    for p in pairs:
        out[p.mode] = out.get(p.mode, 0) + 1
    return out


def _solve(frame: _Frame, budget: float, info: dict):
    """Majorisation-minimisation over the convex program; None when no plan meets the budget."""
    st = frame.settings
    n = frame.n
    pairs = frame.pairs
    const_groups = _constant_groups(pairs)
    const_spend = float(sum(c for c, _ in const_groups))
    groups = _ahead_groups(pairs)
    ahead = [i for g in groups for i in g]
    und = frame.undetected
    n_und = 1 if und is None else len(und["timesteps"])
    shape = (_capacity(len(groups), 4), n_und)
    prog = _program(n, frame.dt, shape[0], shape[1], st.tail)
    info.update(solver="CLARABEL", solver_status=None, iterations=0, solve_time=0.0,
                mm_iterations=0, constant_risk=const_spend)
    # A relative margin of 1e-6 keeps the solver's feasibility tolerance on the safe side.
    budget_left = budget * (1 - 1e-6) - const_spend
    if budget_left <= 0:
        info["fallback_reason"] = "constant events alone exceed the budget"
        return None

    tb = st.tail
    # Initial anchors: each ahead pair's stopping point for risk budget/p, else its reach.
    anchors = np.zeros(len(pairs))
    for i in ahead:
        p = pairs[i]
        x0 = min(0.5, budget / max(p.presence, 1e-300))
        y0 = min(float(inverse_tail(max(x0, 1e-300))), tb.y_max)
        j = int(np.searchsorted(p.g_grid, p.offset - p.sigma * y0, side="right")) - 1
        anchors[i] = frame.grid[max(j, 0)]
    # Undetected: anchor where the corridor alone would use half the budget (the ego cannot
    # go much farther), within each step's reach.
    u_anchor = frame.smax.copy()
    und = frame.undetected
    if und is not None:
        for j, t in enumerate(und["timesteps"]):
            k = n - 1 if len(und["timesteps"]) == 1 else j
            vals = und["values"][t]
            idx = int(np.searchsorted(vals, 0.5 * budget, side="right")) - 1
            u_anchor[k] = min(frame.smax[k], und["knots"][max(idx, 0)])

    values = _static_values(frame, shape, groups, pairs, budget, budget_left)
    best = None
    prev_obj = -np.inf
    retried = False
    it = 0
    while it < st.max_iterations:
        it += 1
        exact = _fill_majorants(frame, values, shape, groups, pairs, anchors, u_anchor, budget)
        t0 = time.perf_counter()
        try:
            problem = prog.solve(values, st.solver_tolerance, st.solver_max_iter)
            status = problem.status
        except (cp.error.SolverError, ArithmeticError, ValueError) as exc:
            status = f"error: {exc}"
        # Wall time of the cvxpy call (parameter update, canonicalisation, clarabel).
        info["solve_wall_time"] = info.get("solve_wall_time", 0.0) + time.perf_counter() - t0
        info["solves"] = info.get("solves", 0) + 1
        info["mm_iterations"] = it
        info["solver_status"] = status
        stats = getattr(prog.problem, "solver_stats", None)
        if stats is not None and stats.num_iters is not None:
            info["iterations"] += int(stats.num_iters)
            info["solve_time"] += float(stats.solve_time or 0.0)
        if status not in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE) or prog.s.value is None:
            if best is None and not retried and not exact:
                # Majorants anchored too far ahead can make the program infeasible although
                # a slower plan meets the budget: anchor them at the braking profile (where
                # they are then exact) and try once more.
                retried = True
                brake = _braking_profile(frame)
                for i in ahead:
                    anchors[i] = brake[pairs[i].step - 1]
                u_anchor = brake.copy()
                continue
            if best is None:
                info["fallback_reason"] = f"solver status {status}"
            break
        s = np.maximum.accumulate(np.maximum(prog.s.value, 0.0))  # rounding below 0 / backwards
        y_opt = np.clip(prog.y.value, values["ylo"], tb.y_max)
        lines = values["la"][None, :] + y_opt[:, None] * values["lb"][None, :]
        allocated = const_spend + budget * float(values["pg"] @ lines.max(axis=1)
                                                 + np.sum(np.maximum(prog.u.value, 0)))
        obj = float(-prog.problem.value)
        if obj < prev_obj - 1e-6:  # MM never gets worse; stop if rounding made it so
            break
        improved = obj - prev_obj
        best, prev_obj = (s, allocated, obj), obj
        if exact or improved < 1e-4 * max(1.0, abs(obj)):
            break
        for i in ahead:
            anchors[i] = s[pairs[i].step - 1]
        u_anchor = s.copy()
    return best


def _static_values(frame, shape, groups, pairs, budget, budget_left):
    G, _ = shape
    n = frame.n
    lim, st = frame.limits, frame.settings
    jerk = 1e6 if lim.jerk is None else lim.jerk
    sig = np.zeros(n * G)
    pg = np.zeros(G)
    for g, members in enumerate(groups):
        pg[g] = max(pairs[i].presence for i in members)
        for i in members:
            sig[(pairs[i].step - 1) * G + g] = pairs[i].sigma
    # No group can afford less tightening than Q^{-1}(budget / p_g): its risk alone would
    # exceed the budget. Each group is bounded below by its own value, and the tail bound's
    # pieces are spread over [the smallest of them, y_max].
    ylo = np.zeros(G)
    for g in range(len(groups)):
        ylo[g] = min(float(inverse_tail(min(0.5, budget / max(pg[g], 1e-300)))),
                     st.tail.y_max)
    la, lb = st.tail.chords(float(ylo[:len(groups)].min()) if len(groups) else 0.0)
    return {"v0": frame.v0, "vlim": frame.vlim, "acc": lim.acceleration,
            "dec": lim.deceleration, "jerk": jerk, "sig": sig, "pg": pg,
            "budget": budget_left / budget, "la": la / budget, "lb": lb / budget,
            "ylo": ylo, "w_all": st.progress_weight,
            "w_acc": st.acceleration_weight, "w_jerk": st.jerk_weight}


def _fill_majorants(frame, values, shape, groups, pairs, anchors, u_anchor, scale) -> bool:
    """Write the majorant rows for the current anchors; True if all majorants are exact.
    Undetected risks are divided by ``scale`` (the budget)."""
    n = frame.n
    G, U = shape
    rows = n * G
    a_lo, a_hi = np.zeros(rows), np.zeros(rows)
    c_lo, c_hi = np.full(rows, -1.0), np.full(rows, -1.0)  # empty rows: -1 <= 0
    B_lo, B_hi = np.zeros(rows), np.zeros(rows)
    exact = True
    for g, members in enumerate(groups):
        for i in members:
            p = pairs[i]
            k = p.step - 1
            row = k * G + g
            m = anchored_majorant(frame.grid, p.g_grid, anchors[i])
            a_lo[row], a_hi[row] = m.left, m.right
            if k == n - 1 and frame.settings.terminal_braking:
                # The last step's ahead constraints hold at the point where the ego would
                # stop braking from its final speed (safety beyond the horizon; G and its
                # majorant are nondecreasing, so this implies the step's own constraint).
                B_lo[row], B_hi[row] = m.left, m.right
            c_lo[row] = m.value - m.left * m.anchor - p.offset
            c_hi[row] = m.value - m.right * m.anchor - p.offset
            exact = exact and _is_exact(m, frame.grid, p.g_grid)
    m_lo, m_hi = np.zeros(U), np.zeros(U)
    cu_lo, cu_hi = np.zeros(U), np.zeros(U)
    und = frame.undetected
    if und is not None:
        for j, t in enumerate(und["timesteps"]):
            k = n - 1 if len(und["timesteps"]) == 1 else j
            m = anchored_majorant(und["knots"], und["values"][t], u_anchor[k])
            m_lo[j], m_hi[j] = m.left / scale, m.right / scale
            cu_lo[j] = (m.value - m.left * m.anchor) / scale
            cu_hi[j] = (m.value - m.right * m.anchor) / scale
            exact = exact and _is_exact(m, und["knots"], und["values"][t])
    values.update(a_lo=a_lo, a_hi=a_hi, B_lo=B_lo, B_hi=B_hi, c_lo=c_lo, c_hi=c_hi,
                  m_lo=m_lo, m_hi=m_hi, cu_lo=cu_lo, cu_hi=cu_hi)
    return exact


def _is_exact(m, knots, vals) -> bool:
    return bool(np.max(np.abs(m(knots) - vals)) < 1e-9)


def _braking_profile(frame: _Frame) -> np.ndarray:
    """Arc positions of braking at the deceleration limit to a stop (exact kinematics)."""
    dec = frame.limits.deceleration
    t = np.minimum(np.arange(1, frame.n + 1) * frame.dt, frame.v0 / dec)
    return frame.v0 * t - 0.5 * dec * t**2


def _make_plan(frame, evaluator, s, budget, status, info, allocated) -> Plan:
    n = frame.n
    s_all = np.concatenate([[0.0], s])
    poses = frame.path.pose(s_all)
    traj = Trajectory(poses, frame.dt, name="speed profile" if status == "ok" else "braking",
                      braking=status == "fallback")
    groups = evaluator.detected(s)
    und_total, und_steps = evaluator.undetected(traj, s)
    pairs = frame.pairs
    units = sorted({p.unit for p in pairs}, key=str)
    index = {u: i for i, u in enumerate(units)}
    delta = np.zeros((len(units), n))
    modes = np.full((len(units), n), "", dtype=object)
    per_step = np.zeros(n)
    for p in pairs:
        modes[index[p.unit], p.step - 1] = p.mode
    group_info = []
    for g in groups:
        members = g["members"]
        if g["mode"] == "ahead":
            at = g["binding"]
        else:
            at = min(members, key=lambda i: pairs[i].step)
        delta[index[pairs[at].unit], pairs[at].step - 1] += g["risk"]
        per_step[pairs[at].step - 1] += g["risk"]
        group_info.append({"unit": unit_label(pairs[at].unit), "mode": g["mode"],
                           "steps": sorted(pairs[i].step for i in members),
                           "presence": max(pairs[i].presence for i in members),
                           "risk": g["risk"]})
    detected = float(sum(g["risk"] for g in groups))
    per_step = per_step + und_steps
    total = detected + und_total
    risk = Risk(total=min(total, 1.0), per_step=per_step, detected=min(detected, 1.0),
                undetected=min(und_total, 1.0), bound="allocation",
                allocation={"units": [unit_label(u) for u in units], "delta": delta,
                            "modes": modes, "undetected": und_total,
                            "allocated": allocated, "groups": group_info})
    v = np.diff(s_all) / frame.dt
    a = np.diff(np.concatenate([[frame.v0], v])) / np.concatenate(
        [[frame.dt / 2], np.full(n - 1, frame.dt)])
    lim = frame.limits
    viol = max(0.0, float(np.max(v - frame.vlim)), float(np.max(-v)),
               float(np.max(a - lim.acceleration)), float(np.max(-a - lim.deceleration)))
    if status == "ok" and lim.jerk is not None and n > 1:
        viol = max(viol, float(np.max(np.abs(np.diff(a)) / frame.dt - lim.jerk)))
    info = dict(info)
    info.update(arc_positions=s, speeds=v, accelerations=a, speed_limits=frame.vlim,
                violation=viol, risk_violation=max(0.0, total - budget))
    return Plan(traj, risk, status, budget, info)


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


def speed_planner(perception, risk_budget, *, candidates=None, bound: str = "union",
                  path=None, limits: SpeedLimits | None = None,
                  settings: SpeedSettings | None = None, initial_speed: float | None = None,
                  **unused) -> Plan:
    """Planner-registry entry for :func:`optimize_speed`.

    Follows ``path`` (default: the straightest trajectory of ``candidates``, or a straight
    10 m/s path) over the candidates' number of steps, with their footprint. ``bound`` picks
    how undetected objects are charged when no ``settings`` are given: "union" (static world)
    -> ``undetected="static"``, "boole" (time-indexed) -> ``"per_step"``; detected objects are
    always time-indexed. Other keyword arguments are rejected.
    """
    if unused:
        raise ValueError(f"the speed planner does not take {sorted(unused)}")
    check_bound(bound)
    path, horizon = registry_path(perception, candidates, path)
    if settings is None:
        settings = (SpeedSettings() if candidates is None
                    else SpeedSettings(footprint=candidates.footprint))
    settings = undetected_for_bound(settings, bound)
    return optimize_speed(perception, path, risk_budget, horizon, limits=limits,
                          initial_speed=initial_speed, settings=settings)


def _register():
    from calperun_plan.plan import register_planner

    register_planner("speed", speed_planner)


_register()
