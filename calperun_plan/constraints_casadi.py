"""The chance constraints of :class:`calperun_plan.constraints.ChanceConstraints` on a
casadi problem (:meth:`ChanceConstraints.casadi`): symbolic positions and headings, the
footprint's support smoothed from above, the exact Gaussian tail (casadi's erf).

This module imports casadi; :mod:`calperun_plan.constraints` imports it only when a casadi
problem is built.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from calperun_plan.chance import direction_key, inverse_tail, unit_label, z_direction
from calperun_plan.constraints import SMOOTHING, support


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
    objs = cc.object_steps(n)
    dirs = cc._choose(objs, lin)
    fp = cc.footprint
    groups: dict = {}
    group_p: list = []
    ys = []
    p0 = None if start is None else cc._start(start, None)

    def supp(d, th):
        along = d[0] * ca.cos(th) + d[1] * ca.sin(th)
        across = d[1] * ca.cos(th) - d[0] * ca.sin(th)
        return (fp.length / 2 * ca.sqrt(along**2 + SMOOTHING**2)
                + fp.width / 2 * ca.sqrt(across**2 + SMOOTHING**2))

    infeasible = np.zeros(len(objs), dtype=bool)
    if p0 is not None:
        pmax: dict = {}
        for o in objs:
            pmax[o.unit] = max(pmax.get(o.unit, 0.0), o.presence)
        for i, o in enumerate(objs):
            if o.step == 1 and o.presence > 0:
                d = dirs[i]
                need = min(float(inverse_tail(min(0.5, cc.budget / pmax[o.unit]))),
                           cc.tail_bound.y_max)
                gap = float(d @ (o.mean - p0[:2]) - support(d, p0[2], fp) - o.reach(d))
                infeasible[i] = gap < z_direction(o.chol, d)[0] * need - 1e-12
    ignored = cc._ignored(objs, infeasible)
    cc.ignored = tuple(sorted(unit_label(u) for u in ignored))
    dropped = float(sum(max(o.presence for o in objs if o.unit == u) for u in ignored))
    for i, o in enumerate(objs):
        d = dirs[i]
        cc._directions[(n, i)] = d
        if o.unit in ignored:
            continue
        sigma, u = z_direction(o.chol, d)
        key = (o.unit, direction_key(u))
        if key not in groups:
            groups[key] = len(groups)
            yv = opti.variable()
            opti.subject_to(opti.bounded(0, yv, cc.tail_bound.y_max))
            opti.set_initial(yv, 2.0)
            ys.append(yv)
            group_p.append(o.presence)
        g = groups[key]
        group_p[g] = max(group_p[g], o.presence)
        k = o.step
        m = o.mean
        r = o.reach(d)
        opti.subject_to(d[0] * (m[0] - x[k - 1]) + d[1] * (m[1] - y[k - 1])
                        - supp(d, headings[k - 1]) - r - sigma * ys[g] >= 0)
        if k >= 2:
            opti.subject_to(d[0] * (m[0] - x[k - 2]) + d[1] * (m[1] - y[k - 2])
                            - supp(d, headings[k - 2]) - r - sigma * ys[g] >= 0)
        elif p0 is not None:
            opti.subject_to(float(d @ (m - p0[:2]) - support(d, p0[2], fp) - r)
                            - sigma * ys[g] >= 0)
    charge = cc._undetected_charge(lin) + dropped
    # Q(y) = (1 - erf(y / sqrt 2)) / 2: casadi has no erfc.
    risk = charge + sum((p * 0.5 * (1 - ca.erf(yv / np.sqrt(2.0)))
                         for p, yv in zip(group_p, ys)), ca.MX(0))
    opti.subject_to(risk <= cc.budget * (1 - 1e-6))
    return risk
