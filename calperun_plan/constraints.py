"""Chance constraints for your own planning problems (cvxpy and casadi).

:class:`ChanceConstraints` prepares, once per :class:`~perception.Perception`, what every
chance-constrained formulation needs: the detected objects at every planning step with their
Gaussians, presences and footprint radii, the grouping of nested events (one tracked object,
one z-space direction: one event, :mod:`calperun_plan.chance`) and the undetected-object
charge. It then writes

    P(collision with any object, detected or not, in steps 1..N) <= risk_budget

into a problem you built yourself:

* :meth:`ChanceConstraints.cvxpy` for ego positions given as affine cvxpy expressions
  ``x``, ``y`` (N,) -- the footprint centres at t = k dt, k = 1..N -- and fixed headings (the
  user linearises). For every object-step a halfspace of the object's location Gaussian that
  contains the ego footprint (grown by the object's radius) at poses k-1 and k gives
  ``d'p + supp(d, theta) + r + sigma y <= d'm``; the tightening ``y`` of each group of nested
  events is a decision variable and its risk enters through the convex conservative bound
  :class:`~calperun_plan.chance.TailBound`, so the optimiser allocates risk over objects and
  steps. Every datum is a :class:`cvxpy.Parameter` (vectors only: each object keeps one slot
  over its steps and a 0/1 link per slot ties a step's tightening to the step before, so a
  group is a run of consecutive steps with the same z-space direction; nested events of one
  object at non-consecutive steps are charged apart, which is valid): the problem is DPP, and
  :meth:`ChanceConstraints.update` refills it for a new perception (same slots).
  :attr:`ChanceConstraints.risk_expression` is the cvxpy upper bound the constraints keep
  below the budget (use it in a cost).
* :meth:`ChanceConstraints.cvxpy_path` for arc positions ``s`` (N,) along a fixed reference
  path, the heading the path's (a speed profile; :mod:`calperun_plan.constraints_path`, the
  form :func:`calperun_plan.speed.optimize_speed` is built on).
* :meth:`ChanceConstraints.casadi` adds the same constraints to a :class:`casadi.Opti` with
  symbolic positions and headings, the footprint's support smoothed from above (as
  :mod:`calperun_plan.mpc` does) and the exact tail ``p Q(y)`` in the risk sum.
* :meth:`ChanceConstraints.risk` re-checks a solution ((N+1) x 3 poses from t = 0) exactly:
  per step the area the footprint sweeps (:func:`calperun_plan.swept.swept_steps`), the best
  of several halfspaces per object, nested events counted once, and the undetected-object risk
  of the solution's own corridor. It returns a :class:`~calperun_plan.plan.Risk` with
  ``bound="allocation"``, the claim the built-in optimisers make.

**Directions.** A halfspace direction ``d`` is fixed data of the convex program. It is chosen
at a linearisation point (``guess`` poses; else the expressions' current values; else the
``start`` pose held; else the headings): among rotations of the heading and the direction
towards the object, the one with the largest standardised margin there. Any direction gives a
valid bound; a good one gives a tight bound. Re-solve with ``guess`` set to the solution
(sequential convex programming) for turning or lane-change problems.

**Undetected objects** are never left out of the claim. ``undetected="static"`` (default)
claims ``p_uo`` at timestep 0 of the corridor the solution sweeps, ``"per_step"`` the sum over
steps of ``p_uo`` of step k's swept area at timestep k, and a shapely region ``R`` charges
``p_uo(R)`` at timestep 0 inside the program (valid for every solution whose corridor stays in
``R``; :meth:`risk` still claims the solution's own corridor, which is smaller then, and
reports whether it stayed inside). With "static" or "per_step" the program charges the
corridor of the linearisation poses (zero without any); the exact claim comes from
:meth:`risk` after solving, so check ``risk(poses).total <= budget`` and re-solve from the
solution when it is not.

**Objects no plan can avoid.** An object that overlaps the ego's footprint at the start
leaves no halfspace that meets the budget, and the program is infeasible (the user brakes).
With ``ignore="infeasible"`` such an object is dropped from the constraints and its whole
presence probability charged instead, so the program stays feasible when the budget allows.

**Your planner in the registry.** Wrap the problem in a function
``planner(perception, risk_budget, *, candidates=None, bound="union", **settings) -> Plan``
that returns ``Plan(trajectory, cc.risk(poses), status, risk_budget, info)`` (braking with
status "fallback" when the claim misses the budget) and call
``calperun_plan.plan.register_planner("mine", planner)``; then
``evaluate_logs(..., planner="mine")`` judges it against logged truth like the built-in
planners, and so does ``calperun sweep/validate --plugin my_planner.py --planner mine`` (the
command imports the file first, :mod:`calperun_plan.registry`). ``examples/your_own_planner.py``
is a complete lane change.
"""

from __future__ import annotations

import numpy as np
import shapely
from scipy import sparse

from calperun_plan.allocation import ObjectStepMode, allocation_risk, unique_rows, unit_groups
from calperun_plan.chance import (
    DIRECTION_TOLERANCE,
    TailBound,
    check_budget,
    direction_key,
    inverse_tail,
    object_steps,
    reaches,
    unit_label,
    z_direction,
)
from calperun_plan.plan import Risk
from calperun_plan.swept import departure, step_hulls, swept_steps, swept_union
from calperun_plan.trajectories import Footprint
from calperun_plan.tube import corridor_set
from perception.validation import finite_array

UNDETECTED_MODES = ("static", "per_step")
IGNORE_MODES = ("none", "infeasible")
#: Rotations of the heading tried as halfspace directions (every 15 degrees, all round).
ANGLES = np.deg2rad(np.arange(0, 360, 15))
#: Smoothing of |.| in the casadi support function (an upper bound by at most this, metres).
SMOOTHING = 1e-3


def support(d, theta, footprint: Footprint):
    """How far the footprint at heading ``theta`` reaches along unit direction ``d`` (exact)."""
    h = np.stack([np.cos(theta), np.sin(theta)], axis=-1)
    along = np.sum(np.asarray(d) * h, axis=-1)
    across = np.asarray(d)[..., 1] * h[..., 0] - np.asarray(d)[..., 0] * h[..., 1]
    return footprint.length / 2 * np.abs(along) + footprint.width / 2 * np.abs(across)


class ChanceConstraints:
    """A perception's chance constraint, ready to put into your own problem.

    Parameters
    ----------
    perception : Perception
    risk_budget : float
        Largest allowed probability of at least one collision over the horizon, in (0, 1).
    footprint : Footprint, default=Footprint()
        Ego footprint, centred on the pose.
    dt : float, optional
        Planning step; must equal ``perception.dt`` (the default): step k is compared with
        the perception's timestep k (the last one held beyond its horizon).
    undetected : {"static", "per_step"} or shapely geometry, default="static"
        How undetected objects are charged (see the module docstring).
    tail_bound : TailBound, optional
        Piecewise-linear bound of the Gaussian tail used by :meth:`cvxpy`.
    ignore : {"none", "infeasible"}, default="none"
        Objects the programs may drop. "infeasible": an object with an event that the start
        pose alone already forces above the budget (under the ego's nose, so no tightening
        can meet it and the program would be infeasible) is left out of the constraints and
        its full presence probability is charged instead (in :attr:`risk_expression` and
        against the budget), so the program stays feasible when the rest of the budget
        allows. Needs ``start``. :attr:`ignored` names the objects dropped by the last
        :meth:`cvxpy` / :meth:`update` / :meth:`casadi`; :meth:`risk` still claims them
        exactly (at most their presence) and labels them "ignored".

    Raises
    ------
    TypeError
        For a footprint that is not a Footprint, or a tail bound that is not a TailBound.
    ValueError
        For a budget outside (0, 1), a dt different from the perception's, or an unknown
        undetected or ignore mode.
    """

    def __init__(self, perception, risk_budget, *, footprint: Footprint | None = None,
                 dt: float | None = None, undetected="static",
                 tail_bound: TailBound | None = None, ignore: str = "none"):
        self.budget = check_budget(risk_budget)
        if not isinstance(ignore, str) or ignore not in IGNORE_MODES:
            raise ValueError(f"ignore must be one of {IGNORE_MODES}, got {ignore!r}")
        self.ignore = ignore
        self.ignored: tuple = ()
        footprint = Footprint() if footprint is None else footprint
        if not isinstance(footprint, Footprint):
            raise TypeError(f"footprint must be a Footprint, got {type(footprint).__name__}")
        tail_bound = TailBound() if tail_bound is None else tail_bound
        if not isinstance(tail_bound, TailBound):
            raise TypeError(f"tail_bound must be a TailBound, got {type(tail_bound).__name__}")
        if isinstance(undetected, str):
            if undetected not in UNDETECTED_MODES:
                raise ValueError(f"undetected must be one of {UNDETECTED_MODES} or a region, "
                                 f"got {undetected!r}")
        elif not isinstance(undetected, shapely.Geometry):
            raise ValueError(f"undetected must be one of {UNDETECTED_MODES} or a shapely "
                             f"region, got {type(undetected).__name__}")
        self.footprint, self.tail_bound, self.undetected = footprint, tail_bound, undetected
        self._set_perception(perception, dt)
        self._cvx = None
        self._directions: dict = {}

    def _set_perception(self, perception, dt):
        if not hasattr(perception, "objects") or not hasattr(perception, "undetected"):
            raise TypeError(f"perception must be a Perception, got {type(perception).__name__}")
        if dt is not None and abs(float(dt) - float(perception.dt)) > 1e-9:
            raise ValueError(f"dt must equal perception.dt = {perception.dt}, got {dt}")
        self.perception = perception
        self.dt = float(perception.dt)
        self._steps: dict = {}

    def object_steps(self, n: int):
        """The detected objects at steps 1..n (:func:`calperun_plan.chance.object_steps`),
        prepared once per horizon."""
        if n not in self._steps:
            self._steps[n] = object_steps(self.perception, n)[0]
        return self._steps[n]

    # -- directions ------------------------------------------------------------------------
    def _choose(self, objs, poses):
        """Per object-step the direction with the largest standardised margin at ``poses``
        ((N+1, 3), pose 0 the start): {object-step index: d}."""
        # Candidates are rotations of the heading at each object's first step, shared by all
        # its steps, so that the steps of one object keep nested events where they can.
        out, first = {}, {}
        for i, o in enumerate(objs):
            k = o.step
            th0 = first.setdefault(o.unit, poses[k, 2])
            cands = np.stack([np.cos(th0 + ANGLES), np.sin(th0 + ANGLES)], axis=1)
            out[i] = cands[int(np.argmax(self._margins(cands, o, poses[k - 1:k + 1])))]
        return out

    def _margins(self, cands, o, two_poses):
        """Standardised margins of directions ``cands`` (C, 2) at the two poses of a step."""
        sig = np.hypot(*(o.chol.T @ cands.T))
        gap = np.full(len(cands), np.inf)
        for p in two_poses:
            gap = np.minimum(gap, cands @ (o.mean - p[:2]) - support(cands, p[2], self.footprint)
                             - o.reach(cands))
        return gap / sig

    def _linearisation(self, n, headings, guess, start, values=None):
        if guess is not None:
            g = finite_array(guess, "guess")
            if g.shape == (n, 3):
                start_pose = self._start(start, g[0])
                g = np.vstack([start_pose, g])
            if g.shape != (n + 1, 3):
                raise ValueError(f"guess must have shape ({n + 1}, 3) or ({n}, 3), got "
                                 f"{g.shape}")
            return g
        if values is not None:
            xy = values
        elif start is not None:
            xy = np.tile(self._start(start, None)[:2], (n, 1))
        else:
            xy = None
        if xy is None:
            # No point at all: directions along the headings (an object ahead on a straight
            # path gets the along-track halfspace, which is what gives the closed form).
            return None
        p0 = self._start(start, np.array([xy[0, 0], xy[0, 1], headings[0]]))
        return np.vstack([p0, np.column_stack([xy, headings])])

    @staticmethod
    def _start(start, default):
        if start is None:
            if default is None:
                raise ValueError("start is required here")
            return np.asarray(default, dtype=float)
        return finite_array(start, "start", shape=(3,))

    def _directions_for(self, objs, n, headings, lin):
        if lin is None:
            return {i: np.array([np.cos(headings[o.step - 1]), np.sin(headings[o.step - 1])])
                    for i, o in enumerate(objs)}
        return self._choose(objs, lin)

    # -- cvxpy -----------------------------------------------------------------------------
    def cvxpy(self, x, y, headings, *, start=None, guess=None, slots: int | None = None):
        """Chance constraints on affine cvxpy positions (DPP).

        Parameters
        ----------
        x, y : cvxpy Expression of shape (N,)
            Affine in the variables: footprint centres at t = k dt, k = 1..N.
        headings : array_like of shape (N,)
            Fixed headings at those poses, radians.
        start : array_like of shape (3,), optional
            Pose at t = 0; when given, step 1's halfspaces also contain the footprint there.
        guess : array_like of shape (N, 3) or (N+1, 3), optional
            Linearisation poses (see the module docstring).
        slots : int, optional
            Objects the constraints can hold at once (default: as many as this perception
            needs, rounded up to a power of two). Each object keeps one slot over its steps
            (objects whose steps do not overlap share one); :meth:`update` refuses a
            perception that needs more.

        Returns
        -------
        list of cvxpy Constraint
            Also kept: :attr:`risk_expression`, :attr:`tightenings`. One formulation per
            instance: calling this again replaces what :meth:`update` refills.

        Raises
        ------
        TypeError
            For ``x`` or ``y`` that are not cvxpy expressions.
        ValueError
            For non-affine or badly shaped expressions, headings that are not finite of
            shape (N,), or more object-steps per step than ``slots``.
        """
        import cvxpy as cp

        for name, e in (("x", x), ("y", y)):
            if not isinstance(e, cp.Expression):
                raise TypeError(f"{name} must be a cvxpy Expression, got {type(e).__name__}")
            if not e.is_affine():
                raise ValueError(f"{name} must be affine in the variables (linearise it)")
            if e.ndim != 1:
                raise ValueError(f"{name} must have shape (N,), got {e.shape}")
        n = x.shape[0]
        if y.shape != (n,) or n < 1:
            raise ValueError(f"y must have the shape of x, ({n},), got {y.shape}")
        headings = finite_array(headings, "headings", shape=(n,))
        objs = self.object_steps(n)
        need = _lanes(objs)[1]
        if slots is None:
            slots = max(1, 1 << max(need - 1, 0).bit_length())
        elif isinstance(slots, bool) or not isinstance(slots, int) or slots < 1:
            raise ValueError(f"slots must be a positive integer, got {slots!r}")
        K = slots
        S = n * K
        lines = len(self.tail_bound.breakpoints) - 1
        P = {"dx": cp.Parameter(S), "dy": cp.Parameter(S), "sig": cp.Parameter(S, nonneg=True),
             "c1": cp.Parameter(S), "c0": cp.Parameter(S),
             "link": cp.Parameter(S, nonneg=True), "pg": cp.Parameter(S, nonneg=True),
             "pgb": cp.Parameter(S, nonneg=True), "ylo": cp.Parameter(S, nonneg=True),
             "la": cp.Parameter(lines), "lb": cp.Parameter(lines),
             "left": cp.Parameter(), "u": cp.Parameter(nonneg=True)}
        # Slot (k, i): object lane i at step k. Nested events of one object at consecutive
        # steps share one tightening: link[k, i] = 1 ties slot (k, i) to (k-1, i), so a
        # group is a run of linked slots whose risk is carried by its first slot (pg); the
        # layout is fixed, the grouping is data (DPP), and every parameter is a vector.
        ys = cp.Variable(S, name="tightening")
        r = cp.Variable(S, name="risk")  # in units of the budget
        eye = sparse.eye(n, format="csr")
        rows = sparse.kron(eye, np.ones((K, 1)), format="csr")  # slot (k, i) -> pose k
        prev = sparse.kron(sparse.eye(n, k=-1), np.ones((K, 1)), format="csr")  # -> pose k-1
        before = sparse.kron(sparse.eye(n, k=-1), sparse.eye(K), format="csr")  # -> (k-1, i)
        x_now, y_now = rows @ x, rows @ y
        cons = [
            cp.multiply(P["link"], ys - before @ ys) == 0,
            cp.multiply(P["dx"], x_now) + cp.multiply(P["dy"], y_now)
            + cp.multiply(P["sig"], ys) + P["c1"] <= 0,
            # Pose k-1 of the same step (for step 1 the start pose is data, folded into c0).
            cp.multiply(P["dx"], prev @ x) + cp.multiply(P["dy"], prev @ y)
            + cp.multiply(P["sig"], ys) + P["c0"] <= 0,
            ys >= P["ylo"], ys <= self.tail_bound.y_max,
            cp.reshape(r, (S, 1), order="C") @ np.ones((1, lines))
            >= np.ones((S, 1)) @ cp.reshape(P["la"], (1, lines), order="C")
            + cp.reshape(ys, (S, 1), order="C") @ cp.reshape(P["lb"], (1, lines), order="C"),
            P["pg"] @ r <= P["left"],
        ]
        self._cvx = {"n": n, "K": K, "P": P, "ys": ys, "r": r, "start": start}
        self.risk_expression = P["pgb"] @ r + P["u"]
        self.tightenings = ys
        self._fill(headings, guess, start, self._values(x, y))
        return cons

    @staticmethod
    def _values(x, y):
        try:
            vx, vy = x.value, y.value
        except (ValueError, TypeError):
            return None
        if vx is None or vy is None:
            return None
        return np.column_stack([np.ravel(vx), np.ravel(vy)])

    def update(self, perception=None, *, risk_budget=None, headings=None, guess=None,
               start=None):
        """Refill the parameters of the cvxpy constraints built by :meth:`cvxpy` for a new
        perception, budget and/or linearisation (the problem is not rebuilt: DPP).

        ``perception`` must have the same dt; ``headings``, ``start`` default to the last
        ones; ``guess`` as in :meth:`cvxpy` (default: none, directions along the headings or
        from the start pose).
        """
        if self._cvx is None:
            raise ValueError("update needs constraints built by cvxpy() first")
        if perception is not None:
            self._set_perception(perception, self.dt)
        if risk_budget is not None:
            self.budget = check_budget(risk_budget)
        c = self._cvx
        if headings is None:
            headings = c["headings"]
        headings = finite_array(headings, "headings", shape=(c["n"],))
        if start is not None:
            c["start"] = start
        self._fill(headings, guess, c["start"], None)

    def _fill(self, headings, guess, start, values):
        c = self._cvx
        n, K, P = c["n"], c["K"], c["P"]
        c["headings"] = headings
        objs = self.object_steps(n)
        lin = self._linearisation(n, headings, guess, start, values)
        dirs = self._directions_for(objs, n, headings, lin)
        lane, lanes = _lanes(objs)
        if lanes > K:
            raise ValueError(f"the perception needs {lanes} slots (objects at once), more "
                             f"than slots={K}; build the constraints again with a larger slots")
        v = {name: np.zeros(p.shape) for name, p in P.items()}
        v["c1"][:] = -1.0  # empty slots: -1 <= 0
        v["c0"][:] = -1.0
        fp = self.footprint
        p0 = None if start is None else self._start(start, None)
        slot = np.array([(o.step - 1) * K + lane[o.unit] for o in objs], dtype=int)
        sig = np.zeros(len(objs))
        keys = []
        start_row = np.full(len(objs), -np.inf)  # step 1 at the start pose: c0 (data only)
        for i, o in enumerate(objs):
            k, j, d = o.step, slot[i], dirs[i]
            sigma, u = z_direction(o.chol, d)
            sig[i] = sigma
            keys.append(direction_key(u))
            v["dx"][j], v["dy"][j], v["sig"][j] = d[0], d[1], sigma
            r = o.reach(d)  # the object's footprint along d (its radius for a disc)
            v["c1"][j] = float(support(d, headings[k - 1], fp)) + r - float(d @ o.mean)
            if k >= 2:
                v["c0"][j] = (float(support(d, headings[k - 2], fp)) + r
                              - float(d @ o.mean))
            elif p0 is not None:
                # The start pose is data: its row reads 0 + sigma y + c0 <= 0.
                v["c0"][j] = (float(d @ p0[:2]) + float(support(d, p0[2], fp)) + r
                              - float(d @ o.mean))
                start_row[i] = v["c0"][j]
            else:
                v["c0"][j] = -1e6  # no start pose: step 1 binds at pose 1 only
            self._directions[(n, i)] = d
        b = self.budget
        head, runs = _runs(objs, slot, keys, K)
        presence = np.array([o.presence for o in objs])
        run_p = np.zeros(len(runs))
        np.maximum.at(run_p, head, presence)
        ylo_run = np.where(run_p > 0, np.minimum(inverse_tail(np.minimum(
            0.5, b / np.maximum(run_p, 1e-300))), self.tail_bound.y_max), 0.0)
        ignored = self._ignored(objs, sig * ylo_run[head] + start_row > 1e-12)
        keep = np.array([o.unit not in ignored for o in objs], dtype=bool)
        for i in np.flatnonzero(~keep):  # dropped: its rows read -1 <= 0
            j = slot[i]
            v["dx"][j] = v["dy"][j] = v["sig"][j] = 0.0
            v["c1"][j] = v["c0"][j] = -1.0
        heads = [runs[r] for r in range(len(runs)) if keep[runs[r]]]
        for i in np.flatnonzero(keep):
            j = slot[i]
            v["ylo"][j] = ylo_run[head[i]]
            if runs[head[i]] != i:
                v["link"][j] = 1.0
        for r in range(len(runs)):
            if keep[runs[r]]:
                v["pg"][slot[runs[r]]] = run_p[r]
        active = v["pg"] > 0
        la, lb = self.tail_bound.chords(float(v["ylo"][active].min()) if active.any() else 0.0)
        v["la"], v["lb"] = la / b, lb / b
        v["pgb"] = v["pg"] * b
        self.ignored = tuple(sorted(unit_label(u) for u in ignored))
        charge = self._undetected_charge(lin)
        dropped = float(sum(max(o.presence for o in objs if o.unit == u) for u in ignored))
        v["u"] = charge + dropped
        c["charge"], c["dropped"], c["heads"] = charge, dropped, heads
        v["left"] = (b * (1 - 1e-6) - charge - dropped) / b
        for name, p in P.items():
            p.value = v[name]

    def _ignored(self, objs, infeasible) -> set:
        """Objects dropped from the program (``ignore``): with "infeasible", those with an
        event that the start pose alone forces above the budget."""
        if self.ignore == "none":
            return set()
        return {objs[i].unit for i in np.flatnonzero(infeasible)}

    def _undetected_charge(self, lin) -> float:
        """What the program charges for undetected objects (see the module docstring)."""
        und = self.undetected
        if not isinstance(und, str):
            return float(self.perception.undetected(und, 0))
        if lin is None:
            return 0.0
        return self._undetected_of(lin)[0]

    def _undetected_of(self, poses, hulls=None, corridor=None):
        """(total, per step) undetected risk of the corridor swept by ``poses`` (``hulls``:
        their :func:`~calperun_plan.swept.step_hulls`, ``corridor``: their
        :func:`~calperun_plan.swept.swept_union`, if built). "static": the total is
        ``p_uo`` of the whole corridor at timestep 0, split over the steps in proportion to
        ``p_uo`` of each step's area (an attribution; the claim is the total)."""
        fp = self.footprint
        perc = self.perception
        hulls = step_hulls(poses, fp) if hulls is None else hulls
        if self.undetected == "per_step":
            last = perc.n_timesteps - 1
            per = np.array([float(perc.undetected(region, min(k, last))) for k, region in
                            enumerate(swept_steps(poses, fp, hulls), start=1)])
            return float(per.sum()), per
        if corridor is None:
            corridor = swept_union(poses, fp, hulls)
        steps = [row[0] if len(row) == 1 else shapely.union_all(row) for row in hulls]
        # The corridor and the step areas in one query (each region's answer is its own: the
        # same numbers as asked apart), checked in one vectorised pass, not one by one.
        p_uo = np.asarray(perc.undetected(corridor_set([corridor, *steps]), 0), dtype=float)
        total, parts = float(p_uo[0]), p_uo[1:]
        weight = float(parts.sum())
        shares = (parts * (total / weight) if weight > 0
                  else np.eye(1, len(hulls))[0] * total)
        return total, shares

    # -- cvxpy, along a path ---------------------------------------------------------------
    def cvxpy_path(self, s, path, *, reach, braking=None, braking_reach=None, extent=None,
                   options=None, groups: int | None = None):
        """Chance constraints on affine cvxpy arc positions along a fixed path (DPP).

        The footprint is centred on ``path`` at arc length ``s_k`` with the path's heading
        (a speed profile); events, majorants and the undetected tube are those of
        :mod:`calperun_plan.constraints_path`, which documents every argument
        (:func:`~calperun_plan.constraints_path.along_path`).

        Parameters
        ----------
        s : cvxpy Expression of shape (N,)
            Affine arc positions at t = k dt, k = 1..N (0 at t = 0).
        path : ReferencePath or array_like of shape (M, 3)
        reach : float or array_like of shape (N,)
            Largest arc position per step; the constraints keep ``0 <= s_1 <= .. <= reach``.
        braking, braking_reach, extent, options, groups
            Terminal braking (an affine stopping distance beyond ``s_N`` and its largest
            value), the path grid's length, :class:`~calperun_plan.constraints_path.
            PathOptions`, the event-group capacity.

        Returns
        -------
        list of cvxpy Constraint
            Also kept: :attr:`risk_expression` and :attr:`path_constraints` (its
            ``solve(problem)`` re-anchors the majorants, ``update(perception)`` refills the
            parameters, ``risk(s)`` claims a solution exactly).
        """
        # The along-path form lives in its own module (it needs the path geometry).
        from calperun_plan.constraints_path import along_path

        pc = along_path(self, s, path, reach=reach, braking=braking,
                        braking_reach=braking_reach, extent=extent, options=options,
                        groups=groups)
        self.path_constraints = pc
        self.risk_expression = pc.program.risk_expression
        return pc.program.constraints

    # -- casadi ----------------------------------------------------------------------------
    def casadi(self, opti, x, y, headings, *, start=None, guess=None):
        """Chance constraints on symbolic casadi positions and headings.

        Adds, per object-step, ``d'(m - p_j) >= supp~(d, theta_j) + r + sigma y_g`` for the
        step's poses j = k-1, k (``supp~`` the footprint's support with |.| smoothed from
        above by :data:`SMOOTHING`), ``0 <= y_g <= y_max`` and ``sum_g p_g Q(y_g) + charge <=
        budget`` to ``opti`` (``charge``: undetected objects, and the presence of objects
        dropped by ``ignore``).

        Parameters
        ----------
        opti : casadi.Opti
        x, y, headings : casadi MX of N elements
            Poses at t = k dt, k = 1..N.
        start : array_like of shape (3,), optional
            Pose at t = 0 (data).
        guess : array_like of shape (N, 3) or (N+1, 3), optional
            Linearisation poses; default the problem's initial values (``opti.set_initial``).

        Returns
        -------
        casadi MX
            The risk bound the constraints keep below the budget.
        """
        # casadi is imported only here, where a casadi problem is built
        from calperun_plan.constraints_casadi import add_chance_constraints

        return add_chance_constraints(self, opti, x, y, headings, start=start, guess=guess)

    # -- exact re-check --------------------------------------------------------------------
    def risk(self, poses, *, directions=None, modes=None) -> Risk:
        """The exact claimed risk of a solution, as the built-in optimisers claim theirs.

        Parameters
        ----------
        poses : array_like of shape (N+1, 3)
            (x, y, heading) at t = 0, dt, ..., N dt.
        directions : sequence of array_like (2,) or None, optional
            One per object-step of :meth:`object_steps` (N), in its order: the halfspace
            direction (from the ego towards the object) your program used for it, tried
            besides the layer's own candidates, also all together. A planner that passes the
            directions its constraints held is claimed at most what those constraints
            bound (for the same area per step). None entries are skipped.
        modes : sequence of str, optional
            One per object-step: how your program treated it, for the allocation table only
            (default "constrained"); the risk is the same whatever the mode.

        Returns
        -------
        Risk
            ``bound="allocation"``; ``allocation`` has ``units``, ``delta`` (units x N),
            ``modes``, ``undetected``, ``groups`` and ``allocated`` (None: the program's own
            bound is not known here).
        """
        poses = finite_array(poses, "poses")
        if poses.ndim != 2 or poses.shape[1] != 3 or len(poses) < 2:
            raise ValueError(f"poses must have shape (N+1, 3) with N >= 1, got {poses.shape}")
        n = len(poses) - 1
        objs = self.object_steps(n)
        given = self._given(directions, len(objs), "directions")
        if modes is None:
            dropped = set(self.ignored)
            modes = ["ignored" if unit_label(o.unit) in dropped else "constrained"
                     for o in objs]
        elif len(modes) != len(objs) or not all(isinstance(m, str) for m in modes):
            raise ValueError(f"modes must be {len(objs)} strings, one per object-step")
        # Per step, the vertices of the hulls that make up its swept area (the sweep leaves
        # them by at most ``gap``): how far the step reaches along any direction.
        hulls = step_hulls(poses, self.footprint)
        gap = departure(poses, self.footprint)
        by_unit: dict = {}
        for i, o in enumerate(objs):
            by_unit.setdefault(o.unit, []).append(i)
        groups = []
        if objs:
            # Every step's vertices in one array (padded with a repeat of the first: the
            # largest projection is unchanged), and the object-steps' data as arrays.
            pad = _step_vertices(hulls)
            data = {"step": np.array([o.step for o in objs]),
                    "mean": np.stack([o.mean for o in objs]),
                    "chol": np.stack([o.chol for o in objs]),
                    "presence": np.array([o.presence for o in objs])}
            data["to"] = data["mean"] - poses[data["step"], :2]
            # The given directions as rows (NaN where none), for whole-object slices.
            data["has_given"] = np.array([d is not None for d in given], dtype=bool)
            data["given"] = np.full((len(objs), 2), np.nan)
            if data["has_given"].any():
                data["given"][data["has_given"]] = np.stack([d for d in given if d is not None])
        if objs:
            groups = self._groups(objs, list(by_unit.values()), poses, pad, gap, given, data)
        # The corridor the whole plan sweeps, built once for the charge and the region check.
        per_step = isinstance(self.undetected, str) and self.undetected == "per_step"
        corridor = None if per_step else swept_union(poses, self.footprint, hulls)
        und, und_steps = self._undetected_of(poses, hulls, corridor)
        items = [ObjectStepMode(o.unit, o.step, m, o.presence) for o, m in zip(objs, modes)]
        risk = allocation_risk(items, groups, n, und, und_steps, None)
        if not isinstance(self.undetected, str):
            risk.allocation["undetected_region_covers"] = bool(self.undetected.covers(corridor))
        return risk

    @staticmethod
    def _given(directions, count, name):
        if directions is None:
            return [None] * count
        if len(directions) != count:
            raise ValueError(f"{name} must have one entry per object-step ({count}), got "
                             f"{len(directions)}")
        there = [i for i, d in enumerate(directions) if d is not None]
        out = [None] * count
        if there:
            d = finite_array([directions[i] for i in there], name, shape=(len(there), 2))
            norm = np.hypot(d[:, 0], d[:, 1])
            if np.any(norm < 1e-12):
                raise ValueError(f"{name} must be non-zero directions")
            for i, row in zip(there, d / norm[:, None]):
                out[i] = row
        return out

    def _candidates(self, members, poses, given, data):
        """One object's candidate directions (C, 2): the rotations of the heading at its
        first step, then (once each) the directions towards it from every step's pose, the
        layer's own earlier choices and the given ones. Also which columns the given
        directions are (per member that has one) and which the layer tries without them."""
        th = poses[data["step"][members[0]], 2]
        cands = [np.stack([np.cos(th + ANGLES), np.sin(th + ANGLES)], axis=1)]
        to = data["to"][np.asarray(members)]
        dist = np.hypot(to[:, 0], to[:, 1])
        far = dist > 1e-9
        n = len(poses) - 1
        chosen = ([self._directions.get((n, i)) for i in members] if self._directions
                  else [None] * len(members))
        if all(d is None for d in chosen):  # (the usual case: one array operation)
            extra = to[far] / dist[far][:, None]
        else:
            rows = []
            for a, d in enumerate(chosen):
                if far[a]:
                    rows.append(to[a] / dist[a])
                if d is not None:
                    rows.append(d)
            extra = np.asarray(rows, dtype=float).reshape(-1, 2)
        own_rows = np.flatnonzero(data["has_given"][members])
        own = own_rows.tolist()
        if own:
            extra = np.concatenate([extra, data["given"][members][own_rows]])
        # Repeated directions (a group's members share theirs) are tried once.
        where = np.zeros(0, dtype=int)
        if len(extra):
            first, where = unique_rows(np.round(extra, 12))
            cands.append(extra[first])
        cands = np.concatenate(cands)
        own_column = len(ANGLES) + where[len(where) - len(own):]
        # Columns the layer tries without any given direction: with given directions the
        # result can then only be smaller (every option of the call without them is tried).
        base = np.zeros(len(cands), dtype=bool)
        base[:len(ANGLES)] = True
        base[len(ANGLES) + where[:len(where) - len(own)]] = True
        return cands, own, own_column, base

    def _groups(self, objs, units, poses, pad, gap, given, data):
        """Event groups of every object (:func:`~calperun_plan.allocation.unit_groups`), the
        thresholds and z-space keys of all object-steps along all their object's candidates
        computed at once (the candidate sets padded to one length with repeats of their
        first, never read)."""
        per_unit = [self._candidates(members, poses, given, data) for members in units]
        width = max(len(p[0]) for p in per_unit)
        table = np.stack([np.vstack([p[0], np.repeat(p[0][:1], width - len(p[0]), axis=0)])
                          for p in per_unit])  # (U, C, 2)
        order = np.concatenate([np.asarray(m) for m in units])
        cand = table[np.repeat(np.arange(len(units)), [len(m) for m in units])]  # (K, C, 2)
        # c[a, j]: standardised threshold of object-step a's event along candidate j;
        # keys[a, j] its z-space direction (nested events share one).
        radius = reaches([objs[i] for i in order], cand)
        reach = np.max(pad[data["step"][order] - 1] @ np.swapaxes(cand, 1, 2), axis=1) + gap
        # g = L' d per object-step and candidate, written out (einsum is slow at this size).
        chol = data["chol"][order][:, None]  # (K, 1, 2, 2)
        g = np.stack([chol[..., 0, 0] * cand[..., 0] + chol[..., 1, 0] * cand[..., 1],
                      chol[..., 0, 1] * cand[..., 0] + chol[..., 1, 1] * cand[..., 1]], axis=-1)
        sig = np.hypot(g[..., 0], g[..., 1])
        along = (data["mean"][order][:, None, :] @ np.swapaxes(cand, 1, 2))[:, 0, :]
        c = (along - reach - radius) / sig
        keys = np.round(g / sig[..., None] / DIRECTION_TOLERANCE).astype(np.int64)
        out, at = [], 0
        for members, (cands, own, own_column, base) in zip(units, per_unit):
            rows = slice(at, at + len(members))
            at += len(members)
            out.extend(unit_groups(members, c[rows, :len(cands)],
                                         keys[rows, :len(cands)],
                                         data["presence"][np.asarray(members)], own,
                                         own_column, base))
        return out

    def casadi_program(self, n: int, *, slots: int | None = None, soft: bool = False,
                       smoothing: float = SMOOTHING):
        """The parametric casadi form of these constraints, for an NLP compiled once: a
        :class:`~calperun_plan.constraints_casadi.CasadiChanceProgram` of ``n`` steps and
        ``slots`` objects at once (default: this perception's need, rounded up to a power of
        two), the footprint and tail bound's ``y_max`` of this layer. Its ``values(cc,
        guess)`` fills it from any layer with this footprint (a new perception each call)."""
        from calperun_plan.constraints_casadi import CasadiChanceProgram
        from perception.validation import integer

        n = integer(n, "n", minimum=1)
        if slots is None:
            slots = max(1, 1 << max(_lanes(self.object_steps(n))[1] - 1, 0).bit_length())
        return CasadiChanceProgram(n, slots, self.footprint, y_max=self.tail_bound.y_max,
                                   smoothing=smoothing, soft=soft)


def _step_vertices(hulls) -> np.ndarray:
    """The vertices of each step's hulls, (N, V, 2): in order, each step's padded to the
    longest with repeats of its first (which leaves every largest projection unchanged), from
    one coordinate extraction for all steps."""
    counts = np.array([len(row) for row in hulls])
    xy, owner = shapely.get_coordinates(np.concatenate(hulls), return_index=True)
    step = np.repeat(np.arange(len(hulls)), counts)[owner]  # the step of every vertex
    per = np.bincount(step, minlength=len(hulls))
    first = np.cumsum(per) - per
    pad = np.repeat(xy[first][:, None, :], int(per.max()), axis=1)
    pad[step, np.arange(len(step)) - first[step]] = xy
    return pad


def _lanes(objs) -> tuple[dict, int]:
    """A slot index (lane) per object, kept over its steps; objects whose steps do not
    overlap share a lane (first come, lowest free lane). Returns (unit -> lane, lanes)."""
    steps: dict = {}
    for o in objs:
        steps.setdefault(o.unit, set()).add(o.step)
    taken: list[set] = []
    lane = {}
    for unit, st in steps.items():
        free = next((i for i, t in enumerate(taken) if not t & st), None)
        if free is None:
            taken.append(set())
            free = len(taken) - 1
        taken[free] |= st
        lane[unit] = free
    return lane, len(taken)


def _runs(objs, slot, keys, K):
    """Groups of nested events the program can tie: runs of consecutive steps of one object
    (same lane) with the same z-space direction. Returns (run of each object-step, first
    object-step of each run)."""
    at = {int(j): i for i, j in enumerate(slot)}
    head = np.zeros(len(objs), dtype=int)
    runs: list[int] = []
    for i in sorted(range(len(objs)), key=lambda i: objs[i].step):
        j = int(slot[i])
        before = at.get(j - K) if objs[i].step >= 2 else None
        if (before is not None and objs[before].unit == objs[i].unit
                and keys[before] == keys[i]):
            head[i] = head[before]
        else:
            head[i] = len(runs)
            runs.append(i)
    return head, runs
