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

**Cost.** The MPC maximises progress along the reference path (final and mean), keeps close
to the path (lateral offset, heading) and penalises inputs and their rates; the speed limit
caps the speed (tracking the reference's speed is available as a weight, off by default). The
last step's chance constraints also hold where the ego would stop braking at the limit
(``terminal_braking``, not part of the claim).

**Soft constraints, verification, fallback.** The chance constraints carry non-negative slacks
penalised in the cost; ``plan.info["violation"]`` is the largest slack used (metres). After the
solve the claimed risk is re-evaluated exactly for the planned poses (true ``Q``, unsmoothed
footprint support, the undetected-object risk of the plan's own corridor). The plan is "ok" if
that claim meets the budget. Otherwise the solve is repeated (up to ``passes``): re-linearised
at its solution when slack was used, under a budget lowered by the excess when the NLP's own
estimate was low, from the cold start when a warm start failed. If no pass verifies (or ipopt
fails), the plan is the convex speed profile along the reference under the same budget
(:func:`~calperun_plan.speed.optimize_speed`, with its own verified claim;
``info["source"] = "speed profile"``, ``info["mpc_failure"]`` says why) when that meets the
budget, else straight braking at the deceleration limit with ``status="fallback"`` and the
risk it carries.

**Undetected objects.** ``"static"``: ``p_uo`` at timestep 0 of the corridor the plan sweeps;
``"per_step"``: the sum over steps of ``p_uo`` of step k's corridor at timestep k. Inside the
NLP the static charge is a convex majorant (anchored at the linearisation point) of ``p_uo`` of
the corridor swept along the reference path, as a function of the progress along it; the
per-step charge uses that corridor's value at each step's reach (a constant). These only steer
the NLP (the ego may leave the path by up to the lateral-deviation limit): the final claim is
the exact value of the plan's own corridor (the union of its step corridors), and a claim
above the budget sends the NLP round again under a lowered budget.

**Warm start.** The returned plan's ``info["warm_start"]`` holds the solution; passing the plan
as ``warm_start`` to the next call shifts it by one step and starts ipopt from it (primal and
dual), and skips the cold start's second linearisation pass. Solvers are compiled once per
problem size and cached.

Horizon and timing follow :func:`calperun_plan.speed.optimize_speed`: ``dt`` must equal
``perception.dt`` and the last prediction is held beyond the perception's horizon.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, fields

import casadi as ca
import numpy as np
import shapely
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
from calperun_plan.speed import (
    ReferencePath,
    SpeedLimits,
    SpeedSettings,
    _capacity,
    _check_dt,
    _horizon,
    optimize_speed,
    registry_path,
    stop_corridors,
    undetected_for_bound,
)
from calperun_plan.trajectories import Footprint, Trajectory
from perception.validation import positive

UNDETECTED_MODES = ("static", "per_step")


@dataclass(frozen=True)
class Vehicle:
    """Kinematic bicycle with the reference point at the footprint's centre.

    Parameters
    ----------
    wheelbase : float, default=2.8
        Metres; the centre of gravity is taken midway (``l_r = wheelbase / 2``).
    footprint : Footprint
        Rectangle centred on the pose (default 4.5 × 2.0 m).
    """

    wheelbase: float = 2.8
    footprint: Footprint = field(default_factory=Footprint)

    def __post_init__(self):
        positive(self.wheelbase, "vehicle.wheelbase")
        if not isinstance(self.footprint, Footprint):
            raise ValueError("vehicle.footprint must be a Footprint")


@dataclass(frozen=True)
class MPCLimits:
    """State and input limits.

    Parameters
    ----------
    speed : float, default=10.0
        m/s (no reversing).
    acceleration, deceleration : float, default=2.5, 6.0
        m/s²; the deceleration limit is also the fallback's.
    steering : float, default=0.5
        Largest steering angle, rad.
    steering_rate : float, default=0.7
        rad/s.
    lateral_acceleration : float, default=4.0
        ``v² tan(delta) / wheelbase`` limit, m/s².
    lateral_deviation : float, default=2.0
        Largest distance of the ego's position from the reference path, metres.
    """

    speed: float = 10.0
    acceleration: float = 2.5
    deceleration: float = 6.0
    steering: float = 0.5
    steering_rate: float = 0.7
    lateral_acceleration: float = 4.0
    lateral_deviation: float = 2.0

    def __post_init__(self):
        for f in fields(self):
            positive(getattr(self, f.name), f"limits.{f.name}")


@dataclass(frozen=True)
class MPCWeights:
    """Cost weights (all >= 0).

    ``lateral``, ``heading``: squared distance from and heading error to the reference path;
    ``speed``: squared error to the reference's speed (off by default: the planner maximises
    progress, as the speed profile does, and the speed limit caps it); ``progress``: reward per
    metre of final progress along the path; ``progress_all``: reward of the mean progress over
    the steps; ``acceleration``, ``steering`` and their ``_rate`` variants:
    squared inputs and input changes per second; ``slack``: L1 and L2 penalty of the chance
    constraints' slacks.
    """

    lateral: float = 1.0
    heading: float = 2.0
    speed: float = 0.0
    progress: float = 1.0
    progress_all: float = 0.1
    acceleration: float = 0.1
    steering: float = 1.0
    acceleration_rate: float = 0.02
    steering_rate: float = 1.0
    slack: float = 1e4

    def __post_init__(self):
        for f in fields(self):
            positive(getattr(self, f.name), f"weights.{f.name}", allow_zero=True)


@dataclass(frozen=True)
class SolverOptions:
    """ipopt options (quiet by default). ``acceptable_iter`` consecutive iterations within
    ``acceptable_tol`` end the solve (ipopt's default of 15 mostly polishes digits that the
    plan does not need)."""

    max_iter: int = 150
    tol: float = 1e-6
    acceptable_tol: float = 1e-4
    acceptable_iter: int = 2
    max_cpu_time: float = 5.0
    linear_solver: str = "mumps"
    print_level: int = 0

    def __post_init__(self):
        for name in ("max_iter", "print_level", "acceptable_iter"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise ValueError(f"solver.{name} must be a non-negative integer, got {v!r}")
        for name in ("tol", "acceptable_tol", "max_cpu_time"):
            positive(getattr(self, name), f"solver.{name}")


@dataclass(frozen=True)
class MPCSettings:
    """Everything :func:`plan_mpc` needs besides the perception, state and reference.

    Parameters
    ----------
    vehicle, limits, weights, solver : dataclasses
    y_max : float, default=7.0
        Largest tightening, standard deviations (an event is charged at least ``Q(7)``).
    clear_fraction : float, default=0.1
        Share of the budget that constant ("clear") events may take.
    undetected : {"static", "per_step"}, default="static"
    passes : int, default=3
        Largest number of linearisation passes; a pass is repeated (re-linearised at its
        solution) only when it used slack beyond ``violation_tolerance`` or its verified claim
        missed the budget.
    terminal_braking : bool, default=True
        The last step's chance constraints also hold where the ego would stop braking at the
        deceleration limit from its final state (a constraint for safety beyond the horizon;
        the claimed risk covers steps 1..N).
    violation_tolerance : float, default=1e-3
        Slack (metres) below which a solution is accepted without another pass.
    support_smoothing : float, default=0.05
        ``|a|`` in the footprint support is replaced by ``sqrt(a² + eps²) >= |a|``.
    undetected_spacing : float, default=1.0
    undetected_points : int, default=25
        Stopping points of the undetected-risk tube, as in
        :class:`~calperun_plan.speed.SpeedSettings` (fewer: inside the NLP the tube only
        steers; the claim is the plan's exact corridor).
    """

    vehicle: Vehicle = field(default_factory=Vehicle)
    limits: MPCLimits = field(default_factory=MPCLimits)
    weights: MPCWeights = field(default_factory=MPCWeights)
    solver: SolverOptions = field(default_factory=SolverOptions)
    y_max: float = 7.0
    clear_fraction: float = 0.1
    undetected: str = "static"
    passes: int = 3
    terminal_braking: bool = True
    violation_tolerance: float = 1e-3
    support_smoothing: float = 0.05
    undetected_spacing: float = 1.0
    undetected_points: int = 25

    def __post_init__(self):
        for name, cls in (("vehicle", Vehicle), ("limits", MPCLimits), ("weights", MPCWeights),
                          ("solver", SolverOptions)):
            if not isinstance(getattr(self, name), cls):
                raise ValueError(f"settings.{name} must be a {cls.__name__}")
        TailBound(self.y_max)  # validates y_max
        if not (isinstance(self.clear_fraction, int | float)
                and np.isfinite(self.clear_fraction) and 0 <= self.clear_fraction < 1):
            raise ValueError(f"settings.clear_fraction must lie in [0, 1), "
                             f"got {self.clear_fraction!r}")
        if self.undetected not in UNDETECTED_MODES:
            raise ValueError(f"settings.undetected must be one of {UNDETECTED_MODES}, "
                             f"got {self.undetected!r}")
        for name in ("passes", "undetected_points"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"settings.{name} must be a positive integer, got {v!r}")
        positive(self.support_smoothing, "settings.support_smoothing")
        positive(self.violation_tolerance, "settings.violation_tolerance")
        if not isinstance(self.terminal_braking, bool):
            raise ValueError("settings.terminal_braking must be a bool")
        positive(self.undetected_spacing, "settings.undetected_spacing")


# ---------------------------------------------------------------------------------------------
def _support(n, theta, footprint: Footprint, eps):
    """How far the footprint at heading ``theta`` reaches along ``-n`` from its centre (casadi
    or numpy; ``eps > 0`` smooths ``|.|`` from above, ``eps = 0`` is exact)."""
    lib = ca if isinstance(theta, ca.SX | ca.MX) else np
    c, s = lib.cos(theta), lib.sin(theta)
    along = n[0] * c + n[1] * s
    across = -n[0] * s + n[1] * c
    return (footprint.length / 2 * lib.sqrt(along**2 + eps**2)
            + footprint.width / 2 * lib.sqrt(across**2 + eps**2))


class _Program:
    """The NLP for one problem size, compiled once.

    Object-steps sit in ``slots`` per step; an object keeps its slot over its steps, so the
    tightenings of a nested group are chained by equalities ``y[k+1, j] = y[k, j]`` whose
    bounds are opened (to +-inf) where the chain breaks. The budget charges ``w_i Q(y_i)`` with
    ``w_i`` the group's largest presence at its first slot and 0 elsewhere. Everything that
    changes between frames is a parameter or a bound, so the sparsity never changes.
    """

    def __init__(self, n, dt, slots, settings: MPCSettings):
        self.n, self.dt, self.slots = n, dt, slots
        veh, lim, w = settings.vehicle, settings.limits, settings.weights
        fp = veh.footprint
        lr = veh.wheelbase / 2
        n_pairs = n * slots
        self.n_pairs = n_pairs

        X = ca.SX.sym("X", 4, n + 1)
        U = ca.SX.sym("U", 2, n)
        Y = ca.SX.sym("Y", n_pairs)
        E = ca.SX.sym("E", n_pairs)
        UU = ca.SX.sym("UU", 1)
        self.sizes = [4 * (n + 1), 2 * n, n_pairs, n_pairs, 1]
        z = ca.vertcat(ca.vec(X), ca.vec(U), Y, E, UU)

        x0 = ca.SX.sym("x0", 4)
        u_prev = ca.SX.sym("u_prev", 2)
        ref = ca.SX.sym("ref", 7, n)  # q (2), t (2), theta_ref, v_ref, s(q) per step 1..N
        pair = ca.SX.sym("pair", 7, n_pairs)  # n (2), m (2), r, sigma, risk weight
        scal = ca.SX.sym("scal", 7)  # budget_left/b, 1/b, maj value, left, right, anchor, s0_N
        p = ca.vertcat(x0, u_prev, ca.vec(ref), ca.vec(pair), scal)

        def f(x, u):
            beta = ca.atan(lr / veh.wheelbase * ca.tan(u[1]))
            return ca.vertcat(x[3] * ca.cos(x[2] + beta), x[3] * ca.sin(x[2] + beta),
                              x[3] / lr * ca.sin(beta), u[0])

        def rk4(x, u, h):
            k1 = f(x, u)
            k2 = f(x + h / 2 * k1, u)
            k3 = f(x + h / 2 * k2, u)
            k4 = f(x + h * k3, u)
            return x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)

        g, lbg, ubg = [], [], []

        def add(expr, lo, hi):
            g.append(expr)
            lbg.extend([lo] * expr.shape[0])
            ubg.extend([hi] * expr.shape[0])

        add(X[:, 0] - x0, 0.0, 0.0)
        for k in range(n):
            xk = X[:, k]
            for _ in range(2):  # two RK4 sub-steps per step
                xk = rk4(xk, U[:, k], dt / 2)
            add(X[:, k + 1] - xk, 0.0, 0.0)
        eps = settings.support_smoothing
        # Where the ego would stop braking at the limit from its final state.
        stop_dist = X[3, n] ** 2 / (2 * lim.deceleration)
        p_stop = X[0:2, n] + stop_dist * ca.vertcat(ca.cos(X[2, n]), ca.sin(X[2, n]))
        for i in range(n_pairs):
            k = i // slots + 1  # step k spans poses k-1 and k
            nv, m, r, sig = pair[0:2, i], pair[2:4, i], pair[4, i], pair[5, i]
            points = [(X[0:2, k - 1], X[2, k - 1]), (X[0:2, k], X[2, k])]
            if k == n and settings.terminal_braking:
                points.append((p_stop, X[2, n]))  # safety beyond the horizon (not claimed)
            for pj, th in points:
                add(ca.dot(nv, pj - m) - _support(nv, th, fp, eps) - r - sig * Y[i] + E[i],
                    0.0, ca.inf)
        self.chain_start = len(lbg)
        for i in range(n_pairs - slots):  # y of slot j at step k+1 minus at step k
            add(Y[i + slots] - Y[i], -ca.inf, ca.inf)
        self.chain_end = len(lbg)
        cost = 0
        for k in range(1, n + 1):
            q, t = ref[0:2, k - 1], ref[2:4, k - 1]
            nrm = ca.vertcat(-t[1], t[0])
            lat = ca.dot(nrm, X[0:2, k] - q)
            add(lat, -lim.lateral_deviation, lim.lateral_deviation)
            cost += w.lateral * lat**2 + w.heading * (X[2, k] - ref[4, k - 1]) ** 2
            cost += w.speed * (X[3, k] - ref[5, k - 1]) ** 2
            # Progress along the path at every step (arc length of the reference point plus
            # the displacement along its tangent).
            cost += -w.progress_all / n * (ref[6, k - 1] + ca.dot(t, X[0:2, k] - q))
        for k in range(n):
            prev = u_prev if k == 0 else U[:, k - 1]
            add((U[1, k] - prev[1]) / dt, -lim.steering_rate, lim.steering_rate)
            add(X[3, k] ** 2 * ca.tan(U[1, k]) / veh.wheelbase, -lim.lateral_acceleration,
                lim.lateral_acceleration)
            cost += dt * (w.acceleration * U[0, k] ** 2 + w.steering * U[1, k] ** 2)
            cost += dt * (w.acceleration_rate * ((U[0, k] - prev[0]) / dt) ** 2
                          + w.steering_rate * ((U[1, k] - prev[1]) / dt) ** 2)
        # Budget, in units of the budget (scal[1] = 1 / budget).
        risk = ca.dot(pair[6, :].T, 0.5 * (1 - ca.erf(Y / np.sqrt(2))))
        add(risk * scal[1] + UU - scal[0], -ca.inf, 0.0)
        # Progress along the reference at the last step and the undetected majorant.
        qN, tN = ref[0:2, n - 1], ref[2:4, n - 1]
        progress = ref[6, n - 1] + ca.dot(tN, X[0:2, n] - qN)
        add(UU - (scal[2] + scal[3] * (progress - scal[5])) * scal[1], 0.0, ca.inf)
        add(UU - (scal[2] + scal[4] * (progress - scal[5])) * scal[1], 0.0, ca.inf)
        cost += -w.progress * progress
        cost += w.slack * (ca.sum1(E) + ca.sumsqr(E))
        cost += 1e-4 * ca.sumsqr(settings.y_max - Y)  # a free tightening goes to y_max

        self.lbg, self.ubg = np.array(lbg, dtype=float), np.array(ubg, dtype=float)
        opts = {"ipopt.max_iter": settings.solver.max_iter, "ipopt.tol": settings.solver.tol,
                "ipopt.acceptable_tol": settings.solver.acceptable_tol,
                "ipopt.acceptable_iter": settings.solver.acceptable_iter,
                "ipopt.max_cpu_time": settings.solver.max_cpu_time,
                "ipopt.linear_solver": settings.solver.linear_solver,
                "ipopt.print_level": settings.solver.print_level, "ipopt.sb": "yes",
                "print_time": False, "error_on_fail": False}
        self.opts = opts
        self.nlp = {"x": z, "p": p, "f": cost, "g": ca.vertcat(*g)}
        self.cold = ca.nlpsol("mpc", "ipopt", self.nlp, opts)
        warm = dict(opts)
        warm.update({"ipopt.warm_start_init_point": "yes", "ipopt.mu_init": 1e-4,
                     "ipopt.warm_start_bound_push": 1e-6,
                     "ipopt.warm_start_mult_bound_push": 1e-6})
        self.warm = ca.nlpsol("mpc_warm", "ipopt", self.nlp, warm)

    def split(self, z):
        z = np.asarray(z).ravel()
        out, i = [], 0
        for size in self.sizes:
            out.append(z[i:i + size])
            i += size
        X = out[0].reshape(self.n + 1, 4).T
        U = out[1].reshape(self.n, 2).T
        return X, U, out[2], out[3], out[4]


_PROGRAMS: dict = {}


def _program(n, dt, slots, settings) -> _Program:
    key = (n, round(dt, 12), slots, settings.vehicle, settings.limits, settings.weights,
           settings.solver, settings.y_max, settings.support_smoothing,
           settings.terminal_braking)
    if key not in _PROGRAMS:
        if len(_PROGRAMS) >= 16:
            _PROGRAMS.pop(next(iter(_PROGRAMS)))
        _PROGRAMS[key] = _Program(n, dt, slots, settings)
    return _PROGRAMS[key]


# ---------------------------------------------------------------------------------------------
@dataclass
class _Pair:
    obj: object  # ObjectStep
    mode: str = "constrained"  # or "clear"
    direction: np.ndarray | None = None
    sigma: float = 1.0
    key: tuple = ()
    clear_c: float = np.inf


def _static_units(objs) -> set:
    """Objects whose every detection is identical over their steps: a standing tracked
    object, or a detection held beyond the perception's horizon."""
    first: dict = {}
    moving: set = set()
    for o in objs:
        if o.unit not in first:
            first[o.unit] = o
        elif not (np.allclose(o.mean, first[o.unit].mean, atol=1e-9)
                  and np.allclose(o.cov, first[o.unit].cov, atol=1e-12)):
            moving.add(o.unit)
    return set(first) - moving


class _Problem:
    """One frame: reference path, objects, reachable set, undetected tube."""

    def __init__(self, perception, state, reference: Trajectory, n, dt, budget,
                 settings: MPCSettings):
        self.perception, self.state, self.n, self.dt = perception, state, n, dt
        self.budget, self.settings = budget, settings
        self.internal_budget = budget  # what the NLP plans under (lowered after a miss)
        self.guide: Plan | None = None  # the convex speed profile of a cold start
        lim, fp = settings.limits, settings.vehicle.footprint
        v0 = state[3]
        # Reachable distance per step (speed and acceleration limits only).
        v, d, reach = v0, 0.0, np.zeros(n)
        for k in range(n):
            v = min(lim.speed, v + lim.acceleration * dt)
            d += v * dt
            reach[k] = d
        self.reach = reach
        start = reference.poses[0]
        offset = float(np.hypot(*(state[:2] - start[:2])))
        self.path = ReferencePath(reference.poses, reach[-1] + offset + 2 * fp.length + 5.0,
                                  0.2, back=fp.length + 10.0)
        xi0, _, _, _ = self.path.project(state[None, :2])
        self.s_start = float(xi0[0])
        # Reference speed at each step (the reference's step speeds, the last one held).
        speeds = reference.step_lengths / reference.dt
        times = (np.arange(1, n + 1) - 0.5) * dt
        idx = np.minimum((times / reference.dt).astype(int), len(speeds) - 1)
        self.v_ref = speeds[idx]
        self.objects, self.held = object_steps(perception, n)
        self.static = _static_units(self.objects)
        self.tube = self._tube(perception)

    # -- undetected --------------------------------------------------------------------------
    def _tube(self, perception):
        st = self.settings
        fp = st.vehicle.footprint
        wide = fp  # the ego's own footprint along the path; the final claim is exact
        top = self.s_start + self.reach[-1] + 1.0
        n_max = st.undetected_points
        step = max(st.undetected_spacing, (top - self.s_start) / (n_max - 1))
        stops = np.arange(self.s_start, top + 2 * step, step)
        timesteps = [0] if st.undetected == "static" else sorted(
            {min(k, perception.n_timesteps - 1) for k in range(1, self.n + 1)})
        pts = self.path.pose(np.linspace(stops[0], stops[-1], 4 * len(stops)))[:, :2]
        around = LineString(pts).buffer(wide.circumradius + 0.5)
        if all(float(perception.undetected(around, t)) == 0.0 for t in timesteps):
            return None
        _, regions = stop_corridors(self.path.pose(stops), wide)
        values = {t: np.maximum.accumulate(np.asarray(perception.undetected(regions, t)))
                  for t in timesteps}
        return {"knots": stops - step, "values": values, "timesteps": timesteps}

    def undetected_majorant(self, anchor):
        """(value, left, right, anchor) of the static charge, or zeros."""
        if self.tube is None:
            return 0.0, 0.0, 0.0, 0.0
        if self.settings.undetected == "static":
            m = anchored_majorant(self.tube["knots"], self.tube["values"][0], anchor)
            return m.value, m.left, m.right, m.anchor
        # per step: a constant, the tube's charge of every step at its reach
        total = 0.0
        for k in range(1, self.n + 1):
            t = min(k, self.perception.n_timesteps - 1)
            total += float(np.interp(self.s_start + self.reach[k - 1], self.tube["knots"],
                                     self.tube["values"][t]))
        return total, 0.0, 0.0, 0.0

    # -- objects -----------------------------------------------------------------------------
    def pairs(self, guess):
        """Object-steps with their halfspace directions for the linearisation ``guess``
        (poses (N+1, 3)) or, when None, the cold-start heuristic along the path."""
        st = self.settings
        fp = st.vehicle.footprint
        out = []
        if not self.objects:
            return out
        means = np.stack([o.mean for o in self.objects])
        xi, q, tangent, normal = self.path.project(means)
        p0 = self.state[:2]
        for o in self.objects:
            pair = _Pair(o)
            # Constant "clear" event: the footprint stays within reach + circumradius of the
            # start, so {n'(p0 - x) <= R + r} with n from the object to the start holds.
            d0 = p0 - o.mean
            dist = float(np.hypot(*d0))
            if dist > 1e-9:
                n0 = d0 / dist
                sig0, _ = z_direction(o.chol, n0)
                radius = self.reach[o.step - 1] + fp.circumradius
                if o.step == self.n and st.terminal_braking:
                    radius += st.limits.speed**2 / (2 * st.limits.deceleration)
                pair.clear_c = (dist - radius - o.radius) / sig0
            out.append(pair)
        # Directions: the candidate with the largest standardised margin at the guess (both
        # poses of the step); one direction for all steps of a static track (the one whose
        # worst margin over the steps is largest), so that its events stay nested.
        eps = st.support_smoothing
        static_candidates: dict = {}
        for i, pair in enumerate(out):
            o = pair.obj
            poses = guess[[o.step - 1, o.step]]
            cands = [-tangent[i], tangent[i], normal[i], -normal[i]]
            for pt in (poses[0, :2], poses[1, :2], poses[:, :2].mean(axis=0)):
                diff = pt - o.mean
                dist = float(np.hypot(*diff))
                if dist > 1e-6:
                    cands.append(diff / dist)
            mid = cands[-1]
            for ang in np.deg2rad([15, -15, 30, -30, 45, -45]):
                c, s_ = np.cos(ang), np.sin(ang)
                cands.append(np.array([c * mid[0] - s_ * mid[1], s_ * mid[0] + c * mid[1]]))
            cands = np.array(cands)
            margins = _margins(cands, poses, o, fp, eps)
            pair.direction = cands[int(np.argmax(margins))]
            if o.unit in self.static:
                static_candidates.setdefault(o.unit, []).append((i, cands))
        for items in static_candidates.values():
            cands = np.vstack([c for _, c in items])
            worst = np.full(len(cands), np.inf)
            for i, _ in items:
                o = out[i].obj
                worst = np.minimum(worst, _margins(cands, guess[[o.step - 1, o.step]], o, fp,
                                                   eps))
            d = cands[int(np.argmax(worst))]
            for i, _ in items:
                out[i].direction = d
        for pair in out:
            pair.sigma, u = z_direction(pair.obj.chol, pair.direction)
            pair.key = (pair.obj.unit, direction_key(u))
        self._admit_clear(out)
        return out

    def _admit_clear(self, pairs):
        cap = self.settings.clear_fraction * self.budget
        order = sorted(range(len(pairs)), key=lambda i: pairs[i].obj.presence
                       * float(tail(pairs[i].clear_c)))
        # Identical events (a static object's steps) count once: per event, the largest
        # presence times the tail of the smallest threshold (as _clear_cost computes).
        events: dict = {}
        spent = 0.0
        for i in order:
            p = pairs[i]
            if not np.isfinite(p.clear_c):
                continue
            key = _event_key(p)
            pmax, cmin = events.get(key, (0.0, np.inf))
            old = pmax * float(tail(cmin)) if pmax > 0 else 0.0
            pmax, cmin = max(pmax, p.obj.presence), min(cmin, p.clear_c)
            new = pmax * float(tail(cmin))
            if spent + new - old <= cap:
                spent += new - old
                events[key] = (pmax, cmin)
                p.mode = "clear"

    def fallback_poses(self):
        """Straight braking from the state at the deceleration limit."""
        x, y, th, v = self.state
        dec = self.settings.limits.deceleration
        poses = [(x, y, th)]
        s = 0.0
        for _ in range(self.n):
            v_new = max(0.0, v - dec * self.dt)
            s += 0.5 * (v + v_new) * self.dt
            v = v_new
            poses.append((x + s * np.cos(th), y + s * np.sin(th), th))
        return np.array(poses)


def _margins(cands, poses, o, footprint, eps) -> np.ndarray:
    """Standardised margin ``min_j (d'(p_j - m) - supp(d, theta_j) - r) / sigma_d`` of each
    candidate direction (C, 2) at the poses (2, 3) of a step."""
    sig = np.sqrt(np.einsum("ci,ij,cj->c", cands, o.cov, cands) + 1e-12)
    out = np.full(len(cands), np.inf)
    for pose in poses:
        supp = _support(cands.T, pose[2], footprint, eps)
        out = np.minimum(out, cands @ (pose[:2] - o.mean) - supp - o.radius)
    return out / sig


def _event_key(p) -> tuple:
    """Clear events of one object that are the same event: same detection values."""
    return (p.obj.unit, tuple(np.round(p.obj.mean, 9)), tuple(np.round(p.obj.cov.ravel(), 12)))


def _clear_cost(members) -> float:
    """Nested clear events of one object: the direction differs per step unless the object
    is static, so they are added (Boole) except for identical ones."""
    if not members:
        return 0.0
    by_event: dict = {}
    for p in members:
        by_event.setdefault(_event_key(p), []).append(p)
    total = 0.0
    for group in by_event.values():
        total += max(p.obj.presence for p in group) * float(tail(min(p.clear_c for p in group)))
    return min(total, 1.0)


def _groups(pairs):
    buckets: dict = {}
    for i, p in enumerate(pairs):
        if p.mode == "constrained":
            buckets.setdefault(p.key, []).append(i)
    return list(buckets.values())


# ---------------------------------------------------------------------------------------------
def _claimed(problem: _Problem, pairs, poses):
    """Exact claimed risk of the poses (N+1, 3): groups, undetected, per step."""
    fp = problem.settings.vehicle.footprint
    n = problem.n
    per_step = np.zeros(n)
    groups = []
    clear_members: dict = {}
    for i, p in enumerate(pairs):
        if p.mode == "clear":
            clear_members.setdefault(p.obj.unit, []).append(i)
    for unit, members in clear_members.items():
        cost = _clear_cost([pairs[i] for i in members])
        at = min(members, key=lambda i: pairs[i].obj.step)
        groups.append({"unit": unit, "mode": "clear", "members": members, "risk": cost,
                       "at": at})
    for members in _groups(pairs):
        cs = []
        for i in members:
            p = pairs[i]
            o, d = p.obj, p.direction
            k = o.step
            c = min(float(d @ (poses[j, :2] - o.mean)) - float(_support(d, poses[j, 2], fp, 0.0))
                    - o.radius for j in (k - 1, k)) / p.sigma
            cs.append(c)
        pmax = max(pairs[i].obj.presence for i in members)
        groups.append({"unit": pairs[members[0]].obj.unit, "mode": "constrained",
                       "members": members, "risk": min(1.0, pmax * float(tail(min(cs)))),
                       "at": members[int(np.argmin(cs))]})
    for g in groups:
        per_step[pairs[g["at"]].obj.step - 1] += g["risk"]
    detected = float(sum(g["risk"] for g in groups))
    und_total, und_steps = 0.0, np.zeros(n)
    if problem.tube is not None:
        traj = Trajectory(poses, problem.dt)
        steps = traj.step_corridors(fp)
        if problem.settings.undetected == "static":
            # The union of the step corridors contains the area swept from pose 0 to N: one
            # query. Its split over steps follows the tube's risk at each step's progress
            # (first contact), scaled to the total.
            und_total = float(problem.perception.undetected(shapely.union_all(steps), 0))
            xi, _, _, _ = problem.path.project(poses[:, :2])
            knots = np.maximum.accumulate(np.interp(np.maximum.accumulate(xi),
                                                    problem.tube["knots"],
                                                    problem.tube["values"][0]))
            shares = np.diff(knots)
            shares[0] += knots[0]
            total_knots = float(shares.sum())
            und_steps = (shares * (und_total / total_knots) if total_knots > 0
                         else np.eye(1, n)[0] * und_total)
        else:
            for k, region in enumerate(steps, start=1):
                t = min(k, problem.perception.n_timesteps - 1)
                und_steps[k - 1] = float(problem.perception.undetected(region, t))
            und_total = float(und_steps.sum())
    return groups, detected, und_total, per_step + und_steps


def plan_mpc(perception, state, reference, risk_budget, horizon: int | None = None,
             dt: float | None = None, settings: MPCSettings | None = None, *,
             warm_start: Plan | None = None) -> Plan:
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
    ValueError
        For a budget outside (0, 1), NaN or badly shaped state or reference, dt different
        from the perception's, or bad settings. Solver failures give the fallback plan.
    """
    t_start = time.perf_counter()
    budget = check_budget(risk_budget)
    settings = MPCSettings() if settings is None else settings
    if not isinstance(settings, MPCSettings):
        raise ValueError(f"settings must be MPCSettings, got {type(settings).__name__}")
    if not isinstance(reference, Trajectory):
        raise ValueError(f"reference must be a Trajectory, got {type(reference).__name__}")
    try:
        state = np.asarray(state, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError("state must be (x, y, heading, speed)") from exc
    if state.shape != (4,) or not np.all(np.isfinite(state)):
        raise ValueError(f"state must be 4 finite numbers (x, y, heading, speed), got {state}")
    if state[3] < 0:
        raise ValueError(f"state speed must be >= 0, got {state[3]}")
    n = _horizon(horizon, perception, reference.n_steps)
    dt = _check_dt(dt, perception)
    if warm_start is not None and not isinstance(warm_start, Plan):
        raise ValueError("warm_start must be a Plan returned by plan_mpc")

    problem = _Problem(perception, state, reference, n, dt, budget, settings)
    info = {"planner": "mpc", "source": "mpc", "held_steps": problem.held, "iterations": 0,
            "solve_time": 0.0, "solver": "ipopt", "setup_time": 0.0}
    prev = None if warm_start is None else warm_start.info.get("warm_start")
    if prev is not None and prev.get("n") != n:
        prev = None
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
            groups, detected, und, per_step = _claimed(problem, pairs, poses)
            total = detected + und
            info.update(violation=violation, states=X, controls=U)
            verified = total <= budget * (1 + 1e-9)
            if verified and (plan is None or poses[-1, 0] >= plan.trajectory.progress - 1e-6):
                plan = _make_plan(problem, pairs, poses, groups, detected, und, per_step, "ok",
                                  allocated, info)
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
        if guide.status == "ok" and guide.risk.total <= budget:
            info["source"] = "speed profile"
            info["mpc_failure"] = info.pop("fallback_reason", info.get("solver_status"))
            merged = dict(guide.info)
            merged.update(info)
            plan = Plan(guide.trajectory, guide.risk, "ok", budget, merged)
    if plan is None:
        poses = problem.fallback_poses()
        pairs = problem.pairs(poses)  # directions from each object to the braking poses
        groups, detected, und, per_step = _claimed(problem, pairs, poses)
        plan = _make_plan(problem, pairs, poses, groups, detected, und, per_step, "fallback",
                          None, info)
    plan.info["total_time"] = time.perf_counter() - t_start
    return plan


def _initial_guess(problem: _Problem, prev):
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
    start_v = min(problem.state[3], lim.speed)
    path = problem.path.pose(problem.s_start + np.linspace(0.0, problem.reach[-1] + 1.0, 200))
    path[:, :2] += problem.state[:2] - path[0, :2]  # from the ego's position
    guide = optimize_speed(problem.perception, path, problem.budget, n, dt, speed_limits,
                           initial_speed=start_v, settings=speed_settings)
    problem.guide = guide
    poses = guide.trajectory.poses.copy()
    poses[0] = problem.state[:3]
    speeds = np.concatenate([[problem.state[3]], guide.info["speeds"]])
    X = np.zeros((4, n + 1))
    X[:3] = poses.T
    X[3] = np.clip(speeds, 0.0, lim.speed)
    U = np.zeros((2, n))
    U[0] = np.clip(np.diff(X[3]) / dt, -lim.deceleration, lim.acceleration)
    dth = np.diff(np.unwrap(X[2]))
    with np.errstate(divide="ignore", invalid="ignore"):
        kappa = np.where(X[3, 1:] > 1e-3, dth / (X[3, 1:] * dt), 0.0)
    U[1] = np.clip(np.arctan(kappa * st.vehicle.wheelbase), -lim.steering, lim.steering)
    return poses, {"X": X, "U": U, "rest": None, "u_prev": np.zeros(2)}, None


def _layout(pairs, n):
    """Slots for the constrained object-steps: each object keeps one slot over its steps
    (objects whose steps do not overlap share slots). Returns (slot of each pair, number of
    slots, runs): a run is a chain of consecutive steps of one object with one direction key,
    i.e. one nested group of the NLP."""
    units: dict = {}
    for i, p in enumerate(pairs):
        if p.mode == "constrained":
            units.setdefault(p.obj.unit, []).append(i)
    occupied: list[set] = []
    slot_of = {}
    for members in units.values():
        steps = {pairs[i].obj.step for i in members}
        free = [j for j, taken in enumerate(occupied) if not taken & steps]
        if free:
            j = free[0]
        else:
            occupied.append(set())
            j = len(occupied) - 1
        occupied[j] |= steps
        for i in members:
            slot_of[i] = j
    runs = []
    for members in units.values():
        members = sorted(members, key=lambda i: pairs[i].obj.step)
        run = [members[0]]
        for a, b in zip(members[:-1], members[1:]):
            if pairs[b].obj.step == pairs[a].obj.step + 1 and pairs[b].key == pairs[a].key:
                run.append(b)
            else:
                runs.append(run)
                run = [b]
        runs.append(run)
    return slot_of, len(occupied), runs


def _solve_once(problem: _Problem, pairs, start, lam, info):
    """Fill, solve and unpack; None on solver failure."""
    st = problem.settings
    n, dt = problem.n, problem.dt
    slot_of, n_slots, runs = _layout(pairs, n)
    slots = _capacity(n_slots, 2)
    prog = _program(n, dt, slots, st)
    budget = problem.budget
    guess_X = start["X"]
    proj_xi, proj_q, proj_t, _ = problem.path.project(guess_X[:2, 1:].T)
    theta_ref = problem.path.pose(proj_xi)[:, 2]
    # Unwrap the reference heading near the guess's heading.
    theta_ref = theta_ref + 2 * np.pi * np.round((guess_X[2, 1:] - theta_ref) / (2 * np.pi))
    ref = np.vstack([proj_q.T, proj_t.T, theta_ref, problem.v_ref, proj_xi])
    pair_par = np.zeros((7, prog.n_pairs))
    pair_par[4] = -10.0  # empty slots: 0 - supp(0) + 10 >= 0
    col = {}
    for i, j in slot_of.items():
        p = pairs[i]
        c = (p.obj.step - 1) * slots + j
        col[i] = c
        pair_par[:6, c] = [*p.direction, *p.obj.mean, p.obj.radius, p.sigma]
    lbg, ubg = prog.lbg.copy(), prog.ubg.copy()
    # No group can afford less tightening than Q^{-1}(budget / p): its risk alone would
    # exceed the budget; every slot of a run gets its run's bound.
    y_lower = np.zeros(prog.n_pairs)
    for run in runs:
        weight = max(pairs[i].obj.presence for i in run)
        pair_par[6, col[run[0]]] = weight
        bound = min(float(inverse_tail(min(0.5, budget / max(weight, 1e-300)))), st.y_max)
        for i in run:
            y_lower[col[i]] = bound
        for a in run[1:]:  # chain: y at this step equals y at the step before
            row = prog.chain_start + col[a] - slots
            lbg[row] = ubg[row] = 0.0
    const = _clear_constant(pairs)
    val, left, right, a = problem.undetected_majorant(float(proj_xi[-1]))
    budget_left = problem.internal_budget * (1 - 1e-6) - const
    if budget_left <= 0:
        info["solver_status"] = "not solved: constant events exceed the budget"
        return None
    scal = np.array([budget_left / budget, 1.0 / budget, val, left, right, a, proj_xi[-1]])
    params = np.concatenate([problem.state, start["u_prev"], ref.T.ravel(),
                             pair_par.T.ravel(), scal])
    lim = st.limits
    big = np.inf
    lbx = np.concatenate([
        np.tile([-big, -big, -big, 0.0], n + 1), np.tile([-lim.deceleration, -lim.steering], n),
        y_lower, np.zeros(prog.n_pairs), [0.0]])
    ubx = np.concatenate([
        np.tile([big, big, big, lim.speed], n + 1), np.tile([lim.acceleration, lim.steering], n),
        np.full(prog.n_pairs, st.y_max), np.full(prog.n_pairs, big), [big]])
    rest = start.get("rest")
    if rest is not None and len(rest) == 2 * prog.n_pairs + 1:
        y0, e0, uu0 = rest[:prog.n_pairs], rest[prog.n_pairs:-1], rest[-1:]
    else:
        y0, e0, uu0 = np.full(prog.n_pairs, st.y_max), np.zeros(prog.n_pairs), np.zeros(1)
    X0 = start["X"].copy()
    X0[3] = np.clip(X0[3], 0.0, lim.speed)
    U0 = np.clip(start["U"], [[-lim.deceleration], [-lim.steering]],
                 [[lim.acceleration], [lim.steering]])
    z0 = np.concatenate([X0.T.ravel(), U0.T.ravel(), np.clip(y0, y_lower, st.y_max),
                         np.maximum(e0, 0.0), np.maximum(uu0, 0.0)])
    args = dict(x0=z0, p=params, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
    solver = prog.cold
    if lam is not None and len(lam["g"]) == len(lbg) and len(lam["x"]) == len(z0):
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
    allocated = const + float(pair_par[6] @ tail(np.clip(Y, 0, st.y_max))) + budget * float(UU[0])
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
    return float(sum(_clear_cost(m) for m in members.values()))


def _make_plan(problem: _Problem, pairs, poses, groups, detected, und, per_step, status,
               allocated, info) -> Plan:
    n = problem.n
    traj = Trajectory(poses, problem.dt, name="mpc" if status == "ok" else "braking",
                      braking=status == "fallback")
    units = sorted({p.obj.unit for p in pairs}, key=str)
    index = {u: i for i, u in enumerate(units)}
    delta = np.zeros((len(units), n))
    modes = np.full((len(units), n), "", dtype=object)
    for p in pairs:
        modes[index[p.obj.unit], p.obj.step - 1] = p.mode
    group_info = []
    for g in groups:
        at = pairs[g["at"]]
        delta[index[at.obj.unit], at.obj.step - 1] += g["risk"]
        group_info.append({"unit": unit_label(g["unit"]), "mode": g["mode"],
                           "steps": sorted(pairs[i].obj.step for i in g["members"]),
                           "presence": max(pairs[i].obj.presence for i in g["members"]),
                           "risk": g["risk"]})
    total = detected + und
    risk = Risk(total=min(total, 1.0), per_step=per_step, detected=min(detected, 1.0),
                undetected=min(und, 1.0), bound="allocation",
                allocation={"units": [unit_label(u) for u in units], "delta": delta,
                            "modes": modes, "undetected": und, "allocated": allocated,
                            "groups": group_info})
    info = dict(info)
    info["risk_violation"] = max(0.0, total - problem.budget)
    return Plan(traj, risk, status, problem.budget, info)



# ---------------------------------------------------------------------------------------------
def mpc_planner(perception, risk_budget, *, candidates=None, bound: str = "union",
                reference: Trajectory | None = None, state=None,
                settings: MPCSettings | None = None, **unused) -> Plan:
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
    return plan_mpc(perception, state, reference, risk_budget, horizon, settings=settings)


def _register():
    from calperun_plan.plan import register_planner

    register_planner("mpc", mpc_planner)


_register()
