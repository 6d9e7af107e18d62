"""Cost of the obj-cal step, ``PerceptionCalibrator.calibrate_perception``, per frame.

The new path calibrates each timestep's detections in one vectorised pass (one call of the
presence map, the axis frames and covariance rescaling as array operations); the baseline is
the previous one, a ``calibrate_detection`` call per detection (two scalar map calls and a
validated Detection each), kept below as ``baseline_calibrate_perception``. Both run in one
process on the same raw Perceptions (detection is left out of both), on one thread,
interleaved repeat by repeat so that load from other processes hits both alike. Reported:
medians over the repeats of the time for all frames, their ratio, and the largest difference
between the two paths' numbers.

Frames: the simulator's default (ETH/UCY tracks, 200×200 cells, t = 0..4).

Usage::

    python benchmarks/calibration_apply.py             # 20 test frames, 15 repeats
    python benchmarks/calibration_apply.py --cpu-time  # CPU instead of wall-clock time
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

# Run as a script, this file's folder comes first on sys.path and the sibling perception.py
# would shadow the `perception` package; drop it.
_HERE = Path(__file__).resolve().parent
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != _HERE]

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402

import numpy as np  # noqa: E402

from perception import Perception  # noqa: E402
from perception.calibration import PerceptionCalibrator, region_tiles  # noqa: E402
from perception.calibration.apply import CalibratedUndetected  # noqa: E402
from perception.scenes import simulate_frames  # noqa: E402


def baseline_calibrate_perception(cal: PerceptionCalibrator, raw: Perception) -> Perception:
    """The obj-cal step as it was: one ``calibrate_detection`` call per detection."""
    per_t = [raw.objects(t) for t in range(raw.n_timesteps)]
    calibrated = [[cal.calibrate_detection(d) for d in dets] for dets in per_t]
    undetected = CalibratedUndetected(raw.grid, per_t, cal.expected_size, cal.undetected_)
    return Perception(calibrated, undetected, dt=raw.dt, footprint_radius=cal.footprint_radius_,
                      grid=raw.grid, object_class=raw.object_class)


def largest_difference(a: Perception, b: Perception) -> float:
    worst = 0.0
    for t in range(a.n_timesteps):
        for da, db in zip(a.objects(t), b.objects(t), strict=True):
            worst = max(worst, float(np.max(np.abs(da.mean - db.mean))),
                        float(np.max(np.abs(da.cov - db.cov))), abs(da.presence - db.presence))
    return worst


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=20, help="test frames (default 20)")
    parser.add_argument("--repeats", type=int, default=15, help="repeats (default 15)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--cpu-time", action="store_true",
                        help="time with the process's CPU clock instead of the wall clock")
    args = parser.parse_args(argv)
    clock = time.process_time if args.cpu_time else time.perf_counter

    frames = list(simulate_frames(20 + args.frames, seed=args.seed))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # pooled fallbacks of a small fit
        cal = PerceptionCalibrator(region_tiles(frames[0].grid().extent), progress=False)
        cal.fit(frames, np.arange(20))
    raws = [cal.perceive(f, "uncal") for f in frames[20:]]
    n_det = sum(len(r.objects(t)) for r in raws for t in range(r.n_timesteps))

    old, new = [], []
    for _ in range(args.repeats):
        t0 = clock()
        base = [baseline_calibrate_perception(cal, r) for r in raws]
        t1 = clock()
        fast = [cal.calibrate_perception(r) for r in raws]
        t2 = clock()
        old.append(t1 - t0)
        new.append(t2 - t1)
    diff = max(largest_difference(a, b) for a, b in zip(base, fast))
    unit = "CPU" if args.cpu_time else "wall-clock"
    print(f"{len(raws)} frames, {n_det} detections over t = 0..{raws[0].n_timesteps - 1}, "
          f"{args.repeats} repeats, {unit} ms for all frames (median)")
    print(f"  per detection (baseline) {1e3 * np.median(old):9.2f}")
    print(f"  per timestep (vectorised) {1e3 * np.median(new):8.2f}")
    print(f"  ratio baseline / new      {np.median(old) / np.median(new):8.2f}x")
    print(f"  largest difference        {diff:.2e}")


if __name__ == "__main__":
    main()
