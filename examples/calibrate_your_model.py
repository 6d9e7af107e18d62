"""Calibrate your own BEV model: from numpy arrays to a fitted, saved calibration.

What a user with a trained segmentation model does, step by step:

1. **Collect the model's outputs with ground truth** as plain arrays: per-cell probabilities
   ``(N, T, H, W)`` (after the sigmoid), ground-truth occupancy rasters of the same shape,
   ground-truth object centres per frame and timestep, the drive (sequence) each frame belongs
   to and the ego speed. Here the scene simulator stands in for the model; every line marked
   ``REPLACE`` is where your own outputs go.
2. **Write them as a logged dataset** with :func:`perception.io.write_model_outputs` (a Zarr
   store chunked by frame; numpy arrays or torch tensors).
3. **Open it and split it by sequence** (:func:`perception.io.split_by_sequence`), so that
   calibration and test frames never share a drive.
4. **Fit** a :class:`perception.calibration.PerceptionCalibrator` on the validation part only
   and **save** it as versioned JSON (``calibration.json``), ready for
   ``PerceptionCalibrator.load`` in a planner (see ``quickstart.py --calibration``).
5. **Check it on the test part**: presence ECE before (uncalibrated), with pixel-wise
   calibration and after object-wise calibration, with :mod:`perception.metrics`, plus a
   reliability diagram (``presence_reliability.png``) and a short summary of the other maps.

Writes into ``--out``: ``my_model.zarr`` (the dataset), ``calibration.json``,
``calibration_report.json`` (every number printed) and ``presence_reliability.png``.
``perception.evaluation.evaluate`` (``calperun evaluate``) produces the full report of the method
paper's comparison from the same dataset.

Run::

    python examples/calibrate_your_model.py            # 320 frames, about 40 s
    python examples/calibrate_your_model.py --quick    # 60 frames, about 10 s
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
import warnings
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from perception.atomic import save_figure, write_json
from perception.calibration import PerceptionCalibrator, region_tiles
from perception.evaluation import collect_statistics, summarise
from perception.io import open_dataset, split_by_sequence, write_model_outputs
from perception.metrics import brier, ece, miscalibration_area, nll
from perception.plots import reliability_diagrams
from perception.scenes import SimulatorSettings, simulate_frames
from perception.tables import format_table

NAME = "calibrate_your_model"
METHODS = ("uncal", "pw-cal", "obj-cal")


def parse_args(argv):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--frames", type=int, default=None,
                   help="frames of the stand-in model (default 320 = 8 drives; --quick 60)")
    p.add_argument("--validation-fraction", type=float, default=0.3,
                   help="share of frames (whole drives) to fit on; default 0.3")
    p.add_argument("--seed", type=int, default=0, help="seed of the stand-in and of the split")
    p.add_argument("--quick", action="store_true", help="a tiny run (for CI)")
    p.add_argument("--out", type=Path, default=None,
                   help=f"output folder (default ./{NAME}-output)")
    args = p.parse_args(argv)
    if args.frames is None:
        args.frames = 60 if args.quick else 320
    if args.frames < 4:
        p.error(f"--frames must be >= 4, got {args.frames}")
    if not 0.0 < args.validation_fraction < 1.0:
        p.error(f"--validation-fraction must lie in (0, 1), got {args.validation_fraction}")
    if args.seed < 0:
        p.error(f"--seed must be >= 0, got {args.seed}")
    args.out = default_out() if args.out is None else args.out
    return args


def default_out() -> Path:
    """``./calibrate_your_model-output``, unless the current directory lies inside this
    repository (then a folder under the system's temporary directory)."""
    out = Path.cwd() / f"{NAME}-output"
    repo = Path(__file__).resolve().parents[1]
    if (repo / "pyproject.toml").is_file() and Path.cwd().resolve().is_relative_to(repo):
        out = Path(tempfile.gettempdir()) / "calperun-examples" / f"{NAME}-output"
    return out


def without_nan(value):
    """``value`` with every NaN (an undefined metric) replaced by None, since JSON has no NaN."""
    if isinstance(value, dict):
        return {k: without_nan(v) for k, v in value.items()}
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


# ------------------------------------------------------------------------------------------------
# Step 1: your model's outputs as arrays
def model_outputs(n_frames: int, seed: int, quick: bool) -> dict:
    """Arrays shaped like a BEV model's output with its ground truth.

    REPLACE this function with a loop over your validation/test data that runs your model. The
    simulator only stands in for it: it produces probabilities with the failure modes of a real
    model (overconfident presence, location errors growing with distance, false positives,
    faint blobs where objects were missed).
    """
    # Drives of 40 frames (20 s); --quick uses drives of 10 frames, so that even 60 frames hold
    # enough drives to split into a validation and a test part.
    settings = SimulatorSettings(sequence_length=10) if quick else SimulatorSettings()
    t, (h, w) = settings.n_timesteps, settings.grid_shape
    out = {
        # REPLACE: sigmoid outputs of your model, (N, T, H, W) in [0, 1]; t = 0 is the current
        # frame, t > 0 its predictions (use T = 1 for a model without predictions).
        "probs": np.empty((n_frames, t, h, w), dtype=np.float32),
        # REPLACE: optional centre heatmap (FIERY's centerness); leave it out if you have none.
        "centres": np.empty((n_frames, t, h, w), dtype=np.float32),
        # REPLACE: ground-truth occupancy rasters (the segmentation labels), same shape, bool.
        "gt_occupancy": np.empty((n_frames, t, h, w), dtype=bool),
        # REPLACE: ground-truth object centres, ego-frame metres (x forward, y left) at t = 0,
        # one (n, 2) array per frame and timestep; optional footprint radii and track ids.
        "gt_objects": [], "gt_radii": [], "gt_ids": [],
        # REPLACE: the drive (scene token) each frame comes from, and the ego speed in m/s.
        "sequences": [], "ego_speeds": np.empty(n_frames),
    }
    frames = simulate_frames(n_frames, seed=seed, settings=settings)
    for i, frame in enumerate(tqdm(frames, total=n_frames, desc="stand-in model",
                                   unit="frame")):
        out["probs"][i] = frame.probs
        out["centres"][i] = frame.centres
        out["gt_occupancy"][i] = frame.gt_occupancy
        out["gt_objects"].append(frame.gt_objects)
        out["gt_radii"].append(frame.gt_radii)
        out["gt_ids"].append(frame.gt_ids)
        out["sequences"].append(frame.sequence)
        out["ego_speeds"][i] = frame.ego_speed
    return out


# ------------------------------------------------------------------------------------------------
def main(argv=None) -> int:
    args = parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)

    # 1. Arrays from your model.
    arrays = model_outputs(args.frames, args.seed, args.quick)

    # 2. Write them as a logged dataset. The grid geometry must be your model's: cell size in
    #    metres, the fractional (row, col) of the ego, seconds between timesteps. Row index
    #    decreases as x grows and column index decreases as y grows (FIERY's layout).
    path = write_model_outputs(
        args.out / "my_model.zarr", arrays["probs"], arrays["gt_occupancy"],
        arrays["gt_objects"], arrays["sequences"], arrays["ego_speeds"],
        centres=arrays["centres"], gt_radii=arrays["gt_radii"], gt_ids=arrays["gt_ids"],
        resolution=0.5, origin=(99.5, 99.5), dt=0.5,
        metadata={"model": "simulated stand-in", "seed": args.seed},
        overwrite=True, progress=True)
    del arrays  # the dataset on disk is read lazily from here on
    ds = open_dataset(path)
    print(f"wrote {ds}")

    # 3. Split by drive: frames of one drive are strongly correlated, so a frame-level split
    #    would test on near-copies of the calibration frames.
    val, test = split_by_sequence(ds, (args.validation_fraction, 1 - args.validation_fraction),
                                  seed=args.seed)
    n_seq = [len({ds.sequences[i] for i in part}) for part in (val, test)]
    print(f"split: {len(val)} validation frames ({n_seq[0]} drives), "
          f"{len(test)} test frames ({n_seq[1]} drives)")

    # 4. Fit on the validation part only, then save. The settings that describe your model:
    #    expected_size is S_exp, the median ground-truth object size in cells (5 for
    #    pedestrians on a 0.5 m grid); undetected_regions is the region family the undetected-
    #    object map is fitted on. Fit it on the regions you will query (e.g. your planner's
    #    corridors, as risk_budget_sweep.py does); here, like `calperun evaluate`, on 10x20 m
    #    tiles over the grid, where missed objects are frequent enough to fit on.
    grid = ds[0].grid()
    calibrator = PerceptionCalibrator(region_tiles(grid.extent), expected_size=5.0)
    with warnings.catch_warnings():
        # Timesteps with too little data use the map pooled over timesteps; reported below.
        warnings.filterwarnings("ignore", message="too little validation data")
        calibrator.fit(ds, val)
    saved = calibrator.save(args.out / "calibration.json")
    pooled = calibrator.fit_summary_["pooled_fallbacks"]
    print(f"calibration fitted on {len(val)} frames, saved to {saved}"
          + (f"\n  pooled over timesteps: {', '.join(pooled)}" if pooled else ""))

    # 5. Judge it on the test part. collect_statistics runs the three methods on every test
    #    frame and returns the predictions with their labels:
    #      stats.presence[(method, t)] = (presence probabilities, is-true-positive labels)
    #    t = 0 and the last timestep are evaluated.
    stats = collect_statistics(ds, test, calibrator, max_pixel_frames=100)
    report = {"validation_frames": len(val), "test_frames": len(test), "presence": {}}
    rows = []
    for t in stats.timesteps:
        for method in METHODS:
            p, y = stats.presence[(method, t)]
            # (The log loss is taken on p kept 1e-6 away from 0 and 1: an uncalibrated
            # presence of exactly 1 on a false positive would make it infinite.)
            row = {"ece": ece(p, y, n_bins=10, strategy="width"),
                   "ece_equal_size": ece(p, y, n_bins=10, strategy="size"),
                   "nll": nll(np.clip(p, 1e-6, 1 - 1e-6), y), "brier": brier(p, y),
                   "mean_presence": float(np.mean(p)), "precision": float(np.mean(y)),
                   "detections": int(p.size)}
            report["presence"][f"{method} t={t}"] = row
            rows.append([t, method, row["ece"], row["ece_equal_size"], row["nll"],
                         row["brier"], row["mean_presence"], row["precision"],
                         row["detections"]])
    print("\nPresence calibration on the test frames (a detection is a true positive when its "
          "99% mask covers a ground-truth cell)")
    print(format_table(["t", "method", "ECE (10 bins)", "ECE (equal size)", "NLL", "Brier",
                        "mean presence", "true-positive share", "detections"], rows,
                       floatfmt=".4f"))
    for t in stats.timesteps:
        before = report["presence"][f"uncal t={t}"]["ece"]
        after = report["presence"][f"obj-cal t={t}"]["ece"]
        print(f"  t = {t}: presence ECE {before:.4f} before -> {after:.4f} after object-wise "
              "calibration")

    # The other maps, briefly (the full tables: perception.evaluation.evaluate).
    metrics = summarise(stats, calibrator)
    rows = []
    for t in stats.timesteps:
        loc = {v: [miscalibration_area(stats.location[(v, t, a)]) for a in
                   ("distance", "direction")] for v in ("uncal", "obj-cal")}
        und = metrics["undetected"]["tiles"]
        px = metrics["pixels"][str(t)]
        rows.append([t, px["uncal"]["ece_width"], px["pw-cal"]["ece_width"],
                     loc["uncal"][0], loc["obj-cal"][0], loc["uncal"][1], loc["obj-cal"][1],
                     und["uncal"][str(t)]["free"].get("ece_width", float("nan")),
                     und["obj-cal"][str(t)]["free"].get("ece_width", float("nan"))])
        report[f"other t={t}"] = dict(zip(
            ["pixel_ece_uncal", "pixel_ece_pw_cal", "distance_area_uncal",
             "distance_area_obj_cal", "direction_area_uncal", "direction_area_obj_cal",
             "undetected_ece_uncal", "undetected_ece_obj_cal"], rows[-1][1:]))
    print("\nThe other maps (before -> after): pixel ECE (15 bins); location miscalibration "
          "area per axis; undetected-object ECE on tiles free of detections")
    print(format_table(["t", "pixel uncal", "pixel pw-cal", "distance uncal",
                        "distance obj-cal", "direction uncal", "direction obj-cal",
                        "undetected uncal", "undetected obj-cal"], rows, floatfmt=".4f"))

    # A reliability diagram per method: bars on the diagonal are calibrated.
    fig = reliability_diagrams({m: stats.presence[(m, 0)] for m in METHODS}, n_bins=10,
                               suptitle=f"Presence on {len(test)} test frames, t = 0")
    save_figure(fig, args.out / "presence_reliability.png", dpi=110)
    write_json(args.out / "calibration_report.json", without_nan(report))
    print(f"\nwrote {saved}, {args.out / 'calibration_report.json'} and "
          f"{args.out / 'presence_reliability.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
