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

**The claim** is the chance-constraint layer's exact re-check of the planned poses,
:meth:`calperun_plan.constraints.ChanceConstraints.risk` (what a user's own planner claims):
per step the area the footprint sweeps in that step, the best of several halfspaces per object
(the program's own event directions among them, so the claim is at most what the program's
events bound), nested events counted once, exact tails, and the undetected risk of the plan's
own corridor. The program's events contain the footprint over the whole drive up to ``s_k``
(``G``), the claim only over step k, so on curved paths the claim is often well below the
program's bound. If the claim exceeds the budget (or the solver fails, or the budget cannot be
met), the plan is a braking profile along the path with ``status="fallback"`` and the risk it
carries.

Speed: the convex program is built once per (horizon, dt, number of event groups, tail bound)
with cvxpy parameters, compiled once (DPP), and re-solved by handing clarabel the matrices the
compiled maps give for the new parameters (:mod:`calperun_plan.speed_program`); the events are
built in batches (:mod:`calperun_plan.speed_events`), the undetected-object tube is a
:class:`~calperun_plan.tube.UndetectedTube` whose corridors are cached per path.

Horizon and timing: step k is compared with the perception's timestep k, so ``dt`` must equal
``perception.dt``; for steps beyond the perception's last timestep the last prediction is held
(``plan.info["held_steps"]`` lists them). The path is extended straight beyond its last pose
(and behind its first) so that the profile is never capped by the path's length.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import cvxpy as cp
import numpy as np

from calperun_plan.braking import braking_distances
from calperun_plan.chance import (
    TailBound,
    anchored_majorants,
    check_budget,
    inverse_tail,
    unit_label,
)
from calperun_plan.constraints import ChanceConstraints
from calperun_plan.plan import Plan, register_planner
from calperun_plan.reference import (  # noqa: F401  (registry helpers re-exported)
    ReferencePath,
    check_dt,
    check_horizon,
    check_initial_speed,
    guaranteed_budget,
    path_poses,
    registry_path,
    straightest,
    undetected_for_bound,
)
from calperun_plan.risk import check_bound
from calperun_plan.speed_events import SpeedFrame, ahead_groups, claim_direction, constant_groups
from calperun_plan.speed_program import capacity, speed_program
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


# ---------------------------------------------------------------------------------------------
def _claim_layer(frame: SpeedFrame, perception, budget) -> ChanceConstraints:
    """The chance-constraint layer that re-checks every profile's claim (one per call)."""
    cc = ChanceConstraints(perception, budget, footprint=frame.settings.footprint,
                           undetected=frame.settings.undetected)
    cc._steps[frame.n] = frame.objects  # the same object-steps, in the pairs' order
    return cc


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


def _braking_plan(perception, poses, n_steps, dt, v0, limits, settings, budget, reason) -> Plan:
    """The braking fallback, when no budget is certified."""
    frame = SpeedFrame(perception, poses, n_steps, dt, v0, limits, settings, budget)
    info = {"planner": "speed", "held_steps": frame.held, "n_object_steps": len(frame.pairs),
            "fallback_reason": reason, "modes": _mode_counts(frame.pairs)}
    return _make_plan(frame, _claim_layer(frame, perception, budget), _braking_profile(frame),
                      budget, "fallback", info, allocated=None)


def _optimize(perception, poses, n_steps, dt, v0, limits, settings, budget, t_start) -> Plan:
    """The profile under ``budget`` (the requested or the certified internal one)."""
    frame = SpeedFrame(perception, poses, n_steps, dt, v0, limits, settings, budget)
    evaluator = _claim_layer(frame, perception, budget)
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
    return plan


def _mode_counts(pairs) -> dict:
    out: dict = {}
    for p in pairs:
        out[p.mode] = out.get(p.mode, 0) + 1
    return out



def _solve(frame: SpeedFrame, budget: float, info: dict):
    """Majorisation-minimisation over the convex program; None when no plan meets the budget."""
    st = frame.settings
    n = frame.n
    pairs = frame.pairs
    const_groups = constant_groups(pairs)
    const_spend = float(sum(c for c, _ in const_groups))
    groups = ahead_groups(pairs)
    ahead = [i for g in groups for i in g]
    tube = frame.tube
    n_und = 1 if tube is None else len(frame.und_timesteps)
    shape = (capacity(len(groups), 4), n_und)
    prog = speed_program(n, frame.dt, shape[0], shape[1], st.tail)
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
    if ahead:
        x0 = np.minimum(0.5, budget / np.maximum([pairs[i].presence for i in ahead], 1e-300))
        y0 = np.minimum(inverse_tail(np.maximum(x0, 1e-300)), tb.y_max)
        for i, y in zip(ahead, y0):
            p = pairs[i]
            j = int(np.searchsorted(p.g_grid, p.offset - p.sigma * y, side="right")) - 1
            anchors[i] = frame.grid[max(j, 0)]
    # Undetected: anchor where the corridor alone would use half the budget (the ego cannot
    # go much farther), within each step's reach.
    u_anchor = frame.smax.copy()
    if tube is not None:
        for j, t in enumerate(frame.und_timesteps):
            k = n - 1 if len(frame.und_timesteps) == 1 else j
            idx = int(np.searchsorted(tube.row(t), 0.5 * budget, side="right")) - 1
            u_anchor[k] = min(frame.smax[k], tube.knots[max(idx, 0)])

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
            sol = prog.solve(values, st.solver_tolerance, st.solver_max_iter)
            status = sol.status
        except (cp.error.SolverError, ArithmeticError, ValueError) as exc:
            sol, status = None, f"error: {exc}"
        # Wall time of the solve (parameters to matrices, clarabel, unpacking).
        info["solve_wall_time"] = info.get("solve_wall_time", 0.0) + time.perf_counter() - t0
        info["solves"] = info.get("solves", 0) + 1
        info["mm_iterations"] = it
        info["solver_status"] = status
        if sol is not None:
            info["iterations"] += sol.iterations
            info["solve_time"] += sol.solve_time
        if sol is None or sol.s is None:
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
        s = np.maximum.accumulate(np.maximum(sol.s, 0.0))  # rounding below 0 / backwards
        y_opt = np.clip(sol.y, values["ylo"], tb.y_max)
        lines = values["la"][None, :] + y_opt[:, None] * values["lb"][None, :]
        allocated = const_spend + budget * float(values["pg"] @ lines.max(axis=1)
                                                 + np.sum(np.maximum(sol.u, 0)))
        obj = float(-sol.objective)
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
    if groups:
        x = np.minimum(0.5, budget / np.maximum(pg[:len(groups)], 1e-300))
        ylo[:len(groups)] = np.minimum(inverse_tail(x), st.tail.y_max)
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
    # Every ahead pair's G is known on the same grid: all majorants in one batch.
    idx = [i for members in groups for i in members]
    if idx:
        row = np.array([(pairs[i].step - 1) * G + g for g, members in enumerate(groups)
                        for i in members])
        last = np.array([pairs[i].step == n for i in idx])
        offset = np.array([pairs[i].offset for i in idx])
        anchor, value, left, right, ok = anchored_majorants(
            frame.grid, np.stack([pairs[i].g_grid for i in idx]), anchors[idx])
        a_lo[row], a_hi[row] = left, right
        if frame.settings.terminal_braking:
            # The last step's ahead constraints hold at the point where the ego would stop
            # braking from its final speed (safety beyond the horizon; G and its majorant are
            # nondecreasing, so this implies the step's own constraint).
            B_lo[row[last]], B_hi[row[last]] = left[last], right[last]
        c_lo[row] = value - left * anchor - offset
        c_hi[row] = value - right * anchor - offset
        exact = bool(ok.all())
    m_lo, m_hi = np.zeros(U), np.zeros(U)
    cu_lo, cu_hi = np.zeros(U), np.zeros(U)
    tube = frame.tube
    if tube is not None:
        for j, t in enumerate(frame.und_timesteps):
            k = n - 1 if len(frame.und_timesteps) == 1 else j
            m = tube.majorant(u_anchor[k], t)
            m_lo[j], m_hi[j] = m.left / scale, m.right / scale
            cu_lo[j] = (m.value - m.left * m.anchor) / scale
            cu_hi[j] = (m.value - m.right * m.anchor) / scale
            exact = exact and _is_exact(m, tube.knots, tube.row(t))
    values.update(a_lo=a_lo, a_hi=a_hi, B_lo=B_lo, B_hi=B_hi, c_lo=c_lo, c_hi=c_hi,
                  m_lo=m_lo, m_hi=m_hi, cu_lo=cu_lo, cu_hi=cu_hi)
    return exact


def _is_exact(m, knots, vals) -> bool:
    return bool(np.max(np.abs(m(knots) - vals)) < 1e-9)


def _braking_profile(frame: SpeedFrame) -> np.ndarray:
    """Arc positions of braking at the deceleration limit to a stop (exact kinematics)."""
    return braking_distances(frame.v0, frame.limits.deceleration, frame.n, frame.dt)[1:]


def _make_plan(frame, layer: ChanceConstraints, s, budget, status, info, allocated) -> Plan:
    """The plan of profile ``s``, claimed by the layer's exact re-check (``cc.risk``), given
    the directions the program's events used (so the claim is at most what they bound)."""
    s_all = np.concatenate([[0.0], s])
    poses = frame.path.pose(s_all)
    traj = Trajectory(poses, frame.dt, name="speed profile" if status == "ok" else "braking",
                      braking=status == "fallback")
    risk = layer.risk(poses, directions=[claim_direction(p) for p in frame.pairs],
                      modes=[p.mode for p in frame.pairs])
    risk.allocation["allocated"] = allocated
    total = risk.total
    n = frame.n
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
