"""The paper's comparison of uncalibrated, pixel-wise and object-wise calibrated perception.

:func:`evaluate` splits a logged dataset by sequence, fits a
:class:`~perception.calibration.PerceptionCalibrator` on the validation part only, and judges the
three methods on the test part:

* pixels: ECE, NLL and Brier score of cell probabilities before and after pixel-wise
  calibration (at t = 0 and the last timestep; one isotonic map is fitted on the cells of every
  timestep), from an exact histogram of the cells (:class:`perception.metrics.BinaryHistogram`);
* presence: ECE of uncal / pw-cal / obj-cal presence at t = 0 and the last timestep;
* location: regression calibration (miscalibration area, largest gap to the diagonal) of the
  distance and direction axes, for the raw Gaussians, the pixel-calibrated ones, the full
  quantile remapping and its Gaussian summary;
* undetected objects: ECE of p_uo in the paper's 10×20 m region ahead of the ego (all test
  frames, and the frames where no detection mask meets the region).

It writes ``report.md`` (the tables), ``metrics.json`` (every number, versioned), the figures
as PNG and the fitted ``calibration.json`` into an output folder. Computing
(:func:`collect_statistics`, :func:`summarise`) is separate from drawing (:func:`make_figures`).

With a ``distributed.Client`` (``client=``), the test frames are evaluated as Dask tasks
(:func:`perception.parallel.map_frames`): each returns one frame's compact statistics, and they
are merged in frame order, so every number equals the serial run's for any number of workers
and chunk size. Without a client nothing of Dask is imported.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass, field, replace
from functools import partial
from pathlib import Path

import numpy as np

from perception.atomic import atomic_write_text, save_figure, write_json
from perception.calibration.bundle import (
    AXES,
    METHODS,
    PerceptionCalibrator,
    default_region,
    region_tiles,
)
from perception.calibration.labels import label_timestep
from perception.detect import detect_timesteps
from perception.grid import BEVGrid
from perception.io import Dataset, Frame, split_by_sequence
from perception.metrics import (
    BinaryHistogram,
    auc,
    brier,
    ece,
    histogram_metrics,
    histogram_reliability_bins,
    max_calibration_deviation,
    miscalibration_area,
    nll,
)
from perception.parallel import map_frames
from perception.progress import progress_bar
from perception.regions import RegionSet, as_region, cell_masks_on
from perception.roq_reliability import roq_evaluation, roq_tables
from perception.tables import format_table
from perception.validation import check_fitted, frame_indices, integer, real_number

#: Name and version of ``metrics.json``.
METRICS_FORMAT = "calperun-evaluation"
#: 2: the pixel Brier score is that of the cells (version 1 scored the per-value frequencies).
METRICS_VERSION = 2
#: Location variants: raw Gaussians of uncal / pw-cal detections, the full quantile remapping
#: and its Gaussian summary (what the ROQ integrates).
LOCATION_VARIANTS = ("uncal", "pw-cal", "obj-cal", "obj-cal (Gaussian)")


@dataclass
class TestStatistics:
    """Everything measured on the test frames, per method and timestep.

    Attributes
    ----------
    timesteps : tuple of int
        The evaluated timesteps (t = 0 and the last).
    pixels : dict t -> BinaryHistogram
        Exact histogram of raw test cell probabilities with their occupancy
        (``values``, ``counts``, ``positives``).
    presence : dict (method, t) -> (p, y)
    location : dict (variant, t, axis) -> q
        CDF values of the matched ground-truth centre.
    undetected : dict (family, method, t) -> (p, y, free)
        p_uo of each region of the family ("box": the evaluation region; "tiles": its copies
        tiling the grid), its label, and whether the region met no detection mask.
    n_frames : int
    pixel_frames : int
        Test frames whose cells entered ``pixels``.
    """

    timesteps: tuple[int, ...]
    pixels: dict = field(default_factory=dict)
    presence: dict = field(default_factory=dict)
    location: dict = field(default_factory=dict)
    undetected: dict = field(default_factory=dict)
    n_frames: int = 0
    pixel_frames: int = 0


def check_dataset(dataset, name: str = "dataset"):
    """Check that ``dataset`` is a logged dataset or a sequence of frames.

    Accepts a :class:`perception.io.Dataset` or any non-empty sequence (``len`` and integer
    indexing) whose items are :class:`perception.io.Frame` (the first is checked here, every
    other one by :func:`check_frame` where it is read).

    Raises
    ------
    TypeError
        Naming ``name`` for None, a string, a mapping or a sequence of something else (e.g.
        frame indices passed where the frames belong).
    ValueError
        For an empty dataset.
    """

    if isinstance(dataset, Dataset):
        if len(dataset) == 0:
            raise ValueError(f"{name} holds no frames")
        return dataset
    if (dataset is None or isinstance(dataset, str | bytes | dict)
            or not hasattr(dataset, "__len__") or not hasattr(dataset, "__getitem__")):
        raise TypeError(f"{name} must be a Dataset or a sequence of Frame, got "
                        f"{type(dataset).__name__}")
    if len(dataset) == 0:
        raise ValueError(f"{name} holds no frames")
    check_frame(dataset[0], name)
    return dataset


def check_store(dataset, client, name: str = "dataset"):
    """With a ``client``, ``dataset`` must be a store on disk that workers can open by path."""

    if client is not None and not isinstance(dataset, Dataset):
        raise TypeError(f"{name} must be a Dataset (perception.io.open_dataset) to run on a "
                        f"Dask client, got {type(dataset).__name__}")
    return dataset


def check_frame(frame, name: str = "dataset"):
    """``frame`` if it is a :class:`perception.io.Frame`, else a TypeError naming ``name``."""

    if not isinstance(frame, Frame):
        raise TypeError(f"{name} must be a Dataset or a sequence of Frame, got an item of type "
                        f"{type(frame).__name__}")
    return frame


def _check_calibrator(calibrator) -> PerceptionCalibrator:
    if not isinstance(calibrator, PerceptionCalibrator):
        raise TypeError("calibrator must be a PerceptionCalibrator, got "
                        f"{type(calibrator).__name__}")
    return calibrator


def _detect(grid: BEVGrid, heat, settings) -> list:
    """The detections :func:`perception.perceive` makes at every timestep of ``grid``."""
    return detect_timesteps(grid, heat, **settings)


@dataclass(frozen=True)
class _TestJob:
    """What every test frame is evaluated with; small and picklable, sent with each task.

    ``cells_key`` is the grid geometry of the first test frame (shape, resolution, origin): the
    region masks are computed on it once per process (:func:`_region_cells`), as the serial
    loop computes them once on the first frame.
    """

    calibrator: PerceptionCalibrator
    settings: dict
    timesteps: tuple[int, ...]
    regions: RegionSet
    families: dict
    cells_key: tuple
    pixel_frames: frozenset = frozenset()


# The region masks of the job last used in this process (one entry: a run uses one job).
_CELLS: dict = {}


def _region_cells(job: _TestJob) -> np.ndarray:
    # The same job object asks once per frame: skip writing 51 regions' WKB for the key.
    last = _CELLS.get("job")
    if last is not None and last[0]() is job:
        return last[1]
    cells = cell_masks_on(job.cells_key, job.regions)
    _CELLS["job"] = (weakref.ref(job), cells)
    return cells


def _frame_statistics(job: _TestJob, frame, i: int, pixels: bool) -> dict:
    """One test frame's statistics: per key of each store, a tuple of 1-D arrays to append.

    ``pixels``: also return this frame's cells as one BinaryHistogram per timestep (else None).
    The arrays are the frame's detections and regions, never its grids.
    """
    check_frame(frame)
    ts = job.timesteps
    if frame.n_timesteps - 1 != ts[-1]:
        raise ValueError(f"frame {i} has {frame.n_timesteps} timesteps, the first "
                         f"test frame {ts[-1] + 1}")
    calibrator, settings = job.calibrator, job.settings
    cells = _region_cells(job)
    out = {"presence": {}, "location": {}, "undetected": {}, "pixels": None}
    # Detection is per timestep: a grid of the evaluated timesteps only spares detecting
    # (and validating) the others.
    grid = BEVGrid(frame.probs[list(ts)], frame.resolution, frame.origin)
    heat = None if frame.centres is None else frame.centres[list(ts)]
    raw = _detect(grid, heat, settings)
    pw_grid = BEVGrid(calibrator.calibrate_probs(grid.probs), grid.resolution, grid.origin)
    pw = _detect(pw_grid, heat, settings)
    if pixels:
        out["pixels"] = {}
    presence, location, undetected = out["presence"], out["location"], out["undetected"]
    for j, t in enumerate(ts):
        if pixels:
            out["pixels"][t] = hist = BinaryHistogram()
            hist.add(frame.probs[t], frame.gt_occupancy[t])
        args = (frame.gt_occupancy[t], frame.gt_objects[t], job.regions,
                calibrator.expected_size, cells)
        lab = label_timestep(grid, j, raw[j], *args)
        lab_pw = label_timestep(pw_grid, j, pw[j], *args)
        tp, tp_pw = lab.present, lab_pw.present
        presence[("uncal", t)] = (np.minimum(lab.presence_raw, 1.0), tp)
        presence[("pw-cal", t)] = (np.minimum(lab_pw.presence_raw, 1.0), tp_pw)
        presence[("obj-cal", t)] = (calibrator.calibrate_presence(lab.presence_raw, t), tp)
        loc = calibrator.location_[t]
        for axis, q, z, q_pw in ((AXES[0], lab.q_distance, lab.z_distance, lab_pw.q_distance),
                                 (AXES[1], lab.q_direction, lab.z_direction,
                                  lab_pw.q_direction)):
            location[("uncal", t, axis)] = (q[tp],)
            location[("pw-cal", t, axis)] = (q_pw[tp_pw],)
            location[("obj-cal", t, axis)] = (loc[axis].predict(q[tp]),)
            location[("obj-cal (Gaussian)", t, axis)] = (loc[axis].gaussian_cdf(z[tp]),)
        for name, part in job.families.items():
            raw_u, raw_pw = lab.undetected_raw[part], lab_pw.undetected_raw[part]
            undetected[(name, "uncal", t)] = (np.minimum(raw_u, 1.0), lab.undetected[part],
                                              lab.region_free[part])
            undetected[(name, "pw-cal", t)] = (np.minimum(raw_pw, 1.0), lab_pw.undetected[part],
                                               lab_pw.region_free[part])
            undetected[(name, "obj-cal", t)] = (calibrator.calibrate_undetected(raw_u, t),
                                                lab.undetected[part], lab.region_free[part])
    for store in (presence, location, undetected):
        for key, values in store.items():
            store[key] = tuple(np.atleast_1d(np.asarray(v)) for v in values)
    return out


def _test_frame_task(job: _TestJob, dataset, i: int) -> dict:
    """The Dask task body of :func:`collect_statistics`: frame ``i`` of the store."""
    return _frame_statistics(job, dataset[i], i, i in job.pixel_frames)


def collect_statistics(dataset, frames, calibrator: PerceptionCalibrator, region=None, *,
                       tiles: bool = True, max_pixel_frames: int | None = 400,
                       progress: bool = True, client=None,
                       chunk_size: int | None = None) -> TestStatistics:
    """Run the three methods on test frames and gather predictions with their labels.

    Each method's detections are made once per frame and evaluated timestep (``obj-cal``
    calibrates the ``uncal`` ones) and labelled once, against the evaluation region and the
    tiles together; presence, location and undetected statistics all come from that labelling.

    Parameters
    ----------
    dataset : Dataset or sequence of Frame
        With a ``client``, a Dataset (its store is opened by path on the workers).
    frames : array_like of int or None
        Test frame positions (never the frames the calibrator was fitted on); None: all.
    calibrator : PerceptionCalibrator
        Fitted.
    region : shapely geometry, optional
        Region of the undetected-object evaluation. Default: the paper's 10×20 m box ahead.
    tiles : bool, default=True
        Also evaluate undetected objects on every copy of the 10×20 m box tiling the grid
        (:func:`perception.calibration.region_tiles`): many more regions, so many more
        missed objects to judge the calibration by.
    max_pixel_frames : int or None, default=400
        Pixel metrics use at most this many test frames, evenly spaced (every test frame when
        None); each adds 2 × H × W cells to an exact histogram.
    progress : bool, default=True
    client : distributed.Client, optional
        Evaluate the frames as tasks on this cluster (:func:`perception.parallel.map_frames`);
        the statistics are merged in frame order, so they equal the serial run's exactly for
        any number of workers and chunk size. None (default): serially in this process.
    chunk_size : int, optional
        Frames per task with a client (default: about four tasks per worker).

    Returns
    -------
    TestStatistics

    Raises
    ------
    perception.parallel.FrameTaskError
        With a client, when a frame fails (it names the frame and the error).
    """
    dataset = check_store(check_dataset(dataset), client)
    _check_calibrator(calibrator)
    check_fitted(calibrator, "pixel_")
    box_region = as_region(default_region() if region is None else region, "region")
    indices = frame_indices(frames, len(dataset))
    if indices.size == 0:
        raise ValueError("frames must hold at least one frame index")
    if max_pixel_frames is not None:
        max_pixel_frames = integer(max_pixel_frames, "max_pixel_frames", minimum=1)
    settings = calibrator.detect_settings()
    settings.pop("footprint_radius")  # a Perception setting, not a detection one
    pixel_every = 1
    if max_pixel_frames is not None:
        pixel_every = max(1, int(np.ceil(indices.size / max_pixel_frames)))
    pixel_positions = np.arange(indices.size) % pixel_every == 0
    # The first test frame fixes the timesteps and the regions (as the loop always did).
    first = check_frame(dataset[int(indices[0])])
    last = first.n_timesteps - 1
    timesteps = (0,) if last == 0 else (0, last)
    geoms = [box_region]
    families = {"box": slice(0, 1)}
    if tiles:
        geoms += region_tiles(first.grid().extent)
        families["tiles"] = slice(1, len(geoms))
    job = _TestJob(calibrator, settings, timesteps, RegionSet(geoms), families,
                   (first.shape, first.resolution, tuple(np.asarray(first.origin).tolist())))
    if client is None:
        per_frame = (_frame_statistics(job, dataset[int(i)], int(i), bool(pixel_positions[k]))
                     for k, i in enumerate(progress_bar(indices, desc="test frames",
                                                        enabled=progress, leave=False)))
    else:
        store_indices = np.asarray(dataset.indices)[indices]
        job = replace(job, pixel_frames=frozenset(store_indices[pixel_positions].tolist()))
        per_frame = map_frames(partial(_test_frame_task, job), dataset, indices, client=client,
                               chunk_size=chunk_size, progress=progress, desc="test frames")
    return _merge_statistics(job.timesteps, per_frame, pixel_positions)


def _merge_statistics(timesteps, per_frame, pixel_positions) -> TestStatistics:
    """Concatenate per-frame statistics in frame order (exactly what one loop would build)."""
    stats = TestStatistics(timesteps=timesteps)
    stats.pixels = {t: BinaryHistogram() for t in timesteps}
    lists: dict[str, dict] = {"presence": {}, "location": {}, "undetected": {}}
    for k, result in enumerate(per_frame):
        for name, store in lists.items():
            for key, values in result[name].items():
                acc = store.setdefault(key, tuple([] for _ in values))
                for a, v in zip(acc, values):
                    a.append(v)
        # A frame listed twice is counted as often as its positions ask for.
        if pixel_positions[k]:
            for t, hist in result["pixels"].items():
                stats.pixels[t].merge(hist)
        stats.n_frames += 1
    stats.pixel_frames = int(np.count_nonzero(pixel_positions))
    for name, store in lists.items():
        merged = getattr(stats, name)
        for key, acc in store.items():
            arrays = tuple(np.concatenate(v) for v in acc)
            merged[key] = arrays[0] if len(arrays) == 1 else arrays
    return stats


# ------------------------------------------------------------------------------------------------
def _binary_metrics(p, y, n_bins) -> dict:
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


def summarise(stats: TestStatistics, calibrator: PerceptionCalibrator, *, n_bins: int = 10,
              pixel_bins: int = 15) -> dict:
    """Every metric of the comparison as a JSON-ready dict."""
    pixels = {}
    for t, counts in stats.pixels.items():
        v, n, pos = counts.values, counts.counts, counts.positives
        # The calibrated values keep the raw order (the map is non-decreasing), so equal-size
        # bins of both methods cut the cells in the same order.
        cal = calibrator.pixel_.predict(v)
        pixels[str(t)] = {"n_cells": float(n.sum()), "occupied": float(pos.sum()),
                          **histogram_metrics({"uncal": v, "pw-cal": cal}, n, pos, pixel_bins)}
    presence = {m: {str(t): _binary_metrics(*stats.presence[(m, t)], n_bins)
                    for t in stats.timesteps}
                for m in METHODS}
    location = {}
    for variant in LOCATION_VARIANTS:
        location[variant] = {}
        for t in stats.timesteps:
            location[variant][str(t)] = {}
            for axis in AXES:
                q = stats.location[(variant, t, axis)]
                location[variant][str(t)][axis] = (
                    {"n": int(q.size), "area": miscalibration_area(q),
                     "max_gap": max_calibration_deviation(q)} if q.size else {"n": 0})
    undetected = {}
    for family in sorted({key[0] for key in stats.undetected}):
        undetected[family] = {}
        for m in METHODS:
            undetected[family][m] = {}
            for t in stats.timesteps:
                p, y, free = stats.undetected[(family, m, t)]
                undetected[family][m][str(t)] = {
                    "all": _binary_metrics(p, y, n_bins),
                    "free": _binary_metrics(p[free], y[free], n_bins)}
    return {
        "format": METRICS_FORMAT, "format_version": METRICS_VERSION,
        "n_test_frames": stats.n_frames, "n_pixel_frames": stats.pixel_frames,
        "timesteps": list(stats.timesteps),
        "n_bins": n_bins, "pixel_bins": pixel_bins,
        "fit_summary": calibrator.fit_summary_,
        "pixels": pixels, "presence": presence, "location": location,
        "undetected": undetected,
    }


# ------------------------------------------------------------------------------------------------
def make_figures(stats: TestStatistics, calibrator: PerceptionCalibrator, *, n_bins: int = 10,
                 pixel_bins: int = 15) -> dict:
    """The comparison's figures, name -> matplotlib Figure (nothing saved)."""
    # matplotlib only where figures are drawn (Dask workers run the statistics without it)
    from perception.plots import location_calibration_plot, reliability_diagrams


    figs = {}
    for t, counts in stats.pixels.items():
        v, n, pos = counts.values, counts.counts, counts.positives
        cal = calibrator.pixel_.predict(v)
        for strategy, log, what in (("width", False, "equal-width bins"),
                                    ("size", True, "equal-size bins (log axes)")):
            figs[f"pixels_t{t}_{strategy}"] = reliability_diagrams(
                {m: histogram_reliability_bins(p, n, pos, pixel_bins, strategy)
                 for m, p in (("uncal", v), ("pw-cal", cal))},
                log=log, suptitle=f"Cell probabilities, t = {t}, {what}")
    for t in stats.timesteps:
        figs[f"presence_t{t}"] = reliability_diagrams(
            {m: stats.presence[(m, t)] for m in METHODS}, n_bins=n_bins,
            suptitle=f"Object presence, t = {t}")
        for family, what in (("box", "the 10×20 m region ahead"),
                             ("tiles", "10×20 m tiles over the grid")):
            if (family, "uncal", t) not in stats.undetected:
                continue
            panels = {}
            for m in METHODS:
                p, y, free = stats.undetected[(family, m, t)]
                panels[m] = (p[free], y[free])
            if min(len(v[0]) for v in panels.values()) == 0:
                continue
            figs[f"undetected_{family}_t{t}"] = reliability_diagrams(
                panels, n_bins=n_bins, strategy="size", log=True,
                suptitle=f"Undetected objects in {what}, regions free of detection masks, "
                         f"t = {t} (equal-size bins)")
        curves = {axis: {v: stats.location[(v, t, axis)] for v in LOCATION_VARIANTS
                         if stats.location[(v, t, axis)].size}
                  for axis in AXES}
        if curves["distance"] and curves["direction"]:
            figs[f"location_t{t}"] = location_calibration_plot(
                curves["distance"], curves["direction"],
                suptitle=f"Object location, t = {t} (true positives)")
    return figs


# ------------------------------------------------------------------------------------------------
def report_tables(metrics: dict) -> dict[str, tuple[list[str], list[list]]]:
    """The report's tables: title -> (headers, rows)."""
    ts = [str(t) for t in metrics["timesteps"]]
    nan = float("nan")
    tables = {}
    rows = []
    for t in ts:
        px = metrics["pixels"][t]
        for m in ("uncal", "pw-cal"):
            rows.append([t, m, px[m]["ece_width"], px[m]["ece_size"], px[m]["nll"],
                         px[m]["brier"], px[m]["mean_predicted"], px["occupied"] / px["n_cells"],
                         int(px["n_cells"])])
    tables[f"Pixel-wise calibration (cells of {metrics['n_pixel_frames']} test frames)"] = (
        ["t", "method", f"ECE width ({metrics['pixel_bins']})",
         f"ECE size ({metrics['pixel_bins']})", "NLL", "Brier", "mean p", "occupied share",
         "cells"], rows)
    rows = []
    for t in ts:
        for m in METHODS:
            r = metrics["presence"][m][t]
            rows.append([t, m, r.get("ece_width", nan), r.get("ece_size", nan), r.get("nll", nan),
                         r.get("brier", nan), r.get("auc", nan), r["mean_predicted"],
                         r["frequency"], r["n"]])
    tables["Object presence"] = (
        ["t", "method", f"ECE width ({metrics['n_bins']})", f"ECE size ({metrics['n_bins']})",
         "NLL", "Brier", "AUC", "mean p", "frequency", "detections"], rows)
    rows = []
    for t in ts:
        for v in LOCATION_VARIANTS:
            r = metrics["location"][v][t]
            rows.append([t, v, r["distance"].get("area", nan), r["distance"].get("max_gap", nan),
                         r["direction"].get("area", nan), r["direction"].get("max_gap", nan),
                         r["distance"]["n"]])
    tables["Object location (regression calibration of true positives)"] = (
        ["t", "method", "distance area", "distance max gap", "direction area",
         "direction max gap", "true positives"], rows)
    for family, title in (("box", "Undetected objects in the 10×20 m region ahead"),
                          ("tiles", "Undetected objects in 10×20 m tiles over the grid")):
        if family not in metrics["undetected"]:
            continue
        rows = []
        for t in ts:
            for subset in ("free", "all"):
                for m in METHODS:
                    r = metrics["undetected"][family][m][t][subset]
                    rows.append([t, subset, m, r.get("ece_width", nan), r.get("ece_size", nan),
                                 r.get("nll", nan), r.get("brier", nan), r.get("auc", nan),
                                 r["mean_predicted"], r["frequency"], r["positives"], r["n"]])
        tables[title] = (
            ["t", "regions", "method", f"ECE width ({metrics['n_bins']})",
             f"ECE size ({metrics['n_bins']})", "NLL", "Brier", "AUC", "mean p", "frequency",
             "positives", "n"], rows)
    if "roq" in metrics:  # ROQ reliability over corridor families (its own module)

        tables.update(roq_tables(metrics["roq"]))
    return tables


def _report_text(metrics: dict, figures: list[str], notes: list[str]) -> str:
    """The markdown report: notes, every table of :func:`report_tables`, the figures."""
    parts = ["# Calibration report", ""]
    parts += [f"- {n}" for n in notes]
    fs = metrics["fit_summary"]
    parts += [f"- calibration fitted on {fs['n_frames']} validation frames "
              f"({int(fs['n_cells'])} cells); evaluated on {metrics['n_test_frames']} test "
              "frames of other sequences",
              "- presence, location and undetected maps are fitted per timestep"
              + (f"; pooled maps used for: {', '.join(fs['pooled_fallbacks'])}"
                 if fs["pooled_fallbacks"] else ""),
              "- ECE: equal-width or equal-size bins; location: area between the regression "
              "calibration curve and the diagonal, and its largest vertical gap",
              "- undetected objects: 'free' rows are the regions that meet no detection mask "
              "(the population the paper fits the map on), 'all' rows every region; where "
              "positives are few, ECE mostly measures the mean prediction (see the positives "
              "column)", ""]
    for title, (headers, rows) in report_tables(metrics).items():
        parts += [f"## {title}", "", format_table(headers, rows, markdown=True), ""]
    parts += ["## Figures", ""]
    parts += [f"![{name}]({name}.png)" for name in figures]
    return "\n".join(parts) + "\n"


@dataclass(frozen=True)
class Evaluation:
    """Result of :func:`evaluate`.

    Attributes
    ----------
    metrics : dict
        Everything in ``metrics.json``.
    calibrator : PerceptionCalibrator
    validation_frames, test_frames : ndarray of int
    files : dict of str to Path
        What was written (report, metrics, calibration, figures).
    """

    metrics: dict
    calibrator: PerceptionCalibrator
    validation_frames: np.ndarray
    test_frames: np.ndarray
    files: dict


def evaluate(dataset, out_dir, *, calibrator: PerceptionCalibrator | None = None,
             validation_fraction: float = 0.2, seed: int = 0, region=None, n_bins: int = 10,
             pixel_bins: int = 15, tiles: bool = True, max_pixel_frames: int | None = 400,
             progress: bool = True, client=None, chunk_size: int | None = None,
             roq_methods=None) -> Evaluation:
    """The paper's calibration comparison on a logged dataset; writes the report.

    Parameters
    ----------
    dataset : Dataset or sequence of Frame
        Logged frames (:func:`perception.io.open_dataset`), at least two sequences.
    out_dir : path-like
        Folder for ``report.md``, ``metrics.json``, ``calibration.json`` and the PNG figures.
    calibrator : PerceptionCalibrator, optional
        An unfitted calibrator to use the settings of. It is fitted on the validation frames
        here. Default: default settings, with the undetected map fitted on the copies of the
        10×20 m box tiling the grid (:func:`perception.calibration.region_tiles`), because
        missed objects in the one box ahead are too rare to fit a map on.
    validation_fraction : float, default=0.2
        Share of frames used for calibration; whole sequences go to one side
        (:func:`perception.io.split_by_sequence`).
    seed : int, default=0
        Seed of the split.
    region : shapely geometry, optional
        Undetected-object region (default: the paper's 10×20 m box ahead of the ego). The
        undetected map is fitted on the calibrator's own region family.
    n_bins, pixel_bins : int, default=10, 15
        ECE bins for objects/regions and for cells.
    tiles, max_pixel_frames :
        As in :func:`collect_statistics`.
    progress : bool, default=True
        Progress bars.
    client : distributed.Client, optional
        Fit the calibrator (:meth:`PerceptionCalibrator.fit`) and evaluate the test frames
        (see :func:`collect_statistics`) on this cluster; every number written equals the
        serial run's.
    chunk_size : int, optional
        Frames per task with a client.
    roq_methods : sequence of str, optional
        Also measure the ROQ reliability over corridor families for these methods
        (:mod:`perception.roq_reliability`; serial, "roq-cal" needs a calibrator with
        ``roq=True``): key ``"roq"`` of the metrics, its tables and figures. None: not measured.

    Returns
    -------
    Evaluation

    Notes
    -----
    Every file is written atomically, and only once every frame has been evaluated: a run that
    fails (e.g. with :class:`perception.parallel.FrameTaskError`) leaves no new file behind.
    ``metrics.json`` holds results only (no timings, hosts or worker counts), so runs on
    different clusters can be compared file to file.
    """

    dataset = check_store(check_dataset(dataset), client)
    if calibrator is not None:
        _check_calibrator(calibrator)
    validation_fraction = real_number(validation_fraction, "validation_fraction")
    if not 0 < validation_fraction < 1:
        raise ValueError(f"validation_fraction must lie in (0, 1), got {validation_fraction}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    sequences = (dataset.sequences if hasattr(dataset, "sequences")
                 else [f.sequence for f in dataset])
    val, test = split_by_sequence(sequences, (validation_fraction, 1 - validation_fraction),
                                  seed=seed)
    if calibrator is None:
        calibrator = PerceptionCalibrator(region_tiles(dataset[int(val[0])].grid().extent),
                                          progress=progress)
    calibrator.fit(dataset, val, client=client, chunk_size=chunk_size)
    stats = collect_statistics(dataset, test, calibrator, region, tiles=tiles,
                               max_pixel_frames=max_pixel_frames, progress=progress,
                               client=client, chunk_size=chunk_size)
    files = {"calibration": calibrator.save(out / "calibration.json")}
    metrics = summarise(stats, calibrator, n_bins=n_bins, pixel_bins=pixel_bins)
    metrics["split"] = {"seed": seed, "validation_fraction": validation_fraction,
                        "validation_frames": int(len(val)), "test_frames": int(len(test)),
                        "validation_sequences": len({sequences[i] for i in val}),
                        "test_sequences": len({sequences[i] for i in test})}
    figures = make_figures(stats, calibrator, n_bins=n_bins, pixel_bins=pixel_bins)
    if roq_methods is not None:  # ROQ reliability over corridor families (its own module)

        roq = roq_evaluation(dataset, test, calibrator, methods=roq_methods, n_bins=n_bins,
                             progress=progress)
        metrics["roq"] = roq.metrics
        figures.update(roq.figures)
    for name, fig in figures.items():
        files[name] = out / f"{name}.png"
        save_figure(fig, files[name], dpi=110)
    files["metrics"] = write_json(out / "metrics.json", metrics, indent=1, allow_nan=True)
    notes = [f"split by sequence (seed {seed}): {len(val)} validation frames in "
             f"{metrics['split']['validation_sequences']} sequences, {len(test)} test frames in "
             f"{metrics['split']['test_sequences']} sequences",
             "undetected map fitted on a family of "
             f"{len(calibrator.undetected_region_set())} regions, "
             + ("using those free of detection masks" if calibrator.undetected_fit == "free"
                else "using all of them")]
    files["report"] = atomic_write_text(out / "report.md",
                                        _report_text(metrics, list(figures), notes))
    return Evaluation(metrics, calibrator, val, test, files)
