"""The NLP of the MPC (casadi, multiple shooting), built and compiled once per problem size.

Everything that changes between frames is a parameter or a bound, so the sparsity never
changes and the casadi functions and ipopt solvers are kept across calls
(:func:`mpc_program`).
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from calperun_plan.cache import BoundedCache
from calperun_plan.constraints_casadi import DATA_ROWS, SIGMA_ROW, CasadiChanceProgram
from calperun_plan.mpc_settings import MPCSettings


class MPCProgram:
    """The NLP for one problem size, compiled once: the bicycle, its limits and cost here, the
    chance constraints from the layer's parametric form (:attr:`chance`, a
    :class:`~calperun_plan.constraints_casadi.CasadiChanceProgram` with slacks, its last
    step also held where the ego would stop braking). Everything that changes between frames
    is a parameter or a bound, so the sparsity never changes.
    """

    def __init__(self, n, dt, slots, settings: MPCSettings):
        self.n, self.dt, self.slots = n, dt, slots
        veh, lim, w = settings.vehicle, settings.limits, settings.weights
        cc = CasadiChanceProgram(n, slots, veh.footprint, y_max=settings.y_max,
                                 smoothing=settings.support_smoothing, soft=True)
        self.chance = cc
        n_pairs = cc.size
        self.n_pairs = n_pairs

        X = ca.SX.sym("X", 4, n + 1)
        U = ca.SX.sym("U", 2, n)
        UU = ca.SX.sym("UU", 1)
        self.sizes = [4 * (n + 1), 2 * n, n_pairs, n_pairs, 1]
        z = ca.vertcat(ca.vec(X), ca.vec(U), cc.variables, UU)

        x0 = ca.SX.sym("x0", 4)
        u_prev = ca.SX.sym("u_prev", 2)
        ref = ca.SX.sym("ref", 7, n)  # q (2), t (2), theta_ref, v_ref, s(q) per step 1..N
        scal = ca.SX.sym("scal", 4)  # majorant value, left, right slopes, anchor
        p = ca.vertcat(x0, u_prev, ca.vec(ref), cc.parameters, scal)

        g, lbg, ubg = [], [], []

        def add(expr, lo, hi):
            g.append(expr)
            lbg.extend([lo] * expr.shape[0])
            ubg.extend([hi] * expr.shape[0])

        add(X[:, 0] - x0, 0.0, 0.0)
        for k in range(n):
            add(X[:, k + 1] - bicycle_step(X[:, k], U[:, k], dt, veh.wheelbase), 0.0, 0.0)
        # Where the ego would stop braking at the limit from its final state.
        stop_dist = X[3, n] ** 2 / (2 * lim.deceleration)
        p_stop = X[0:2, n] + stop_dist * ca.vertcat(ca.cos(X[2, n]), ca.sin(X[2, n]))
        terminal = (p_stop[0], p_stop[1], X[2, n]) if settings.terminal_braking else None
        self.chance_start = len(lbg)
        g.append(cc.constraints(X[0, :].T, X[1, :].T, X[2, :].T, terminal=terminal))
        # The halfspace rows as a function of (z, p), to start the tightenings and slacks
        # of a warm start where the rows hold (:meth:`start_tightenings`).
        self._halfspace = ca.Function("mpc_halfspace", [z, p], [g[-1][:cc.n_halfspace]])
        lbg.extend([0.0] * g[-1].shape[0])  # the layer's bounds, per frame
        ubg.extend([0.0] * g[-1].shape[0])
        self.chance_end = len(lbg)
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
        # Budget, in units of the budget; UU the undetected majorant at the final progress.
        add(cc.budget_row(UU), -ca.inf, 0.0)
        qN, tN = ref[0:2, n - 1], ref[2:4, n - 1]
        progress = ref[6, n - 1] + ca.dot(tN, X[0:2, n] - qN)
        add(UU - (scal[0] + scal[1] * (progress - scal[3])) * cc.inverse_budget, 0.0, ca.inf)
        add(UU - (scal[0] + scal[2] * (progress - scal[3])) * cc.inverse_budget, 0.0, ca.inf)
        cost += -w.progress * progress
        cost += w.slack * (ca.sum1(cc.slacks) + ca.sumsqr(cc.slacks))
        cost += 1e-4 * ca.sumsqr(settings.y_max - cc.tightenings)  # free ones go to y_max

        self.lbg, self.ubg = np.array(lbg, dtype=float), np.array(ubg, dtype=float)
        # Where each slot's sigma sits in p: the layer's data (DATA_ROWS per slot, column by
        # column) follows x0, u_prev and ref.
        data_start = x0.numel() + u_prev.numel() + ref.numel()
        self._sigma = data_start + DATA_ROWS * np.arange(n_pairs) + SIGMA_ROW
        opts = {"ipopt.max_iter": settings.solver.max_iter, "ipopt.tol": settings.solver.tol,
                "ipopt.acceptable_tol": settings.solver.acceptable_tol,
                "ipopt.acceptable_iter": settings.solver.acceptable_iter,
                "ipopt.max_cpu_time": settings.solver.max_cpu_time,
                "ipopt.linear_solver": settings.solver.linear_solver,
                "ipopt.print_level": settings.solver.print_level, "ipopt.sb": "yes",
                "print_time": False, "error_on_fail": False}
        self.opts = opts
        self.nlp = {"x": z, "p": p, "f": cost, "g": ca.vertcat(*g)}
        warm = dict(opts)
        warm.update(WARM_OPTIONS)
        try:
            self.cold = ca.nlpsol("mpc", "ipopt", self.nlp, opts)
            self.warm = ca.nlpsol("mpc_warm", "ipopt", self.nlp, warm)
        except RuntimeError as exc:  # casadi reports a refused option this way
            raise solver_option_error(settings, str(exc)) from exc

    def start_tightenings(self, z0, params, lbx, ubx, lbg, ubg):
        """Tightenings and slacks for the start ``z0`` (its own ones ignored) under which the
        halfspace rows hold at its poses: per slot the largest tightening its margin there
        allows, within its bounds (the smallest over a nested group, whose tightenings are
        tied), and the slack that covers what the lower bound leaves. The shifted solution
        of the previous frame met the previous frame's rows; this meets the current ones, so
        ipopt starts from a point that violates only what the dynamics and budget rows do.

        Returns the start with its tightenings and slacks replaced.
        """
        S, off = self.n_pairs, self.sizes[0] + self.sizes[1]
        z = np.array(z0, dtype=float)
        z[off:off + 2 * S] = 0.0
        rows = np.asarray(self._halfspace(z, params)).ravel()
        base = np.full(S, np.inf)
        np.minimum.at(base, self.chance.row_slot, rows)
        sig = params[self._sigma]
        lo, hi = lbx[off:off + S], ubx[off:off + S]
        with np.errstate(divide="ignore", invalid="ignore"):
            y = np.clip(np.where(sig > 0, base / np.where(sig > 0, sig, 1.0), hi), lo, hi)
        # Tied tightenings (chain rows with both bounds 0): one value per group, its smallest.
        chain = slice(self.chance_start + self.chance.n_halfspace, self.chance_end)
        tied = np.flatnonzero((lbg[chain] == 0.0) & (ubg[chain] == 0.0))
        group = np.arange(S)
        for i in tied.tolist():  # increasing: a slot's group is known before the next step's
            group[i + self.slots] = group[i]
        low = np.full(S, np.inf)
        np.minimum.at(low, group, y)
        y = low[group]
        z[off:off + S] = y
        z[off + S:off + 2 * S] = np.maximum(sig * y - base, 0.0)
        return z

    def split(self, z):
        z = np.asarray(z).ravel()
        out, i = [], 0
        for size in self.sizes:
            out.append(z[i:i + size])
            i += size
        X = out[0].reshape(self.n + 1, 4).T
        U = out[1].reshape(self.n, 2).T
        return X, U, out[2], out[3], out[4]


#: ipopt options of a warm start (the previous frame's solution shifted, or the previous
#: pass's): it is near the solution, so the barrier starts small (mu_init 1e-5: at ipopt's
#: default 0.1, or at 1e-4, its first iterations only solve a barrier problem that is far from
#: the NLP's, whose hundreds of bound and inequality terms shift the cost by about
#: rows x mu), and without ipopt's gradient-based scaling: the slack penalty's gradient (1e4)
#: made it scale the cost by about 0.01, so its tolerances on the cost's stationarity were
#: two orders looser than asked and the solve stopped that much short of the optimum. The
#: bounds and the constraint-violation tolerances are those of the cold solve.
WARM_OPTIONS = {"ipopt.warm_start_init_point": "yes", "ipopt.mu_init": 1e-5,
                "ipopt.nlp_scaling_method": "none", "ipopt.warm_start_bound_push": 1e-6,
                "ipopt.warm_start_mult_bound_push": 1e-6}


def bicycle_step(x, u, dt, wheelbase):
    """The kinematic bicycle (reference point midway between the axles) over one step:
    two RK4 sub-steps (casadi SX or MX, or numbers through :func:`bicycle_function`)."""
    lr = wheelbase / 2

    def f(x, u):
        beta = ca.atan(lr / wheelbase * ca.tan(u[1]))
        return ca.vertcat(x[3] * ca.cos(x[2] + beta), x[3] * ca.sin(x[2] + beta),
                          x[3] / lr * ca.sin(beta), u[0])

    h = dt / 2
    for _ in range(2):
        k1 = f(x, u)
        k2 = f(x + h / 2 * k1, u)
        k3 = f(x + h / 2 * k2, u)
        k4 = f(x + h * k3, u)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


_STEPS = BoundedCache(16)


def bicycle_function(dt, wheelbase) -> ca.Function:
    """:func:`bicycle_step` as a casadi Function ``(x (4), u (2)) -> x next``, built once."""
    def build():
        x, u = ca.SX.sym("x", 4), ca.SX.sym("u", 2)
        return ca.Function("bicycle_step", [x, u], [bicycle_step(x, u, dt, wheelbase)])
    return _STEPS.get((round(dt, 12), wheelbase), build)


_PROGRAMS = BoundedCache(16)


def mpc_program(n, dt, slots, settings: MPCSettings) -> MPCProgram:
    """The NLP of this size and these settings, built once (its casadi functions and ipopt
    solvers are kept across calls)."""
    key = (n, round(dt, 12), slots, settings.vehicle, settings.limits, settings.weights,
           settings.solver, settings.y_max, settings.support_smoothing,
           settings.terminal_braking)
    return _PROGRAMS.get(key, lambda: MPCProgram(n, dt, slots, settings))


def solver_option_error(settings: MPCSettings, message: str) -> ValueError:
    """ipopt refused an option: a ValueError naming the ``settings.solver`` field."""
    names = [f"solver.{f}" for f in ("linear_solver", "print_level", "max_iter", "tol",
                                     "acceptable_tol", "acceptable_iter", "max_cpu_time")]
    named = [n for n in names if n.split(".")[1] in message] or ["solver.linear_solver"]
    return ValueError(f"settings.{named[0]} was refused by ipopt "
                      f"({settings.solver!r}): {message.strip()[:300]} (ipopt's output, with "
                      "solver.print_level > 0, says more)")


def compile_sizes(n: int, dt: float, slots=(2, 4, 8, 16), settings: MPCSettings | None = None):
    """Build the NLPs (casadi functions, ipopt solvers) of these sizes now (start-up, not
    planning time); ``slots`` are object slots per step, rounded up to powers of two."""
    settings = MPCSettings() if settings is None else settings
    for k in slots:
        mpc_program(n, dt, max(2, 1 << max(int(k) - 1, 0).bit_length()), settings)
