"""Nonlinear MPC under a chance constraint (casadi, multiple shooting, ipopt).

:func:`plan_mpc` plans N steps of a kinematic bicycle (state x, y, heading, speed; controls
acceleration and steering angle) that follows a reference trajectory while

    P(collision with any object, detected or not, in steps 1..N) <= risk_budget.

**Chance constraints.** For every detected object and step k, a halfspace of the object's
location Gaussian contains the ego footprint grown by the object's radius at both poses of the
step (k-1 and k), so it contains their convex hull, the area swept in the step:

    n'(p_j - m) >= supp(n, theta_j) + r + sigma y,    j = k-1, k,

where ``n`` is a unit direction chosen at the linearisation point (the previous solution, or
for a cold start the convex speed profile along the reference under the same budget): among
the directions from ``m`` to the step's poses, the path's tangent and normal and rotations,
the one with the largest standardised margin there. ``supp(n, theta) = L/2 |n'h| + W/2 |n'h_perp|``
is how far the rectangular footprint reaches towards the object (``|.|`` smoothed from above,
so the constraint is conservative), ``sigma = sqrt(n' cov n)`` and ``y`` the tightening in
standard deviations. Its risk is ``p_obj Q(y)``; the tightenings are decision variables and
``sum_groups p Q(y) + undetected <= budget`` is a constraint of the NLP, so risk is allocated
over objects and steps by the optimiser. As in :mod:`calperun_plan.chance`, the events of one
tracked object with the same z-space direction are nested and share one ``y`` (a static object
gets one direction for the whole horizon, so it is a single event). Objects that cannot reach
any footprint the ego can reach in a step (checked with a halfspace around the reachable disc)
are charged that small risk as a constant instead, within ``clear_fraction`` of the budget.

These rows, their nested-group chains and risk weights are the chance-constraint layer's
parametric casadi form (:class:`~calperun_plan.constraints_casadi.CasadiChanceProgram`, the
one a user's own casadi NLP uses), filled each pass by its ``values`` from the directions
chosen here; the bicycle, cost, limits, warm start and fallback are this module's.

**Cost.** The MPC maximises progress along the reference path (final and mean), keeps close
to the path (lateral offset, heading) and penalises inputs and their rates; the speed limit
caps the speed (tracking the reference's speed is available as a weight, off by default). The
last step's chance constraints also hold where the ego would stop braking at the limit
(``terminal_braking``, not part of the claim).

**Soft constraints, verification, fallback.** The chance constraints carry non-negative slacks
penalised in the cost; ``plan.info["violation"]`` is the largest slack used (metres). After the
solve the claim is the chance-constraint layer's exact re-check of the planned poses
(:meth:`calperun_plan.constraints.ChanceConstraints.risk`, as for the speed profile and a user's
own planner: the area swept in each step, the NLP's halfspace directions among the candidates,
exact tails, the undetected-object risk of the plan's own corridor). The plan is "ok" if that
claim meets the budget. Otherwise the solve is repeated (up to ``passes``): re-linearised at its
solution when slack was used, under a budget lowered by the excess when the NLP's own estimate
was low, from the cold start when a warm start failed. If no pass verifies (or ipopt fails), the
plan is the convex speed profile along the reference under the same budget
(:func:`~calperun_plan.speed.optimize_speed`, with its own verified claim; ``info["source"] =
"speed profile"``, ``info["mpc_failure"]`` says why) when that meets the budget, else straight
braking at the deceleration limit with ``status="fallback"`` and the risk it carries.

**Undetected objects.** ``"static"``: ``p_uo`` at timestep 0 of the corridor the plan sweeps;
``"per_step"``: the sum over steps of ``p_uo`` of step k's corridor at timestep k. Inside the
NLP the static charge is a convex majorant (anchored at the linearisation point) of ``p_uo`` of
the corridor swept along the reference path, as a function of the progress along it; the
per-step charge uses that corridor's value at each step's reach (a constant). These only steer
the NLP (the ego may leave the path by up to the lateral-deviation limit): the final claim is
the exact value of the plan's own corridor (the union of its step corridors), and a claim
above the budget sends the NLP round again under a lowered budget.

**Warm start.** The returned plan's ``info["warm_start"]`` holds the solution; passing the plan
as ``warm_start`` to the next call shifts it by one step (the new last state is the old one
driven on by the last control, so the start meets the dynamics) and starts ipopt from it
(primal and dual, with a small barrier parameter and without gradient scaling:
:data:`~calperun_plan.mpc_program.WARM_OPTIONS`), and skips the cold start's second
linearisation pass. The chance rows are re-linearised every frame, so the tightenings and
slacks of a warm (or re-linearised) start are set where the new rows hold at its poses
(:meth:`~calperun_plan.mpc_program.MPCProgram.start_tightenings`). The casadi functions and ipopt
solvers are built once per problem size and settings and kept across calls
(:mod:`calperun_plan.mpc_program`; :func:`~calperun_plan.mpc_program.compile_sizes` builds
them at start-up).

Horizon and timing follow :func:`calperun_plan.speed.optimize_speed`: ``dt`` must equal
``perception.dt`` and the last prediction is held beyond the perception's horizon.
"""

from __future__ import annotations

import time

import numpy as np

from calperun_plan.chance import TailBound, check_budget, tail
from calperun_plan.constraints_casadi import lanes_needed
from calperun_plan.constraints_path import capacity
from calperun_plan.mpc_frame import MPCFrame, clear_cost
from calperun_plan.mpc_program import bicycle_function, mpc_program, solver_option_error
from calperun_plan.mpc_settings import (  # noqa: F401  (public names of this module)
    MPCLimits,
    MPCSettings,
    MPCWeights,
    SolverOptions,
    Vehicle,
)
from calperun_plan.plan import Plan, Risk, register_planner
from calperun_plan.reference import (
    check_dt,
    check_horizon,
    check_initial_speed,
    guaranteed_budget,
    registry_path,
    undetected_for_bound,
)
from calperun_plan.risk import check_bound
from calperun_plan.speed import SpeedLimits, SpeedSettings, optimize_speed
from calperun_plan.trajectories import Trajectory
from perception.validation import finite_array


# ---------------------------------------------------------------------------------------------
def _claimed(problem: MPCFrame, pairs, poses) -> Risk:
    """Exact claimed risk of the poses (N+1, 3): the layer's re-check (``cc.risk``), given
    the directions the NLP's halfspaces used (constrained) or the direction to the object
    (clear events).

    The layer's directions point from the ego towards the object (its halfspace is
    ``d'(m - p) >= supp + r + sigma y``), as :func:`_solve_once` passes them to
    ``values``; an :class:`~calperun_plan.mpc_frame.MPCEvent`'s points the other way, so it
    is negated here too: the program's own halfspaces are then candidates of the re-check,
    and the claim is at most what they bound for the same poses.

    The layer tries its own candidates with and without the given ones, so passing the
    program's directions can only lower the claim for the same poses.
    """
    directions = []
    for p in pairs:
        if p.mode == "constrained":
            directions.append(-p.direction)
        else:
            to = p.obj.mean - problem.state[:2]
            directions.append(to if np.hypot(*to) > 1e-9 else None)
    return problem.layer.risk(poses, directions=directions, modes=[p.mode for p in pairs])


def plan_mpc(perception, state, reference, risk_budget, horizon: int | None = None,
             dt: float | None = None, settings: MPCSettings | None = None, *,
             warm_start: Plan | None = None, guarantee=None) -> Plan:
    """Chance-constrained nonlinear MPC step.

    Parameters
    ----------
    perception : Perception
    state : array_like of shape (4,)
        (x, y, heading, speed) of the ego in ego-frame metres, radians and m/s (speed >= 0).
    reference : Trajectory
        The trajectory to follow: its poses give the path (extended straight beyond its end),
        its step speeds the reference speed (the last one held).
    risk_budget : float
        Largest allowed probability of at least one collision over the horizon, in (0, 1).
    horizon : int, optional
        Number of steps N (default ``perception.n_timesteps - 1``, or the reference's number of
        steps for a single-timestep perception).
    dt : float, optional
        Must equal ``perception.dt`` (the default).
    settings : MPCSettings, optional
    warm_start : Plan, optional
        The previous call's plan (from the same problem size): ipopt starts from its solution
        shifted by one step.
    guarantee : RiskGuarantee, optional
        As for :func:`~calperun_plan.speed.optimize_speed`: plan under the internal budget it
        certifies for ``risk_budget``, brake (status "fallback") when it certifies none;
        ``info["internal_budget"]`` and ``info["guarantee"]`` say which and why, the plan's
        ``budget`` stays ``risk_budget``.

    Returns
    -------
    Plan
        ``trajectory`` (the planned poses), ``risk`` (claimed, re-evaluated exactly, with the
        allocation: ``units``, ``delta`` units × N, ``modes``, ``undetected``, ``allocated``,
        ``groups``), ``status`` ("ok" or "fallback"), ``info``: ``solver_status``,
        ``iterations`` and ``solve_time`` (ipopt, summed over passes), ``passes``,
        ``warm_started``, ``violation`` (largest slack, metres), ``risk_violation``,
        ``states`` (4 × N+1), ``controls`` (2 × N), ``setup_time``, ``total_time``,
        ``held_steps``, ``warm_start`` (for the next call) and, for a fallback,
        ``fallback_reason``.

    Raises
    ------
    TypeError
        For a reference that is not a Trajectory, settings that are not MPCSettings, a state
        that is not numeric, or a warm start that is not a Plan.
    ValueError
        For a budget outside (0, 1), NaN or badly shaped state, dt different from the
        perception's, bad settings or an ipopt option ipopt refuses (naming the
        ``settings.solver`` field), a state speed that braking cannot bring under the limit
        within the horizon, or a warm start from another horizon or with malformed data.
        Solver failures give the fallback plan.

    Notes
    -----
    A plan is "ok" only if it is dynamically feasible from ``state``: the NLP's (whose first
    state is ``state``; a speed above the limit is braked at the deceleration limit), or the
    speed-profile guide moved rigidly onto the state, used only when the bicycle can drive it
    (heading change per step within the steering limit, motion within its slip angle, within
    the lateral-deviation limit; otherwise ``info["guide_rejected"]`` says why).
    """
    t_start = time.perf_counter()
    budget = check_budget(risk_budget)
    settings = MPCSettings() if settings is None else settings
    if not isinstance(settings, MPCSettings):
        raise TypeError(f"settings must be MPCSettings, got {type(settings).__name__}")
    if not isinstance(reference, Trajectory):
        raise TypeError(f"reference must be a Trajectory, got {type(reference).__name__}")
    state = finite_array(state, "state", shape=(4,))
    n = check_horizon(horizon, perception, reference.n_steps)
    dt = check_dt(dt, perception, n)
    lim = settings.limits
    state[3] = check_initial_speed(float(state[3]), "state speed", lim.speed, lim.deceleration,
                                   n, dt)
    prev = _check_warm_start(warm_start, n)
    bound = "union" if settings.undetected == "static" else "boole"
    internal, why = guaranteed_budget(guarantee, budget, bound, "mpc")
    if internal is None:
        problem = MPCFrame(perception, state, reference, n, dt, budget, settings)
        poses = problem.fallback_poses()
        pairs = problem.pairs(poses)
        plan = _make_plan(problem, poses, _claimed(problem, pairs, poses), "fallback", None,
                          {"planner": "mpc", "source": "braking", "fallback_reason": why,
                           "held_steps": problem.held})
    else:
        plan = _plan(perception, state, reference, n, dt, internal, settings, prev, t_start)
    if guarantee is not None:
        plan = Plan(plan.trajectory, plan.risk, plan.status, budget,
                    dict(plan.info, internal_budget=internal, guarantee=why))
    plan.info["total_time"] = time.perf_counter() - t_start
    return plan


def _plan(perception, state, reference, n, dt, budget, settings, prev, t_start) -> Plan:
    """The MPC plan under ``budget`` (the requested or the certified internal one)."""
    problem = MPCFrame(perception, state, reference, n, dt, budget, settings)
    info = {"planner": "mpc", "source": "mpc", "held_steps": problem.held, "iterations": 0,
            "solve_time": 0.0, "solver": "ipopt", "setup_time": 0.0}
    guess_poses, z0, lam = _initial_guess(problem, prev)
    info["setup_time"] = time.perf_counter() - t_start
    plan = None
    warm = prev is not None
    info["warm_started"] = warm
    for _ in range(settings.passes + int(warm)):
        # Linearise at the current guess; solve; verify. Another pass (re-linearised at the
        # solution) only when the slacks were used or the verified claim missed the budget; a
        # warm start that does not verify is retried from the cold start.
        pairs = problem.pairs(guess_poses)
        result = _solve_once(problem, pairs, z0, lam, info)
        verified = False
        if result is not None:
            X, U, allocated, violation, new_start, lam_all = result
            poses = X[:3].T.copy()
            risk = _claimed(problem, pairs, poses)
            total = risk.total
            info.update(violation=violation, states=X, controls=U)
            verified = total <= budget * (1 + 1e-9)
            if verified and (plan is None or poses[-1, 0] >= plan.trajectory.progress - 1e-6):
                plan = _make_plan(problem, poses, risk, "ok", allocated, info)
                plan.info["warm_start"] = {"n": n, "X": X, "U": U, "rest": new_start["rest"],
                                           "lam": lam_all}
            if not verified:
                info["fallback_reason"] = (f"claimed risk {total:.3g} exceeds the budget after "
                                           f"the exact re-evaluation (largest slack "
                                           f"{violation:.3g} m)")
                if violation <= settings.violation_tolerance:
                    # The NLP's own estimate was too low (the undetected risk of the tube
                    # along the path, or the smoothed geometry): plan the next pass under a
                    # budget lowered by the excess.
                    problem.internal_budget -= 2.0 * (total - budget) + 1e-3 * budget
            elif violation <= settings.violation_tolerance:
                break
        if problem.internal_budget <= 0:
            break
        if not verified and warm:
            guess_poses, z0, lam = _initial_guess(problem, None)
            warm = False
            continue
        if result is None:
            break
        guess_poses, z0, lam = poses, new_start, lam_all
    if plan is not None:
        plan.info.pop("fallback_reason", None)
        for key in ("iterations", "solve_time", "passes", "solver_status"):
            plan.info[key] = info.get(key)
    if plan is None:
        # No NLP solution verified. The convex speed profile along the reference under the
        # same budget (the cold start's guide) is a verified plan too: use it when it meets
        # the budget, else brake.
        if problem.guide is None:
            _initial_guess(problem, None)
        guide = problem.guide
        infeasible = _guide_infeasibility(problem, guide) if guide.status == "ok" else None
        if infeasible is not None:
            info["guide_rejected"] = infeasible
        if guide.status == "ok" and guide.risk.total <= budget and infeasible is None:
            info["source"] = "speed profile"
            info["mpc_failure"] = info.pop("fallback_reason", info.get("solver_status"))
            merged = dict(guide.info)
            # The unverified NLP solution's states do not describe the guide.
            merged.update({k: v for k, v in info.items()
                           if k not in ("states", "controls", "violation")})
            plan = Plan(guide.trajectory, guide.risk, "ok", budget, merged)
        elif infeasible is not None:
            guide_reason = f"the speed-profile guide is not feasible from the state: {infeasible}"
        elif guide.status != "ok":
            guide_reason = "the speed-profile guide fell back too"
        else:
            guide_reason = (f"the speed-profile guide's claimed risk {guide.risk.total:.3g} "
                            "exceeds the budget")
    if plan is None:
        poses = problem.fallback_poses()
        pairs = problem.pairs(poses)  # directions from each object to the braking poses
        risk = _claimed(problem, pairs, poses)
        mpc_reason = info.get("fallback_reason") or f"ipopt status {info.get('solver_status')}"
        info["fallback_reason"] = f"{mpc_reason}; {guide_reason}"
        plan = _make_plan(problem, poses, risk, "fallback", None, info)
    return plan


def _initial_guess(problem: MPCFrame, prev):
    """Poses for linearisation, the primal start and the duals for ipopt.

    A warm start shifts the previous solution by one step (dropping its first pose, repeating
    the last) and moves it rigidly so that its new first pose is the current state: this works
    whether successive frames share a world frame or are each in the ego frame.
    """
    n = problem.n
    if prev is not None:
        Xp, Up = prev["X"], prev["U"]
        X = np.concatenate([Xp[:, 1:], Xp[:, -1:]], axis=1)
        U = np.concatenate([Up[:, 1:], Up[:, -1:]], axis=1)
        # The new last state: the old last one driven on by the repeated last control, so
        # that the shifted start meets the dynamics in every step (repeating the last state
        # would leave a gap of a step's travel).
        step = bicycle_function(problem.dt, problem.settings.vehicle.wheelbase)
        X[:, n] = np.asarray(step(X[:, n - 1], U[:, n - 1])).ravel()
        dth = problem.state[2] - X[2, 0]
        c, s = np.cos(dth), np.sin(dth)
        rel = X[:2] - X[:2, :1]
        X[:2] = problem.state[:2, None] + np.array([[c, -s], [s, c]]) @ rel
        X[2] = X[2] + dth
        X[:, 0] = problem.state
        start = {"X": X, "U": U, "rest": prev["rest"], "u_prev": Up[:, 0]}
        return X[:3].T.copy(), start, prev["lam"]
    # Cold: the convex speed profile along the reference path under the same budget (it
    # keeps the chance constraints, so ipopt starts near a feasible point with useful
    # linearisation directions); the braking profile if that falls back.
    st = problem.settings
    lim = st.limits
    dt = problem.dt
    speed_limits = SpeedLimits(speed=lim.speed, acceleration=lim.acceleration,
                               deceleration=lim.deceleration, jerk=None,
                               lateral_acceleration=lim.lateral_acceleration)
    speed_settings = SpeedSettings(footprint=st.vehicle.footprint, undetected=st.undetected,
                                   clear_fraction=st.clear_fraction,
                                   tail=TailBound(st.y_max), max_iterations=2)
    start_v = problem.state[3]  # the guide starts from the state (braking if above the limit)
    path = problem.path.pose(problem.s_start + np.linspace(0.0, problem.reach[-1] + 1.0, 200))
    # The reference moved rigidly onto the state (position and heading), so that the guide is
    # a plan from the state: a small heading error turns it slightly away from the reference
    # (checked against the lateral-deviation limit before the guide is used as a plan).
    turn = float(np.angle(np.exp(1j * (problem.state[2] - path[0, 2]))))
    c, s_ = np.cos(turn), np.sin(turn)
    rel = path[:, :2] - path[0, :2]
    path[:, :2] = problem.state[:2] + rel @ np.array([[c, s_], [-s_, c]])
    path[:, 2] += turn
    guide = optimize_speed(problem.perception, path, problem.budget, n, dt, speed_limits,
                           initial_speed=start_v, settings=speed_settings)
    problem.guide = guide
    poses = guide.trajectory.poses.copy()
    poses[0] = problem.state[:3]
    speeds = np.concatenate([[problem.state[3]], guide.info["speeds"]])
    X = np.zeros((4, n + 1))
    X[:3] = poses.T
    X[3] = np.clip(speeds, 0.0, problem.vmax)
    U = np.zeros((2, n))
    U[0] = np.clip(np.diff(X[3]) / dt, -lim.deceleration, lim.acceleration)
    dth = np.diff(np.unwrap(X[2]))
    with np.errstate(divide="ignore", invalid="ignore"):
        kappa = np.where(X[3, 1:] > 1e-3, dth / (X[3, 1:] * dt), 0.0)
    U[1] = np.clip(np.arctan(kappa * st.vehicle.wheelbase), -lim.steering, lim.steering)
    return poses, {"X": X, "U": U, "rest": None, "u_prev": np.zeros(2)}, None


def _solve_once(problem: MPCFrame, pairs, start, lam, info):
    """Fill, solve and unpack; None on solver failure."""
    st = problem.settings
    n, dt = problem.n, problem.dt
    held = [p.obj for p in pairs if p.mode == "constrained"]
    prog = mpc_program(n, dt, capacity(lanes_needed(held), 2), st)
    guess_X = start["X"]
    proj_xi, proj_q, proj_t, _ = problem.path.project(guess_X[:2, 1:].T)
    theta_ref = problem.path.pose(proj_xi)[:, 2]
    # Unwrap the reference heading near the guess's heading.
    theta_ref = theta_ref + 2 * np.pi * np.round((guess_X[2, 1:] - theta_ref) / (2 * np.pi))
    ref = np.vstack([proj_q.T, proj_t.T, theta_ref, problem.v_ref, proj_xi])
    # The layer fills the chance constraints: the constrained object-steps with the
    # directions chosen here (from the ego towards the object), the clear ones charged as a
    # constant, under the internal budget.
    const = _clear_constant(pairs)
    chance = prog.chance.values(
        problem.layer, directions=[-p.direction if p.mode == "constrained" else None
                                   for p in pairs], charge=const,
        budget=problem.internal_budget)
    if chance.budget_left <= 0:
        info["solver_status"] = "not solved: constant events exceed the budget"
        return None
    scal = np.array(problem.undetected_majorant(float(proj_xi[-1])))
    params = np.concatenate([problem.state, start["u_prev"], ref.T.ravel(), chance.p, scal])
    lbg, ubg = prog.lbg.copy(), prog.ubg.copy()
    lbg[prog.chance_start:prog.chance_end] = chance.lbg
    ubg[prog.chance_start:prog.chance_end] = chance.ubg
    lim = st.limits
    big = np.inf
    lbx = np.concatenate([
        np.tile([-big, -big, -big, 0.0], n + 1), np.tile([-lim.deceleration, -lim.steering], n),
        chance.lbx, [0.0]])
    ubx = np.concatenate([
        np.column_stack([np.full((n + 1, 3), big), problem.vmax]).ravel(),
        np.tile([lim.acceleration, lim.steering], n), chance.ubx, [big]])
    y_lower = chance.lbx[:prog.n_pairs]
    rest = start.get("rest")
    if rest is not None and len(rest) == 2 * prog.n_pairs + 1:
        y0, e0, uu0 = rest[:prog.n_pairs], rest[prog.n_pairs:-1], rest[-1:]
    else:
        y0, e0, uu0 = np.full(prog.n_pairs, st.y_max), np.zeros(prog.n_pairs), np.zeros(1)
    X0 = start["X"].copy()
    X0[3] = np.clip(X0[3], 0.0, problem.vmax)
    U0 = np.clip(start["U"], [[-lim.deceleration], [-lim.steering]],
                 [[lim.acceleration], [lim.steering]])
    z0 = np.concatenate([X0.T.ravel(), U0.T.ravel(), np.clip(y0, y_lower, st.y_max),
                         np.maximum(e0, 0.0), np.maximum(uu0, 0.0)])
    solver = prog.cold
    warm = lam is not None and len(lam["g"]) == len(lbg) and len(lam["x"]) == len(z0)
    if warm:
        # The rows were re-linearised since that solution (new directions, data): start the
        # tightenings and slacks where the new rows hold at its poses.
        z0 = prog.start_tightenings(z0, params, lbx, ubx, lbg, ubg)
    args = dict(x0=z0, p=params, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
    if warm:
        args.update(lam_g0=lam["g"], lam_x0=lam["x"])
        solver = prog.warm
    t0 = time.perf_counter()
    try:
        sol = solver(**args)
    except RuntimeError as exc:  # casadi reports evaluation errors this way
        info["solver_status"] = f"error: {exc}"
        return None
    info["solve_time"] += time.perf_counter() - t0
    stats = solver.stats()
    info["iterations"] += int(stats.get("iter_count", 0))
    info["solver_status"] = stats.get("return_status", "unknown")
    if info["solver_status"] == "Invalid_Option":
        raise solver_option_error(st, "ipopt returned Invalid_Option")
    info["passes"] = info.get("passes", 0) + 1
    if not stats.get("success", False) and info["solver_status"] != "Solved_To_Acceptable_Level":
        return None
    z = np.asarray(sol["x"]).ravel()
    if not np.all(np.isfinite(z)):
        info["solver_status"] = "non-finite solution"
        return None
    X, U, Y, E, UU = prog.split(z)
    # ipopt meets bounds to its tolerance (1e-8); a speed of -1e-9 is a stopped ego.
    X[3] = np.where((X[3] < 0) & (X[3] > -1e-6), 0.0, X[3])
    allocated = (const + float(chance.weights @ tail(np.clip(Y, 0, st.y_max)))
                 + problem.budget * float(UU[0]))
    violation = float(E.max()) if E.size else 0.0
    new_start = {"X": X, "U": U, "rest": np.concatenate([Y, E, UU]),
                 "u_prev": start["u_prev"]}
    lam_all = {"g": np.asarray(sol["lam_g"]).ravel(), "x": np.asarray(sol["lam_x"]).ravel()}
    return X, U, allocated, violation, new_start, lam_all


def _clear_constant(pairs) -> float:
    members: dict = {}
    for p in pairs:
        if p.mode == "clear":
            members.setdefault(p.obj.unit, []).append(p)
    return float(sum(clear_cost(m) for m in members.values()))


def _make_plan(problem: MPCFrame, poses, risk: Risk, status, allocated, info) -> Plan:
    traj = Trajectory(poses, problem.dt, name="mpc" if status == "ok" else "braking",
                      braking=status == "fallback")
    risk.allocation["allocated"] = allocated
    info = dict(info)
    info["risk_violation"] = max(0.0, risk.total - problem.budget)
    return Plan(traj, risk, status, problem.budget, info)


def _check_warm_start(warm_start, n: int):
    """The previous solution in ``warm_start`` (a Plan from :func:`plan_mpc` over the same
    horizon), None for no warm start or a plan without one (a fallback or a guide)."""
    if warm_start is None:
        return None
    if not isinstance(warm_start, Plan):
        raise TypeError(f"warm_start must be a Plan returned by plan_mpc, got "
                        f"{type(warm_start).__name__}")
    prev = warm_start.info.get("warm_start")
    if prev is None:
        return None
    if not isinstance(prev, dict) or not {"n", "X", "U", "rest", "lam"} <= set(prev):
        raise ValueError("warm_start.info['warm_start'] must be the solution plan_mpc stores")
    if prev["n"] != n:
        raise ValueError(f"warm_start is a plan over {prev['n']} steps, but horizon is {n}")
    X, U = (np.asarray(prev[k], dtype=float) for k in ("X", "U"))
    if X.shape != (4, n + 1) or U.shape != (2, n):
        raise ValueError(f"warm_start states and controls must have shapes (4, {n + 1}) and "
                         f"(2, {n}), got {X.shape} and {U.shape}")
    if not (np.all(np.isfinite(X)) and np.all(np.isfinite(U))):
        raise ValueError("warm_start states and controls contain NaN or infinite values")
    return dict(prev, X=X, U=U)


def _guide_infeasibility(problem: MPCFrame, guide: Plan) -> str | None:
    """Why the speed-profile guide is not a plan the vehicle can drive from the state (None
    when it is): it follows the path from the state's position, so its heading, the direction
    it moves in and its turning must all be within the bicycle's reach."""
    st = problem.settings
    lim, veh = st.limits, st.vehicle
    poses, dt = guide.trajectory.poses, problem.dt
    start = problem.state[:3]
    gap = max(float(np.hypot(*(poses[0, :2] - start[:2]))),
              abs(float(np.angle(np.exp(1j * (poses[0, 2] - start[2]))))))
    if gap > 1e-6:
        return f"it starts {gap:.3g} (m or rad) away from the state"
    v_mean = np.asarray(guide.info["speeds"], dtype=float)
    # The bicycle's largest slip angle and yaw rate per step (at the largest speed within it).
    lr = veh.wheelbase / 2
    beta = float(np.arctan(lr / veh.wheelbase * np.tan(lim.steering)))
    v_high = v_mean + max(lim.acceleration, lim.deceleration) * dt / 2
    dtheta = np.diff(np.unwrap(poses[:, 2]))
    yaw_reach = v_high * dt * np.sin(beta) / lr
    worst = int(np.argmax(np.abs(dtheta) - yaw_reach))
    if abs(dtheta[worst]) > yaw_reach[worst] + 1e-6:
        return (f"its heading turns {abs(dtheta[worst]):.3g} rad in step {worst + 1}, the "
                f"steering limit allows {yaw_reach[worst]:.3g} rad")
    chord = np.diff(poses[:, :2], axis=0)
    moving = np.hypot(chord[:, 0], chord[:, 1]) > 1e-6
    mid = poses[:-1, 2] + dtheta / 2
    slip = np.abs(np.angle(np.exp(1j * (np.arctan2(chord[:, 1], chord[:, 0]) - mid))))
    slip = np.where(moving, slip - np.abs(dtheta) / 2, 0.0)
    worst = int(np.argmax(slip))
    if slip[worst] > beta + 1e-3:
        return (f"it moves {slip[worst]:.3g} rad off the vehicle's heading in step {worst + 1} "
                f"(the bicycle's largest slip angle is {beta:.3g} rad)")
    _, q, _, _ = problem.path.project(poses[1:, :2])
    off = float(np.max(np.hypot(*(poses[1:, :2] - q).T)))
    if off > lim.lateral_deviation + 1e-6:
        return (f"it runs {off:.3g} m from the reference, beyond the lateral-deviation limit "
                f"({lim.lateral_deviation:g} m)")
    return None


# ---------------------------------------------------------------------------------------------
def mpc_planner(perception, risk_budget, *, candidates=None, bound: str = "union",
                reference: Trajectory | None = None, state=None,
                settings: MPCSettings | None = None, guarantee=None, **unused) -> Plan:
    """Planner-registry entry for :func:`plan_mpc`.

    Follows ``reference`` (default: the straightest trajectory of ``candidates``, or a straight
    10 m/s path) from ``state`` (default: at the reference's start with its first step's
    speed) over the candidates' number of steps. ``bound`` maps to the undetected-object
    charge as for the speed planner ("union" -> static, "boole" -> per step). Other keyword
    arguments are rejected.
    """
    if unused:
        raise ValueError(f"the mpc planner does not take {sorted(unused)}")
    check_bound(bound)
    reference, horizon = registry_path(perception, candidates, reference)
    if settings is None:
        settings = (MPCSettings() if candidates is None
                    else MPCSettings(vehicle=Vehicle(footprint=candidates.footprint)))
    settings = undetected_for_bound(settings, bound)
    if state is None:
        p0 = reference.poses[0]
        state = (p0[0], p0[1], p0[2], float(reference.step_lengths[0] / reference.dt))
    return plan_mpc(perception, state, reference, risk_budget, horizon, settings=settings,
                    guarantee=guarantee)


register_planner("mpc", mpc_planner)
