"""Risk-budget sweep: does a budget of 1 % mean at most 1 % collisions on logged frames?

A chance-constrained planner promises that the plan's collision probability is at most the risk
budget. This example checks the promise the way a safety engineer would, on logged frames with
ground truth:

1. **Logged frames**: a dataset given with ``--dataset`` (e.g. written by
   ``calibrate_your_model.py`` or ``calperun simulate``), or one simulated into the output
   folder.
2. **Calibration** on one part of the drives (``--calibration-fraction``), or loaded with
   ``--calibration``; the other drives are the test frames.
3. **Planning**: every test frame, under every budget (0.001 .. 0.2), with the chosen planner
   (``--planner select|speed|mpc``) on each chosen perception method (``--methods``).
4. **Ground truth**: a plan collides when the ego footprint at a planned pose meets a logged
   pedestrian at that timestep (:func:`calperun_plan.validate.collision_labels`).
5. **Report**: per method and budget the realized collision rate with its exact
   Clopper-Pearson interval, the same over the plans that met the budget ("ok" plans: the
   promise is about them), the mean claimed risk, mean progress and fallback (braking) rate
   (:class:`calperun_plan.validate.SweepResult`), and the sweep figure ``sweep.png``.

The loop below is spelled out to show the pieces; :func:`calperun_plan.validate.evaluate_logs`
(``calperun sweep``) runs the same sweep for every method at once, with the cost-map baselines.

Writes into ``--out``: ``dataset.zarr`` (when simulated), ``calibration.json`` (when fitted),
``sweep.json`` and ``sweep.png``.

Run::

    python examples/risk_budget_sweep.py                     # 800 frames, about 2 minutes
    python examples/risk_budget_sweep.py --planner mpc       # nonlinear MPC, about 10 minutes
    python examples/risk_budget_sweep.py --quick             # 60 frames, about 10 s
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import warnings
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

import perception
from calperun_plan import CorridorSet, get_planner, paper_trajectories, planner_names
from calperun_plan.validate import SweepResult, collision_labels, json_safe, planning_calibrator
from perception.atomic import save_figure, write_json
from perception.calibration import PerceptionCalibrator
from perception.io import open_dataset, split_by_sequence
from perception.scenes import SimulatorSettings, simulate_dataset

NAME = "risk_budget_sweep"
METHODS = ("uncal", "pw-cal", "obj-cal")
BUDGETS = (0.001, 0.01, 0.05, 0.1, 0.2)


def parse_args(argv):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    data = p.add_argument_group("data")
    data.add_argument("--dataset", help="logged dataset (default: simulate one into --out)")
    data.add_argument("--frames", type=int, default=None,
                      help="frames to simulate without --dataset (default 800; --quick 60)")
    data.add_argument("--calibration", help="saved calibration (JSON) instead of fitting one")
    data.add_argument("--calibration-fraction", type=float, default=0.3,
                      help="share of frames (whole drives) the calibration is fitted on; the "
                           "rest are test frames (default 0.3)")
    data.add_argument("--seed", type=int, default=0, help="seed of the simulation and the split")
    p.add_argument("--planner", choices=planner_names(), default="select",
                   help="select: best of the 25 candidates; speed: convex speed profile along "
                        "the straight candidate; mpc: nonlinear MPC (default select)")
    p.add_argument("--methods", nargs="+", choices=METHODS, default=["uncal", "obj-cal"],
                   help="perception methods to plan with (default: uncal obj-cal)")
    p.add_argument("--budgets", nargs="+", type=float, default=list(BUDGETS),
                   help="risk budgets, each in (0, 1) (default 0.001 0.01 0.05 0.1 0.2)")
    p.add_argument("--bound", choices=("union", "boole"), default="union",
                   help="how the planner turns occupancy into risk (default union)")
    p.add_argument("--confidence", type=float, default=0.99,
                   help="of the Clopper-Pearson intervals (default 0.99)")
    p.add_argument("--quick", action="store_true", help="a tiny run (for CI)")
    p.add_argument("--out", type=Path, default=None,
                   help=f"output folder (default ./{NAME}-output)")
    args = p.parse_args(argv)
    if args.frames is None:
        args.frames = 60 if args.quick else 800
    if args.frames < 4:
        p.error(f"--frames must be >= 4, got {args.frames}")
    for b in args.budgets:
        if not 0.0 < b < 1.0:
            p.error(f"--budgets must lie strictly between 0 and 1, got {b}")
    if not 0.0 < args.calibration_fraction < 1.0:
        p.error(f"--calibration-fraction must lie in (0, 1), got {args.calibration_fraction}")
    if not 0.0 < args.confidence < 1.0:
        p.error(f"--confidence must lie in (0, 1), got {args.confidence}")
    if args.seed < 0:
        p.error(f"--seed must be >= 0, got {args.seed}")
    if args.dataset is not None:
        try:
            ds = open_dataset(args.dataset)  # lazy: reads only the index arrays
        except ValueError as exc:
            p.error(f"--dataset: {exc}")
        if len(set(ds.sequences)) < 2:
            p.error("--dataset must hold at least two sequences (drives): one part to "
                    "calibrate on, another to test on")
        if ds.n_timesteps < 5:
            p.error("--dataset frames need 5 timesteps (now and 4 predicted) for the 4-step "
                    f"candidates, got {ds.n_timesteps}")
    if args.calibration is not None and not Path(args.calibration).is_file():
        p.error(f"--calibration {args.calibration!r} is not a file")
    args.budgets = sorted(set(args.budgets))
    args.methods = list(dict.fromkeys(args.methods))
    args.out = default_out() if args.out is None else args.out
    return args


def default_out() -> Path:
    """``./risk_budget_sweep-output``, unless the current directory lies inside this repository
    (then a folder under the system's temporary directory)."""
    out = Path.cwd() / f"{NAME}-output"
    repo = Path(__file__).resolve().parents[1]
    if (repo / "pyproject.toml").is_file() and Path.cwd().resolve().is_relative_to(repo):
        out = Path(tempfile.gettempdir()) / "calperun-examples" / f"{NAME}-output"
    return out


# ------------------------------------------------------------------------------------------------
def logged_frames(args):
    """The dataset, its calibration and test frame positions, and the calibration frames."""
    if args.dataset is not None:
        ds = open_dataset(args.dataset)
    else:
        # Drives of 10 frames in --quick, so that 60 frames still hold six drives to split.
        settings = SimulatorSettings(sequence_length=10) if args.quick else None
        path = simulate_dataset(args.out / "dataset.zarr", args.frames, seed=args.seed,
                                settings=settings, progress=True, overwrite=True)
        ds = open_dataset(path)
    # Whole drives go to one side, so the test drives are never seen by the calibration.
    fit_part, test = split_by_sequence(
        ds, (args.calibration_fraction, 1 - args.calibration_fraction), seed=args.seed)
    print(f"dataset {ds.path}: {len(ds)} frames; {len(fit_part)} for calibration, "
          f"{len(test)} test frames")
    return ds, fit_part, test


def get_calibrator(args, ds, fit_part, corridors: CorridorSet):
    """A fitted PerceptionCalibrator, or None when only "uncal" is planned with."""
    if args.calibration is not None:
        print(f"calibration: loaded {args.calibration}")
        return PerceptionCalibrator.load(args.calibration)
    if args.methods == ["uncal"]:
        return None
    # The planner's calibration: its undetected-object map is fitted on the corridors the
    # planner queries and on 10x20 m tiles over the grid (missed pedestrians inside the
    # corridors alone are too rare to fit a map on); see planning_calibrator.
    calibrator = planning_calibrator(corridors, ds[0].grid().extent)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="too little validation data")
        calibrator.fit(ds, fit_part)
    path = calibrator.save(args.out / "calibration.json")
    pooled = calibrator.fit_summary_["pooled_fallbacks"]
    print(f"calibration: fitted on {len(fit_part)} frames, saved to {path}"
          + (f" (pooled over timesteps: {', '.join(pooled)})" if pooled else ""))
    return calibrator


def perceive(frame, method, calibrator):
    """The frame's Perception under one method."""
    if method == "uncal":
        return perception.perceive(frame.grid(), frame.centres, dt=frame.dt)
    return calibrator.perceive(frame, method)


# ------------------------------------------------------------------------------------------------
def main(argv=None) -> int:
    args = parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)

    # The paper's 25 trajectories plus braking (the fallback when no candidate meets the
    # budget). The select planner chooses among them; speed and mpc follow the straight one
    # and optimise the speed (and steering) themselves.
    corridors = CorridorSet(paper_trajectories())
    ds, fit_part, test = logged_frames(args)
    calibrator = get_calibrator(args, ds, fit_part, corridors)
    planner = get_planner(args.planner)

    budgets = np.asarray(args.budgets)
    shape = (len(budgets), len(test))
    names = [f"{m} ({args.planner})" for m in args.methods]
    collided = {n: np.zeros(shape, dtype=bool) for n in names}
    fallback = {n: np.zeros(shape, dtype=bool) for n in names}
    claimed = {n: np.zeros(shape) for n in names}
    progress = {n: np.zeros(shape) for n in names}

    for f, i in enumerate(tqdm(test, desc=f"planning ({args.planner})", unit="frame")):
        frame = ds[int(i)]
        for method, name in zip(args.methods, names):
            perc = perceive(frame, method, calibrator)
            for b, budget in enumerate(budgets):
                # Every registered planner has this call: Perception, budget, candidates and
                # bound in, a Plan (trajectory, claimed Risk, status "ok"/"fallback") out.
                plan = planner(perc, float(budget), candidates=corridors, bound=args.bound)
                # Did the planned motion meet a logged pedestrian at any of its steps?
                hit = collision_labels([plan.trajectory], frame.gt_objects, frame.gt_radii,
                                       corridors.footprint)
                collided[name][b, f] = hit.any()
                fallback[name][b, f] = plan.status == "fallback"
                claimed[name][b, f] = plan.risk.total
                progress[name][b, f] = plan.progress

    sweep = SweepResult(budgets, collided, fallback, claimed, progress,
                        confidence=args.confidence)
    print(f"\nRisk sweep over {len(test)} test frames ({args.planner} planner, {args.bound} "
          "bound)")
    print(sweep.table())
    # How to read it: "realized rate" counts every plan, braking fallbacks included; the
    # promise concerns the "ok" plans, whose claimed risk met the budget. "ok <= budget" is NO
    # when the whole confidence interval of their collision rate lies above the budget.
    print("(realized rate: every plan, braking fallbacks included; ok plans: those whose claimed "
          "risk met the budget, which the budget is a promise about)")
    for row in sweep.summary():
        if not row["ok_within_budget"]:
            print(f"  {row['method']} at budget {row['budget']:g}: ok plans collided at "
                  f"{row['ok_rate']:.4f} [{row['ok_rate_lo']:.4f}, {row['ok_rate_hi']:.4f}], "
                  "above the budget")

    doc = {"settings": {"planner": args.planner, "bound": args.bound, "methods": args.methods,
                        "budgets": budgets.tolist(), "test_frames": int(len(test)),
                        "calibration_frames": int(len(fit_part)),
                        "confidence": args.confidence, "dataset": str(ds.path)},
           "sweep": json_safe(sweep.summary())}
    write_json(args.out / "sweep.json", doc)
    fig_path = save_figure(sweep.figure(), args.out / "sweep.png")
    print(f"\nwrote {args.out / 'sweep.json'} and {fig_path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
