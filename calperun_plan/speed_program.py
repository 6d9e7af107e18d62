"""The convex program of the speed profile, compiled once per size and re-solved with new data.

:class:`SpeedProgram` is a cvxpy problem whose data are all :class:`cvxpy.Parameter` s (DPP):
cvxpy compiles it once. A re-solve then only needs the new numbers, so the compiled problem
data are kept and clarabel is handed the matrices the parameters map to (cvxpy's
``ParamConeProg.apply_parameters``), without cvxpy's per-solve canonicalisation.
"""

from __future__ import annotations

from dataclasses import dataclass

import cvxpy as cp
import numpy as np
from scipy import sparse

from calperun_plan.cache import BoundedCache
from calperun_plan.chance import TailBound


class SpeedProgram:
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
        # Every parameter needs a value before the first solve; those the caller never sets
        # (none today) would stay zero.
        self._values = {name: np.zeros(par.shape) for name, par in P.items()}
        self._compiled = None

    def solve(self, values: dict, tol: float, max_iter: int) -> ProgramSolution:
        """Solve with the parameter ``values`` (name -> value; names not given keep theirs).

        The first solve compiles the problem (cvxpy, DPP); every solve maps the parameters
        to clarabel's matrices with the compiled map and calls clarabel directly.
        """
        import clarabel

        for name, v in values.items():
            self._values[name] = np.asarray(v, dtype=float)
        if self._compiled is None:
            self._compile()
        maps, cones, cols = self._compiled
        P, q, offset, A, b = maps.apply(self._values)
        settings = clarabel.DefaultSettings()
        settings.verbose = False
        settings.tol_gap_abs = settings.tol_gap_rel = settings.tol_feas = tol
        settings.max_iter = max_iter
        solver = clarabel.DefaultSolver(P, q, A, b, cones, settings)
        sol = solver.solve()
        status = _STATUS.get(str(sol.status), cp.SOLVER_ERROR)
        x = np.asarray(sol.x, dtype=float)
        if status not in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE) or not np.all(np.isfinite(x)):
            return ProgramSolution(status, None, None, None, np.nan, int(sol.iterations),
                                   float(sol.solve_time))
        part = {name: x[c:c + size] for name, (c, size) in cols.items()}
        return ProgramSolution(status, part["s"], part["y"], part["u"],
                               float(sol.obj_val + offset), int(sol.iterations),
                               float(sol.solve_time))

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
        return {"mat": sparse.csr_matrix(reduced.reduced_mat), "keep": keep,
                "indices": indices[keep].astype(np.int64),
                "indptr": np.concatenate([[0], np.cumsum(counts)]).astype(np.int64),
                "shape": (rows, cols), "offset_rows": indices[end:indptr[cols + 1]]
                if with_offset else None, "end": end}

    def apply(self, values: dict):
        vec = np.zeros(self.size)
        vec[self.constant] = 1.0
        for name, col, size in self.slots:
            vec[col:col + size] = np.ravel(values[name], order="F")
        qd = self.q @ vec
        A = self._matrix(self.A, vec, negate=True)
        b = np.zeros(self.A["shape"][0])
        data = self.A["mat"] @ vec
        b[self.A["offset_rows"]] = data[self.A["end"]:]
        P = self._matrix(self.P, vec)
        return P, qd[:self.n], float(qd[self.n]), A, b

    @staticmethod
    def _matrix(m, vec, negate: bool = False):
        data = (m["mat"] @ vec)[m["keep"]]
        return sparse.csc_matrix((-data if negate else data, m["indices"], m["indptr"]),
                                 shape=m["shape"])


def lo_constant_id():
    """cvxpy's id of the constant column in a parameter vector."""
    from cvxpy.lin_ops import lin_op

    return lin_op.CONSTANT_ID


_STATUS = {"Solved": cp.OPTIMAL, "AlmostSolved": cp.OPTIMAL_INACCURATE,
           "PrimalInfeasible": cp.INFEASIBLE, "DualInfeasible": cp.UNBOUNDED,
           "AlmostPrimalInfeasible": cp.INFEASIBLE_INACCURATE,
           "AlmostDualInfeasible": cp.UNBOUNDED_INACCURATE,
           "MaxIterations": cp.USER_LIMIT, "MaxTime": cp.USER_LIMIT}


@dataclass(frozen=True)
class ProgramSolution:
    """One solve: cvxpy's status name, the arc positions ``s``, tightenings ``y`` and
    undetected charges ``u`` (None unless solved), the objective, clarabel's iterations and
    solve time (s)."""

    status: str
    s: np.ndarray | None
    y: np.ndarray | None
    u: np.ndarray | None
    objective: float
    iterations: int
    solve_time: float


_PROGRAMS = BoundedCache(32)


def speed_program(n, dt, n_groups, n_und, tail_bound) -> SpeedProgram:
    """The program of this size, built (and compiled on its first solve) once."""
    key = (n, round(dt, 12), n_groups, n_und, tail_bound)
    return _PROGRAMS.get(key, lambda: SpeedProgram(n, dt, n_groups, n_und, tail_bound))


def capacity(n: int, minimum: int) -> int:
    """Round a size up to a power of two (so programs are reused across frames)."""
    return max(minimum, 1 << max(int(n) - 1, 0).bit_length())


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
