"""Discrete planning: the best candidate trajectory whose risk meets the budget.

Among the candidates whose claimed risk (``Risk.total``, see :mod:`calperun_plan.risk`) is at
most the budget, pick the one with the best objective (the most forward progress by default);
if none qualifies, fall back to the set's braking trajectory with ``status="fallback"`` and the
risk it carries. Ties are broken by lower risk, then by candidate order, so the choice is
deterministic.

Monotonicity follows from the rule: a larger budget only adds candidates to the feasible set, so
the chosen objective never gets worse; higher risks only remove candidates. (A fallback is not
part of that order: if some candidate is slower than braking, a budget that admits only it gives
less progress than the braking fallback of a smaller budget. The paper's set has no such
candidate.)
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from functools import lru_cache

import numpy as np

from calperun_plan.chance import check_budget
from calperun_plan.conformal import check_guarantee
from calperun_plan.plan import Plan, register_planner
from calperun_plan.risk import (
    CorridorSet,
    RiskTable,
    candidate_risks,
    check_bound,
    check_perception,
    check_table,
    risk_of,
)
from calperun_plan.trajectories import Footprint, Trajectory, paper_trajectories
from perception.validation import index, real_number

#: Objectives by name: each maps a trajectory to a cost to minimise.
OBJECTIVES: dict[str, Callable[[Trajectory], float]] = {
    "progress": lambda t: -t.progress,
}


def objective_costs(trajectories: Sequence[Trajectory], objective) -> np.ndarray:
    """Cost (lower is better) of each trajectory under ``objective``.

    Parameters
    ----------
    trajectories : sequence of Trajectory
    objective : str, callable or array_like
        A name in :data:`OBJECTIVES` ("progress": maximise forward progress), a callable
        ``trajectory -> cost``, or one cost per trajectory.
    """
    if isinstance(objective, str):
        if objective not in OBJECTIVES:
            raise ValueError(f"objective must be one of {sorted(OBJECTIVES)} or a callable, "
                             f"got {objective!r}")
        objective = OBJECTIVES[objective]
    if callable(objective):
        costs = np.array([float(objective(t)) for t in trajectories])
    else:
        costs = np.asarray(objective, dtype=float)
        if costs.shape != (len(trajectories),):
            raise ValueError(f"objective as costs must have one value per candidate "
                             f"({len(trajectories)}), got shape {costs.shape}")
    if not np.all(np.isfinite(costs)):
        raise ValueError(f"objective costs must be finite, got {costs}")
    return costs


def budget_value(risk_budget, name: str = "risk_budget") -> float:
    """A risk budget as a float in (0, 1): TypeError for a non-number (a string, None, a bool),
    ValueError for NaN, infinities and values outside the open interval."""
    return check_budget(real_number(risk_budget, name))


def _checked_candidates(risks, costs, fallback) -> tuple[np.ndarray, np.ndarray, int]:
    """The decision rule's inputs checked: risks in [0, 1] and costs (M,), a fallback index."""
    risks = np.asarray(risks, dtype=float)
    costs = np.asarray(costs, dtype=float)
    if risks.ndim != 1 or risks.size == 0 or costs.shape != risks.shape:
        raise ValueError(f"risks and costs must be non-empty 1-D arrays of one shape, got "
                         f"{risks.shape} and {costs.shape}")
    if not np.all(np.isfinite(risks) & (risks >= 0) & (risks <= 1)):
        raise ValueError(f"risks must be probabilities in [0, 1], got {risks}")
    fallback = index(fallback, "fallback", risks.size)
    return risks, costs, fallback


def select_index(risks, costs, risk_budget, fallback: int) -> tuple[int, str]:
    """The decision rule on arrays: index of the chosen candidate and the plan status.

    Parameters
    ----------
    risks : array_like (M,)
        Claimed risk of each candidate, in [0, 1].
    costs : array_like (M,)
        Objective cost of each candidate (lower is better).
    risk_budget : float
        In (0, 1).
    fallback : int
        Index of the braking trajectory, taken with status "fallback" when no risk meets the
        budget.

    Returns
    -------
    index : int
    status : {"ok", "fallback"}
    """
    b = budget_value(risk_budget)
    risks, costs, fallback = _checked_candidates(risks, costs, fallback)
    feasible = np.flatnonzero(risks <= b)
    if feasible.size == 0:
        return int(fallback), "fallback"
    # lexsort: last key is primary -> cost, then risk, then index.
    order = np.lexsort((feasible, risks[feasible], costs[feasible]))
    return int(feasible[order[0]]), "ok"


def select_indices(risks, costs, budgets, fallback: int) -> tuple[np.ndarray, np.ndarray]:
    """:func:`select_index` for several budgets at once: the same choices, one sort.

    The rule orders candidates by (cost, risk, index), a total order; for each budget the
    choice is the first candidate in that order whose risk meets the budget, which is what
    :func:`select_index` picks among the feasible ones.

    Parameters
    ----------
    risks : array_like (M,)
        Claimed risk of each candidate, in [0, 1].
    costs : array_like (M,)
        Objective cost of each candidate (lower is better).
    budgets : array_like (B,)
        Each in (0, 1).
    fallback : int
        Index of the braking trajectory.

    Returns
    -------
    indices : ndarray of int (B,)
    fell_back : ndarray of bool (B,)
        True where no candidate met the budget (status "fallback").
    """
    budgets = np.array([real_number(b, "budgets") for b in np.ravel(budgets)], dtype=float)
    if not np.all((budgets > 0) & (budgets < 1)):
        raise ValueError(f"budgets must lie in (0, 1), got {budgets}")
    risks, costs, fallback = _checked_candidates(risks, costs, fallback)
    order = np.lexsort((np.arange(risks.size), risks, costs))
    meets = risks[order][None, :] <= budgets[:, None]  # (B, M) in the rule's order
    fell_back = ~meets.any(axis=1)
    chosen = order[np.argmax(meets, axis=1)]
    return np.where(fell_back, fallback, chosen), fell_back


def select_trajectory(perception, candidates, risk_budget, objective="progress", *,
                      footprint: Footprint | None = None, bound: str = "union",
                      table: RiskTable | None = None, guarantee=None) -> Plan:
    """Best candidate by ``objective`` among those with risk <= ``risk_budget``.

    Parameters
    ----------
    perception : Perception
    candidates : sequence of Trajectory or CorridorSet
        Must include a braking trajectory (``braking=True``), the fallback. Pass a
        :class:`~calperun_plan.risk.CorridorSet` to reuse the corridors across frames.
    risk_budget : float
        Allowed probability of at least one collision, strictly between 0 and 1.
    objective : str, callable or array_like, default="progress"
        See :func:`objective_costs`.
    footprint : Footprint, optional
        Ego footprint; ignored when ``candidates`` is a CorridorSet (which carries its own).
    bound : {"union", "boole"}, default="union"
        How the risk is computed (see :mod:`calperun_plan.risk`).
    table : RiskTable, optional
        :func:`~calperun_plan.risk.candidate_risks` of this perception, candidates and bound,
        when the caller has it already (e.g. to plan one frame under several budgets).
    guarantee : RiskGuarantee, optional
        A distribution-free budget map fitted on calibration frames
        (:mod:`calperun_plan.conformal`): candidates are then held to the certified internal
        budget for ``risk_budget`` (at most ``risk_budget``), and a budget the calibration
        could not certify brakes (status "fallback"), with the reason in ``info``.

    Returns
    -------
    Plan
        ``status="ok"`` with the chosen trajectory and its risk, or ``status="fallback"`` with
        the braking trajectory and the risk it carries (which exceeds the budget, or, with a
        guarantee, was not certified). ``budget`` is the requested ``risk_budget``.
        ``info`` holds ``index``, ``candidate_risks`` (every candidate's total),
        ``feasible`` (mask), ``bound``, ``planner`` and ``internal_budget`` (the budget the
        candidates were held to; None when a guarantee certifies none), and with a guarantee
        ``guarantee`` (why that internal budget).

    Raises
    ------
    TypeError
        For a budget that is no number, a non-Perception, candidates that are no sequence of
        Trajectory, or a footprint, table or guarantee of the wrong type.
    ValueError
        For a budget outside (0, 1), empty candidates, no braking trajectory, mismatched dt,
        too few perception timesteps for ``bound="boole"``, a table of another bound or size,
        or a guarantee fitted with another bound or candidate set.
    """
    b = budget_value(risk_budget)
    bound = check_bound(bound)
    check_perception(perception)
    if isinstance(candidates, CorridorSet):
        if footprint is not None and footprint != candidates.footprint:
            raise ValueError("footprint differs from the CorridorSet's footprint")
        corridors = candidates
    else:
        corridors = CorridorSet(candidates, footprint)
    fallback = corridors.braking_index
    if fallback is None:
        raise ValueError("candidates must include a braking trajectory (braking=True) as the "
                         "fallback")
    costs = objective_costs(corridors.trajectories, objective)
    if table is None:
        table = candidate_risks(perception, corridors, bound)
    else:
        check_table(table, corridors, bound)
    internal, reason = b, None
    if guarantee is not None:
        internal, reason = check_guarantee(guarantee, corridors, bound).internal_budget(b)
    if internal is None:
        index, status = fallback, "fallback"
        feasible = np.zeros(len(corridors), dtype=bool)
    else:
        index, status = select_index(table.total, costs, internal, fallback)
        feasible = table.total <= internal
    risk = risk_of(perception, corridors, index, bound, table)
    info = {"index": index, "candidate_risks": table.total.copy(), "feasible": feasible,
            "bound": bound, "planner": "select", "internal_budget": internal}
    if guarantee is not None:
        info["guarantee"] = reason
    return Plan(corridors.trajectories[index], risk, status, b, info)


def paper_candidates(footprint: Footprint | None = None) -> CorridorSet:
    """The paper's 25 trajectories plus braking, as a CorridorSet built once per footprint."""
    return _paper_candidates(Footprint() if footprint is None else footprint)


@lru_cache(maxsize=8)
def _paper_candidates(footprint: Footprint) -> CorridorSet:
    return CorridorSet(paper_trajectories(), footprint)


def select_planner(perception, risk_budget, *, candidates=None, footprint=None,
                   bound: str = "union", objective="progress", guarantee=None,
                   **unused) -> Plan:
    """Planner-registry entry for :func:`select_trajectory` (default: the paper's set).

    Keyword arguments other planners understand and this one does not are rejected, so a typo
    does not pass silently.
    """
    if unused:
        raise ValueError(f"the select planner does not take {sorted(unused)}")
    if candidates is None:
        candidates = paper_candidates(footprint)
        footprint = None
    return select_trajectory(perception, candidates, risk_budget, objective,
                             footprint=footprint, bound=bound, guarantee=guarantee)


register_planner("select", select_planner)
