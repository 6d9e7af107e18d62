"""Calibration of the ROQ where the planner asks: uncal vs obj-cal vs roq-cal, held out twice.

Simulates two scene families with :func:`perception.scenes.simulate_dataset`:

* **main** — ETH/UCY tracks of students001 (a dense campus crowd), biwi_hotel, crowds_zara01
  and crowds_zara02, default simulator settings except crowds crossing the road every 30-90 m
  (so that the corridors are often occupied); split by drive
  (:func:`perception.io.split_by_sequence`), 40% of the drives for validation, the rest for
  testing;
* **second** — tracks the calibration never saw (biwi_eth and uni_examples) and other simulator
  settings (shorter detection range, lower far confidence, more false positives, wider halos,
  larger pedestrians, crossings every 20-60 m); used only for testing.

Every map (object-wise, region-aware undetected, final ROQ) is fitted on the validation frames
of main only. The region families are those of
:func:`perception.calibration.default_families`: the swept corridors of the method paper's 25
trajectories and braking, the footprint boxes at pose t (asked at timestep t; pose 1 at t = 0),
the step corridors (the area swept in step t, asked at t) and 10×20 m tiles. roq-cal's ROQ is
what a planner's query gets: each region through the map its shape is assigned
(:meth:`perception.calibration.ROQMap.family_of`). Labels: a ground-truth object disc (its own
radius) meets the region. "roq-cal + guard" is the same final map weighed by the
covariate-shift guard (:mod:`perception.calibration.roq_guard`, fitted on the same validation
frames; ``ROQCalibration(guard=True)``), "mean guard weight" its mean weight of the map on the
test set. ECE: 10 equal-width bins (:func:`perception.metrics.ece`). The
"frames for ~100" column: test frames it takes for about 100 positive regions at the rate
seen (:func:`perception.roq_reliability.frames_needed`).

Usage::

    python benchmarks/roq_calibration.py            # full run
    python benchmarks/roq_calibration.py --quick    # a smaller run, a couple of minutes
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

_HERE = Path(__file__).resolve().parent
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != _HERE]

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402

import numpy as np  # noqa: E402

from perception.calibration import (  # noqa: E402
    PerceptionCalibrator,
    collect_region_samples,
    default_families,
    region_tiles,
)
from perception.calibration.roq_perception import ROQCalibration  # noqa: E402
from perception.calibration.roq_samples import compose  # noqa: E402
from perception.io import open_dataset, split_by_sequence  # noqa: E402
from perception.metrics import ece  # noqa: E402
from perception.roq_reliability import frames_needed, mapped_roq  # noqa: E402
from perception.scenes.settings import KNOWN_SCENES, SimulatorSettings  # noqa: E402
from perception.scenes.simulator import simulate_dataset  # noqa: E402
from perception.tables import format_table  # noqa: E402

MAIN_SCENES = ("students001", "biwi_hotel", "crowds_zara01", "crowds_zara02")
SECOND_SCENES = ("biwi_eth", "uni_examples")


def _weights(scenes):
    return {s: (1.0 if s in scenes else 0.0) for s in KNOWN_SCENES}


def settings_for(family: str, sequence_length: int) -> SimulatorSettings:
    """Simulator settings of the two scene families."""
    base = SimulatorSettings(sequence_length=sequence_length)
    if family == "main":
        return base.replace(scene_weights=_weights(MAIN_SCENES), crossing_spacing=(30.0, 90.0))
    return base.replace(scene_weights=_weights(SECOND_SCENES), crossing_spacing=(20.0, 60.0),
                        detect_range=28.0,
                        confidence_far=0.6, false_positive_rate=5.0, halo_fraction=0.25,
                        pedestrian_radius=(0.27, 0.40))


def _ece(p, y):
    return ece(p, y.astype(float), 10) if p.size else float("nan")


def measure(cal, guard, samples, name, families):
    """ROQ and undetected rows of one test set (``guard``: the covariate guard to compare)."""
    roq_rows, uo_rows, out = [], [], {}
    regions = {f.name: f for f in families}
    for fam, t in sorted(samples.keys()):
        g = samples.entries[(fam, t)]
        y, yu = g["occupied"], g["undetected"]
        uncal = compose(g["raw_uo"], g["detected_uncal"])
        objcal = compose(g["uo_objcal"], g["detected_objcal"])
        roqcal = mapped_roq(cal, samples, fam, t, regions[fam].at(t))
        # The same map weighed by the covariate guard (an option, off by default).
        cal.roq_.guard_ = guard
        guarded = mapped_roq(cal, samples, fam, t, regions[fam].at(t))
        cal.roq_.guard_ = None
        weight = guard.weight(g["frame_covariates"], t)
        region_uo = cal.roq_.calibrated_undetected(samples, fam, t)
        r = {"n": int(y.size), "occupied": float(y.mean()), "positives": int(y.sum()),
             "positive_frames": int(np.unique(g["frame"][y]).size),
             "frames_needed": frames_needed(int(y.sum()), samples.n_frames),
             "ece_uncal": _ece(uncal, y), "ece_objcal": _ece(objcal, y),
             "ece_roqcal": _ece(roqcal, y), "ece_guarded": _ece(guarded, y),
             "mean_weight": float(weight.mean()), "mean_objcal": float(objcal.mean()),
             "mean_roqcal": float(roqcal.mean()), "mean_guarded": float(guarded.mean()),
             "uo_positives": int(yu.sum()),
             "uo_ece_uncal": _ece(g["raw_uo"], yu), "uo_ece_objcal": _ece(g["uo_objcal"], yu),
             "uo_ece_region": _ece(region_uo, yu), "uo_mean_region": float(region_uo.mean())}
        out[f"{fam}/t{t}"] = r
        roq_rows.append([name, fam, t, r["n"], r["positives"], r["positive_frames"],
                         r["frames_needed"] or "-", r["occupied"], r["ece_uncal"],
                         r["ece_objcal"], r["ece_roqcal"], r["ece_guarded"],
                         r["mean_weight"], r["mean_objcal"], r["mean_roqcal"],
                         r["mean_guarded"]])
        uo_rows.append([name, fam, t, r["uo_positives"], r["n"], yu.mean(), r["uo_ece_uncal"],
                        r["uo_ece_objcal"], r["uo_ece_region"], r["uo_mean_region"]])
    return roq_rows, uo_rows, out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="smaller datasets")
    parser.add_argument("--json", type=Path, help="also write every number to this file")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    n_main, n_second, seq = (160, 60, 10) if args.quick else (400, 160, 20)
    warnings.simplefilter("ignore", UserWarning)
    start = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        paths = {}
        for fam, n, seed in (("main", n_main, args.seed), ("second", n_second, args.seed + 1)):
            paths[fam] = simulate_dataset(Path(tmp) / f"{fam}.zarr", n, seed=seed,
                                          settings=settings_for(fam, seq))
        main_ds, second_ds = open_dataset(paths["main"]), open_dataset(paths["second"])
        val, test = split_by_sequence(main_ds, (0.4, 0.6), seed=args.seed)
        print(f"simulated in {time.perf_counter() - start:.0f} s; main: {len(val)} validation "
              f"+ {len(test)} test frames, second: {len(second_ds)} test frames")
        cal = PerceptionCalibrator(region_tiles(main_ds[0].grid().extent), progress=False)
        cal.fit(main_ds, val)
        families = default_families(main_ds[0].grid().extent, cal.n_timesteps_)
        # What cal.fit_roq(main_ds, val) does, keeping the samples to fit the guard on too.
        val_samples = collect_region_samples(cal, main_ds, val, families)
        cal.roq_ = ROQCalibration(cal.roq_undetected, cal.min_class_samples).fit(val_samples)
        guard = ROQCalibration(cal.roq_undetected, cal.min_class_samples,
                               guard=True).fit(val_samples).guard_
        print(f"fitted in {time.perf_counter() - start:.0f} s")
        results, roq_rows, uo_rows = {}, [], []
        for name, ds, frames in (("main (held-out drives)", main_ds, test),
                                 ("second (unseen scenes)", second_ds, None)):
            samples = collect_region_samples(cal, ds, frames, families)
            r, u, out = measure(cal, guard, samples, name, families)
            roq_rows += r
            uo_rows += u
            results[name] = out
    print(f"done in {time.perf_counter() - start:.0f} s\n")
    print("ROQ calibration (label: a ground-truth object disc meets the region), ECE 10 bins")
    print(format_table(["test set", "family", "t", "regions", "positives", "positive frames",
                        "frames for ~100", "occupied share", "uncal ECE",
                        "obj-cal ECE", "roq-cal ECE", "roq-cal + guard ECE",
                        "mean guard weight", "mean obj-cal", "mean roq-cal",
                        "mean roq-cal + guard"],
                       roq_rows, markdown=True))
    print("\nUndetected objects (label: a disc of an object no mask touches meets the region)")
    print(format_table(["test set", "family", "t", "positives", "regions", "positive share",
                        "uncal ECE", "obj-cal (paper map) ECE", "region-aware ECE",
                        "mean region-aware"], uo_rows, markdown=True))
    print("\nROQ map sources per family (t = 0..T-1):",
          json.dumps(cal.roq_.map_.source_))
    if args.json:
        args.json.write_text(json.dumps({"quick": args.quick, "results": results,
                                         "map_sources": cal.roq_.map_.source_}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
