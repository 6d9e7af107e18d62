"""The distribution-free budget fitted on logged frames: the select planner replayed under
every internal budget of the grid, each plan labelled by the frame's ground truth, then
:func:`calperun_plan.conformal.fit_guarantee` (the test itself, and the guarantee record, are in
:mod:`calperun_plan.conformal`; both names are also reachable from there).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

import perception
from calperun_plan.conformal import (
    DEFAULT_BUDGETS,
    DEFAULT_START,
    CalibrationOutcomes,
    RiskGuarantee,
    candidates_digest,
    default_internal_budgets,
    fit_guarantee,
    outcomes_from_labels,
)
from calperun_plan.risk import CorridorSet, candidate_risks, check_bound, check_perception
from calperun_plan.select import objective_costs, paper_candidates
from calperun_plan.validate import frame_collision_labels
from perception.progress import progress_bar
from perception.validation import integer


def calibration_outcomes(frames, perceive: Callable | None = None, candidates=None, *,
                         internal_budgets=None, bound: str = "union", objective="progress",
                         positions: Sequence[int] | None = None, by_sequence: bool = True,
                         progress: bool = False) -> CalibrationOutcomes:
    """Run :func:`~calperun_plan.select.select_trajectory`'s rule on calibration frames under
    every internal budget and label each plan with the frame's ground truth.

    Parameters
    ----------
    frames : Dataset or sequence of Frame
        Calibration frames, with ground-truth centres and radii for timesteps 0..N. Use frames
        (better: sequences) disjoint from the test frames.
    perceive : callable ``frame -> Perception``, optional
        The perception the planner will use at test time, e.g.
        ``lambda f: calibrator.calibrate_perception(calibrator.perceive(f, "uncal"))``.
        Default: the uncalibrated :func:`perception.perceive` of the frame's grid.
    candidates : CorridorSet, optional
        Default: the paper's 25 trajectories plus braking.
    internal_budgets : array_like, optional
        Ascending grid, fixed in advance (default :func:`default_internal_budgets`).
    bound : {"union", "boole"}, default="union"
    objective : default="progress"
        As for :func:`~calperun_plan.select.objective_costs`.
    positions : sequence of int, optional
        Positions into ``frames`` to use (default all); stored so that test frames can be
        checked against them.
    by_sequence : bool, default=True
        Record each frame's drive (``frame.sequence``) as its group, so that the fit treats
        drives as the exchangeable units (frames without a ``sequence`` get no groups).
    progress : bool, default=False
        Show a progress bar.

    Returns
    -------
    CalibrationOutcomes
    """
    bound = check_bound(bound)
    cs = paper_candidates() if candidates is None else candidates
    if not isinstance(cs, CorridorSet):
        cs = CorridorSet(cs)
    if cs.braking_index is None:
        raise ValueError("candidates must include a braking trajectory (braking=True)")
    if perceive is None:
        def perceive(frame):
            return perception.perceive(frame.grid(), frame.centres, dt=frame.dt)
    if not callable(perceive):
        raise TypeError(f"perceive must be a callable frame -> Perception, got "
                        f"{type(perceive).__name__}")
    grid = (default_internal_budgets() if internal_budgets is None
            else np.asarray(internal_budgets, dtype=float))
    rows = (np.arange(len(frames)) if positions is None
            else np.asarray([integer(p, "positions") for p in positions], dtype=np.int64))
    if rows.size == 0:
        raise ValueError("frames must hold at least one calibration frame")
    costs = objective_costs(cs.trajectories, objective)
    prog_of = np.array([t.progress for t in cs.trajectories])
    ok = np.zeros((rows.size, grid.size), dtype=bool)
    hit, prog = np.zeros_like(ok), np.zeros(ok.shape)
    groups = []
    for f, i in enumerate(progress_bar(rows, enabled=bool(progress), desc="calibration frames",
                                       leave=False)):
        frame = frames[int(i)]
        groups.append(getattr(frame, "sequence", None))
        # Every object of the frame: boxes where it has them, discs otherwise, all classes.
        labels = frame_collision_labels(cs, frame).any(axis=1)
        perc = check_perception(perceive(frame), "perceive(frame)")
        table = candidate_risks(perc, cs, bound)
        ok[f], hit[f], prog[f] = outcomes_from_labels(table.total, labels, costs,
                                                      cs.braking_index, grid, prog_of)
    known = by_sequence and all(g is not None for g in groups)
    return CalibrationOutcomes(grid, ok, hit, prog, rows,
                               np.asarray([str(g) for g in groups]) if known else None)


def fit_on_frames(frames, budgets=DEFAULT_BUDGETS, delta: float = 0.1, *, perceive=None,
                  candidates=None, bound: str = "union", method: str | None = None,
                  start: float = DEFAULT_START, **kwargs) -> RiskGuarantee:
    """:func:`calibration_outcomes` then :func:`fit_guarantee`, recording the bound, the
    candidate set's digest, the planner whose rule was replayed ("select") and ``method`` (a
    label for the perception used) in the metadata.

    ``kwargs`` go to :func:`calibration_outcomes` (``internal_budgets``, ``positions``,
    ``objective``, ``progress``). The default grid is :func:`default_internal_budgets` of
    ``budgets``.
    """
    cs = paper_candidates() if candidates is None else candidates
    if not isinstance(cs, CorridorSet):
        cs = CorridorSet(cs)
    kwargs.setdefault("internal_budgets", default_internal_budgets(budgets))
    outcomes = calibration_outcomes(frames, perceive, cs, bound=bound, **kwargs)
    meta = {"bound": bound, "candidates_digest": candidates_digest(cs),
            "n_candidates": len(cs), "planner": "select"}
    if method is not None:
        meta["method"] = str(method)
    return fit_guarantee(outcomes, budgets, delta, start=start, metadata=meta)
