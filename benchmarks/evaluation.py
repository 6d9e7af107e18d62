"""Per-frame cost of ``perception.evaluation`` (collect + summarise) and of ``evaluate_logs``.

Each is run side by side with the PREVIOUS implementation, copied below as the baseline
(``baseline_collect_statistics`` / ``baseline_summarise`` / ``baseline_evaluate_logs``), in one
process, on the same in-memory frames (reading the store is left out of both), on one thread,
old and new interleaved block by block so that load from other processes hits both alike:

* evaluation: the three methods at t = 0 and the last timestep, presence, location,
  undetected (box and tiles) and the pixel statistics of every frame; one block is
  ``collect_statistics`` + ``summarise`` over ``--block`` frames, and its time per frame is
  one sample;
* the pixel panels of the evaluation's figures: the reliability bins of both methods and both
  binnings, per evaluated timestep, from the same histogram;
* the labelling step (``label_timestep``, against its previous dense implementation, copied
  below) and the detection of the evaluated timesteps (one ``detect_objects`` call per
  timestep against one ``detect_timesteps`` call per grid), which the baselines above share
  with this implementation;
* detection per frame (both grids of a frame, raw and pixel-calibrated, at t = 0 and the
  last timestep, as the evaluation detects): the previous detection code (its EM before the
  restructuring, kept in ``baseline_detect.py`` next to this file) against the library's,
  with the largest differences of the detections (means, covariances, presences, boxes, masks);
* the evaluation (as in the first item) with the previous detection code patched in for the
  library's, against the library's, and the largest difference of any number they report;
* ``evaluate_logs``: select planner, default budgets, the three methods and the cost maps; one
  frame per call, each call one sample, against the implementation before the batched risk
  tables (also: both minus perceiving the frame, the part the change is about);
* the pixel map of a frame's grid: the previous ``np.interp`` + clip against
  ``PixelCalibrator.predict`` (its knot table), outputs compared bit for bit;
* with numba installed, detection per frame and ``evaluate_logs`` per frame with the mixture
  fit in numpy against the compiled kernel (``perception.detect_numba``), and the largest
  differences (``evaluation_rows.py``).

Medians and 90th percentiles over the samples, the ratio of the medians, and the largest
difference between the numbers both return. The "perception" rows time what neither
implementation can avoid and this module does not own: detecting the objects (and, for
``evaluate_logs``, perceiving with the three methods: detection of the raw and the
pixel-calibrated grid, the pixel map, obj-cal).

Frames: the simulator's default (ETH/UCY tracks, 200×200 cells, t = 0..4); ``--sparse`` spaces
the sidewalk scenes 4× further apart, for fewer pedestrians per frame.

Usage::

    python benchmarks/evaluation.py            # full run (a few minutes)
    python benchmarks/evaluation.py --quick    # a smoke run
    python benchmarks/evaluation.py --cpu-time # CPU instead of wall-clock time (shared machines)
    python benchmarks/evaluation.py --logs-only  # only evaluate_logs, the pixel map, the
                                                 # compiled fit (numba, when installed)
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
import tempfile  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402

import numpy as np  # noqa: E402

import perception  # noqa: E402
from calperun_plan.risk import BOUNDS  # noqa: E402
from calperun_plan.select import paper_candidates  # noqa: E402
from calperun_plan.validate import evaluate_logs, planning_calibrator  # noqa: E402
from perception.calibration import PerceptionCalibrator, region_tiles  # noqa: E402
from perception.calibration.bundle import AXES, METHODS, default_region  # noqa: E402
from perception.calibration.labels import label_timestep  # noqa: E402
from perception.calibration.pixel import PixelCounts  # noqa: E402
from perception.detect import detect_timesteps  # noqa: E402
from perception.evaluation import LOCATION_VARIANTS, collect_statistics, summarise  # noqa: E402
from perception.grid import BEVGrid  # noqa: E402
from perception.metrics import (  # noqa: E402
    auc,
    brier,
    ece,
    histogram_reliability_bins,
    max_calibration_deviation,
    miscalibration_area,
    nll,
    reliability_bins,
)
from perception.occupancy import footprint_groups  # noqa: E402
from perception.regions import RegionSet, as_region, cell_masks  # noqa: E402


def _load_sibling(name):
    """The module ``name``.py next to this file (loaded by path: this folder is not on
    sys.path, see above)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location(name, _HERE / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses and pickling look modules up by name
    spec.loader.exec_module(module)
    return module


def _load_baseline_detect():
    """The previous detection code, ``baseline_detect.py`` next to this file."""
    return _load_sibling("baseline_detect")


# The shared row helpers and the pixel-map and compiled-fit rows live in evaluation_rows.py.
_rows = _load_sibling("evaluation_rows")
stats_line, detection_difference = _rows.stats_line, _rows.detection_difference


# ------------------------------------------------------------------------------------------------
# Baseline: perception.evaluation as it was (perceive every timestep of both grids, label each
# family separately, pixel histogram by float sort, metrics through the validated functions).
def _append(store, key, *values):
    lists = store.setdefault(key, tuple([] for _ in values))
    for acc, v in zip(lists, values):
        acc.append(np.atleast_1d(np.asarray(v)))


def baseline_collect_statistics(dataset, frames, calibrator, region=None, *, tiles=True,
                                max_pixel_frames=400):
    box_region = as_region(default_region() if region is None else region, "region")
    indices = np.asarray(frames)
    settings = calibrator.detect_settings()
    stats = None
    families = {}
    pixel_every = 1
    if max_pixel_frames is not None:
        pixel_every = max(1, int(np.ceil(indices.size / max(int(max_pixel_frames), 1))))
    for k, i in enumerate(indices):
        frame = dataset[int(i)]
        if stats is None:
            last = frame.n_timesteps - 1
            stats = {"timesteps": (0,) if last == 0 else (0, last), "presence": {},
                     "location": {}, "undetected": {}, "n_frames": 0}
            stats["pixels"] = {t: PixelCounts() for t in stats["timesteps"]}
        grid = frame.grid()
        if not families:
            sets = {"box": RegionSet([box_region])}
            if tiles:
                sets["tiles"] = RegionSet(region_tiles(grid.extent))
            families = {name: (rs, cell_masks(grid, rs)) for name, rs in sets.items()}
        raw = perception.perceive(grid, frame.centres, dt=frame.dt, **settings)
        pw_grid = BEVGrid(calibrator.calibrate_probs(grid.probs), grid.resolution, grid.origin)
        pw = perception.perceive(pw_grid, frame.centres, dt=frame.dt, **settings)
        for t in stats["timesteps"]:
            if k % pixel_every == 0:
                stats["pixels"][t].add(frame.probs[t], frame.gt_occupancy[t])
            args = (frame.gt_occupancy[t], frame.gt_objects[t])
            lab = label_timestep(grid, t, raw.objects(t), *args)
            lab_pw = label_timestep(pw_grid, t, pw.objects(t), *args)
            tp, tp_pw = lab.present, lab_pw.present
            _append(stats["presence"], ("uncal", t), np.minimum(lab.presence_raw, 1.0), tp)
            _append(stats["presence"], ("pw-cal", t), np.minimum(lab_pw.presence_raw, 1.0),
                    tp_pw)
            _append(stats["presence"], ("obj-cal", t),
                    calibrator.calibrate_presence(lab.presence_raw, t), tp)
            loc = calibrator.location_[t]
            for axis, q, z, q_pw in ((AXES[0], lab.q_distance, lab.z_distance,
                                      lab_pw.q_distance),
                                     (AXES[1], lab.q_direction, lab.z_direction,
                                      lab_pw.q_direction)):
                _append(stats["location"], ("uncal", t, axis), q[tp])
                _append(stats["location"], ("pw-cal", t, axis), q_pw[tp_pw])
                _append(stats["location"], ("obj-cal", t, axis), loc[axis].predict(q[tp]))
                _append(stats["location"], ("obj-cal (Gaussian)", t, axis),
                        loc[axis].gaussian_cdf(z[tp]))
            for name, (rs, cells) in families.items():
                extra = (rs, calibrator.expected_size, cells)
                u = label_timestep(grid, t, raw.objects(t), *args, *extra)
                u_pw = label_timestep(pw_grid, t, pw.objects(t), *args, *extra)
                _append(stats["undetected"], (name, "uncal", t),
                        np.minimum(u.undetected_raw, 1.0), u.undetected, u.region_free)
                _append(stats["undetected"], (name, "pw-cal", t),
                        np.minimum(u_pw.undetected_raw, 1.0), u_pw.undetected, u_pw.region_free)
                _append(stats["undetected"], (name, "obj-cal", t),
                        calibrator.calibrate_undetected(u.undetected_raw, t), u.undetected,
                        u.region_free)
        stats["n_frames"] += 1
    for store in (stats["presence"], stats["location"], stats["undetected"]):
        for key, lists in store.items():
            arrays = tuple(np.concatenate(v) for v in lists)
            store[key] = arrays[0] if len(arrays) == 1 else arrays
    return stats


def _baseline_binary_metrics(p, y, n_bins):
    out = {"n": int(p.size), "positives": int(np.sum(y)),
           "mean_predicted": float(p.mean()) if p.size else float("nan"),
           "frequency": float(np.mean(y)) if p.size else float("nan")}
    if p.size == 0:
        return out
    out["ece_width"] = ece(p, y, n_bins, "width")
    out["ece_size"] = ece(p, y, n_bins, "size")
    out["nll"] = nll(p, y)
    out["brier"] = brier(p, y)
    if 0 < np.sum(y) < y.size:
        out["auc"] = auc(p, y)
    return out


def baseline_summarise(stats, calibrator, *, n_bins=10, pixel_bins=15):
    pixels = {}
    for t, counts in stats["pixels"].items():
        v, n, pos = counts.values, counts.counts, counts.positives
        freq = pos / n
        cal = calibrator.pixel_.predict(v)
        pixels[str(t)] = {
            "n_cells": float(n.sum()), "occupied": float(pos.sum()),
            "uncal": {"ece_width": ece(v, freq, pixel_bins, "width", n),
                      "ece_size": ece(v, freq, pixel_bins, "size", n), "nll": nll(v, freq, n),
                      "brier": brier(v, freq, n), "mean_predicted": float(np.dot(v, n) / n.sum())},
            "pw-cal": {"ece_width": ece(cal, freq, pixel_bins, "width", n),
                       "ece_size": ece(cal, freq, pixel_bins, "size", n),
                       "nll": nll(cal, freq, n), "brier": brier(cal, freq, n),
                       "mean_predicted": float(np.dot(cal, n) / n.sum())},
        }
    ts = stats["timesteps"]
    presence = {m: {str(t): _baseline_binary_metrics(*stats["presence"][(m, t)], n_bins)
                    for t in ts} for m in METHODS}
    location = {}
    for variant in LOCATION_VARIANTS:
        location[variant] = {}
        for t in ts:
            location[variant][str(t)] = {}
            for axis in AXES:
                q = stats["location"][(variant, t, axis)]
                location[variant][str(t)][axis] = (
                    {"n": int(q.size), "area": miscalibration_area(q),
                     "max_gap": max_calibration_deviation(q)} if q.size else {"n": 0})
    undetected = {}
    for family in sorted({key[0] for key in stats["undetected"]}):
        undetected[family] = {}
        for m in METHODS:
            undetected[family][m] = {}
            for t in ts:
                p, y, free = stats["undetected"][(family, m, t)]
                undetected[family][m][str(t)] = {
                    "all": _baseline_binary_metrics(p, y, n_bins),
                    "free": _baseline_binary_metrics(p[free], y[free], n_bins)}
    return {"pixels": pixels, "presence": presence, "location": location,
            "undetected": undetected}


# ------------------------------------------------------------------------------------------------
# Baseline: evaluate_logs as it was before the batched risk tables (each method's six tables as
# 15 separate ROQ calls, prefix sums of the undetected mass over the whole grid for each
# perception and timestep, select_index per budget, labels step by step), returning the arrays
# it recorded. The perceptions are made by the same library calls as this implementation's.
def _baseline_perceive_all(frame, methods, calibrator):
    out, raw = {}, None
    for method in methods:
        if method in ("uncal", "obj-cal"):
            if raw is None:
                raw = calibrator.perceive(frame, "uncal")
            out[method] = raw if method == "uncal" else calibrator.calibrate_perception(raw)
        else:
            out[method] = calibrator.perceive(frame, method)
    return out


def _baseline_labels(cs, gt_objects, gt_radii):
    """collision_labels as it was: one footprint array per call, one distance call per step."""
    import shapely

    poses = np.stack([t.poses for t in cs.trajectories])
    boxes = shapely.polygons(cs.footprint.corners(poses[:, 1:]))
    out = np.zeros(boxes.shape, dtype=bool)
    for k in range(1, cs.n_steps + 1):
        centres = np.asarray(gt_objects[k], dtype=float).reshape(-1, 2)
        radii = np.asarray(gt_radii[k], dtype=float).reshape(-1)
        if len(centres) == 0:
            continue
        d = shapely.distance(boxes[:, k - 1, None], shapely.points(centres)[None, :])
        out[:, k - 1] = np.any(d <= radii[None, :], axis=1)
    return out


class _BaselineQueries:
    """Perception.query as it was, one call per (regions, t): whole-grid prefix sums of the
    undetected mass, once per perception and timestep, and the overlap kernel per call."""

    def __init__(self, perc):
        self.perc, self.prefix = perc, {}

    def query(self, regions, t):
        from perception.calibration.apply import CalibratedUndetected
        from perception.occupancy import grouped_overlap, undetected_mass
        from perception.regions import cell_sums, prefix_sums

        per, und = self.perc, self.perc._undetected
        if t not in self.prefix:
            free = undetected_mass(und.grid, und.detections_per_timestep[t], t)
            self.prefix[t] = prefix_sums(free)
        raw = cell_sums(und.grid, None, regions, prefix=self.prefix[t]) / und.expected_size
        if isinstance(und, CalibratedUndetected):
            p_uo = und.calibrators[t].predict(np.minimum(raw, 1.0))
        else:
            p_uo = np.minimum(raw, 1.0)
        dets = per.objects(t)
        presence = np.array([d.presence_probability for d in dets], dtype=float)
        groups = footprint_groups(dets, per.footprint_radius) if dets else []
        overlap = (grouped_overlap(groups, len(presence), regions) if groups
                   else np.zeros((0, len(regions))))
        detected = 1.0 - np.prod(1.0 - presence[:, None] * overlap, axis=0)
        return p_uo, detected


def _baseline_tables(perc, cs):
    queries = _BaselineQueries(perc)
    und, det = queries.query(cs.union, 0)
    tables = {"union": 1.0 - (1.0 - und) * (1.0 - det)}
    per_step = np.stack([1.0 - (1.0 - u) * (1.0 - d) for u, d in
                         (queries.query(r, k) for k, r in enumerate(cs.steps, 1))], axis=1)
    tables["boole"] = np.minimum(per_step.sum(axis=1), 1.0)
    return tables


def baseline_evaluate_logs(frames, calibrator, budgets=(0.001, 0.01, 0.05, 0.1, 0.2),
                           methods=METHODS, bound="union"):
    from calperun_plan.select import objective_costs, select_index
    from perception.regions import cell_sums, prefix_sums

    cs = paper_candidates()
    progress_costs = objective_costs(cs.trajectories, "progress")
    progress_m = np.array([t.progress for t in cs.trajectories])
    n_f, n_b = len(frames), len(budgets)
    labels = np.zeros((n_f, len(cs)), dtype=bool)
    preds, sweep = {}, {}

    def record_rule(name, f, risk):
        arrays = sweep.setdefault(name, [np.zeros((n_b, n_f)) for _ in range(4)])
        for b, budget in enumerate(budgets):
            j, status = select_index(risk, progress_costs, budget, cs.braking_index)
            for a, v in zip(arrays, (labels[f, j], status == "fallback", risk[j],
                                     progress_m[j])):
                a[b, f] = v

    def predict(name, f, p):
        preds.setdefault(name, np.zeros((n_f, len(cs))))[f] = p

    for f, frame in enumerate(frames):
        labels[f] = _baseline_labels(cs, frame.gt_objects, frame.gt_radii).any(axis=1)
        perceptions = _baseline_perceive_all(frame, methods, calibrator)
        for method in methods:
            perc = perceptions[method]
            tables = _baseline_tables(perc, cs)
            for b_name in BOUNDS:
                predict(f"{method} ROQ {b_name}", f, tables[b_name])
            if method in ("uncal", "pw-cal"):
                sums = cell_sums(perc.grid, None, cs.union, prefix=prefix_sums(perc.grid.probs[0]))
                risk = np.minimum(sums, 1.0)
                predict(f"{method} cost map", f, risk)
                record_rule(f"{method} cost map", f, risk)
            record_rule(f"{method} ROQ", f, tables[bound])
    return preds, labels, sweep


# ------------------------------------------------------------------------------------------------
# Baseline of the labelling step: label_timestep as it was (owners on the whole grid, np.isin
# over it, the M×H×W region masks intersected whole). Timed against the library's, which the
# baselines above call too (so their ratios leave this step's gain out).
def baseline_label_timestep(grid, t, detections, occupied, centres, regions, expected_size,
                            region_cells):
    from scipy.stats import norm as normal

    from perception.calibration.labels import axis_frame, axis_sds
    from perception.occupancy import undetected_probability

    centres = np.asarray(centres, dtype=float).reshape(-1, 2)
    owner = np.full(occupied.shape, -1, dtype=np.int64)
    rows, cols = np.nonzero(occupied)
    if rows.size and len(centres):
        xy = grid.to_metric(np.stack([rows, cols], axis=1).astype(float))
        owner[rows, cols] = np.argmin(((xy[:, None] - centres[None]) ** 2).sum(-1), axis=1)
    k = len(detections)
    present, z = np.zeros(k, dtype=bool), np.full((k, 2), np.nan)
    touched = np.zeros(len(centres), dtype=bool)
    union = np.zeros(grid.shape, dtype=bool)
    for i, d in enumerate(detections):
        union |= d.mask
        hit = np.unique(owner[d.mask & occupied])
        hit = hit[hit >= 0]
        if hit.size == 0:
            continue
        present[i] = touched[hit] = True
        g = centres[hit[np.argmin(((centres[hit] - d.mean) ** 2).sum(axis=1))]]
        u, v = axis_frame(d.mean)
        sd_r, sd_t = axis_sds(d)
        z[i] = ((g - d.mean) @ u / sd_r, (g - d.mean) @ v / sd_t)
    q = normal.cdf(z)
    missed = occupied & np.isin(owner, np.flatnonzero(~touched))
    undetected = np.any(region_cells & missed[None], axis=(1, 2))
    free = ~np.any(region_cells & union[None], axis=(1, 2))
    raw = undetected_probability(grid, detections, regions, t, expected_size, clip=False)
    return present, q, z, undetected, free, raw


def component_rows(frames, cal, clock, repeats=5):
    """Labelling and detection of the evaluated timesteps: previous code against this, in
    turns, one sample per round (the whole set of frames); identical outputs asserted."""
    grid0 = frames[0].grid()
    regions = RegionSet([default_region()] + region_tiles(grid0.extent))
    cells = cell_masks(grid0, regions)
    settings = cal.detect_settings()
    settings.pop("footprint_radius")
    cases = []
    for f in frames:
        grid = BEVGrid(f.probs[[0, -1]], f.resolution, f.origin)
        heat = None if f.centres is None else f.centres[[0, -1]]
        dets = detect_timesteps(grid, heat, **settings)
        for j, t in enumerate((0, f.n_timesteps - 1)):
            cases.append((grid, j, dets[j], f.gt_occupancy[t], f.gt_objects[t]))
    times = {name: [] for name in ("label old", "label new", "detect old", "detect new")}
    for _ in range(repeats):
        t0 = clock()
        old = [baseline_label_timestep(g, j, d, o, c, regions, cal.expected_size, cells)
               for g, j, d, o, c in cases]
        t1 = clock()
        new = [label_timestep(g, j, d, o, c, regions, cal.expected_size, cells)
               for g, j, d, o, c in cases]
        t2 = clock()
        times["label old"].append((t1 - t0) / len(cases) * 1e3)
        times["label new"].append((t2 - t1) / len(cases) * 1e3)
        for f in frames:
            grid = BEVGrid(f.probs[[0, -1]], f.resolution, f.origin)
            heat = None if f.centres is None else f.centres[[0, -1]]
            t0 = clock()
            per_t = [perception.detect_objects(grid, j, heat, **settings) for j in range(2)]
            t1 = clock()
            both = detect_timesteps(grid, heat, **settings)
            t2 = clock()
            times["detect old"].append((t1 - t0) * 1e3)
            times["detect new"].append((t2 - t1) * 1e3)
            assert [len(a) for a in per_t] == [len(b) for b in both]
    for a, b in zip(old, new):
        np.testing.assert_array_equal(a[0], b.present)
        np.testing.assert_array_equal(a[1], np.stack([b.q_distance, b.q_direction], 1))
        np.testing.assert_array_equal(a[3], b.undetected)
        np.testing.assert_array_equal(a[4], b.region_free)
        np.testing.assert_array_equal(a[5], b.undetected_raw)
    print(stats_line("label_timestep (per call), previous", times["label old"]))
    print(stats_line("label_timestep (per call), this", times["label new"]))
    print(f"{'  speed-up (ratio of medians)':<44} "
          f"{np.median(times['label old']) / np.median(times['label new']):>9.2f}")
    print(stats_line("detection of t = 0, last (per grid), per t", times["detect old"]))
    print(stats_line("detection of t = 0, last (per grid), batched", times["detect new"]))
    print(f"{'  speed-up (ratio of medians)':<44} "
          f"{np.median(times['detect old']) / np.median(times['detect new']):>9.2f}")
    print("  labels identical to the previous code")


def detection_rows(frames, cal, clock, repeats=3):
    """Detection per frame, the previous code against the library's, in turns (one sample per
    frame and round, the order alternating); the largest differences of the detections."""
    baseline = _load_baseline_detect()
    settings = cal.detect_settings()
    settings.pop("footprint_radius")
    cases = []
    for f in frames:
        heat = None if f.centres is None else f.centres[[0, -1]]
        cases.append([(BEVGrid(probs[[0, -1]], f.resolution, f.origin), heat)
                      for probs in (f.probs, cal.calibrate_probs(f.probs))])
    times = {"old": [], "new": []}
    worst = {}
    for r in range(repeats):
        for i, grids in enumerate(cases):
            order = (("old", baseline.detect_timesteps), ("new", detect_timesteps))
            if (r + i) % 2:
                order = order[::-1]
            out = {}
            for name, detect in order:
                t0 = clock()
                out[name] = [detect(g, h, **settings) for g, h in grids]
                times[name].append((clock() - t0) * 1e3)
            if r == 0:
                for a, b in zip(out["old"], out["new"]):
                    for key, value in detection_difference(a, b).items():
                        worst[key] = max(worst.get(key, 0), value)
    print(stats_line("detection per frame, previous", times["old"]))
    print(stats_line("detection per frame, this", times["new"]))
    print(f"{'  speed-up (ratio of medians)':<44} "
          f"{np.median(times['old']) / np.median(times['new']):>9.2f}")
    print(f"{'  speed-up (ratio of p90s)':<44} "
          f"{np.percentile(times['old'], 90) / np.percentile(times['new'], 90):>9.2f}")
    print("  largest relative difference of a detection's mean {mean:.1e}, covariance {cov:.1e}, "
          "presence {presence:.1e}, box {box:.1e}; mask cells that differ: {mask cells}"
          .format(**worst))


def evaluation_detection_rows(frames, cal, clock, block):
    """``collect_statistics`` + ``summarise`` with the previous detection code (patched in
    for the library's) against this, in turns per block of frames (the order alternating); the
    largest difference of any number the two metric trees hold (pixel statistics included:
    they do not depend on detection)."""
    import perception.evaluation as evaluation

    baseline = _load_baseline_detect()
    library_detect = evaluation._detect
    times = {"previous": [], "this": []}
    worst = (0.0, "")
    for b, start in enumerate(range(0, len(frames) - block + 1, block)):
        part = frames[start:start + block]
        idx = np.arange(len(part))
        order = ["previous", "this"] if b % 2 == 0 else ["this", "previous"]
        out = {}
        for name in order:
            evaluation._detect = (library_detect if name == "this" else
                                  lambda grid, heat, settings: baseline.detect_timesteps(
                                      grid, heat, **settings))
            try:
                t0 = clock()
                out[name] = summarise(collect_statistics(part, idx, cal, max_pixel_frames=None,
                                                         progress=False), cal)
                times[name].append((clock() - t0) / len(part) * 1e3)
            finally:
                evaluation._detect = library_detect
        worst = max(worst, largest_difference(out["this"], out["previous"]))
    print(stats_line("evaluate statistics, previous detection", times["previous"]))
    print(stats_line("evaluate statistics, this detection", times["this"]))
    print(f"{'  speed-up (ratio of medians)':<44} "
          f"{np.median(times['previous']) / np.median(times['this']):>9.2f}")
    print(f"  largest difference of any number: {worst[0]:.2e} ({worst[1] or '-'})")


# ------------------------------------------------------------------------------------------------
def evaluate_logs_rows(frames, plan_cal, clock, repeats=1):
    """``evaluate_logs`` one frame per call against :func:`baseline_evaluate_logs`, in turns
    frame by frame, and what neither can avoid: perceiving the frame with the three methods
    (detection of the raw and the pixel-calibrated grid, the pixel map, obj-cal). Every number
    both return is compared."""
    old_ms, new_ms, floor_ms = [], [], []
    worst = 0.0
    for _ in range(repeats):
        for frame in frames:
            t0 = clock()
            preds, labels, sweep = baseline_evaluate_logs([frame], plan_cal)
            t1 = clock()
            rep = evaluate_logs([frame], None, plan_cal, progress=False)
            t2 = clock()
            _baseline_perceive_all(frame, METHODS, plan_cal)
            t3 = clock()
            old_ms.append((t1 - t0) * 1e3)
            new_ms.append((t2 - t1) * 1e3)
            floor_ms.append((t3 - t2) * 1e3)
            assert np.array_equal(labels, rep.evaluation.labels)
            for name, p in preds.items():
                worst = max(worst, float(np.abs(p - rep.evaluation.predictions[name]).max()))
            for name, arrays in sweep.items():
                for kind, a in zip(("collided", "fallback", "claimed", "progress"), arrays):
                    b = getattr(rep.sweep, kind)[name].astype(float)
                    worst = max(worst, float(np.abs(a - b).max()))
    old, new, floor = (np.asarray(v) for v in (old_ms, new_ms, floor_ms))
    print(stats_line("evaluate_logs, previous implementation", old))
    print(stats_line("evaluate_logs, this implementation", new))
    print(stats_line("  of which perceiving 3 methods (not this module)", floor))
    print(stats_line("  previous minus perceiving", old - floor))
    print(stats_line("  this minus perceiving", new - floor))
    print(f"{'  speed-up (ratio of medians)':<44} {np.median(old) / np.median(new):>9.2f}")
    print(f"{'  speed-up outside perceiving':<44} "
          f"{np.median(old - floor) / np.median(new - floor):>9.2f}")
    print(f"  largest difference of any number: {worst:.2e}")
    return old, new, floor


# ------------------------------------------------------------------------------------------------
def _numbers(tree, prefix=""):
    """Flatten nested dicts to {path: number}."""
    out = {}
    for k, v in tree.items():
        path = f"{prefix}/{k}"
        if isinstance(v, dict):
            out.update(_numbers(v, path))
        elif isinstance(v, int | float) and not isinstance(v, bool):
            out[path] = float(v)
    return out


def largest_difference(new: dict, old: dict) -> tuple[float, str]:
    """Largest |new - old| over the numbers both metric trees hold, and where."""
    a, b = _numbers(new), _numbers(old)
    worst, where = 0.0, ""
    for key in sorted(set(a) & set(b)):
        x, y = a[key], b[key]
        if np.isnan(x) and np.isnan(y) or x == y:
            continue
        d = abs(x - y)
        if d > worst:
            worst, where = d, key
    return worst, where


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="few frames, for a smoke run")
    ap.add_argument("--frames", type=int, default=None,
                    help="test frames per benchmark (default 80, 12 with --quick)")
    ap.add_argument("--block", type=int, default=8,
                    help="frames per evaluation sample (default 8)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--sparse", action="store_true",
                    help="sidewalk scenes 4x further apart than the simulator's default (fewer "
                         "pedestrians per frame, so cheaper detection)")
    ap.add_argument("--cpu-time", action="store_true",
                    help="time with the process's CPU clock instead of the wall clock (steadier "
                         "on a machine shared with other work)")
    ap.add_argument("--logs-only", action="store_true",
                    help="only the evaluate_logs, pixel map and compiled-fit rows")
    args = ap.parse_args(argv)
    clock = time.process_time if args.cpu_time else time.perf_counter
    n_test = args.frames or (12 if args.quick else 80)
    block = min(args.block, n_test)
    from perception.io import open_dataset, split_by_sequence
    from perception.scenes import SimulatorSettings, simulate_dataset

    with tempfile.TemporaryDirectory() as tmp, warnings.catch_warnings():
        warnings.simplefilter("ignore")  # pooled fallbacks of small fits
        n_sim = 60 if args.quick else 240
        sim = SimulatorSettings(sidewalk_spacing=(120.0, 320.0)) if args.sparse else None
        ds = open_dataset(simulate_dataset(Path(tmp) / "ds", n_sim, seed=args.seed,
                                           settings=sim))
        fit, test = split_by_sequence(ds, (0.3, 0.7), seed=args.seed)
        cal = PerceptionCalibrator(region_tiles(ds[0].grid().extent), progress=False)
        cal.fit(ds, fit)
        plan_cal = planning_calibrator(paper_candidates(), ds[0].grid().extent,
                                       progress=False).fit(ds, fit)
        frames = [ds[int(i)] for i in test[:n_test]]
    objects = np.mean([len(f.gt_objects[0]) for f in frames])
    print(f"{len(frames)} test frames of {frames[0].probs.shape} (simulator "
          f"{'defaults, sidewalks 4x sparser' if args.sparse else 'defaults'}; {objects:.1f} "
          "pedestrians per frame), "
          f"calibrations fitted on {len(fit)} others; one thread; "
          f"{'CPU' if args.cpu_time else 'wall-clock'} times in ms per frame\n")
    print(f"{'':<44} {'median':>9} {'p90':>9} {'n':>6}")
    if args.logs_only:
        evaluate_logs_rows(frames, plan_cal, clock)
        _rows.pixel_map_rows(frames, plan_cal, clock)
        _rows.compiled_rows(frames, cal, plan_cal, clock)
        return 0

    # -- perception.evaluation: blocks of frames, old and new interleaved.
    old_ms, new_ms, floor_ms = [], [], []
    worst = (0.0, "")
    settings = cal.detect_settings()
    settings.pop("footprint_radius")
    for start in range(0, len(frames) - block + 1, block):
        part = frames[start:start + block]
        idx = np.arange(len(part))
        t0 = clock()
        old = baseline_summarise(baseline_collect_statistics(part, idx, cal,
                                                             max_pixel_frames=None), cal)
        t1 = clock()
        new = summarise(collect_statistics(part, idx, cal, max_pixel_frames=None,
                                           progress=False), cal)
        t2 = clock()
        for frame in part:  # what neither can avoid: detection at t = 0 and the last
            for probs in (frame.probs, cal.calibrate_probs(frame.probs)):
                grid = BEVGrid(probs[[0, -1]], frame.resolution, frame.origin)
                heat = None if frame.centres is None else frame.centres[[0, -1]]
                for j in range(2):
                    perception.detect_objects(grid, j, heat, **settings)
        t3 = clock()
        old_ms.append((t1 - t0) / len(part) * 1e3)
        new_ms.append((t2 - t1) / len(part) * 1e3)
        floor_ms.append((t3 - t2) / len(part) * 1e3)
        # Pixel Brier scores moved on purpose (per cell now); compare everything else.
        diff = largest_difference({k: v for k, v in new.items() if k != "pixels"},
                                  {k: v for k, v in old.items() if k != "pixels"})
        px = {t: {m: {k: v for k, v in r.items() if k != "brier"} for m, r in d.items()
                  if isinstance(r, dict)} for t, d in new["pixels"].items()}
        px_old = {t: {m: {k: v for k, v in r.items() if k != "brier"} for m, r in d.items()
                      if isinstance(r, dict)} for t, d in old["pixels"].items()}
        diff = max(diff, largest_difference(px, px_old))
        worst = max(worst, diff)
    print(stats_line("evaluate statistics, previous implementation", old_ms))
    print(stats_line("evaluate statistics, this implementation", new_ms))
    print(stats_line("  of which detection (not this module)", floor_ms))
    print(f"{'  speed-up (ratio of medians)':<44} {np.median(old_ms) / np.median(new_ms):>9.2f}")
    print(f"  largest difference of any other number: {worst[0]:.2e} ({worst[1] or '-'})")
    print("  pixel Brier scores differ on purpose: per cell now, per distinct value before")
    evaluation_detection_rows(frames, cal, clock, block)

    # -- the labelling and detection steps, previous code against this (in this process).
    component_rows(frames, cal, clock)
    detection_rows(frames, cal, clock)

    # -- the pixel panels of the figures: binning millions of cells (the drawing itself is a
    # fixed cost per figure, the same for both).
    old_ms, new_ms = [], []
    worst = 0.0
    for start in range(0, len(frames) - block + 1, block):
        part = frames[start:start + block]
        stats = collect_statistics(part, np.arange(len(part)), cal, max_pixel_frames=None,
                                   progress=False)
        for counts in stats.pixels.values():
            v, n, pos = counts.values, counts.counts, counts.positives
            t0 = clock()
            cal_v = cal.pixel_.predict(v)
            old = [reliability_bins(p, pos / n, 15, s, n) for p in (v, cal_v)
                   for s in ("width", "size")]
            t1 = clock()
            cal_v = cal.pixel_.predict(v)
            new = [histogram_reliability_bins(p, n, pos, 15, s) for p in (v, cal_v)
                   for s in ("width", "size")]
            t2 = clock()
            old_ms.append((t1 - t0) / len(part) * 1e3)
            new_ms.append((t2 - t1) / len(part) * 1e3)
            for a, b in zip(old, new):
                keep = a.nonempty
                worst = max(worst, float(np.abs(a.mean_predicted[keep]
                                                - b.mean_predicted[keep]).max()),
                            float(np.abs(a.frequency[keep] - b.frequency[keep]).max()),
                            abs(a.ece - b.ece))
    print(stats_line("pixel figure bins (per timestep), previous", old_ms))
    print(stats_line("pixel figure bins (per timestep), this", new_ms))
    print(f"{'  speed-up (ratio of medians)':<44} {np.median(old_ms) / np.median(new_ms):>9.2f}")
    print(f"  largest difference of a bin mean, frequency or ECE: {worst:.2e}")

    # -- evaluate_logs: one frame per call.
    evaluate_logs_rows(frames, plan_cal, clock)
    _rows.pixel_map_rows(frames, plan_cal, clock)
    _rows.compiled_rows(frames, cal, plan_cal, clock)
    return 0


if __name__ == "__main__":
    sys.exit(main())
