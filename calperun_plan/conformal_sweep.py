"""The distribution-free budget in a risk sweep: fit per perception method, plan, save.

:mod:`calperun_plan.conformal` fits the map from a requested budget Δ to a certified internal
budget on calibration frames. This module does what a validation run needs around it:

* :func:`split_calibration`: split the calibration drives in two, one part to fit the
  perception calibration, the other to fit the guarantee. The guarantee rests on the
  exchangeability of its calibration drives with the test drives; drives the perception
  calibration was fitted on are not exchangeable with test drives (the calibrator has seen
  them), so they must not fit the guarantee.
* :func:`fit_guarantees`: one :class:`~calperun_plan.conformal.RiskGuarantee` per method.
* :func:`add_conformal_rows`: plan every test frame with each method under its guarantee and
  add the rows ``"<method> ROQ conformal"`` to a sweep, beside the plain ``"<method> ROQ"``.
* :func:`save_guarantees` / :func:`load_guarantees`: the fitted guarantees as one JSON
  document, saved beside the results and next to the calibration JSON
  (:func:`guarantee_path`).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from calperun_plan.conformal import (
    RiskGuarantee,
    check_delta,
    check_format,
    check_guarantee,
    fit_on_frames,
)
from calperun_plan.logs import method_perceiver
from calperun_plan.plan import get_planner
from calperun_plan.risk import CorridorSet, candidate_risks
from calperun_plan.select import paper_candidates, select_trajectory
from calperun_plan.validate import frame_collision_labels
from perception.atomic import write_json
from perception.calibration import PAPER_METHODS
from perception.io import split_by_sequence
from perception.progress import progress_bar
from perception.validation import real_number

#: Name and version of the document :func:`save_guarantees` writes.
GUARANTEES_FORMAT = "calperun-plan-risk-guarantees"
GUARANTEES_VERSION = 1
#: Suffix of the guarantee file saved beside a calibration JSON.
GUARANTEE_SUFFIX = ".guarantee.json"
#: Suffix of the conformal sweep rows.
CONFORMAL = "conformal"
#: Methods that get conformal rows by default: the paper's three (no cost map needed to plan;
#: "roq-cal" is accepted when asked, with a calibrator fitted with ``fit_roq``).
DEFAULT_METHODS = PAPER_METHODS


def split_calibration(sequences, frames, fraction: float = 0.5, seed: int = 0
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Split calibration frames by drive into a perception part and a guarantee part.

    Parameters
    ----------
    sequences : sequence of str
        The drive of every frame of the dataset (``Dataset.sequences``).
    frames : array_like of int
        Positions of the calibration frames.
    fraction : float, default=0.5
        Share of the calibration frames (whole drives) that fit the guarantee, in (0, 1).
    seed : int, default=0
        Seed of :func:`perception.io.split_by_sequence`.

    Returns
    -------
    perception_frames, guarantee_frames : ndarray of int
        Sorted dataset positions; no drive is in both.

    Raises
    ------
    ValueError
        For a fraction outside (0, 1) or fewer than two calibration drives.
    """

    fraction = real_number(fraction, "fraction")
    if not 0.0 < fraction < 1.0:
        raise ValueError(f"fraction must lie in (0, 1), got {fraction}")
    frames = np.asarray(frames, dtype=np.int64)
    names = [str(sequences[int(i)]) for i in frames]
    if len(set(names)) < 2:
        raise ValueError(f"frames must span at least two drives to split them, got "
                         f"{len(set(names))}")
    first, second = split_by_sequence(names, (1 - fraction, fraction), seed=seed)
    return np.sort(frames[first]), np.sort(frames[second])


def method_perceive(method: str, calibrator=None):
    """``frame -> Perception`` of one method, as :func:`calperun_plan.validate.evaluate_logs`
    perceives (obj-cal calibrates the uncal detections; uncal without a calibrator uses
    :func:`perception.perceive` of the frame's grid; a MultiClassCalibrator merges its
    classes): :func:`calperun_plan.logs.method_perceiver`."""
    return method_perceiver(method, calibrator)


def fit_guarantees(dataset, frames, calibrator=None, *, methods=("uncal", "obj-cal"),
                   budgets=(0.001, 0.01, 0.05, 0.1, 0.2), delta: float = 0.1,
                   bound: str = "union", candidates=None, progress: bool = False
                   ) -> dict[str, RiskGuarantee]:
    """One guarantee per perception method, fitted on ``frames`` (see
    :func:`calperun_plan.conformal.fit_on_frames`; drives are the exchangeable units).

    Parameters
    ----------
    dataset : Dataset or sequence of Frame
    frames : array_like of int
        The guarantee's calibration frames: disjoint (by drive) from the frames the
        perception calibration was fitted on and from the test frames.
    calibrator : PerceptionCalibrator, optional
        Fitted; needed for methods other than "uncal".
    methods : sequence of str, default=("uncal", "obj-cal")
    budgets : sequence of float
        Requested budgets to certify.
    delta : float, default=0.1
        In (0, 1).
    bound : {"union", "boole"}, default="union"
    candidates : CorridorSet, optional
    progress : bool, default=False

    Returns
    -------
    dict of str to RiskGuarantee
    """

    delta = check_delta(delta)
    positions = [int(i) for i in np.asarray(frames, dtype=np.int64)]
    out = {}
    for method in methods:
        out[method] = fit_on_frames(dataset, budgets, delta, perceive=method_perceive(method,
                                                                                     calibrator),
                                    candidates=candidates, bound=bound, method=method,
                                    positions=positions, progress=progress)
    return out


def conformal_name(method: str) -> str:
    """The sweep row name of a method planned under its guarantee."""
    return f"{method} ROQ {CONFORMAL}"


def uncertified_notes(guarantees: dict[str, RiskGuarantee], budgets) -> list[str]:
    """One line per (method, budget) the guarantee does not certify: that row brakes on every
    frame, and why."""
    lines = []
    for method, g in guarantees.items():
        for b in budgets:
            internal, reason = g.internal_budget(float(b))
            if internal is None:
                lines.append(f"{conformal_name(method)}, budget {float(b):g}: brakes on every "
                             f"frame: {reason}")
    return lines


def add_conformal_rows(report, dataset, calibrator, guarantees: dict[str, RiskGuarantee], *,
                       planner: str = "select", candidates=None, progress: bool = False,
                       **planner_settings) -> None:
    """Plan the report's test frames with each method under its guarantee and add the rows
    ``"<method> ROQ conformal"`` to ``report.sweep``, each right after ``"<method> ROQ"``.

    Parameters
    ----------
    report : ValidationReport
        From :func:`calperun_plan.validate.evaluate_logs` on ``dataset``; its frames, budgets
        and bound are used, and its labels judge the plans.
    dataset : Dataset or sequence of Frame
    calibrator : PerceptionCalibrator or None
    guarantees : dict of str to RiskGuarantee
        From :func:`fit_guarantees`, on frames disjoint from the report's.
    planner : str, default="select"
        The planner, called with ``guarantee=``.
    candidates : CorridorSet, optional
    progress : bool, default=False
    **planner_settings
        Passed to the planner.

    Raises
    ------
    ValueError
        When a guarantee was fitted on one of the report's frames, or with another bound or
        candidate set.
    """

    cs = paper_candidates() if candidates is None else candidates
    if not isinstance(cs, CorridorSet):
        cs = CorridorSet(cs)
    bound = report.settings["bound"]
    frames = report.evaluation.frames
    labels = report.evaluation.labels
    for g in guarantees.values():
        check_guarantee(g, cs, bound).check_disjoint(frames)
    sweep = report.sweep
    n_b, n_f = len(sweep.budgets), len(frames)
    position = {id(t): i for i, t in enumerate(cs.trajectories)}
    plan_fn = get_planner(planner)
    arrays = {m: {k: np.zeros((n_b, n_f), dtype=bool if k in ("collided", "fallback")
                              else float) for k in ("collided", "fallback", "claimed",
                                                     "progress")} for m in guarantees}
    perceive = {m: method_perceive(m, calibrator) for m in guarantees}
    for f, i in enumerate(progress_bar(frames, desc="conformal plans", enabled=progress,
                                       leave=False)):
        frame = dataset[int(i)]
        for m, g in guarantees.items():
            perc = perceive[m](frame)
            table = candidate_risks(perc, cs, bound) if planner == "select" else None
            for b, budget in enumerate(sweep.budgets):
                if table is not None and not planner_settings:
                    plan = select_trajectory(perc, cs, float(budget), bound=bound, table=table,
                                             guarantee=g)
                else:
                    plan = plan_fn(perc, float(budget), candidates=cs, bound=bound,
                                   guarantee=g, **planner_settings)
                j = position.get(id(plan.trajectory))
                if j is None:  # a planner that builds its own trajectory
                    hit = frame_collision_labels([plan.trajectory], frame, cs.footprint).any()
                else:
                    hit = labels[f, j]
                a = arrays[m]
                a["collided"][b, f], a["fallback"][b, f] = hit, plan.status == "fallback"
                a["claimed"][b, f], a["progress"][b, f] = plan.risk.total, plan.progress
    # Rebuild the row dicts so each conformal row follows its plain one.
    for kind in ("collided", "fallback", "claimed", "progress"):
        old = getattr(sweep, kind)
        new = {}
        for name, v in old.items():
            new[name] = v
            method = name[:-len(" ROQ")] if name.endswith(" ROQ") else None
            if method in arrays:
                new[conformal_name(method)] = arrays[method][kind]
        for m in arrays:  # a method without plain rows still gets its conformal rows
            new.setdefault(conformal_name(m), arrays[m][kind])
        setattr(sweep, kind, new)
    report.settings["conformal"] = {
        "delta": float(next(iter(guarantees.values())).delta) if guarantees else None,
        "methods": list(guarantees),
        "rows": "<method> ROQ conformal: planned under the certified internal budget of the "
                "guarantee fitted on calibration drives disjoint from the perception "
                "calibration's and the test drives; an uncertified budget brakes"}


# ---------------------------------------------------------------------------------------------
def guarantee_path(calibration) -> Path:
    """Where the guarantee of a calibration JSON is kept: ``X.json`` -> ``X.guarantee.json``."""
    path = Path(calibration)
    stem = path.name[:-len(".json")] if path.name.endswith(".json") else path.name
    return path.with_name(stem + GUARANTEE_SUFFIX)


def guarantees_to_dict(guarantees: dict[str, RiskGuarantee], **extra) -> dict:
    """The versioned document of :func:`save_guarantees` (``extra``: JSON-safe notes such as
    how the frames were split)."""
    for m, g in guarantees.items():
        if not isinstance(g, RiskGuarantee):
            raise TypeError(f"guarantees[{m!r}] must be a RiskGuarantee, got "
                            f"{type(g).__name__}")
    return {"format": GUARANTEES_FORMAT, "format_version": GUARANTEES_VERSION,
            **extra, "guarantees": {m: g.to_dict() for m, g in guarantees.items()}}


def guarantees_from_dict(data) -> dict[str, RiskGuarantee]:
    """Inverse of :func:`guarantees_to_dict`.

    Raises
    ------
    TypeError
        When ``data`` is not a dict.
    ValueError
        On another format or version, or a guarantee that does not read.
    """
    check_format(data, GUARANTEES_FORMAT, GUARANTEES_VERSION)
    entries = data.get("guarantees")
    if not isinstance(entries, dict):
        raise ValueError("data lacks its 'guarantees' object")
    return {str(m): RiskGuarantee.from_dict(d) for m, d in entries.items()}


def save_guarantees(path, guarantees: dict[str, RiskGuarantee], **extra) -> Path:
    """Write :func:`guarantees_to_dict` atomically to ``path``."""

    return write_json(Path(path), guarantees_to_dict(guarantees, **extra))


def load_guarantees(path) -> dict[str, RiskGuarantee]:
    """The guarantees saved by :func:`save_guarantees` at ``path``."""

    return guarantees_from_dict(json.loads(Path(path).read_text(encoding="utf-8")))
