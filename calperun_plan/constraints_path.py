"""Chance constraints along a fixed path: arc positions ``s`` as the decision variables.

:meth:`calperun_plan.constraints.ChanceConstraints.cvxpy_path` writes

    P(collision with any object, detected or not, in steps 1..N) <= risk_budget

for an ego that drives along a given reference path, its footprint centred on the path and
its heading the path's heading there, at arc positions ``s_1 .. s_N`` (an affine cvxpy
expression: the user's own speed-profile problem, their cost and their other constraints).
On a curved path the positions are not affine in ``s``, so the layer's ``cc.cvxpy(x, y,
headings)`` does not apply; this form works on ``s`` itself.

**Events.** Boole's inequality splits the collision probability into events (see
:mod:`calperun_plan.chance`): for every detected object and step, a halfspace of the object's
location Gaussian that contains the ego footprint (grown by the object's reach) wherever the
ego can be; events of one tracked object with the same direction in its standard normal
coordinates are nested and count once (:mod:`calperun_plan.speed_events`):

* ``ahead``: ``d'(x - m) <= G(s_k)``, where ``d`` is the path's tangent at the object's
  projection on the path, or that tangent rotated by up to ±75°, whichever lets the ego get
  farthest, and ``G(s)`` the farthest any point of the grown footprint gets along ``d`` while
  the ego drives from 0 to ``s`` (exact from the footprint's corners on a fine grid of the
  path, so the halfspace contains every footprint up to ``s``). Its chance constraint is
  ``G(s_k) + sigma_d y <= 0`` with risk ``p Q(y)``; the tightening ``y`` of each group of
  nested events is a decision variable, so the optimiser allocates risk over objects and
  steps. On a straight path with ``d`` the tangent, ``G(s) = s - mu + L/2 + r`` and the
  constraint reads ``s_k <= mu - L/2 - r - sigma y``.
* constant events that do not depend on ``s``, charged to the budget as fixed risk:
  ``lateral`` (beside the swept tube: a slab of ±``slab_sigmas`` sd along the tangent and the
  ego's largest extent towards the object within it), ``behind`` (behind every footprint the
  ego can reach), ``out_of_reach`` (beyond the farthest reachable footprint) and ``ignored``
  (its whole presence). They are admitted cheapest first while together they cost at most
  ``clear_fraction`` of the budget; every other object-step gets an ``ahead`` constraint.
  Objects of low presence (together within ``ignore_fraction`` of the budget) are also tried
  ignored as a whole by :meth:`PathConstraints.solve` (the better plan is kept).
* terminal braking (optional, ``braking``): the last step's ahead constraints also hold at
  ``s_N + b``, where ``b`` is the user's affine expression for the stopping distance (e.g. a
  variable with ``2 a_brake b >= v_N²``), so the plan does not end where a collision just
  after the horizon is unavoidable. A constraint only; the claim covers steps 1..N.

**Convexity.** ``Q`` is convex and decreasing for ``y >= 0``; the risks enter through the
convex, conservative piecewise-linear bound :class:`~calperun_plan.chance.TailBound`. ``G`` (on
a curved path) and the undetected-object risk of the corridor swept up to ``s``
(:mod:`calperun_plan.tube`: ``"static"`` charges ``p_uo`` at timestep 0 of the corridor to
``s_N``, ``"per_step"`` step k's corridor to ``s_k`` at timestep k; a shapely region ``R``
charges ``p_uo(R)`` at timestep 0 as a constant) are monotone functions of ``s`` known on a
grid; they enter through convex majorants anchored at a point
(:func:`~calperun_plan.chance.anchored_majorants`), valid bounds wherever the solution lands.
:meth:`PathConstraints.solve` re-anchors them at the solution and re-solves
(majorisation-minimisation, which never loses progress); on a straight path ``G`` is linear
and one solve suffices.

**Validity.** The events assume a forward drive within reach: the constraints include
``0 <= s_1 <= ... <= s_N`` and ``s <= reach``. The claim of a solution is the layer's exact
re-check :meth:`PathConstraints.risk` (``cc.risk`` of the poses, given the directions the
events used, so the claim is at most what the program's events bound).

**DPP.** Every datum is a :class:`cvxpy.Parameter` (vectors on a fixed layout: row ``k G + g``
holds group g's ahead constraint at step k), so a problem built once re-solves with new data
(:meth:`PathConstraints.update`), and a compiled problem's data can be handed to a solver
directly (:mod:`calperun_plan.speed_program` does so for clarabel).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import shapely
from scipy import sparse

from calperun_plan.chance import (
    TailBound,
    anchored_majorants,
    check_budget,
    inverse_tail,
    object_steps,
    unit_label,
)
from calperun_plan.reference import ReferencePath, reference_path
from calperun_plan.speed_events import PathEvents, ahead_groups, claim_direction, constant_groups
from perception.validation import finite_array, integer, positive

#: Solver outcomes the iteration treats as a failed solve (not a bug: the plan falls back).
SOLVE_ERRORS = (ArithmeticError, ValueError)


@dataclass(frozen=True)
class PathOptions:
    """How the along-path events are built.

    Parameters
    ----------
    spacing : float, default=0.2
        Grid spacing along the path, metres (footprint geometry, projections).
    slab_sigmas : float, default=6.5
        Half-width, in standard deviations along the path, of the slab of ``lateral`` events.
    clear_fraction : float, default=0.1
        Share of the budget that constant events may take in total.
    ignore_fraction : float, default=0.5
        Constrained objects whose presences add up to at most this share of the budget
        (lowest first) are also tried ignored by :meth:`PathConstraints.solve`.
    undetected_spacing : float, default=1.0
        Spacing of the stopping points of the undetected-object tube (widened to at most
        ``undetected_points`` of them).
    undetected_points : int, default=60
    """

    spacing: float = 0.2
    slab_sigmas: float = 6.5
    clear_fraction: float = 0.1
    ignore_fraction: float = 0.5
    undetected_spacing: float = 1.0
    undetected_points: int = 60

    def __post_init__(self):
        for name in ("spacing", "slab_sigmas", "undetected_spacing"):
            positive(getattr(self, name), f"options.{name}")
        for name in ("clear_fraction", "ignore_fraction"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and not isinstance(v, bool) and np.isfinite(v)
                    and 0 <= v < 1):
                raise ValueError(f"options.{name} must lie in [0, 1), got {v!r}")
        integer(self.undetected_points, "options.undetected_points", minimum=2)


@dataclass(frozen=True)
class ProgramSolution:
    """One solve: its status (cvxpy's names), the arc positions ``s``, tightenings ``y`` and
    undetected charges ``u`` (None unless solved), the objective (minimised), the solver's
    iterations and solve time (s)."""

    status: str
    s: np.ndarray | None
    y: np.ndarray | None
    u: np.ndarray | None
    objective: float
    iterations: int
    solve_time: float


@dataclass(frozen=True)
class PathSolution:
    """The best solution of :meth:`PathConstraints.solve`: arc positions, what the program
    charged (its conservative bound, the risk units of the budget), the objective and, if
    some objects were ignored by the better plan, their labels."""

    s: np.ndarray
    allocated: float
    objective: float
    ignored: tuple = ()


class PathProgram:
    """The cvxpy structure of the along-path constraints for one size (no data).

    Variables ``y`` (tightening per group), ``r`` (its risk bound, in budget units) and ``u``
    (undetected charges, in budget units); every datum a parameter in :attr:`params`. Group
    rows touch only ``s_k``, ``y_g`` and the braking distance, so the solver's matrices stay
    as sparse as the problem.

    Parameters
    ----------
    s : cvxpy Expression (N,)
        Affine arc positions.
    n_groups, n_und : int
        Capacity: event groups, undetected charges (1, or N for "per_step").
    tail_bound : TailBound
    braking : cvxpy Expression (scalar), optional
        Affine stopping distance beyond ``s_N`` (terminal braking).
    bounds : bool, default=True
        Include ``0 <= s_1 <= ... <= s_N <= reach`` (the forward drive within reach that the
        events assume). A problem whose own constraints imply them (the speed profile's
        kinematics do) may leave them out.
    """

    def __init__(self, s, n_groups: int, n_und: int, tail_bound: TailBound, braking=None,
                 bounds: bool = True):
        import cvxpy as cp

        n = s.shape[0]
        self.shape = (n, n_groups, n_und)
        self.tail_bound = tail_bound
        rows = n * n_groups
        self.y = cp.Variable(n_groups, name="tightening")
        self.r = cp.Variable(n_groups, name="group_risk")
        self.u = cp.Variable(n_und, name="undetected")
        P = {}
        for side in ("lo", "hi"):
            P[f"a_{side}"] = cp.Parameter(rows)  # majorant slope on s_k
            P[f"c_{side}"] = cp.Parameter(rows)
            if braking is not None:
                P[f"B_{side}"] = cp.Parameter(rows, nonneg=True)  # ... on b (last step)
            P[f"m_{side}"] = cp.Parameter(n_und)  # undetected majorant slope
            P[f"cu_{side}"] = cp.Parameter(n_und)
        P["sig"] = cp.Parameter(rows, nonneg=True)
        P["pg"] = cp.Parameter(n_groups, nonneg=True)
        P["budget"] = cp.Parameter()
        n_lines = len(tail_bound.breakpoints) - 1
        P["la"] = cp.Parameter(n_lines)
        P["lb"] = cp.Parameter(n_lines)
        P["ylo"] = cp.Parameter(n_groups, nonneg=True)
        P["smax"] = cp.Parameter(n)
        # The risk bound in probability units: pgb = pg * budget, ub = budget, fixed: the
        # constant events and the undetected region's charge.
        P["pgb"] = cp.Parameter(n_groups, nonneg=True)
        P["ub"] = cp.Parameter(nonneg=True)
        P["fixed"] = cp.Parameter(nonneg=True)
        self.params = P
        y, r, u = self.y, self.r, self.u
        # Fixed selections: s_k and y_g for every row (k, g).
        s_rows = sparse.kron(sparse.eye(n), np.ones((n_groups, 1))).tocsr() @ s
        y_rows = sparse.kron(np.ones((n, 1)), sparse.eye(n_groups)).tocsr() @ y
        s_und = s[n - 1:] if n_und == 1 else s
        # Risks are in units of the budget, so the solver's absolute tolerances are relative
        # to the budget however small it is.
        cons = [
            y >= P["ylo"], y <= tail_bound.y_max,
            cp.reshape(r, (n_groups, 1), order="C") @ np.ones((1, n_lines))
            >= np.ones((n_groups, 1)) @ cp.reshape(P["la"], (1, n_lines), order="C")
            + cp.reshape(y, (n_groups, 1), order="C") @ cp.reshape(P["lb"], (1, n_lines),
                                                                   order="C"),
            P["pg"] @ r + cp.sum(u) <= P["budget"],
        ]
        if bounds:  # the events hold for a forward drive within reach
            cons += [s[0] >= 0, s <= P["smax"]]
            if n > 1:
                cons.append(s[1:] >= s[:-1])
        for side in ("lo", "hi"):
            row = cp.multiply(P[f"a_{side}"], s_rows) + cp.multiply(P["sig"], y_rows)
            if braking is not None:
                row = row + P[f"B_{side}"] * braking
            cons.append(row + P[f"c_{side}"] <= 0)
            cons.append(u >= cp.multiply(P[f"m_{side}"], s_und) + P[f"cu_{side}"])
        self.constraints = cons
        self.risk_expression = P["pgb"] @ r + P["ub"] * cp.sum(u) + P["fixed"]

    def write(self, values: dict) -> None:
        """Set the parameters' values (name -> array) for a solve through cvxpy."""
        for name, v in values.items():
            if name in self.params:
                self.params[name].value = v


def capacity(n: int, minimum: int) -> int:
    """Round a size up to a power of two (so programs are reused across frames)."""
    return max(minimum, 1 << max(int(n) - 1, 0).bit_length())


class PathConstraints:
    """Along-path chance constraints of one perception, written into a :class:`PathProgram`.

    Built by :meth:`calperun_plan.constraints.ChanceConstraints.cvxpy_path` (for a user's
    problem) or directly by :func:`calperun_plan.speed.optimize_speed` (whose program is
    compiled once and shared between calls). :meth:`values` are the parameters' values at the
    current anchors; :meth:`solve` runs the majorisation-minimisation; :meth:`risk` claims a
    solution exactly.

    Parameters
    ----------
    cc : ChanceConstraints
        The layer (perception, budget, footprint, tail bound, undetected mode).
    path : ReferencePath
    reach : ndarray (N,)
        Largest arc position at each step (nondecreasing).
    braking_reach : float or None
        Largest stopping distance beyond ``s_N`` (None: no terminal braking).
    extent : float
        Arc length of the path geometry's grid.
    options : PathOptions
    program : PathProgram, optional
        Where the values go (its capacity must hold the events); see :meth:`bind`.
    """

    def __init__(self, cc, path: ReferencePath, reach, braking_reach, extent, options,
                 program: PathProgram | None = None):
        self.cc, self.path, self.options = cc, path, options
        self.reach = np.asarray(reach, dtype=float)
        self.braking_reach, self.extent = braking_reach, float(extent)
        self.n = len(self.reach)
        self.program = program
        self._s = None  # the user's arc positions (cvxpy_path), read after a cvxpy solve
        self._prepare()

    def _prepare(self):
        cc, n = self.cc, self.n
        objs, held = object_steps(cc.perception, n)
        cc._steps[n] = objs  # the claim's object-steps, in the events' order
        self.events = PathEvents(cc.perception, self.path, n, self.reach, cc.budget,
                                 footprint=cc.footprint, tail=cc.tail_bound,
                                 options=self.options, braking_reach=self.braking_reach,
                                 extent=self.extent, undetected=cc.undetected,
                                 objects=(objs, held))
        ev = self.events
        self.n_und = 1 if ev.tube is None else len(ev.und_timesteps)
        if isinstance(cc.undetected, str):
            self.region_charge = 0.0
        else:
            self.region_charge = float(cc.perception.undetected(cc.undetected, 0))
        self._groups_for_modes()

    def _groups_for_modes(self):
        ev = self.events
        self.const_groups = constant_groups(ev.pairs)
        self.const_spend = float(sum(c for c, _ in self.const_groups)) + self.region_charge
        self.groups = ahead_groups(ev.pairs)
        self._rows_cache = None

    @property
    def needed(self) -> tuple[int, int]:
        """(event groups, undetected charges) the program must hold."""
        return len(self.groups), self.n_und

    def bind(self, program: PathProgram) -> None:
        """Write into ``program`` (checks that it holds these events)."""
        n, G, U = program.shape
        if n != self.n:
            raise ValueError(f"the program has {n} steps, the constraints {self.n}")
        if len(self.groups) > G or self.n_und != U:
            raise ValueError(f"the perception needs {len(self.groups)} event groups and "
                             f"{self.n_und} undetected charges; the program holds {G} and "
                             f"{U}: build it again with larger groups")
        self.program = program

    # -- parameter values ------------------------------------------------------------------
    def static_values(self) -> dict:
        """Values that do not depend on the anchors."""
        _, G, _ = self.program.shape
        ev, budget, n = self.events, self.cc.budget, self.n
        pairs, groups = ev.pairs, self.groups
        tb = self.cc.tail_bound
        sig = np.zeros(n * G)
        pg = np.zeros(G)
        for g, members in enumerate(groups):
            pg[g] = max(pairs[i].presence for i in members)
            for i in members:
                sig[(pairs[i].step - 1) * G + g] = pairs[i].sigma
        # No group can afford less tightening than Q^{-1}(budget / p_g): its risk alone would
        # exceed the budget. Each group is bounded below by its own value, and the tail
        # bound's pieces are spread over [the smallest of them, y_max].
        ylo = np.zeros(G)
        if groups:
            x = np.minimum(0.5, budget / np.maximum(pg[:len(groups)], 1e-300))
            ylo[:len(groups)] = np.minimum(inverse_tail(x), tb.y_max)
        la, lb = tb.chords(float(ylo[:len(groups)].min()) if len(groups) else 0.0)
        # A relative margin of 1e-6 keeps the solver's feasibility tolerance on the safe side.
        left = budget * (1 - 1e-6) - self.const_spend
        return {"sig": sig, "pg": pg, "budget": left / budget, "la": la / budget,
                "lb": lb / budget, "ylo": ylo, "smax": self.reach, "pgb": pg * budget,
                "ub": budget, "fixed": self.const_spend}

    def initial_anchors(self):
        """Anchors of a first solve: each ahead object-step's stopping point for its whole
        budget; the undetected charge where the corridor alone would use half the budget,
        within each step's reach."""
        ev, budget, tb = self.events, self.cc.budget, self.cc.tail_bound
        pairs = ev.pairs
        ahead = [i for g in self.groups for i in g]
        anchors = np.zeros(len(pairs))
        if ahead:
            x0 = np.minimum(0.5, budget / np.maximum([pairs[i].presence for i in ahead],
                                                     1e-300))
            y0 = np.minimum(inverse_tail(np.maximum(x0, 1e-300)), tb.y_max)
            for i, y in zip(ahead, y0):
                p = pairs[i]
                j = int(np.searchsorted(p.g_grid, p.offset - p.sigma * y, side="right")) - 1
                anchors[i] = ev.grid[max(j, 0)]
        u_anchor = self.reach.copy()
        tube, n = ev.tube, self.n
        if tube is not None:
            for j, t in enumerate(ev.und_timesteps):
                k = n - 1 if len(ev.und_timesteps) == 1 else j
                idx = int(np.searchsorted(tube.row(t), 0.5 * budget, side="right")) - 1
                u_anchor[k] = min(self.reach[k], tube.knots[max(idx, 0)])
        return anchors, u_anchor

    def anchors_at(self, s):
        """Anchors at arc positions ``s`` (N,): every majorant exact there."""
        s = np.asarray(s, dtype=float)
        anchors = np.zeros(len(self.events.pairs))
        for i in (i for g in self.groups for i in g):
            anchors[i] = s[self.events.pairs[i].step - 1]
        return anchors, s.copy()

    def _ahead_rows(self, G: int):
        """The ahead object-steps in group order, their program rows, whether each is at the
        last step, their offsets and their ``G`` on the grid (P, M): what every solve of the
        same groups shares, built once per grouping."""
        groups = self.groups
        key = (id(groups), G)
        if self._rows_cache is not None and self._rows_cache[0] == key:
            return self._rows_cache[1]
        pairs = self.events.pairs
        idx = [i for members in groups for i in members]
        row = np.array([(pairs[i].step - 1) * G + g for g, members in enumerate(groups)
                        for i in members], dtype=np.int64)
        last = np.array([pairs[i].step == self.n for i in idx], dtype=bool)
        offset = np.array([pairs[i].offset for i in idx], dtype=float)
        g_rows = np.stack([pairs[i].g_grid for i in idx]) if idx else None
        found = (idx, row, last, offset, g_rows)
        # Keyed on the groups list itself (kept alive here, so its id is not reused).
        self._rows_cache = (key, found, groups)
        return found

    def majorant_values(self, anchors, u_anchor) -> tuple[dict, bool]:
        """The majorant rows for these anchors, and whether every majorant is exact (then
        one solve is the optimum)."""
        ev, n = self.events, self.n
        _, G, U = self.program.shape
        scale = self.cc.budget
        rows = n * G
        a_lo, a_hi = np.zeros(rows), np.zeros(rows)
        c_lo, c_hi = np.full(rows, -1.0), np.full(rows, -1.0)  # empty rows: -1 <= 0
        B_lo, B_hi = np.zeros(rows), np.zeros(rows)
        exact = True
        # Every ahead pair's G is known on the same grid: all majorants in one batch.
        idx, row, last, offset, g_rows = self._ahead_rows(G)
        if idx:
            anchor, value, left, right, ok = anchored_majorants(ev.grid, g_rows, anchors[idx])
            a_lo[row], a_hi[row] = left, right
            if self.braking_reach is not None:
                # The last step's ahead constraints hold where the ego would stop braking
                # from its final speed (G and its majorant are nondecreasing, so this implies
                # the step's own constraint).
                B_lo[row[last]], B_hi[row[last]] = left[last], right[last]
            c_lo[row] = value - left * anchor - offset
            c_hi[row] = value - right * anchor - offset
            exact = bool(ok.all())
        m_lo, m_hi = np.zeros(U), np.zeros(U)
        cu_lo, cu_hi = np.zeros(U), np.zeros(U)
        tube = ev.tube
        if tube is not None:
            for j, t in enumerate(ev.und_timesteps):
                k = n - 1 if len(ev.und_timesteps) == 1 else j
                m = tube.majorant(u_anchor[k], t)
                m_lo[j], m_hi[j] = m.left / scale, m.right / scale
                cu_lo[j] = (m.value - m.left * m.anchor) / scale
                cu_hi[j] = (m.value - m.right * m.anchor) / scale
                exact = exact and bool(np.max(np.abs(m(tube.knots) - tube.row(t))) < 1e-9)
        out = dict(a_lo=a_lo, a_hi=a_hi, c_lo=c_lo, c_hi=c_hi, m_lo=m_lo, m_hi=m_hi,
                   cu_lo=cu_lo, cu_hi=cu_hi)
        if "B_lo" in self.program.params:  # zero without terminal braking
            out.update(B_lo=B_lo, B_hi=B_hi)
        return out, exact

    def allocated(self, y, u, values) -> float:
        """What the program charged for a solution's tightenings ``y`` and charges ``u``."""
        y = np.clip(y, values["ylo"], self.cc.tail_bound.y_max)
        lines = values["la"][None, :] + y[:, None] * values["lb"][None, :]
        return self.const_spend + self.cc.budget * float(values["pg"] @ lines.max(axis=1)
                                                         + np.sum(np.maximum(u, 0)))

    # -- solving ---------------------------------------------------------------------------
    def solve(self, solve, *, retry_at=None, max_iterations: int = 4,
              info: dict | None = None) -> PathSolution | None:
        """Majorisation-minimisation: solve, re-anchor the majorants at the solution, repeat.

        Parameters
        ----------
        solve : callable or cvxpy Problem
            ``solve(values) -> ProgramSolution`` solving the problem with these parameter
            values; a cvxpy Problem containing the constraints is solved with
            ``Problem.solve`` (clarabel) after writing the values.
        retry_at : array_like (N,), optional
            Arc positions (e.g. braking to a stop) at which to re-anchor once if the first
            solve is infeasible although not exact.
        max_iterations : int, default=4
        info : dict, optional
            Receives ``solver_status``, ``iterations``, ``solve_time``, ``solve_wall_time``,
            ``solves``, ``mm_iterations``, ``constant_risk`` and, when nothing solved,
            ``fallback_reason``; with ``ignored`` when the better plan ignores objects.

        Returns
        -------
        PathSolution or None
            None when no solve met the budget.
        """
        solve = self._solver(solve)
        info = {} if info is None else info
        info.update(solver_status=None, iterations=0, solve_time=0.0, solve_wall_time=0.0,
                    solves=0)
        result = self._iterate(solve, retry_at, max_iterations, info)
        ev = self.events
        if ev.ignorable:
            # Try ignoring the low-presence objects (charging their presence) against keeping
            # them constrained; keep whichever plan is better.
            saved = [(p.mode, p.terms) for p in ev.pairs]
            for p in ev.pairs:
                if p.unit in ev.ignorable and p.mode == "ahead":
                    p.mode, p.terms = "ignored", []
            self._groups_for_modes()
            alt_info = dict(info)
            alt = self._iterate(solve, retry_at, max_iterations, alt_info)
            for key in ("iterations", "solve_time", "solve_wall_time", "solves"):
                info[key] = alt_info[key]
            if alt is not None and (result is None or alt.objective < result.objective - 1e-9):
                result = PathSolution(alt.s, alt.allocated, alt.objective,
                                      tuple(sorted(unit_label(u) for u in ev.ignorable)))
                for key in ("solver_status", "mm_iterations", "constant_risk"):
                    info[key] = alt_info[key]
                info.pop("fallback_reason", None)
                info["ignored"] = list(result.ignored)
            else:
                for p, (mode, terms) in zip(ev.pairs, saved):
                    p.mode, p.terms = mode, terms
                self._groups_for_modes()
        return result

    def _solver(self, solve):
        import cvxpy as cp

        if not isinstance(solve, cp.Problem):
            if not callable(solve):
                raise TypeError(f"solve must be a cvxpy Problem or a callable, got "
                                f"{type(solve).__name__}")
            return solve
        problem, prog = solve, self.program
        sign = -1.0 if isinstance(problem.objective, cp.Maximize) else 1.0

        def run(values):
            prog.write(values)
            problem.solve(solver=cp.CLARABEL)
            if problem.status not in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE):
                return ProgramSolution(problem.status, None, None, None, np.nan, 0, 0.0)
            stats = problem.solver_stats
            return ProgramSolution(problem.status, np.ravel(self._s.value), prog.y.value,
                                   prog.u.value, sign * float(problem.value),
                                   int(stats.num_iters or 0), float(stats.solve_time or 0.0))

        return run

    def _iterate(self, solve, retry_at, max_iterations, info):
        import cvxpy as cp

        info.update(mm_iterations=0, constant_risk=self.const_spend)
        budget = self.cc.budget
        if budget * (1 - 1e-6) - self.const_spend <= 0:
            info["fallback_reason"] = "constant events alone exceed the budget"
            return None
        values = self.static_values()
        anchors, u_anchor = self.initial_anchors()
        best, prev, retried, it = None, np.inf, False, 0
        while it < max_iterations:
            it += 1
            maj, exact = self.majorant_values(anchors, u_anchor)
            values.update(maj)
            t0 = time.perf_counter()
            try:
                sol = solve(values)
                status = sol.status
            except (cp.error.SolverError, *SOLVE_ERRORS) as exc:
                sol, status = None, f"error: {exc}"
            info["solve_wall_time"] += time.perf_counter() - t0
            info["solves"] += 1
            info["mm_iterations"] = it
            info["solver_status"] = status
            if sol is not None:
                info["iterations"] += sol.iterations
                info["solve_time"] += sol.solve_time
            if sol is None or sol.s is None:
                if best is None and not retried and not exact and retry_at is not None:
                    # Majorants anchored too far ahead can make the program infeasible
                    # although a slower plan meets the budget: anchor them there (where they
                    # are then exact) and try once more.
                    retried = True
                    anchors, u_anchor = self.anchors_at(retry_at)
                    continue
                if best is None:
                    info["fallback_reason"] = f"solver status {status}"
                break
            s = np.maximum.accumulate(np.maximum(sol.s, 0.0))  # rounding below 0 / backwards
            obj = float(sol.objective)
            if obj > prev + 1e-6:  # MM never gets worse; stop if rounding made it so
                break
            improved = prev - obj
            best, prev = PathSolution(s, self.allocated(sol.y, sol.u, values), obj), obj
            if exact or improved < 1e-4 * max(1.0, abs(obj)):
                break
            anchors, u_anchor = self.anchors_at(s)
        return best

    # -- claims ----------------------------------------------------------------------------
    def poses(self, s) -> np.ndarray:
        """Poses (N+1, 3) on the path at ``0, s_1 .. s_N``."""
        return self.path.pose(np.concatenate([[0.0], np.asarray(s, dtype=float)]))

    def risk(self, s, allocated=None):
        """The exact claim of arc positions ``s`` (:meth:`ChanceConstraints.risk` of their
        poses, given the directions the events used), with ``allocation["allocated"]``."""
        pairs = self.events.pairs
        risk = self.cc.risk(self.poses(s), directions=[claim_direction(p) for p in pairs],
                            modes=[p.mode for p in pairs])
        risk.allocation["allocated"] = allocated
        return risk

    def mode_counts(self) -> dict:
        out: dict = {}
        for p in self.events.pairs:
            out[p.mode] = out.get(p.mode, 0) + 1
        return out

    def update(self, perception=None, *, risk_budget=None) -> None:
        """New perception data (and/or budget) for the same problem (DPP: not rebuilt);
        writes the parameters at the initial anchors."""
        if perception is not None:
            self.cc._set_perception(perception, self.cc.dt)
        if risk_budget is not None:
            self.cc.budget = check_budget(risk_budget)
        self._prepare()
        self.bind(self.program)
        self.write_initial()

    def write_initial(self) -> None:
        """Write the parameters (static and at the initial anchors) into the program."""
        values = self.static_values()
        values.update(self.majorant_values(*self.initial_anchors())[0])
        self.program.write(values)


# ---------------------------------------------------------------------------------------------
def along_path(cc, s, path, *, reach, braking=None, braking_reach=None, extent=None,
               options: PathOptions | None = None, groups: int | None = None):
    """Along-path chance constraints of ``cc`` on arc positions ``s`` (what
    :meth:`calperun_plan.constraints.ChanceConstraints.cvxpy_path` calls).

    Parameters
    ----------
    cc : ChanceConstraints
    s : cvxpy Expression of shape (N,)
        Affine in the variables: arc positions at t = k dt, k = 1..N (from 0 at t = 0).
    path : ReferencePath or array_like of shape (M, 3)
        The reference path (poses are sampled as :class:`~calperun_plan.reference.
        ReferencePath` does, extended straight at both ends); a ReferencePath must reach
        ``extent``.
    reach : float or array_like of shape (N,)
        Largest arc position at each step (nonnegative, nondecreasing); the constraints
        include ``0 <= s_1 <= ... <= s_N`` and ``s <= reach``, and the events rely on them.
    braking : cvxpy Expression (scalar), optional
        Affine stopping distance beyond ``s_N`` (e.g. a variable ``b`` with
        ``2 a_brake b >= v_N**2``): the last step's ahead constraints also hold at
        ``s_N + b`` (terminal braking; not part of the claim).
    braking_reach : float, optional
        Largest value ``braking`` can take (required with it).
    extent : float, optional
        Arc length of the path geometry prepared (default ``reach[-1] + braking_reach + 1``).
    options : PathOptions, optional
    groups : int, optional
        Event groups the constraints can hold (default: this perception's, rounded up to a
        power of two, at least 4); :meth:`PathConstraints.update` refuses more.

    Returns
    -------
    PathConstraints
        Bound to a new :class:`PathProgram` (``program.constraints``,
        ``program.risk_expression``), its parameters written at the initial anchors.

    Raises
    ------
    TypeError
        For ``s`` or ``braking`` that are not cvxpy expressions, options that are not
        PathOptions, a path that is neither a ReferencePath nor poses.
    ValueError
        For non-affine or badly shaped expressions, a path that is not finite (M, 3) or too
        short, a reach that is not finite, nonnegative and nondecreasing, or fewer ``groups``
        than the perception needs.
    """
    import cvxpy as cp

    if not isinstance(s, cp.Expression):
        raise TypeError(f"s must be a cvxpy Expression, got {type(s).__name__}")
    if not s.is_affine():
        raise ValueError("s must be affine in the variables")
    if s.ndim != 1 or s.shape[0] < 1:
        raise ValueError(f"s must have shape (N,), got {s.shape}")
    n = s.shape[0]
    options = PathOptions() if options is None else options
    if not isinstance(options, PathOptions):
        raise TypeError(f"options must be PathOptions, got {type(options).__name__}")
    reach = finite_array(reach, "reach")
    if reach.ndim == 0:
        reach = np.full(n, float(reach))
    if reach.shape != (n,):
        raise ValueError(f"reach must be a number or have shape ({n},), got {reach.shape}")
    if np.any(reach < 0) or np.any(np.diff(reach) < 0):
        raise ValueError("reach must be nonnegative and nondecreasing")
    if braking is not None:
        if not isinstance(braking, cp.Expression):
            raise TypeError(f"braking must be a cvxpy Expression, got {type(braking).__name__}")
        if not braking.is_affine() or braking.size != 1:
            raise ValueError("braking must be an affine scalar expression")
        if braking_reach is None:
            raise ValueError("braking_reach is required with braking")
        braking_reach = positive(braking_reach, "braking_reach", allow_zero=True)
    elif braking_reach is not None:
        raise ValueError("braking_reach is only used with braking")
    top = float(reach[-1]) + (braking_reach or 0.0) + 1.0
    extent = top if extent is None else positive(extent, "extent")
    if extent < top - 1.0:
        raise ValueError(f"extent must cover reach and braking_reach ({top - 1.0:g} m), got "
                         f"{extent:g}")
    path = _reference(path, extent, cc.footprint, options.spacing)
    pc = PathConstraints(cc, path, reach, braking_reach, extent, options)
    need_g = len(pc.groups)
    if groups is None:
        groups = capacity(need_g, 4)
    groups = integer(groups, "groups", minimum=1)
    if groups < need_g:
        raise ValueError(f"groups must hold the {need_g} event groups of this perception, "
                         f"got {groups}")
    prog = PathProgram(s, groups, pc.n_und, cc.tail_bound,
                       braking=None if braking is None else cp.reshape(braking, (), order="C"))
    pc.bind(prog)
    pc._s = s
    pc.write_initial()
    return pc


def _reference(path, extent, footprint, spacing) -> ReferencePath:
    """The reference path: a ReferencePath as given (long enough), or one built from poses."""
    if isinstance(path, ReferencePath):
        if path.length < extent:
            raise ValueError(f"path must reach {extent:g} m ahead, got {path.length:g} m")
        return path
    if isinstance(path, shapely.Geometry) or isinstance(path, str):
        raise TypeError(f"path must be a ReferencePath or poses (M, 3), got "
                        f"{type(path).__name__}")
    poses = finite_array(path, "path")
    if poses.ndim != 2 or poses.shape[1] != 3 or len(poses) < 1:
        raise ValueError(f"path must have shape (M, 3), got {poses.shape}")
    return reference_path(poses, extent + 2 * footprint.length + 2 * spacing, spacing,
                          back=footprint.length + 10.0)
