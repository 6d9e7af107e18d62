"""Convex speed profile along a fixed path under a chance constraint (cvxpy + clarabel).

:func:`optimize_speed` chooses the ego's arc positions ``s_1 .. s_N`` along a reference path to
maximise progress (and comfort) under kinematic limits and

    P(collision with any object, detected or not, in steps 1..N) <= risk_budget.

The chance constraint is the layer's along-path form
(:meth:`calperun_plan.constraints.ChanceConstraints.cvxpy_path`,
:mod:`calperun_plan.constraints_path`: events per object-step, majorants of the thresholds
``G(s)``, the undetected-object tube, terminal braking at the braking distance), the same
constraints a user puts into their own speed-profile problem. This module adds what is the
speed profile's own: the reference path and the reachable arc range per step, the kinematic
limits (speed, acceleration, jerk, lateral acceleration ``v² κ`` with the largest curvature of
the stretch of path reachable in the step) and the cost (final position, mean position,
comfort).

**The claim** is the layer's exact re-check of the planned poses
(:meth:`calperun_plan.constraints.ChanceConstraints.risk`): per step the area the footprint
sweeps, the best of several halfspaces per object (the program's own event directions among
them), nested events counted once, exact tails, and the undetected risk of the plan's own
corridor. If the claim exceeds the budget (or the solver fails, or the budget cannot be met),
the plan is a braking profile along the path with ``status="fallback"`` and the risk it
carries.

Speed: the convex program is built once per (horizon, dt, number of event groups, tail bound)
with cvxpy parameters, compiled once (DPP), and re-solved by handing clarabel the matrices the
compiled maps give for the new parameters (:mod:`calperun_plan.speed_program`).

Horizon and timing: step k is compared with the perception's timestep k, so ``dt`` must equal
``perception.dt``; for steps beyond the perception's last timestep the last prediction is held
(``plan.info["held_steps"]`` lists them). The path is extended straight beyond its last pose
(and behind its first) so that the profile is never capped by the path's length.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from calperun_plan.braking import braking_distances
from calperun_plan.chance import TailBound, check_budget
from calperun_plan.constraints import ChanceConstraints
from calperun_plan.constraints_path import PathConstraints, PathOptions, capacity
from calperun_plan.plan import Plan, register_planner
from calperun_plan.reference import (  # noqa: F401  (registry helpers re-exported)
    ReferencePath,
    check_dt,
    check_horizon,
    check_initial_speed,
    guaranteed_budget,
    path_poses,
    reference_path,
    registry_path,
    speed_bounds,
    straightest,
    undetected_for_bound,
)
from calperun_plan.risk import check_bound
from calperun_plan.speed_program import speed_program
from calperun_plan.trajectories import Footprint, Trajectory
from calperun_plan.tube import (
    stop_corridors,  # noqa: F401  (public helper re-exported)
)
from perception.validation import positive

UNDETECTED_MODES = ("static", "per_step")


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

    @property
    def path_options(self) -> PathOptions:
        """The layer's :class:`~calperun_plan.constraints_path.PathOptions` of these settings."""
        return PathOptions(self.path_spacing, self.slab_sigmas, self.clear_fraction,
                           self.ignore_fraction, self.undetected_spacing,
                           self.undetected_points)



# ---------------------------------------------------------------------------------------------
def optimize_speed(perception, path, risk_budget, horizon: int | None = None,
                   dt: float | None = None, limits: SpeedLimits | None = None, *,
                   initial_speed: float | None = None,
                   settings: SpeedSettings | None = None, guarantee=None) -> Plan:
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
    guarantee : RiskGuarantee, optional
        A distribution-free budget map fitted on calibration frames
        (:mod:`calperun_plan.conformal`), taken as :func:`~calperun_plan.select.select_trajectory`
        takes it: the profile is planned under the certified internal budget for
        ``risk_budget``; a budget it does not certify brakes (status "fallback"). The plan's
        ``budget`` stays ``risk_budget``; ``info["internal_budget"]`` and
        ``info["guarantee"]`` (why) say what was used.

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
    TypeError
        For arguments of the wrong type (a path that is neither a Trajectory nor poses, limits
        or settings of the wrong class, a non-integer horizon, a non-numeric speed).
    ValueError
        For a budget outside (0, 1), NaN or badly shaped inputs, a dt different from the
        perception's, bad settings, or an initial speed that braking cannot bring under the
        speed limit within the horizon. Solver failures never raise: they give the fallback.

    Notes
    -----
    An ``initial_speed`` above the speed limit is allowed: the profile then brakes at the
    deceleration limit until it is under it (the only profiles that start from that state).
    """
    t_start = time.perf_counter()
    budget = check_budget(risk_budget)
    limits = SpeedLimits() if limits is None else limits
    settings = SpeedSettings() if settings is None else settings
    if not isinstance(limits, SpeedLimits):
        raise TypeError(f"limits must be SpeedLimits, got {type(limits).__name__}")
    if not isinstance(settings, SpeedSettings):
        raise TypeError(f"settings must be SpeedSettings, got {type(settings).__name__}")
    poses, default_v0, path_steps = path_poses(path)
    n_steps = check_horizon(horizon, perception, path_steps)
    dt = check_dt(dt, perception, n_steps)
    if initial_speed is None:
        if default_v0 is None:
            raise ValueError("initial_speed is required when path is a pose array")
        initial_speed = default_v0
    v0 = check_initial_speed(initial_speed, "initial_speed", limits.speed, limits.deceleration,
                             n_steps, dt)
    requested = budget
    bound = "union" if settings.undetected == "static" else "boole"
    internal, why = guaranteed_budget(guarantee, budget, bound, "speed")
    if internal is None:
        plan = _braking_plan(perception, poses, n_steps, dt, v0, limits, settings, budget, why)
    else:
        plan = _optimize(perception, poses, n_steps, dt, v0, limits, settings, internal, t_start)
    if guarantee is not None:
        info = dict(plan.info, internal_budget=internal, guarantee=why)
        plan = Plan(plan.trajectory, plan.risk, plan.status, requested, info)
    plan.info["total_time"] = time.perf_counter() - t_start
    return plan


def _reach(v0, vlim, limits: SpeedLimits, n, dt):
    """Smallest and largest arc position at each step under speed bounds ``vlim`` (N,) and
    the acceleration limits (mean speeds: the first is half a step away)."""
    vmin, vmax = v0, v0
    smin, smax = np.zeros(n), np.zeros(n)
    a, b = 0.0, 0.0
    for k in range(n):
        h = dt / 2 if k == 0 else dt
        vmax = min(vlim[k], vmax + limits.acceleration * h)
        vmin = max(0.0, vmin - limits.deceleration * h)
        a, b = a + vmin * dt, b + max(vmax, vmin) * dt
        smin[k], smax[k] = a, b
    return smin, smax


@dataclass(frozen=True, eq=False)
class _Profile:
    """One call's kinematic frame: the path, the speed bounds, the layer's constraints."""

    n: int
    dt: float
    v0: float
    limits: SpeedLimits
    vlim: np.ndarray
    layer: PathConstraints


def _profile(perception, poses, n, dt, v0, limits, settings, budget) -> _Profile:
    """The reference path, the reachable arc range per step and the layer's constraints."""
    fp, h, dec = settings.footprint, settings.path_spacing, limits.deceleration
    # Reachable arc range per step (speed limit only, then with the curvature limit).
    smin, smax = _reach(v0, np.full(n, limits.speed), limits, n, dt)
    path = reference_path(poses, smax[-1] + limits.speed**2 / (2 * dec) + 2 * fp.length + 2 * h,
                          h, back=fp.length + 10.0)
    kappa = path.max_curvature(np.concatenate([[0.0], smin[:-1]]), smax)
    with np.errstate(divide="ignore"):
        vlat = np.sqrt(limits.lateral_acceleration / kappa)
    # An ego above the limit brakes at full deceleration until it is under it: the plans
    # that start from its state (step k's mean speed is half a step behind its end).
    times = (np.arange(1, n + 1) - 0.5) * dt
    vlim = speed_bounds(v0, np.minimum(limits.speed, vlat), dec, times)
    _, smax = _reach(v0, vlim, limits, n, dt)
    cc = ChanceConstraints(perception, budget, footprint=fp, undetected=settings.undetected,
                           tail_bound=settings.tail)
    braking = vlim[-1] ** 2 / (2 * dec) if settings.terminal_braking else None
    extent = float(smax[-1]) + float(vlim.max()) ** 2 / (2 * dec) + 1.0
    layer = PathConstraints(cc, path, smax, braking, extent, settings.path_options)
    return _Profile(n, dt, v0, limits, vlim, layer)


def _info(frame: _Profile, **more) -> dict:
    return {"planner": "speed", "held_steps": frame.layer.events.held,
            "n_object_steps": len(frame.layer.events.pairs), **more}


def _braking_plan(perception, poses, n_steps, dt, v0, limits, settings, budget, reason) -> Plan:
    """The braking fallback, when no budget is certified."""
    frame = _profile(perception, poses, n_steps, dt, v0, limits, settings, budget)
    info = _info(frame, fallback_reason=reason, modes=frame.layer.mode_counts())
    return _make_plan(frame, _braking_profile(frame), budget, "fallback", info, None)


def _optimize(perception, poses, n_steps, dt, v0, limits, settings, budget, t_start) -> Plan:
    """The profile under ``budget`` (the requested or the certified internal one)."""
    frame = _profile(perception, poses, n_steps, dt, v0, limits, settings, budget)
    layer = frame.layer
    info = _info(frame, setup_time=time.perf_counter() - t_start, solver="CLARABEL")
    groups, n_und = layer.needed
    prog = speed_program(n_steps, dt, capacity(groups, 4), n_und, settings.tail)
    layer.bind(prog.chance)
    jerk = 1e6 if limits.jerk is None else limits.jerk
    kinematics = {"v0": v0, "vlim": frame.vlim, "acc": limits.acceleration,
                  "dec": limits.deceleration, "jerk": jerk, "w_all": settings.progress_weight,
                  "w_acc": settings.acceleration_weight, "w_jerk": settings.jerk_weight}

    def solve(values):
        return prog.solve({**kinematics, **values}, settings.solver_tolerance,
                          settings.solver_max_iter)

    with prog.reusing():  # this call's re-solves update one clarabel solver
        result = layer.solve(solve, retry_at=_braking_profile(frame),
                             max_iterations=settings.max_iterations, info=info)
    info["modes"] = layer.mode_counts()
    if result is None:
        return _make_plan(frame, _braking_profile(frame), budget, "fallback", info, None)
    plan = _make_plan(frame, result.s, budget, "ok", info, result.allocated)
    if plan.risk.total > budget * (1 + 1e-9):
        info["fallback_reason"] = (f"claimed risk {plan.risk.total:.3g} exceeds the budget "
                                   "after the final re-evaluation")
        plan = _make_plan(frame, _braking_profile(frame), budget, "fallback", info, None)
    return plan


def _braking_profile(frame: _Profile) -> np.ndarray:
    """Arc positions of braking at the deceleration limit to a stop (exact kinematics)."""
    return braking_distances(frame.v0, frame.limits.deceleration, frame.n, frame.dt)[1:]


def _make_plan(frame: _Profile, s, budget, status, info, allocated) -> Plan:
    """The plan of profile ``s``, claimed by the layer's exact re-check."""
    s_all = np.concatenate([[0.0], s])
    traj = Trajectory(frame.layer.poses(s), frame.dt,
                      name="speed profile" if status == "ok" else "braking",
                      braking=status == "fallback")
    risk = frame.layer.risk(s, allocated)
    n, dt = frame.n, frame.dt
    v = np.diff(s_all) / dt
    a = np.diff(np.concatenate([[frame.v0], v])) / np.concatenate([[dt / 2], np.full(n - 1, dt)])
    lim = frame.limits
    viol = max(0.0, float(np.max(v - frame.vlim)), float(np.max(-v)),
               float(np.max(a - lim.acceleration)), float(np.max(-a - lim.deceleration)))
    if status == "ok" and lim.jerk is not None and n > 1:
        viol = max(viol, float(np.max(np.abs(np.diff(a)) / dt - lim.jerk)))
    info = dict(info)
    info.update(arc_positions=s, speeds=v, accelerations=a, speed_limits=frame.vlim,
                violation=viol, risk_violation=max(0.0, risk.total - budget))
    return Plan(traj, risk, status, budget, info)


# ---------------------------------------------------------------------------------------------
def speed_planner(perception, risk_budget, *, candidates=None, bound: str = "union",
                  path=None, limits: SpeedLimits | None = None,
                  settings: SpeedSettings | None = None, initial_speed: float | None = None,
                  guarantee=None, **unused) -> Plan:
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
                          initial_speed=initial_speed, settings=settings, guarantee=guarantee)


register_planner("speed", speed_planner)
