"""ROQ reliability: how calibrated the region occupancy query is where a planner asks.

Object-wise calibration judges each part of the ROQ on its own (presence, location, undetected
mass); a planner consumes their composition over its corridors. This module measures that
composition on test frames, per region family, timestep and perception method:

* ``corridors`` at t = 0 — the swept corridors of the method paper's 25 trajectories and
  braking, asked against the objects as perceived now (the select planner's union bound);
* ``boxes`` at every t — the ego footprint at pose t (pose 1 at t = 0);
* ``steps`` at every t >= 1 — the area swept in step t, asked at timestep t (the time-indexed
  bound), when the families hold it.

For each, the label is "some ground-truth object disc meets the region" and the predictions
are the ROQ of uncal, obj-cal (and pw-cal, and roq-cal when the calibrator has the ROQ maps,
each region through the map a planner's query gets). It reports ECE (equal-width and
equal-size bins), Brier score, NLL, mean ROQ, the occupied share, the number of positive
regions and of frames with one, and how many test frames it takes for about 100 positive
regions (:data:`TARGET_POSITIVES`) at the rate seen. The regions of one frame are strongly
correlated (26 overlapping corridors), so the number of frames, not of regions, sets how far
the numbers can be trusted.

:func:`collect_roq_reliability` computes, :func:`summarise_roq` makes the JSON-ready numbers,
:func:`roq_tables` the report tables and :func:`roq_figures` the reliability diagrams.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from perception.calibration.families import check_families, default_families
from perception.calibration.roq_samples import PWCAL_FIELD, collect_region_samples, compose
from perception.metrics import auc, brier, ece, nll
from perception.validation import check_fitted, frame_indices, integer

#: Methods the ROQ reliability is measured for (names as in :mod:`perception.calibration`).
ROQ_METHODS = ("uncal", "pw-cal", "obj-cal", "roq-cal")
#: Positive regions per (family, t) the "frames needed" column aims at.
TARGET_POSITIVES = 100
#: (family, timesteps) measured by default: None = every timestep of the perception.
DEFAULT_QUERIES = (("corridors", (0,)), ("boxes", None), ("steps", None))


@dataclass
class ROQReliability:
    """Predicted ROQ against the occupancy label, per (family, method, t).

    Attributes
    ----------
    predictions : dict (family, method, t) -> ndarray
    labels : dict (family, t) -> ndarray of bool
    frames : dict (family, t) -> ndarray of int
        The dataset position of each region's frame.
    methods : tuple of str
    n_frames : int
    """

    predictions: dict
    labels: dict
    frames: dict
    methods: tuple
    n_frames: int


def check_methods(methods, calibrator) -> tuple[str, ...]:
    """A non-empty selection of :data:`ROQ_METHODS`, roq-cal only with the ROQ maps fitted."""
    if isinstance(methods, str) or not hasattr(methods, "__iter__"):
        raise TypeError(f"methods must be a sequence of method names, got "
                        f"{type(methods).__name__}")
    methods = tuple(methods)
    if not methods or any(m not in ROQ_METHODS for m in methods):
        raise ValueError(f"methods must be a non-empty selection of {ROQ_METHODS}, "
                         f"got {methods}")
    if "roq-cal" in methods and getattr(calibrator, "roq_", None) is None:
        raise ValueError("methods: 'roq-cal' needs a calibrator with the ROQ maps (fit it "
                         "with roq=True, or call fit_roq)")
    return methods


def collect_roq_reliability(dataset, frames, calibrator, *, methods=("uncal", "pw-cal",
                                                                     "obj-cal"),
                            families=None, queries=DEFAULT_QUERIES,
                            label_radius: float | None = None,
                            progress: bool = False) -> ROQReliability:
    """The ROQ of every region of the queried families on test frames, with its label.

    Parameters
    ----------
    dataset : Dataset or sequence of Frame
    frames : array_like of int, optional
        Test frame positions (None: every frame). Never the frames the calibration saw.
    calibrator : PerceptionCalibrator
        Fitted.
    methods : sequence of str, default=("uncal", "pw-cal", "obj-cal")
        From :data:`ROQ_METHODS`; "roq-cal" needs the calibrator's ROQ maps.
    families : sequence of RegionFamily, optional
        Default :func:`~perception.calibration.families.default_families` of the first
        frame's grid.
    queries : sequence of (family name, timesteps or None), default=DEFAULT_QUERIES
        Which families at which timesteps; a family the families do not hold is skipped.
    label_radius : float, optional
        Disc radius of every ground-truth object in the labels; default the frames' own.
    progress : bool, default=False

    Returns
    -------
    ROQReliability
    """
    check_fitted(calibrator, "pixel_")
    methods = check_methods(methods, calibrator)
    indices = frame_indices(frames, len(dataset))
    if indices.size == 0:
        raise ValueError("frames must hold at least one frame index")
    n_t = calibrator.n_timesteps_
    if families is None:
        families = default_families(dataset[int(indices[0])].grid().extent, n_t)
    families = {f.name: f for f in check_families(families)}
    wanted = {}
    for name, ts in queries:
        if name in families:
            wanted[name] = tuple(range(n_t)) if ts is None else tuple(
                integer(t, "queries timestep", minimum=0, maximum=n_t - 1) for t in ts)
    if not wanted:
        raise ValueError(f"queries name none of the families {tuple(families)}")
    samples = collect_region_samples(calibrator, dataset, indices,
                                     [families[n] for n in wanted], label_radius=label_radius,
                                     pwcal="pw-cal" in methods, progress=progress)
    preds, labels, where = {}, {}, {}
    for name, ts in wanted.items():
        for t in ts:
            if (name, t) not in samples.keys():
                continue
            g = samples.entries[(name, t)]
            labels[(name, t)] = g["occupied"].astype(bool)
            where[(name, t)] = g["frame"]
            objcal = compose(g["uo_objcal"], g["detected_objcal"])
            out = {"uncal": compose(np.minimum(g["raw_uo"], 1.0), g["detected_uncal"]),
                   "obj-cal": objcal}
            if "pw-cal" in methods:
                out["pw-cal"] = g[PWCAL_FIELD]
            if "roq-cal" in methods:
                out["roq-cal"] = mapped_roq(calibrator, samples, name, t, families[name].at(t))
            for m in methods:
                preds[(name, m, t)] = np.asarray(out[m], dtype=float)
    return ROQReliability(preds, labels, where, methods, int(indices.size))


def mapped_roq(calibrator, samples, family: str, t: int, regions) -> np.ndarray:
    """The roq-cal ROQ of one (family, t) of ``samples`` as a planner's query gets it: every
    region through the map :meth:`~perception.calibration.ROQMap.family_of` assigns it
    (``regions``: the family's RegionSet at ``t``, the same in every frame), weighed by the
    covariate guard (:meth:`~perception.calibration.ROQCalibration.mapped`)."""
    return calibrator.roq_.mapped(samples, family, t, regions)


def frames_needed(positives: int, n_frames: int, target: int = TARGET_POSITIVES):
    """Frames for about ``target`` positive regions at the rate seen (None with no positive)."""
    if positives <= 0:
        return None
    return int(math.ceil(target * n_frames / positives))


def _metrics(p, y, n_bins) -> dict:
    yf = y.astype(float)
    out = {"n": int(y.size), "positives": int(y.sum()), "mean_predicted": float(np.mean(p)),
           "frequency": float(np.mean(yf)), "ece_width": ece(p, yf, n_bins, "width"),
           "ece_size": ece(p, yf, n_bins, "size"), "brier": brier(p, yf), "nll": nll(p, yf)}
    if 0 < y.sum() < y.size:
        out["auc"] = auc(p, yf)
    return out


def summarise_roq(rel: ROQReliability, n_bins: int = 10) -> dict:
    """JSON-ready numbers: ``{"n_frames", "methods", "target_positives", "families": {family:
    {t: {"positives", "positive_frames", "regions", "frames_needed", method: metrics}}}}``."""
    n_bins = integer(n_bins, "n_bins", minimum=1)
    fams: dict = {}
    for (name, t), y in sorted(rel.labels.items()):
        frames = rel.frames[(name, t)]
        pos = int(y.sum())
        entry = {"regions": int(y.size), "positives": pos,
                 "positive_frames": int(np.unique(frames[y]).size),
                 "frames_needed": frames_needed(pos, rel.n_frames)}
        for m in rel.methods:
            entry[m] = _metrics(rel.predictions[(name, m, t)], y, n_bins)
        fams.setdefault(name, {})[str(t)] = entry
    return {"n_frames": rel.n_frames, "methods": list(rel.methods), "n_bins": n_bins,
            "target_positives": TARGET_POSITIVES, "families": fams}


def roq_tables(summary: dict) -> dict[str, tuple[list[str], list[list]]]:
    """The report tables of :func:`summarise_roq` output: title -> (headers, rows)."""
    nan = float("nan")
    n_bins = summary["n_bins"]
    rows, counts = [], []
    for name, per_t in summary["families"].items():
        for t, e in per_t.items():
            counts.append([name, t, e["regions"], e["positives"], e["positive_frames"],
                           e["frames_needed"] if e["frames_needed"] is not None else "-"])
            for m in summary["methods"]:
                r = e[m]
                rows.append([name, t, m, r["ece_width"], r["ece_size"], r["brier"],
                             r.get("auc", nan), r["mean_predicted"], r["frequency"],
                             r["positives"]])
    title = (f"ROQ reliability over corridor families ({summary['n_frames']} test frames; "
             "label: a ground-truth object meets the region)")
    return {title: (["family", "t", "method", f"ECE width ({n_bins})",
                     f"ECE size ({n_bins})", "Brier", "AUC", "mean ROQ", "occupied share",
                     "positives"], rows),
            f"ROQ reliability: positives per family (frames for ~{summary['target_positives']} "
            "positive regions at this rate)": (
                ["family", "t", "regions", "positive regions", "frames with a positive",
                 "frames needed"], counts)}


def roq_figures(rel: ROQReliability, n_bins: int = 10) -> dict:
    """One reliability figure per (family, t) with every method side by side (name -> Figure)."""
    from perception.plots import reliability_diagrams

    what = {"corridors": "swept corridors", "boxes": "ego footprint boxes",
            "steps": "step corridors"}
    figs = {}
    for (name, t), y in sorted(rel.labels.items()):
        panels = {m: (rel.predictions[(name, m, t)], y.astype(float)) for m in rel.methods}
        figs[f"roq_{name.replace(' ', '_')}_t{t}"] = reliability_diagrams(
            panels, n_bins=n_bins, suptitle=f"ROQ of {what.get(name, name)}, t = {t} "
                                            f"({int(y.sum())} positives of {y.size})")
    return figs


@dataclass(frozen=True)
class ROQEvaluation:
    """What :func:`roq_evaluation` gives the evaluation report: numbers and figures."""

    metrics: dict
    figures: dict


def roq_evaluation(dataset, frames, calibrator, *, methods, n_bins: int = 10,
                   progress: bool = False) -> ROQEvaluation:
    """:func:`collect_roq_reliability`, :func:`summarise_roq` and :func:`roq_figures` at once
    (the hook of :func:`perception.evaluation.evaluate`)."""
    rel = collect_roq_reliability(dataset, frames, calibrator, methods=methods,
                                  progress=progress)
    return ROQEvaluation(summarise_roq(rel, n_bins), roq_figures(rel, n_bins))
