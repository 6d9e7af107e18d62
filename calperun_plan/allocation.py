"""The claimed risk of an optimised plan, with the allocation of risk over objects and steps.

Both optimisers bound the collision probability by a sum over groups of nested events (see
:mod:`calperun_plan.chance`) plus the undetected-object charge, re-evaluated exactly for the
planned poses. :func:`allocation_risk` turns those groups into the :class:`~calperun_plan.plan.Risk`
every planner returns: the total, its split per step (each group's risk at its binding step,
plus the undetected share of the step) and the allocation table.
"""

from __future__ import annotations

from collections.abc import Hashable, Sequence
from dataclasses import dataclass

import numpy as np

from calperun_plan.chance import unit_label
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
