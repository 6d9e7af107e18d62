"""The convex program of the speed profile, compiled once per size and re-solved with new data.

:class:`SpeedProgram` is the speed profile's kinematics and cost with the layer's along-path
chance constraints (:class:`calperun_plan.constraints_path.PathProgram`), a cvxpy problem
whose data are all :class:`cvxpy.Parameter` s (DPP): cvxpy compiles it once. A re-solve then
only needs the new numbers, so the compiled problem data are kept and clarabel is handed the
matrices the parameters map to (cvxpy's ``ParamConeProg.apply_parameters``), without cvxpy's
per-solve canonicalisation.

Within :meth:`SpeedProgram.reusing` (one planning call: its majorisation-minimisation
re-solves), the clarabel solver built for the first solve is kept and re-solved through
clarabel's data update (same sparsity pattern, the new values), which skips clarabel's setup
(equilibration, KKT allocation and symbolic factorisation). The update keeps the first
solve's equilibration, so a re-solve's iterates differ from a fresh solver's by rounding
only: both solve the same problem to the same tolerances. A first solve in a call is always
fresh, so a call's result does not depend on earlier calls.
"""

from __future__ import annotations

import threading
import time
from contextlib import contextmanager

import cvxpy as cp
import numpy as np
from scipy import sparse

from calperun_plan.cache import BoundedCache
from calperun_plan.chance import TailBound
from calperun_plan.constraints_path import (
    PathProgram,
    ProgramSolution,
    capacity,
)


class SpeedProgram:
    """The parametrised convex program (compiled once per size, re-solved with new data).

    The kinematics and the cost of the speed profile (:mod:`calperun_plan.speed`) with the
    along-path chance constraints of the layer (:class:`~calperun_plan.constraints_path.
    PathProgram` on the same arc positions, terminal braking at the braking distance ``b``).
    Every datum is a parameter (DPP: compiled once, re-solved by updating them).
    """

    def __init__(self, n, dt, n_groups, n_und, tail_bound: TailBound):
        self.shape = (n, n_groups, n_und)
        self.s = cp.Variable(n)
        self.b = cp.Variable(nonneg=True)  # braking distance from the last step's speed
        P = {}
        P["v0"] = cp.Parameter()
        P["vlim"] = cp.Parameter(n, nonneg=True)
        P["acc"] = cp.Parameter(nonneg=True)
        P["dec"] = cp.Parameter(nonneg=True)
        P["jerk"] = cp.Parameter(nonneg=True)
        P["w_all"] = cp.Parameter(nonneg=True)
        P["w_acc"] = cp.Parameter(nonneg=True)
        P["w_jerk"] = cp.Parameter(nonneg=True)
        s, b = self.s, self.b
        # The layer's forward-drive and reach bounds are left out: v >= 0 and the
        # acceleration limits imply them (the reach is computed from the same limits).
        self.chance = PathProgram(s, n_groups, n_und, tail_bound, braking=b, bounds=False)
        self.y, self.u = self.chance.y, self.chance.u
        diff = np.eye(n) - np.eye(n, k=-1)
        v = (diff @ s) / dt
        # Accelerations as variables so that the comfort terms stay DPP (weight x convex).
        acc = cp.Variable(n)
        self.acc = acc
        chance = self.chance.constraints
        cons = [
            # v_k is step k's mean speed; from the current (instantaneous) speed v0 the
            # first step's mean is reached in half a step.
            acc[0] == (v[0] - P["v0"]) / (dt / 2),
            v >= 0, v <= P["vlim"],
            acc <= P["acc"], acc >= -P["dec"],
            *chance[:3],  # tightening bounds, tail-bound lines
            2 * P["dec"] * b >= cp.square(v[n - 1]),
            *chance[3:],  # budget, event rows, undetected charges
        ]
        comfort = P["w_acc"] * cp.sum_squares(acc) * dt
        if n > 1:
            cons.append(acc[1:] == (v[1:] - v[:-1]) / dt)
            jerk = (acc[1:] - acc[:-1]) / dt
            cons += [jerk <= P["jerk"], jerk >= -P["jerk"]]
            comfort = comfort + P["w_jerk"] * cp.sum_squares(jerk) * dt
        objective = cp.Minimize(-s[n - 1] - P["w_all"] * cp.sum(s) / n + comfort)
        self.problem = cp.Problem(objective, cons)
        P.update(self.chance.params)
        self.params = P
        # Every parameter needs a value before the first solve; those the caller never sets
        # (the risk expression's, not in this problem) stay zero.
        self._values = {name: np.zeros(par.shape) for name, par in P.items()}
        self._compiled = None
        self._settings: dict = {}  # (tol, max_iter) -> clarabel settings
        self._local = threading.local()  # this thread's reuse session, if any

    @contextmanager
    def reusing(self):
        """Within this block, this thread's solves of the program after the first re-solve
        the first one's clarabel solver with the new data (see the module docstring); where
        clarabel does not allow a data update (its presolve removed rows), or the tolerances
        change, a fresh solver is built as outside the block."""
        before = getattr(self._local, "session", None)
        self._local.session = _Session()
        try:
            yield
        finally:
            self._local.session = before

    def solve(self, values: dict, tol: float, max_iter: int) -> ProgramSolution:
        """Solve with the parameter ``values`` (name -> value; names not given keep theirs).

        The first solve compiles the problem (cvxpy, DPP); every solve maps the parameters
        to clarabel's matrices with the compiled map and calls clarabel directly (within
        :meth:`reusing`, a re-solve updates the data of the call's solver). The solution's
        ``solve_time`` is clarabel's own (its setup and solve timers) for a fresh solver; for
        a re-solve, whose clarabel timers still hold the first setup, it is the time of the
        solve alone (clarabel's solve call, timed around it).
        """
        # The dict is replaced, never mutated: a solve reads its own snapshot.
        vals = {**self._values, **{name: np.asarray(v, dtype=float)
                                   for name, v in values.items()}}
        self._values = vals
        if self._compiled is None:
            self._compile()
        maps, cones, cols = self._compiled
        vec = maps.vector(vals)
        q, offset, b = maps.vectors(vec)
        session = getattr(self._local, "session", None)
        solver = None
        if session is not None and session.solver is not None \
                and session.key == (tol, max_iter) and bool(np.all(np.abs(b) < _INFINITY)):
            try:
                session.solver.update(P=maps.P_data(vec), q=q, A=maps.A_data(vec), b=b)
                solver = session.solver
            except Exception:  # clarabel refused the update: solve afresh (same problem)
                session.solver = None
        reused = solver is not None
        if solver is None:
            import clarabel

            solver = clarabel.DefaultSolver(maps.P_matrix(vec), q, maps.A_matrix(vec), b,
                                            cones, self._clarabel_settings(tol, max_iter))
            if session is not None:
                allowed = solver.is_data_update_allowed()
                session.solver, session.key = (solver if allowed else None), (tol, max_iter)
        t0 = time.perf_counter()
        sol = solver.solve()
        wall = time.perf_counter() - t0
        solve_time = min(wall, float(sol.solve_time)) if reused else float(sol.solve_time)
        status = _STATUS.get(str(sol.status), cp.SOLVER_ERROR)
        x = np.asarray(sol.x, dtype=float)
        if status not in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE) or not np.all(np.isfinite(x)):
            return ProgramSolution(status, None, None, None, np.nan, int(sol.iterations),
                                   solve_time)
        part = {name: x[c:c + size] for name, (c, size) in cols.items()}
        return ProgramSolution(status, part["s"], part["y"], part["u"],
                               float(sol.obj_val + offset), int(sol.iterations), solve_time)

    def _clarabel_settings(self, tol: float, max_iter: int):
        """Clarabel's settings for these tolerances (built once; clarabel copies them)."""
        found = self._settings.get((tol, max_iter))
        if found is None:
            import clarabel

            found = clarabel.DefaultSettings()
            found.verbose = False
            found.tol_gap_abs = found.tol_gap_rel = found.tol_feas = tol
            found.max_iter = max_iter
            self._settings[(tol, max_iter)] = found
        return found

    def compile(self) -> None:
        """Compile now (cvxpy canonicalisation, once per program), e.g. at start-up, so that
        no planning call pays for it."""
        if self._compiled is None:
            self._compile()

    def _compile(self):
        from cvxpy.reductions.solvers.conic_solvers.clarabel_conif import dims_to_solver_cones

        for name, v in self._values.items():
            self.params[name].value = v  # cvxpy checks every value once (shape, sign)
        data, _, _ = self.problem.get_problem_data(cp.CLARABEL)
        pp = data[cp.settings.PARAM_PROB]
        cols = {name: (pp.var_id_to_col[var.id], var.size)
                for name, var in (("s", self.s), ("y", self.y), ("u", self.u))}
        maps = _ParameterMaps(pp, {name: par.id for name, par in self.params.items()})
        self._compiled = (maps, dims_to_solver_cones(data["dims"]), cols)

    def solve_reference(self, values: dict, tol: float, max_iter: int):
        """The same solve through cvxpy's own ``Problem.solve`` (for tests)."""
        for name, v in values.items():
            self.params[name].value = v
        self.problem.solve(solver=cp.CLARABEL, tol_gap_abs=tol, tol_gap_rel=tol, tol_feas=tol,
                           max_iter=max_iter)
        return self.problem


class _ParameterMaps:
    """The compiled maps from parameter values to clarabel's data (cvxpy's reduced tensors
    of a ``ParamConeProg``), applied without cvxpy's per-solve bookkeeping.

    cvxpy keeps, for A (with b as its last column) and P, a CSR matrix whose product with the
    parameter vector is the data array of a CSC matrix of fixed pattern, and a sparse tensor
    for q (with the objective's offset last). Clarabel takes ``-A`` (cvxpy's ``Ax + s = b``
    convention, as cvxpy's own Clarabel interface passes it) and the upper triangle of P.
    """

    def __init__(self, pp, param_ids: dict):
        pp.apply_parameters(quad_obj=True)  # lets cvxpy build and cache its reduced maps
        self.n = pp.x.size
        self.size = pp.total_param_size + 1
        self.slots = []
        for name, pid in param_ids.items():
            if pid in pp.param_id_to_col:
                self.slots.append((name, pp.param_id_to_col[pid], pp.param_id_to_size[pid]))
        self.constant = pp.param_id_to_col[lo_constant_id()]
        self.q = sparse.csr_matrix(pp.q)
        self.A = self._split(pp.reduced_A, with_offset=True)
        self.P = self._split(pp.reduced_P, with_offset=False, upper=True)

    def _split(self, reduced, with_offset: bool, upper: bool = False):
        indices, indptr, shape = reduced.problem_data_index
        rows, cols = shape[0], self.n
        end = indptr[cols]  # entries of the variables' columns; the offset column follows
        keep = np.arange(end)
        col_of = np.repeat(np.arange(cols), np.diff(indptr[:cols + 1]))
        if upper:
            keep = keep[indices[:end] <= col_of]
        counts = np.bincount(col_of[keep], minlength=cols)
        mat = sparse.csr_matrix(reduced.reduced_mat)
        # The rows of the kept entries, and of the offset column's (b), as their own maps.
        out = {"var_mat": mat[keep], "indices": indices[keep].astype(np.int64),
               "indptr": np.concatenate([[0], np.cumsum(counts)]).astype(np.int64),
               "shape": (rows, cols)}
        if with_offset:
            out["offset_rows"] = indices[end:indptr[cols + 1]]
            out["offset_mat"] = mat[end:indptr[cols + 1]]
        return out

    def vector(self, values: dict) -> np.ndarray:
        """The parameter vector of ``values`` (cvxpy's layout, the constant last)."""
        vec = np.zeros(self.size)
        vec[self.constant] = 1.0
        for name, col, size in self.slots:
            v = values[name]  # float arrays (SpeedProgram.solve converts them)
            vec[col:col + size] = v if v.ndim <= 1 else v.ravel(order="F")
        return vec

    def vectors(self, vec):
        """q, the objective's offset and b for parameter vector ``vec``."""
        qd = self.q @ vec
        b = np.zeros(self.A["shape"][0])
        b[self.A["offset_rows"]] = (self.A["offset_mat"] @ vec)
        return qd[:self.n], float(qd[self.n]), b

    def A_data(self, vec) -> np.ndarray:
        """Clarabel's A (``-A`` of cvxpy) as the data of its fixed CSC pattern."""
        return -(self.A["var_mat"] @ vec)

    def P_data(self, vec) -> np.ndarray:
        """The upper triangle of P as the data of its fixed CSC pattern."""
        return self.P["var_mat"] @ vec

    def A_matrix(self, vec):
        return self._csc(self.A, self.A_data(vec))

    def P_matrix(self, vec):
        return self._csc(self.P, self.P_data(vec))

    @staticmethod
    def _csc(m, data):
        return sparse.csc_matrix((data, m["indices"], m["indptr"]), shape=m["shape"])


def lo_constant_id():
    """cvxpy's id of the constant column in a parameter vector."""
    from cvxpy.lin_ops import lin_op

    return lin_op.CONSTANT_ID


_STATUS = {"Solved": cp.OPTIMAL, "AlmostSolved": cp.OPTIMAL_INACCURATE,
           "PrimalInfeasible": cp.INFEASIBLE, "DualInfeasible": cp.UNBOUNDED,
           "AlmostPrimalInfeasible": cp.INFEASIBLE_INACCURATE,
           "AlmostDualInfeasible": cp.UNBOUNDED_INACCURATE,
           "MaxIterations": cp.USER_LIMIT, "MaxTime": cp.USER_LIMIT}


#: Clarabel's bound above which a constraint counts as absent (its presolve removes it; a data
#: update cannot), so a solve with such a bound starts a fresh solver.
_INFINITY = 1e20


class _Session:
    """One thread's reuse block of :meth:`SpeedProgram.reusing`: the solver to update."""

    def __init__(self):
        self.solver = None
        self.key = None


_PROGRAMS = BoundedCache(32)


def speed_program(n, dt, n_groups, n_und, tail_bound) -> SpeedProgram:
    """The program of this size, built (and compiled on its first solve) once."""
    key = (n, round(dt, 12), n_groups, n_und, tail_bound)
    return _PROGRAMS.get(key, lambda: SpeedProgram(n, dt, n_groups, n_und, tail_bound))


def compile_sizes(n: int, dt: float, groups=(4, 8, 16, 32), n_und=(1,),
                  tail_bound: TailBound | None = None) -> None:
    """Build and compile the programs of these sizes now (start-up, not planning time).

    ``groups`` are constrained event groups (rounded up to powers of two, at least 4, as the
    planner does), ``n_und`` the undetected charges (1 for ``"static"``, N for ``"per_step"``).
    """
    tail_bound = TailBound() if tail_bound is None else tail_bound
    for g in groups:
        for u in n_und:
            speed_program(n, dt, capacity(g, 4), u, tail_bound).compile()
