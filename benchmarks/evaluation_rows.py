"""Row helpers of ``evaluation.py`` and its pixel-map and compiled-fit rows.

Loaded by ``evaluation.py`` (by path); see its docstring for how the rows are timed.
"""

from __future__ import annotations

import time

import numpy as np

from calperun_plan.validate import evaluate_logs
from perception.detect import detect_timesteps
from perception.grid import BEVGrid


def stats_line(name, samples_ms):
    s = np.asarray(samples_ms)
    return f"{name:<44} {np.median(s):>9.2f} {np.percentile(s, 90):>9.2f} {s.size:>6}"


def _relative(a, b) -> float:
    """Largest |a - b| relative to the largest |a| (0 when both are zero)."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    scale = float(np.max(np.abs(a))) if a.size else 0.0
    diff = float(np.max(np.abs(a - b))) if a.size else 0.0
    return diff / scale if scale > 0 else diff


def detection_difference(old, new) -> dict:
    """Largest relative differences between two lists (per timestep) of detection lists."""
    worst = {"mean": 0.0, "cov": 0.0, "presence": 0.0, "box": 0.0, "mask cells": 0}
    for per_old, per_new in zip(old, new, strict=True):
        if len(per_old) != len(per_new):
            raise AssertionError(f"{len(per_old)} detections before, {len(per_new)} now")
        for a, b in zip(per_old, per_new):
            worst["mean"] = max(worst["mean"], _relative(a.mean, b.mean))
            worst["cov"] = max(worst["cov"], _relative(a.cov, b.cov))
            worst["presence"] = max(worst["presence"], _relative(a.presence, b.presence))
            if a.extent is not None:
                fields = ("length", "width", "heading", "heading_sd")
                worst["box"] = max(worst["box"], _relative([getattr(a.extent, f) for f in fields],
                                                           [getattr(b.extent, f) for f in fields]))
            worst["mask cells"] = max(worst["mask cells"], int(np.count_nonzero(a.mask != b.mask)))
    return worst


def pixel_map_rows(frames, cal, clock, repeats=3):
    """The pixel map of a frame's grid: the previous ``np.interp`` + clip against
    ``PixelCalibrator.predict`` (its knot table), in turns; outputs compared bit for bit."""
    pixel = cal.pixel_
    times = {"old": [], "new": []}
    same = True
    for r in range(repeats):
        for i, f in enumerate(frames):
            order = ["old", "new"] if (r + i) % 2 == 0 else ["new", "old"]
            out = {}
            for name in order:
                t0 = clock()
                if name == "old":
                    out[name] = np.clip(np.interp(f.probs.astype(np.float64),
                                                  pixel.x_thresholds_, pixel.y_thresholds_),
                                        pixel.floor_, pixel.ceiling_)
                else:
                    out[name] = pixel.predict(f.probs)
                times[name].append((clock() - t0) * 1e3)
            same &= bool(np.array_equal(out["old"], out["new"]))
    print(stats_line(f"pixel map per frame {frames[0].probs.shape}, np.interp", times["old"]))
    print(stats_line("pixel map per frame, knot table", times["new"]))
    print(f"{'  speed-up (ratio of medians)':<44} "
          f"{np.median(times['old']) / np.median(times['new']):>9.2f}")
    print(f"  outputs {'identical' if same else 'DIFFER'} (bit for bit)")


def compiled_rows(frames, cal, plan_cal, clock, repeats=2):
    """Detection per frame (as :func:`detection_rows`) and ``evaluate_logs`` per frame with the
    mixture fit in numpy against the compiled kernel (numba), in turns; the largest
    differences. Skipped without numba."""
    from perception.compiled import use_compiled_fit

    if not use_compiled_fit(True):
        print("compiled mixture fit: numba is not installed, rows skipped")
        return
    settings = cal.detect_settings()
    settings.pop("footprint_radius")
    from perception import detect_numba

    fresh = not detect_numba._fit.signatures  # not yet compiled (or loaded) in this process
    t0 = time.perf_counter()
    detect_timesteps(frames[0].grid(), frames[0].centres, **settings)
    if fresh:
        print(f"compiled mixture fit: first call {time.perf_counter() - t0:.2f} s (compiling, "
              "or loading numba's on-disk cache)")
    times = {"det numpy": [], "det compiled": [], "logs numpy": [], "logs compiled": []}
    worst, worst_logs = {}, 0.0
    try:
        for r in range(repeats):
            for i, f in enumerate(frames):
                grids = [(BEVGrid(probs[[0, -1]], f.resolution, f.origin),
                          None if f.centres is None else f.centres[[0, -1]])
                         for probs in (f.probs, cal.calibrate_probs(f.probs))]
                order = ["numpy", "compiled"] if (r + i) % 2 == 0 else ["compiled", "numpy"]
                dets, reps = {}, {}
                for name in order:
                    use_compiled_fit(name == "compiled")
                    t0 = clock()
                    dets[name] = [detect_timesteps(g, h, **settings) for g, h in grids]
                    t1 = clock()
                    reps[name] = evaluate_logs([f], None, plan_cal, progress=False)
                    t2 = clock()
                    times[f"det {name}"].append((t1 - t0) * 1e3)
                    times[f"logs {name}"].append((t2 - t1) * 1e3)
                if r == 0:
                    for a, b in zip(dets["numpy"], dets["compiled"]):
                        for key, value in detection_difference(a, b).items():
                            worst[key] = max(worst.get(key, 0), value)
                    a, b = reps["numpy"], reps["compiled"]
                    for name, p in a.evaluation.predictions.items():
                        worst_logs = max(worst_logs, float(np.abs(
                            p - b.evaluation.predictions[name]).max()))
                    for kind in ("collided", "fallback", "claimed", "progress"):
                        for name, v in getattr(a.sweep, kind).items():
                            worst_logs = max(worst_logs, float(np.abs(
                                v.astype(float) - getattr(b.sweep, kind)[name]).max()))
    finally:
        use_compiled_fit(True)
    for what in ("det", "logs"):
        label = "detection per frame" if what == "det" else "evaluate_logs per frame"
        print(stats_line(f"{label}, numpy fit", times[f"{what} numpy"]))
        print(stats_line(f"{label}, compiled fit", times[f"{what} compiled"]))
        print(f"{'  speed-up (ratio of medians)':<44} "
              f"{np.median(times[f'{what} numpy']) / np.median(times[f'{what} compiled']):>9.2f}")
    print("  compiled against numpy: largest relative difference of a detection's mean "
          "{mean:.1e}, covariance {cov:.1e}, presence {presence:.1e}, box {box:.1e}; mask cells "
          "that differ: {mask cells}".format(**worst))
    print(f"  evaluate_logs: largest difference of any number {worst_logs:.2e}")
