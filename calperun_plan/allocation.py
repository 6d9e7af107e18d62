"""The claimed risk of an optimised plan, with the allocation of risk over objects and steps.

Both optimisers bound the collision probability by a sum over groups of nested events (see
:mod:`calperun_plan.chance`) plus the undetected-object charge, re-evaluated exactly for the
planned poses. :func:`allocation_risk` turns those groups into the :class:`~calperun_plan.plan.Risk`
every planner returns: the total, its split per step (each group's risk at its binding step,
plus the undetected share of the step) and the allocation table. :func:`unit_groups` picks
one object's cheapest grouping of nested events for the exact claim.
"""

from __future__ import annotations

from collections.abc import Hashable, Sequence
from dataclasses import dataclass

import numpy as np

from calperun_plan.chance import tail, unit_label
from calperun_plan.plan import Risk


@dataclass(frozen=True)
class ObjectStepMode:
    """What an allocation table needs of one object-step: its object, step (1..N), how it is
    charged and its presence probability."""

    unit: Hashable
    step: int
    mode: str
    presence: float


@dataclass(frozen=True)
class EventGroup:
    """Nested events charged once: their ``mode``, the object-steps in it (indices into the
    plan's object-steps), the exact ``risk`` and the member where it binds (``at``)."""

    mode: str
    members: tuple
    risk: float
    at: int


def allocation_risk(items: Sequence[ObjectStepMode], groups: Sequence[EventGroup], n: int,
                    undetected: float, undetected_steps, allocated) -> Risk:
    """The plan's :class:`~calperun_plan.plan.Risk` with ``bound="allocation"``.

    Parameters
    ----------
    items : sequence of ObjectStepMode
        Every object-step of the plan.
    groups : sequence of EventGroup
    n : int
        Number of steps.
    undetected : float
        Undetected-object risk of the plan's corridor.
    undetected_steps : array_like (n,)
        Its split over steps (sums to ``undetected``).
    allocated : float or None
        What the optimiser charged (its own, conservative, bound), None for a fallback.
    """
    units = sorted({it.unit for it in items}, key=str)
    index = {u: i for i, u in enumerate(units)}
    delta = np.zeros((len(units), n))
    modes = np.full((len(units), n), "", dtype=object)
    per_step = np.zeros(n)
    for it in items:
        modes[index[it.unit], it.step - 1] = it.mode
    group_info = []
    for g in groups:
        at = items[g.at]
        delta[index[at.unit], at.step - 1] += g.risk
        per_step[at.step - 1] += g.risk
        group_info.append({"unit": unit_label(at.unit), "mode": g.mode,
                           "steps": sorted(items[i].step for i in g.members),
                           "presence": max(items[i].presence for i in g.members),
                           "risk": g.risk})
    detected = float(sum(g.risk for g in groups))
    total = detected + undetected
    return Risk(total=min(total, 1.0), per_step=per_step + np.asarray(undetected_steps),
                detected=min(detected, 1.0), undetected=min(undetected, 1.0),
                bound="allocation",
                allocation={"units": [unit_label(u) for u in units], "delta": delta,
                            "modes": modes, "undetected": undetected, "allocated": allocated,
                            "groups": group_info})


def unit_groups(members, c, keys, presence, own, own_column, base):
    """Event groups of one object: the cheapest of (a) each step's best direction, (b) one
    direction for all its steps, (c) the given directions, nested events counted once in
    each. Option (a) is tried over the layer's own candidates and, with given directions,
    over all: given directions can only lower the result (the exact claim's choice,
    :meth:`calperun_plan.constraints.ChanceConstraints.risk`).

    Parameters
    ----------
    members : list of int
        The object's object-steps (indices into the claim's object-steps), M of them.
    c, keys : ndarray (M, C), (M, C, 2)
        Standardised thresholds and z-space direction keys of the members' events along the
        object's C candidate directions.
    presence : ndarray (M,)
    own, own_column : list of int, ndarray
        Members with a given direction, and that direction's candidate column.
    base : ndarray of bool (C,)
        The candidates tried without given directions.

    Returns
    -------
    list of EventGroup
    """
    n_cands = c.shape[1]
    rows = np.arange(len(members))
    # Options in order: (a) each member's best, (b) one candidate j for all (columns),
    # (c) the given directions; the first strictly cheapest wins.
    options = [np.argmax(np.where(base, c, -np.inf), axis=1)]
    parts = [grouped_risk(keys[rows, options[0]], c[rows, options[0]], presence)]
    totals = [parts[0][0]]
    # One direction for all steps, where all its events are nested (the common case:
    # covariances of one track proportional): one group each, all columns at once.
    nested = (keys == keys[:1]).all(axis=(0, 2))
    columns = np.minimum(1.0, presence.max() * tail(c.min(axis=0)))
    for j in np.flatnonzero(~nested):
        columns[j] = grouped_risk(keys[:, j], c[:, j], presence)[0]
    totals.extend(columns.tolist())
    if own:
        # (c) the given directions, and (a) over every candidate, the given ones too.
        every = np.argmax(c, axis=1)
        choice = every.copy()
        choice[own] = own_column
        options += [choice, every]
        parts += [grouped_risk(keys[rows, o], c[rows, o], presence) for o in options[1:]]
        totals += [p[0] for p in parts[1:]]
    best, best_total = 0, np.inf
    for o, total in enumerate(totals):
        if total < best_total - 1e-15:
            best, best_total = o, total
    if best == 0:
        choice, part = options[0], parts[0]
    elif best <= n_cands:
        choice = np.full(len(members), best - 1)
        part = grouped_risk(keys[rows, choice], c[rows, choice], presence)
    else:
        choice, part = options[best - n_cands], parts[best - n_cands]
    inverse, cmin, pmax = part[1]
    risk = np.minimum(1.0, pmax * tail(cmin)).tolist()
    threshold = c[rows, choice]
    # Members by group, each group's from its smallest threshold (the first such member on
    # ties, as argmin picks): the binding member comes first.
    by = np.lexsort((threshold, inverse))
    starts = np.flatnonzero(np.r_[True, inverse[by][1:] != inverse[by][:-1]])
    members = np.asarray(members)
    out = []
    for gi, block in enumerate(np.split(by, starts[1:])):
        out.append(EventGroup("constrained", tuple(members[np.sort(block)].tolist()),
                              risk[gi], int(members[block[0]])))
    return out


def grouped_risk(keys, c, presence):
    """Total risk of events (one per member) grouped by z-space direction ``keys`` (M, 2):
    each group costs its largest presence times the tail of its smallest threshold."""
    if len(keys) == 1 or (keys == keys[0]).all():
        inverse = np.zeros(len(keys), dtype=np.int64)
        cmin, pmax = np.array([c.min()]), np.array([presence.max()])
    else:
        # Sorted by key, each group is a block: its extremes in one reduceat each.
        order, starts, inverse = _blocks(keys)
        cmin = np.minimum.reduceat(c[order], starts)
        pmax = np.maximum.reduceat(presence[order], starts)
    total = float(np.sum(np.minimum(1.0, pmax * tail(cmin))))
    return total, (inverse, cmin, pmax)


def _blocks(a):
    """Rows of a two-column array grouped as :func:`unique_rows` numbers them: (the rows in
    sorted order, where each distinct row's block starts there, the inverse)."""
    order = np.lexsort((a[:, 1], a[:, 0]))
    s = a[order]
    new = np.ones(len(a), dtype=bool)
    new[1:] = (s[1:, 0] != s[:-1, 0]) | (s[1:, 1] != s[:-1, 1])
    inverse = np.empty(len(a), dtype=np.int64)
    inverse[order] = np.cumsum(new) - 1
    return order, np.flatnonzero(new), inverse


def unique_rows(a):
    """``np.unique(a, axis=0, return_index=True, return_inverse=True)[1:]`` of a two-column
    array (the same order: rows sorted lexicographically, stably; equal values such as -0.0
    and 0.0 count as one), without the structured-array detour that costs most of a small
    call: (index of each distinct row's first occurrence, inverse)."""
    order, starts, inverse = _blocks(a)
    return order[starts], inverse
