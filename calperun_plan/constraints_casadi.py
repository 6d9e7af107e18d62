"""The chance constraints of :class:`calperun_plan.constraints.ChanceConstraints` on a
casadi problem: symbolic positions and headings, the footprint's support smoothed from above,
the exact Gaussian tail (casadi's erf).

:class:`CasadiChanceProgram` (:meth:`ChanceConstraints.casadi_program`) is the parametric
form for an NLP compiled once: SX rows whose data are parameters and bounds, filled per
perception by :meth:`CasadiChanceProgram.values`; :func:`calperun_plan.mpc.plan_mpc` is built
on it. :meth:`ChanceConstraints.casadi` fills the same form at once into a ``casadi.Opti``.

This module imports casadi; :mod:`calperun_plan.constraints` imports it only when a casadi
problem is built.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from calperun_plan.chance import (
    direction_keys,
    inverse_tail,
    reaches,
    unit_label,
    z_direction,
    z_directions,
)
from calperun_plan.constraints import SMOOTHING, support
from calperun_plan.trajectories import Footprint
from perception.validation import finite_array, integer, positive


def add_chance_constraints(cc, opti, x, y, headings, *, start=None, guess=None):
    """Add ``cc``'s chance constraints to ``opti``; see :meth:`ChanceConstraints.casadi`.

    Returns
    -------
    casadi MX
        The risk bound the constraints keep below the budget.
    """
    if not isinstance(opti, ca.Opti):
        raise TypeError(f"opti must be a casadi.Opti, got {type(opti).__name__}")
    for name, e in (("x", x), ("y", y), ("headings", headings)):
        if not isinstance(e, ca.MX):
            raise TypeError(f"{name} must be a casadi MX, got {type(e).__name__}")
    n = x.numel()
    if y.numel() != n or headings.numel() != n or n < 1:
        raise ValueError(f"x, y and headings must have the same number of elements, got "
                         f"{x.numel()}, {y.numel()}, {headings.numel()}")
    if guess is None:
        vals = np.column_stack([np.ravel(opti.debug.value(e, opti.initial()))
                                for e in (x, y, headings)])
        if not np.all(np.isfinite(vals)):
            raise ValueError("headings: the initial values are not finite")
        guess = vals
    lin = cc._linearisation(n, None, guess, start)
    # The parametric form, filled at once: its rows as a casadi Function of the poses.
    prog = CasadiChanceProgram(n, max(1, lanes_needed(cc.object_steps(n))), cc.footprint,
                               y_max=cc.tail_bound.y_max)
    sym = ca.SX.sym("pose", 3, n + 1)
    rows = ca.Function("chance", [sym, prog.variables, prog.parameters],
                       [prog.constraints(sym[0, :].T, sym[1, :].T, sym[2, :].T), prog.risk])
    v = prog.values(cc, lin)
    ys = opti.variable(prog.size)
    opti.subject_to(opti.bounded(v.lbx, ys, v.ubx))
    opti.set_initial(ys, np.clip(2.0, v.lbx, v.ubx))
    if start is None:
        first = [ca.vec(e)[0] for e in (x, y, headings)]  # a stand-in: its rows are left out
    else:
        first = [float(c) for c in cc._start(start, None)]
    poses = ca.horzcat(*[ca.vertcat(f, ca.vec(e)) for f, e in zip(first, (x, y, headings))]).T
    g, detected = rows(poses, ys, v.p)
    lower = v.lbg > -np.inf
    if start is None:  # no start pose: step 1 binds at pose 1 only
        lower[0:2 * prog.slots:2] = False
    tied = np.flatnonzero(lower & (v.ubg == v.lbg))
    halfspace = np.flatnonzero(lower & (v.ubg > v.lbg))
    opti.subject_to(g[halfspace.tolist()] >= 0)
    if tied.size:
        opti.subject_to(g[tied.tolist()] == 0)
    risk = v.charge + detected
    opti.subject_to(risk <= cc.budget * (1 - 1e-6))
    return risk


# -- the parametric form: programs compiled once --------------------------------------------
def smooth_support(d, theta, footprint, eps):
    """How far the footprint at heading ``theta`` reaches along ``-d`` from its centre, with
    ``|.|`` smoothed from above by ``eps`` (casadi or numpy; ``eps = 0`` is exact)."""
    lib = ca if isinstance(theta, ca.SX | ca.MX) else np
    c, s = lib.cos(theta), lib.sin(theta)
    along = d[0] * c + d[1] * s
    across = -d[0] * s + d[1] * c
    return (footprint.length / 2 * lib.sqrt(along**2 + eps**2)
            + footprint.width / 2 * lib.sqrt(across**2 + eps**2))


def lanes_needed(objects) -> int:
    """Slots per step a :class:`CasadiChanceProgram` needs for these object-steps (each object
    keeps one lane over its steps; objects whose steps do not overlap share one)."""
    from calperun_plan.constraints import _lanes

    return _lanes(objects)[1]


#: Rows of :attr:`CasadiChanceProgram.data`: direction (2), object mean (2), the object's reach
#: along the direction, sigma of the direction, risk weight.
DATA_ROWS = 7
#: The row of :attr:`CasadiChanceProgram.data` holding each slot's sigma.
SIGMA_ROW = 5


@dataclass
class CasadiChanceValues:
    """Numbers for one solve of a :class:`CasadiChanceProgram` (from
    :meth:`CasadiChanceProgram.values`).

    Attributes
    ----------
    p : ndarray
        Values of :attr:`CasadiChanceProgram.parameters`.
    lbx, ubx, x0 : ndarray
        Bounds and a start of :attr:`CasadiChanceProgram.variables` (tightenings, then
        slacks).
    lbg, ubg : ndarray
        Bounds of :attr:`CasadiChanceProgram.g` (halfspace rows, then the chain rows whose
        bounds tie the tightenings of a nested group).
    weights : ndarray
        Risk weight per slot (the group's largest presence at its first slot, else 0).
    budget_left : float
        What the detected objects in the program may spend (the budget, less the charge).
    charge : float
        The constant charged besides the program's groups (undetected objects, dropped ones).
    directions : list
        Per object-step of :meth:`ChanceConstraints.object_steps` the halfspace direction the
        program holds (None where it holds none): pass it to :meth:`ChanceConstraints.risk`.
    slot_of : dict
        Object-step index -> column of :attr:`CasadiChanceProgram.data`.
    """

    p: np.ndarray
    lbx: np.ndarray
    ubx: np.ndarray
    x0: np.ndarray
    lbg: np.ndarray
    ubg: np.ndarray
    weights: np.ndarray
    budget_left: float
    charge: float
    directions: list
    slot_of: dict = field(default_factory=dict)


class CasadiChanceProgram:
    """Symbolic (SX) chance constraints for a casadi NLP compiled once and re-solved with new
    data (:meth:`ChanceConstraints.casadi_program`).

    Object-steps sit in ``slots`` per step (slot ``(k - 1) * slots + j``: lane ``j`` at step
    ``k``); an object keeps its lane over its steps, so the tightenings of a nested group
    (consecutive steps of one object with one z-space direction) are chained by the rows
    ``y[k+1, j] - y[k, j]`` whose bounds are 0 inside a group and open (+-inf) where it
    breaks. Per slot the halfspace rows read

        d'(m - p_j) - supp~(d, theta_j) - r - sigma y + e >= 0,    j = k-1, k

    (``supp~``: the footprint's support, ``|.|`` smoothed from above; ``e >= 0`` a slack,
    fixed at 0 unless ``soft``), and the budget charges ``w_i Q(y_i)`` with ``w_i`` the
    group's largest presence at its first slot and 0 elsewhere. Everything that changes
    between perceptions is a parameter or a bound, so the sparsity never changes.

    Parameters
    ----------
    n, slots : int
        Steps N and slots per step.
    footprint : Footprint
    y_max : float
        Largest tightening (standard deviations).
    smoothing : float, default=SMOOTHING
        Smoothing of the support (metres, > 0 keeps the rows smooth and conservative).
    soft : bool, default=False
        Whether the rows carry slacks (:attr:`slacks`, bounded below by 0; penalise them in
        your cost).

    Attributes
    ----------
    tightenings, slacks : casadi SX
        The decision variables the form adds (``slots * N`` each; ``slacks`` has 0 rows
        unless ``soft``); :attr:`variables` is both, in that order.
    data : casadi SX (7, slots * N)
        Per slot: direction (unit, from the ego towards the object), mean, reach, sigma,
        risk weight (:data:`DATA_ROWS`).
    inverse_budget, budget_left : casadi SX
        ``1 / budget`` and what the detected objects may spend, in units of the budget.
    parameters : casadi SX
        ``vec(data)``, ``inverse_budget``, ``budget_left``: put it into the NLP's ``p``.
    risk : casadi SX
        ``sum_i w_i Q(y_i)``, the detected objects' risk bound.
    n_halfspace : int
        Halfspace rows of :attr:`g` (after :meth:`constraints`); the chain rows follow.
    row_slot : ndarray of int
        The slot of each halfspace row (after :meth:`constraints`).
    """

    def __init__(self, n, slots, footprint, *, y_max, smoothing=SMOOTHING, soft=False):
        n = integer(n, "n", minimum=1)
        slots = integer(slots, "slots", minimum=1)
        if not isinstance(footprint, Footprint):
            raise TypeError(f"footprint must be a Footprint, got {type(footprint).__name__}")
        self.y_max = positive(y_max, "y_max")
        self.smoothing = positive(smoothing, "smoothing")
        self.n, self.slots, self.footprint, self.soft = n, slots, footprint, bool(soft)
        size = n * slots
        self.size = size
        self.tightenings = ca.SX.sym("tightening", size)
        self.slacks = ca.SX.sym("slack", size if self.soft else 0)
        self.variables = ca.vertcat(self.tightenings, self.slacks)
        self.data = ca.SX.sym("chance_data", DATA_ROWS, size)
        self.inverse_budget = ca.SX.sym("inverse_budget")
        self.budget_left = ca.SX.sym("budget_left")
        self.parameters = ca.vertcat(ca.vec(self.data), self.inverse_budget, self.budget_left)
        self.risk = ca.dot(self.data[6, :].T,
                           0.5 * (1 - ca.erf(self.tightenings / np.sqrt(2))))
        self.g = None
        self.terminal = False

    def constraints(self, x, y, headings, *, terminal=None):
        """The halfspace and chain rows for poses at t = 0..N.

        Parameters
        ----------
        x, y, headings : casadi SX of N + 1 elements
            Footprint centres and headings at t = k dt, k = 0..N (pose 0 the start: a
            parameter or a variable fixed to it).
        terminal : tuple of 3 casadi SX, optional
            A further pose (x, y, heading) the last step's halfspaces must also contain
            (e.g. where the ego would stop braking: safety beyond the horizon, not claimed).

        Returns
        -------
        casadi SX
            The rows :attr:`g` (bounds from :meth:`values`): per slot its halfspace rows,
            then ``slots * (N - 1)`` chain rows.
        """
        for name, e in (("x", x), ("y", y), ("headings", headings)):
            if not isinstance(e, ca.SX):
                raise TypeError(f"{name} must be a casadi SX, got {type(e).__name__}")
            if e.numel() != self.n + 1:
                raise ValueError(f"{name} must have N + 1 = {self.n + 1} elements (poses at "
                                 f"t = 0..N), got {e.numel()}")
        if terminal is not None and (len(terminal) != 3 or not all(
                isinstance(e, ca.SX) and e.numel() == 1 for e in terminal)):
            raise ValueError("terminal must be three scalar casadi SX (x, y, heading)")
        D, Y, E = self.data, self.tightenings, self.slacks
        rows, row_slot = [], []
        for i in range(self.size):
            k = i // self.slots + 1  # step k spans poses k-1 and k
            nv, m, r, sig = D[0:2, i], D[2:4, i], D[4, i], D[5, i]
            points = [(ca.vertcat(x[k - 1], y[k - 1]), headings[k - 1]),
                      (ca.vertcat(x[k], y[k]), headings[k])]
            if k == self.n and terminal is not None:
                points.append((ca.vertcat(terminal[0], terminal[1]), terminal[2]))
            slack = E[i] if self.soft else 0
            row_slot.extend([i] * len(points))
            for pj, th in points:
                rows.append(ca.dot(nv, m - pj) - smooth_support(nv, th, self.footprint,
                                                                self.smoothing)
                            - r - sig * Y[i] + slack)
        self.n_halfspace = len(rows)
        self.row_slot = np.array(row_slot, dtype=int)
        for i in range(self.size - self.slots):  # y of lane j at step k+1 minus at step k
            rows.append(Y[i + self.slots] - Y[i])
        self.g = ca.vertcat(*rows)
        self.terminal = terminal is not None
        return self.g

    def budget_row(self, extra=0):
        """``risk / budget + extra - budget_left``, to be kept <= 0 (``extra``: more of the
        budget the caller spends, in units of the budget)."""
        return self.risk * self.inverse_budget + extra - self.budget_left

    def values(self, cc, guess=None, *, directions=None, charge=None,
               budget=None) -> CasadiChanceValues:
        """Fill the form from ``cc``'s perception and a linearisation.

        Parameters
        ----------
        cc : ChanceConstraints
            Its footprint must be this form's; its horizon N is this form's.
        guess : array_like of shape (N+1, 3), optional
            Linearisation poses from t = 0; the layer chooses a direction per object-step
            there (the largest standardised margin) and charges the undetected objects of
            their corridor. Needed unless ``directions`` and ``charge`` are given.
        directions : sequence of array_like (2,) or None, optional
            One per object-step of ``cc.object_steps(N)``: the halfspace direction to hold
            (unit, from the ego towards the object), or None for an object-step the program
            leaves out (the caller charges it, e.g. in ``charge``).
        charge : float, optional
            The constant charged against the budget besides the groups (default: the layer's
            undetected-object charge at ``guess``, plus dropped objects).
        budget : float, optional
            The budget the program plans under (default ``cc.budget``; lower it to leave a
            margin).

        With ``cc.ignore == "infeasible"`` and the layer's own directions, objects with a
        step-1 event that the start pose ``guess[0]`` alone forces above the budget are left
        out and their presence charged (:attr:`ChanceConstraints.ignored` names them).

        Returns
        -------
        CasadiChanceValues

        Raises
        ------
        TypeError
            For ``cc`` that is not a ChanceConstraints.
        ValueError
            For another footprint, a guess of the wrong shape or not finite, directions of
            the wrong number, or more objects at once than the form's slots.
        """
        from calperun_plan.constraints import ChanceConstraints, _lanes, _runs

        if not isinstance(cc, ChanceConstraints):
            raise TypeError(f"cc must be a ChanceConstraints, got {type(cc).__name__}")
        if self.g is None:
            raise ValueError("values needs the rows built by constraints() first")
        if cc.footprint != self.footprint:
            raise ValueError(f"cc.footprint {cc.footprint} is not the form's {self.footprint}")
        n, K, S = self.n, self.slots, self.size
        objs = cc.object_steps(n)
        lin = None
        if guess is not None:
            lin = finite_array(guess, "guess", shape=(n + 1, 3))
        given = directions is not None
        if given:
            if len(directions) != len(objs):
                raise ValueError(f"directions must have one entry per object-step "
                                 f"({len(objs)}), got {len(directions)}")
        elif lin is None:
            raise ValueError("guess is required unless directions are given")
        else:
            chosen = cc._choose(objs, lin)
            directions = [chosen[i] for i in range(len(objs))]
        kept = [i for i, d in enumerate(directions) if d is not None]
        ignored: set = set()
        if kept and not given and cc.ignore == "infeasible":
            ignored = self._infeasible(cc, objs, directions, lin[0])
            kept = [i for i in kept if objs[i].unit not in ignored]
        cc.ignored = tuple(sorted(unit_label(u) for u in ignored))
        dropped = float(sum(max(o.presence for o in objs if o.unit == u) for u in ignored))
        data = np.zeros((DATA_ROWS, S))
        data[4] = -10.0  # empty slots: 0 - supp~(0) + 10 >= 0
        lbg = np.concatenate([np.zeros(self.n_halfspace), np.full(S - K, -np.inf)])
        ubg = np.concatenate([np.full(self.n_halfspace, np.inf), np.full(S - K, np.inf)])
        ylo = np.zeros(S)
        out_dirs: list = [None] * len(objs)
        slot_of: dict = {}
        if kept:
            sub = [objs[i] for i in kept]
            lane, lanes = _lanes(sub)
            if lanes > K:
                raise ValueError(f"the perception needs {lanes} slots (objects at once), more "
                                 f"than the form's slots={K}")
            d = np.array([directions[i] for i in kept], dtype=float)
            if d.shape != (len(kept), 2) or not np.all(np.isfinite(d)):
                raise ValueError("directions must be finite 2-vectors or None")
            chol = np.stack([o.chol for o in sub])
            sig, u = z_directions(chol, d)
            keys = direction_keys(u)
            slot = np.array([(o.step - 1) * K + lane[o.unit] for o in sub], dtype=int)
            data[0:2, slot] = d.T
            data[2:4, slot] = np.stack([o.mean for o in sub]).T
            data[4, slot] = reaches(sub, d[:, None, :])[:, 0]
            data[SIGMA_ROW, slot] = sig
            head, runs = _runs(sub, slot, keys, K)
            run_p = np.zeros(len(runs))
            np.maximum.at(run_p, head, np.array([o.presence for o in sub]))
            data[6, slot[runs]] = run_p
            # No group can afford less tightening than Q^-1(budget / p): its risk alone
            # would exceed the budget.
            bound = np.minimum(inverse_tail(np.minimum(0.5, cc.budget / np.maximum(
                run_p, 1e-300))), self.y_max)
            ylo[slot] = bound[head]
            first = np.zeros(len(sub), dtype=bool)
            first[runs] = True
            tied = slot[~first]  # chain: y at this step equals y at the step before
            lbg[self.n_halfspace + tied - K] = 0.0
            ubg[self.n_halfspace + tied - K] = 0.0
            for a, i in enumerate(kept):
                out_dirs[i] = d[a]
                slot_of[i] = int(slot[a])
                if not given:
                    cc._directions[(n, i)] = d[a]
        if charge is None:
            charge = cc._undetected_charge(lin) + dropped
        b = cc.budget
        left = (b if budget is None else float(budget)) * (1 - 1e-6) - float(charge)
        p = np.concatenate([data.T.ravel(), [1.0 / b, left / b]])
        hi = np.full(S, self.y_max)
        soft = S if self.soft else 0
        lbx = np.concatenate([ylo, np.zeros(soft)])
        ubx = np.concatenate([hi, np.full(soft, np.inf)])
        x0 = np.concatenate([hi, np.zeros(soft)])
        return CasadiChanceValues(p, lbx, ubx, x0, lbg, ubg, data[6].copy(), left,
                                  float(charge), out_dirs, slot_of)

    def _infeasible(self, cc, objs, directions, p0) -> set:
        """Objects with a step-1 event the start pose alone forces above the budget."""
        fp = cc.footprint
        pmax: dict = {}
        for o in objs:
            pmax[o.unit] = max(pmax.get(o.unit, 0.0), o.presence)
        out = set()
        for i, o in enumerate(objs):
            if o.step == 1 and o.presence > 0 and directions[i] is not None:
                d = np.asarray(directions[i], dtype=float)
                need = min(float(inverse_tail(min(0.5, cc.budget / pmax[o.unit]))), self.y_max)
                gap = float(d @ (o.mean - p0[:2]) - support(d, p0[2], fp) - o.reach(d))
                if gap < z_direction(o.chol, d)[0] * need - 1e-12:
                    out.add(o.unit)
        return out
