"""Validate against logs: predicted collision probabilities vs logged collisions (Table 1).

The method paper's downstream test. For every test frame and every one of the 25 candidate
trajectories (plus braking), a *predictor* gives the probability that the trajectory collides
with a pedestrian; the logged ground truth says whether it did (the ego footprint at pose k
meets a ground-truth pedestrian at timestep k, for some k = 1..4). The predictors:

* ``uncal cost map`` / ``pw-cal cost map`` — the paper's baselines: the sum of (raw or
  pixel-wise calibrated) cell probabilities over the corridor, clipped to 1;
* ``<method> ROQ union`` — the region occupancy query of the corridor swept over the whole
  horizon, against the objects perceived now, under uncal / pw-cal / obj-cal perception;
* ``<method> ROQ boole`` — the time-indexed bound: the sum over steps of the ROQ of step k's
  corridor against the objects predicted for timestep k.

Each predictor is scored on every (frame, candidate) pair by NLL and Brier score, and by ROC
AUC (within each frame, averaged over the frames where some candidates collide and some do not,
and over all pairs pooled). Reliability diagrams show whether a predicted 10 % collides one
time in ten.

The loop below shows the pieces (:func:`calperun_plan.validate.collision_labels`,
:func:`calperun_plan.candidate_risks`, :func:`calperun_plan.validate.cost_map_risk`, then
:class:`calperun_plan.validate.PlanningEvaluation` for the scores and figures);
:func:`calperun_plan.validate.evaluate_logs` (``calperun validate``) does the same and also
plans every frame.

Writes into ``--out``: ``dataset.zarr`` (when simulated), ``calibration.json`` (when fitted),
``validation_table.json``, ``reliability.png`` (cost maps and union ROQs) and
``reliability_boole.png``.

Run::

    python examples/validate_against_logs.py            # 800 frames, about 2.5 minutes
    python examples/validate_against_logs.py --quick    # 60 frames, about 15 s
    python examples/validate_against_logs.py --dataset my_model.zarr --calibration cal.json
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
from calperun_plan import CorridorSet, candidate_risks, paper_trajectories
from calperun_plan.validate import (
    PlanningEvaluation,
    collision_labels,
    cost_map_risk,
    json_safe,
    planning_calibrator,
)
from perception.atomic import save_figure, write_json
from perception.calibration import PerceptionCalibrator
from perception.io import open_dataset, split_by_sequence
from perception.metrics import auc
from perception.scenes import SimulatorSettings, simulate_dataset
from perception.tables import format_table

NAME = "validate_against_logs"
METHODS = ("uncal", "pw-cal", "obj-cal")


def parse_args(argv):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--dataset", help="logged dataset (default: simulate one into --out)")
    p.add_argument("--frames", type=int, default=None,
                   help="frames to simulate without --dataset (default 800; --quick 60)")
    p.add_argument("--calibration", help="saved calibration (JSON) instead of fitting one")
    p.add_argument("--calibration-fraction", type=float, default=0.3,
                   help="share of frames (whole drives) the calibration is fitted on; the rest "
                        "are test frames (default 0.3)")
    p.add_argument("--seed", type=int, default=0, help="seed of the simulation and the split")
    p.add_argument("--bins", type=int, default=10,
                   help="bins of the reliability diagrams (equal size; default 10)")
    p.add_argument("--quick", action="store_true", help="a tiny run (for CI)")
    p.add_argument("--out", type=Path, default=None,
                   help=f"output folder (default ./{NAME}-output)")
    args = p.parse_args(argv)
    if args.frames is None:
        args.frames = 60 if args.quick else 800
    if args.frames < 4:
        p.error(f"--frames must be >= 4, got {args.frames}")
    if not 0.0 < args.calibration_fraction < 1.0:
        p.error(f"--calibration-fraction must lie in (0, 1), got {args.calibration_fraction}")
    if args.bins < 1:
        p.error(f"--bins must be >= 1, got {args.bins}")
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
    args.out = default_out() if args.out is None else args.out
    return args


def default_out() -> Path:
    """``./validate_against_logs-output``, unless the current directory lies inside this
    repository (then a folder under the system's temporary directory)."""
    out = Path.cwd() / f"{NAME}-output"
    repo = Path(__file__).resolve().parents[1]
    if (repo / "pyproject.toml").is_file() and Path.cwd().resolve().is_relative_to(repo):
        out = Path(tempfile.gettempdir()) / "calperun-examples" / f"{NAME}-output"
    return out


# ------------------------------------------------------------------------------------------------
def logged_frames(args):
    """The dataset and its calibration / test frame positions (split by drive)."""
    if args.dataset is not None:
        ds = open_dataset(args.dataset)
    else:
        # Drives of 10 frames in --quick, so that 60 frames still hold six drives to split.
        settings = SimulatorSettings(sequence_length=10) if args.quick else None
        path = simulate_dataset(args.out / "dataset.zarr", args.frames, seed=args.seed,
                                settings=settings, progress=True, overwrite=True)
        ds = open_dataset(path)
    fit_part, test = split_by_sequence(
        ds, (args.calibration_fraction, 1 - args.calibration_fraction), seed=args.seed)
    print(f"dataset {ds.path}: {len(ds)} frames; {len(fit_part)} for calibration, "
          f"{len(test)} test frames")
    return ds, fit_part, test


def get_calibrator(args, ds, fit_part, corridors: CorridorSet) -> PerceptionCalibrator:
    """Load the calibration, or fit one on the calibration frames and save it."""
    if args.calibration is not None:
        print(f"calibration: loaded {args.calibration}")
        return PerceptionCalibrator.load(args.calibration)
    # The planner's calibration: its undetected-object map is fitted on the corridors whose
    # ROQ is judged here and on 10x20 m tiles over the grid (missed pedestrians inside the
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


# ------------------------------------------------------------------------------------------------
def main(argv=None) -> int:
    args = parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)

    corridors = CorridorSet(paper_trajectories())  # 25 candidates + braking, corridors cached
    ds, fit_part, test = logged_frames(args)
    calibrator = get_calibrator(args, ds, fit_part, corridors)

    names = ["uncal cost map", "pw-cal cost map"]
    names += [f"{m} ROQ {b}" for b in ("union", "boole") for m in METHODS]
    predictions = {n: np.zeros((len(test), len(corridors))) for n in names}
    labels = np.zeros((len(test), len(corridors)), dtype=bool)

    for f, i in enumerate(tqdm(test, desc="test frames", unit="frame")):
        frame = ds[int(i)]
        # The logged outcome of every candidate: (M, N) per step, collided if any step did.
        labels[f] = collision_labels(corridors, frame.gt_objects, frame.gt_radii).any(axis=1)
        for method in METHODS:
            if method == "uncal":
                perc = perception.perceive(frame.grid(), frame.centres, dt=frame.dt)
            else:
                perc = calibrator.perceive(frame, method)
            for bound in ("union", "boole"):
                predictions[f"{method} ROQ {bound}"][f] = candidate_risks(
                    perc, corridors, bound).total
            if method != "obj-cal":
                # perc.grid holds the probabilities the detections came from: raw for uncal,
                # pixel-wise calibrated for pw-cal.
                predictions[f"{method} cost map"][f] = cost_map_risk(perc.grid, corridors)

    ev = PlanningEvaluation(predictions, labels, np.asarray(test))
    rows, doc_rows = [], []
    for r in ev.metrics():
        p = ev.predictions[r["predictor"]]
        # AUC over all (frame, candidate) pairs pooled: ranks dangerous candidates of one frame
        # against safe candidates of every frame.
        pooled = auc(p.ravel(), labels.ravel()) if 0 < labels.sum() < labels.size else np.nan
        r["auc_pooled"] = float(pooled)
        doc_rows.append(r)
        rows.append([r["predictor"], r["nll"], r["brier"], r["auc_pooled"], r["auc_mixed"],
                     r["mean_prediction"]])
    print(f"\nPredicted collision probability vs logged collisions: {len(test)} frames x "
          f"{len(corridors)} candidates; {labels.mean():.4f} of them collide; "
          f"{int(ev.mixed.sum())} frames have both colliding and safe candidates")
    print(format_table(["predictor", "NLL", "Brier", "AUC (pooled)", "AUC (per frame)",
                        "mean p"], rows, floatfmt=".4f"))
    print(f"(observed collision rate {labels.mean():.4f}: a calibrated predictor's mean p is "
          "close to it; lower NLL and Brier are better, higher AUC is better)")

    union = [n for n in names if not n.endswith("boole")]
    boole = [n for n in names if n.endswith("boole")]
    figs = {"reliability": save_figure(ev.reliability_figure(union, n_bins=args.bins),
                                       args.out / "reliability.png"),
            "reliability_boole": save_figure(ev.reliability_figure(boole, n_bins=args.bins),
                                             args.out / "reliability_boole.png")}
    doc = {"test_frames": int(len(test)), "candidates": len(corridors),
           "collision_rate": float(labels.mean()), "mixed_frames": int(ev.mixed.sum()),
           "table": json_safe(doc_rows)}
    write_json(args.out / "validation_table.json", doc)
    print(f"\nwrote {args.out / 'validation_table.json'}, {figs['reliability']} and "
          f"{figs['reliability_boole']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
