"""``calperun plan``: plan one frame (logged or generated), print every candidate's risk, plot.

The frame is either frame ``--frame`` of a logged dataset (``--dataset``; calibrated with a saved
``--calibration`` for ``--method pw-cal`` / ``obj-cal``) or a generated scene of walking
pedestrians (``--seed``, :func:`perception.scenes.generators.walking_frame`). The planner
(``--planner``, from :mod:`calperun_plan.plan`'s registry) plans under ``--budget``; the
candidates' corridors are drawn over the BEV probabilities, coloured by their claimed risk
(:func:`calperun_plan.plots.plot_plan`). When a risk guarantee was saved beside the calibration
(``X.json`` -> ``X.guarantee.json``, by ``calperun validate|sweep --conformal``) and was fitted
for this method and bound, the planner plans under it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

import perception
from calperun_plan.chance import check_budget
from calperun_plan.commands._common import (
    count,
    guarantee_beside,
    library_names,
    load_calibration,
    open_dataset,
    output_file,
)
from calperun_plan.plan import get_planner, planner_names
from calperun_plan.plots import plot_plan
from calperun_plan.risk import BOUNDS, corridor_risks
from calperun_plan.select import paper_candidates
from perception.atomic import save_figure
from perception.calibration import METHODS
from perception.scenes.generators import walking_frame
from perception.tables import format_table

DESCRIPTION = ("Plan one frame, logged (--dataset, --frame) or generated (--seed, --objects), "
               "print every candidate trajectory's claimed risk and draw the corridors.")

#: Risk budget of ``calperun plan`` and :func:`plan_frame`.
DEFAULT_BUDGET = 0.05


@dataclass
class PlanReport:
    """A plan with what it was chosen from: the candidates and their full risks."""

    plan: object
    corridors: object
    risks: list
    perception: object


def plan_frame(perception, *, planner: str = "select", budget: float = DEFAULT_BUDGET,
               bound: str = "union", candidates=None, **settings) -> PlanReport:
    """Plan one perceived frame and evaluate every candidate's risk for display.

    Parameters
    ----------
    perception : Perception
    planner : str, default="select"
        A name from :func:`calperun_plan.plan.planner_names`.
    budget : float, default=DEFAULT_BUDGET
    bound : {"union", "boole"}, default="union"
    candidates : CorridorSet, optional
        Default: the paper's 25 trajectories plus braking.
    **settings
        Passed to the planner.
    """

    corridors = paper_candidates() if candidates is None else candidates
    plan = get_planner(planner)(perception, budget, candidates=corridors, bound=bound,
                                **settings)
    return PlanReport(plan, corridors, corridor_risks(perception, corridors, bound), perception)


def report_table(report: PlanReport) -> str:
    """Every candidate's progress and risks, the chosen one marked."""

    chosen = report.plan.trajectory
    rows = []
    for t, r in zip(report.corridors.trajectories, report.risks):
        mark = "<-" if t is chosen else ("ok" if r.total <= report.plan.budget else "")
        rows.append((t.name, f"{t.progress:.2f}", r.total, r.detected, r.undetected,
                     " ".join(f"{v:.3g}" for v in r.per_step), mark))
    return format_table(["trajectory", "progress [m]", "risk", "detected", "undetected",
                         "per step", ""], rows, floatfmt=".4g")


def load_perception(args):
    """The Perception of the frame the arguments name, and a title for it."""


    if args.dataset is None:
        if args.method != "uncal" or args.calibration:
            raise ValueError("--method and --calibration need a --dataset frame")

        probs = walking_frame(np.random.default_rng(args.seed), args.objects)
        return perception.perceive(probs), f"generated frame (seed {args.seed}, uncal)"
    if args.method != "uncal" and not args.calibration:
        raise ValueError(f"--method {args.method} needs --calibration (a saved calibration)")
    calibrator = load_calibration(args.calibration) if args.calibration else None
    ds = open_dataset(args.dataset, "--dataset")
    if not 0 <= args.frame < len(ds):
        raise ValueError(f"--frame must lie in 0..{len(ds) - 1}, got {args.frame}")
    frame = ds[args.frame]
    title = f"{args.dataset} frame {args.frame} ({frame.sequence}, {args.method})"
    if calibrator is None:
        return perception.perceive(frame.grid(), frame.centre_grid(), dt=frame.dt), title
    return calibrator.perceive(frame, args.method), title


def run(args) -> int:
    with library_names({"risk_budget": "--budget"}):
        check_budget(args.budget)
    count(args.frame, "--frame", minimum=0)
    count(args.seed, "--seed", minimum=0)
    count(args.objects, "--objects", minimum=0)
    plot = output_file(args.plot, "--plot") if args.plot else None
    perc, title = load_perception(args)
    settings = {}
    if args.calibration:  # a guarantee saved beside the calibration is used when present
        guarantee, note = guarantee_beside(args.calibration, args.method, args.bound)
        if note:
            print(note)
        if guarantee is not None:
            settings["guarantee"] = guarantee
    report = plan_frame(perc, planner=args.planner, budget=args.budget, bound=args.bound,
                        **settings)
    plan = report.plan
    print(f"{title}: {len(perc.objects(0))} detections at t = 0")
    print(report_table(report))
    print(f"\nplan: {plan.trajectory.name} status={plan.status} risk={plan.risk.total:.4g} "
          f"(detected {plan.risk.detected:.4g}, undetected {plan.risk.undetected:.4g}, "
          f"{plan.risk.bound}) budget={plan.budget:g} progress={plan.progress:.2f} m")
    if "guarantee" in plan.info:
        print(f"guarantee: {plan.info['guarantee']}")
    if plot is not None:
        fig = plot_plan(perc, plan, report.corridors, report.risks, title=title)
        print(f"plot: {save_figure(fig, plot)}")
    return 0


def add_arguments(p) -> None:
    p.add_argument("--dataset", help="logged dataset (default: a generated frame)")
    p.add_argument("--frame", type=int, default=0, help="frame index in the dataset")
    p.add_argument("--calibration", help="saved calibration (JSON) for pw-cal / obj-cal; a "
                                         "guarantee saved beside it (X.guarantee.json, by "
                                         "validate|sweep --conformal) is used when present")
    p.add_argument("--method", choices=METHODS, default="uncal",
                   help="perception method (default uncal)")
    p.add_argument("--seed", type=int, default=0, help="seed of the generated frame")
    p.add_argument("--objects", type=int, default=8, help="pedestrians in a generated frame")
    p.add_argument("--budget", type=float, default=DEFAULT_BUDGET,
                   help=f"risk budget (default {DEFAULT_BUDGET})")
    p.add_argument("--bound", choices=BOUNDS, default="union", help="risk bound")
    p.add_argument("--planner", choices=planner_names(), default="select", help="planner")
    p.add_argument("--plot", default="plan.png", help="figure path ('' for none)")
