"""Plans against ground truth: sampled worlds and logged scenes.

Two kinds of ground truth:

* **Sampled** (:func:`simulate_collisions`): worlds drawn from a Perception's own generative
  model (:mod:`perception.sampling`), for checking a claimed risk by simulation.
* **Logged**: ground-truth pedestrian centres per timestep of a recorded scene (see
  :func:`collision_labels`).

An object collides with a region when its disc footprint meets it:
``distance(region, centre) <= radius``.

:func:`evaluate_logs` runs serially, or with ``client=`` a ``distributed.Client`` as one Dask
task per chunk of frames (:func:`perception.parallel.map_frames`); per-frame outcomes are merged
in frame order, so the report is the same either way.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import numpy as np
import shapely

# See calperun_plan.logs: the two modules import each other as modules.
import calperun_plan.logs as logs
from calperun_plan.chance import check_budget
from calperun_plan.plan import get_planner
from calperun_plan.risk import BOUNDS, CorridorSet, check_bound, risk_tables
from calperun_plan.select import objective_costs, paper_candidates, select_indices
from calperun_plan.sweep import (  # noqa: F401  (public names of this module)
    ORACLE,
    VERDICTS,
    SweepResult,
    clopper_pearson,
    json_safe,
    oracle_choice,
    verdict,
)
from calperun_plan.trajectories import Footprint
from perception.atomic import atomic_write, save_figure, write_json
from perception.boxes import boxes_meet
from perception.calibration import METHODS as CALIBRATION_METHODS
from perception.calibration import PAPER_METHODS, PerceptionCalibrator, region_tiles
from perception.evaluation import check_dataset, check_store
from perception.metrics import auc, brier, nll
from perception.parallel import map_frames
from perception.progress import progress_bar
from perception.regions import cell_sums
from perception.sampling import sample_detected
from perception.tables import format_table
from perception.validation import frame_indices, real_number


def disc_hits(region, centres: np.ndarray, radii) -> np.ndarray:
    """Whether discs (centres (n, 2), radii scalar or (n,)) meet ``region``."""
    centres = np.asarray(centres, dtype=float).reshape(-1, 2)
    if len(centres) == 0:
        return np.zeros(0, dtype=bool)
    d = shapely.distance(region, shapely.points(centres))
    return d <= np.asarray(radii, dtype=float)


def _world_hits(region, centres, radii, world, n_worlds) -> np.ndarray:
    hit = disc_hits(region, centres, radii)
    out = np.zeros(n_worlds, dtype=bool)
    out[world[hit]] = True
    return out


def simulate_collisions(perception, corridors: CorridorSet, n_worlds: int,
                        rng: np.random.Generator, bound: str = "union",
                        undetected=None) -> np.ndarray:
    """Sample worlds from the perception's generative model and record which corridors are hit.

    Detected objects are drawn with :func:`perception.sampling.sample_detected` (presence,
    Gaussian centre, footprint radius or, for a box, heading; coupled across timesteps along
    ``track_id``; boxes meet corridors as boxes); undetected objects with
    ``undetected.sample`` (e.g. a :class:`perception.sampling.PoissonUndetected`, static over
    the horizon).

    Parameters
    ----------
    perception : Perception
    corridors : CorridorSet
    n_worlds : int
    rng : numpy.random.Generator
    bound : {"union", "boole"}
        "union": the worlds' objects at t = 0 against each union corridor (the event the union
        risk measures). "boole": objects at timestep k against step k's corridor, k = 1..N.
    undetected : object with ``sample(n_worlds, rng)`` and ``radius``, optional
        Sampler of undetected objects; None samples none.

    Returns
    -------
    ndarray of bool
        (n_worlds, M) for "union"; (n_worlds, M, N) per step for "boole" (a world collides along
        candidate m when any step is hit).
    """

    bound = check_bound(bound)
    if not isinstance(corridors, CorridorSet):
        raise ValueError(f"corridors must be a CorridorSet, got {type(corridors).__name__}")
    n_steps = corridors.n_steps
    if bound == "boole" and perception.n_timesteps < n_steps + 1:
        raise ValueError(f"perception.n_timesteps must be >= {n_steps + 1} for bound='boole'")
    detected = sample_detected(perception, n_worlds, rng)
    if undetected is not None:
        u_centres, u_world = undetected.sample(n_worlds, rng)
        u_radius = undetected.radius
    else:
        u_centres, u_world, u_radius = np.zeros((0, 2)), np.zeros(0, dtype=int), 0.0

    def hits(region, t):
        # Discs by distance, box objects (vehicles) as boxes (SampledObjects.hits).
        out = detected[t].hits(region)
        return out | _world_hits(region, u_centres, u_radius, u_world, n_worlds)

    m = len(corridors)
    if bound == "union":
        out = np.zeros((n_worlds, m), dtype=bool)
        for i, region in enumerate(corridors.union.geometries):
            out[:, i] = hits(region, 0)
        return out
    out = np.zeros((n_worlds, m, n_steps), dtype=bool)
    for k, regions in enumerate(corridors.steps, start=1):
        for i, region in enumerate(regions.geometries):
            out[:, i, k - 1] = hits(region, k)
    return out


# ---------------------------------------------------------------------------------------------
# Logged ground truth
#: Name and version of the validation report written by :meth:`ValidationReport.save`.
REPORT_FORMAT = "calperun-plan-validation"
#: 2: sweep rows carry a verdict, ``ok_plans``, ``progress`` and ``progress_share``, and
#: the oracle's rows follow the planning methods'.
REPORT_VERSION = 2
#: Perception methods: every one :mod:`perception.calibration` has (the paper's three, §5, and
#: the region-level "roq-cal"); evaluated by default: the paper's three (``DEFAULT_METHODS``),
#: since "roq-cal" needs a calibrator fitted with ``fit_roq``.
METHODS = CALIBRATION_METHODS
DEFAULT_METHODS = PAPER_METHODS
#: Budgets of the risk sweep (the issue's list).
DEFAULT_BUDGETS = (0.001, 0.01, 0.05, 0.1, 0.2)
#: NLL is computed on predictions clipped to [EPS, 1 - EPS], as scikit-learn's ``log_loss``
#: did in the method paper's reference code: a cost map of exactly 0 next to a collision would
#: otherwise score infinity and hide every other difference.
NLL_EPS = 1e-15


def collision_labels(trajectories, gt_objects, gt_radii, footprint=None, *,
                     gt_boxes=None) -> np.ndarray:
    """Which trajectories collide with logged objects, per step.

    Step k = 1..N collides when the ego footprint at pose k meets a ground-truth object at
    timestep k: its disc (``distance(footprint, centre) <= radius``), or, with ``gt_boxes``,
    its oriented box (exact polygon intersection; touching counts, as for discs). Pose 0 (now)
    is left out: every candidate shares it, so an object already touching the ego is no
    outcome of the plan.

    Parameters
    ----------
    trajectories : sequence of Trajectory or CorridorSet
        All with N steps.
    gt_objects : sequence of array_like (n_t, 2)
        Ground-truth centres per timestep t = 0..T-1 (ego frame at t = 0), T >= N + 1.
    gt_radii : sequence of array_like (n_t,)
        Their disc radii, metres (read only where ``gt_boxes`` is None).
    footprint : Footprint, optional
        Default: the CorridorSet's, or 4.5 × 2.0 m.
    gt_boxes : sequence of array_like (n_t, 3), optional
        Oriented boxes of the objects, rows (heading rad, length m, width m) per timestep like
        ``gt_objects`` (``Frame.gt_boxes``). None: the objects are discs of ``gt_radii``.

    Returns
    -------
    ndarray of bool, shape (M, N)

    Raises
    ------
    ValueError
        If an argument has the wrong number of timesteps or rows, non-finite values, or
        radii, lengths or widths <= 0 (the message names it).
    """

    if isinstance(trajectories, CorridorSet) and footprint in (None, trajectories.footprint):
        cs = trajectories  # its footprint polygons are built once and kept
    else:
        if isinstance(trajectories, CorridorSet):
            trajectories = trajectories.trajectories
        cs = CorridorSet(trajectories, Footprint() if footprint is None else footprint)
    n = cs.n_steps
    if len(gt_objects) < n + 1 or len(gt_radii) != len(gt_objects):
        raise ValueError(f"gt_objects and gt_radii must hold one entry per timestep 0..{n} "
                         f"(at least {n + 1}), got {len(gt_objects)} and {len(gt_radii)}")
    if gt_boxes is not None and len(gt_boxes) != len(gt_objects):
        raise ValueError(f"gt_boxes must hold one entry per timestep like gt_objects "
                         f"({len(gt_objects)}), got {len(gt_boxes)}")
    boxes = cs.footprints  # (M, N) polygons of the ego footprint at poses 1..N
    m = boxes.shape[0]
    # Every step's objects checked, then every (footprint, object of its step) pair tested
    # in one vectorised call: the same pairwise tests as step by step.
    centres, radii, rows, step = [], [], [], []
    for k in range(1, n + 1):
        c = np.asarray(gt_objects[k], dtype=float).reshape(-1, 2)
        if len(c) and not np.all(np.isfinite(c)):
            raise ValueError(f"gt_objects[{k}] must be finite")
        if gt_boxes is not None:
            rows.append(_box_rows(gt_boxes[k], len(c), k))
        else:
            r = np.asarray(gt_radii[k], dtype=float).reshape(-1)
            if len(r) != len(c):
                raise ValueError(f"gt_radii[{k}] must have one radius per object of "
                                 f"gt_objects[{k}]")
            if len(c) and not np.all(r > 0):
                raise ValueError(f"gt_objects[{k}] / gt_radii[{k}] must be finite, radii > 0")
            radii.append(r)
        centres.append(c)
        step.append(np.full(len(c), k - 1))
    centres, step = np.concatenate(centres), np.concatenate(step)
    out = np.zeros(boxes.shape, dtype=bool)
    if len(centres) == 0:
        return out
    # Pairs (candidate i, object j) with the footprint of candidate i at object j's step.
    i, j = np.repeat(np.arange(m), len(centres)), np.tile(np.arange(len(centres)), m)
    footprints = boxes[i, step[j]]
    if gt_boxes is not None:
        r = np.concatenate(rows)
        hit = boxes_meet(footprints, centres[j], r[j, 1], r[j, 2], r[j, 0])
    else:
        d = shapely.distance(footprints, shapely.points(centres)[j])
        hit = d <= np.concatenate(radii)[j]
    np.logical_or.at(out, (i[hit], step[j[hit]]), True)
    return out


def _box_rows(rows, n_objects: int, k: int) -> np.ndarray:
    """``gt_boxes[k]`` checked: (n_objects, 3) finite rows with positive length and width."""
    rows = np.asarray(rows, dtype=float)
    if rows.size == 0 and n_objects == 0:
        return np.zeros((0, 3))
    if rows.ndim != 2 or rows.shape != (n_objects, 3):
        raise ValueError(f"gt_boxes[{k}] must have shape ({n_objects}, 3) (heading, length, "
                         f"width per object of gt_objects[{k}]), got {rows.shape}")
    if not np.all(np.isfinite(rows)) or np.any(rows[:, 1:] <= 0):
        raise ValueError(f"gt_boxes[{k}] must be finite with lengths and widths > 0")
    return rows


def frame_collision_labels(trajectories, frame, footprint=None) -> np.ndarray:
    """:func:`collision_labels` against every ground-truth object of a logged frame.

    Parameters
    ----------
    trajectories : sequence of Trajectory or CorridorSet
    frame : Frame or MultiClassFrame
        A :class:`~perception.io.Frame` (its ``gt_boxes`` where it has them, else discs of its
        ``gt_radii``), or a :class:`~perception.io.MultiClassFrame`: a step collides when it
        meets an object of any class.
    footprint : Footprint, optional

    Returns
    -------
    ndarray of bool, shape (M, N)
    """
    layers = frame.layers if hasattr(frame, "layers") else (frame,)
    out = None
    for layer in layers:
        labels = collision_labels(trajectories, layer.gt_objects, layer.gt_radii, footprint,
                                  gt_boxes=getattr(layer, "gt_boxes", None))
        out = labels if out is None else out | labels
    return out


def cost_map_sums(grid, corridors: CorridorSet, t: int = 0) -> np.ndarray:
    """The method paper's baseline: the sum of segmentation probabilities over the cells of
    each union corridor at timestep ``t`` (a cell counts when its centre is inside).

    The sum is no probability (it can exceed 1); :func:`cost_map_risk` clips it.
    """

    return cell_sums(grid, grid.probs[grid.check_t(t)], corridors.union)


def cost_map_risk(grid, corridors: CorridorSet, t: int = 0) -> np.ndarray:
    """:func:`cost_map_sums` clipped to [0, 1], used as a collision probability (as the paper's
    reference code did for the Brier score)."""
    return np.minimum(cost_map_sums(grid, corridors, t), 1.0)


def _check_methods(methods, calibrator) -> tuple[str, ...]:
    methods = tuple(methods)
    if not methods or any(m not in METHODS for m in methods):
        raise ValueError(f"methods must be a non-empty selection of {METHODS}, got {methods}")
    if calibrator is None and any(m != "uncal" for m in methods):
        raise ValueError("methods other than 'uncal' need a fitted calibrator")
    if "roq-cal" in methods and not _has_roq(calibrator):
        raise ValueError("methods: 'roq-cal' needs a calibrator with the ROQ maps (fit them "
                         "with PerceptionCalibrator.fit_roq, or fit with roq=True)")
    return methods


def _has_roq(calibrator) -> bool:
    return logs.has_roq(calibrator)


def planning_calibrator(candidates: CorridorSet | None = None,
                        extent=(-50.0, 50.0, -50.0, 50.0), **settings):
    """An unfitted :class:`~perception.calibration.PerceptionCalibrator` for planning.

    Its undetected-object map is fitted on the 10×20 m tiles of the grid and on the candidates'
    corridors, over all of them (``undetected_fit="all"``). The corridors are the regions the
    planner asks about, but missed pedestrians inside them are rare and the 26 overlapping
    corridors count one missed pedestrian many times, so a map fitted on corridors alone rests
    on few distinct events (and cannot be fitted at all on a few dozen frames); the tiles add
    many independent regions of similar size. "all" rather than the paper's mask-free regions:
    the planner also asks about regions that touch detections, where blur outside the masks
    raises the raw value.

    Parameters
    ----------
    candidates : CorridorSet, optional
        Default: the paper's 25 trajectories plus braking.
    extent : (x_min, x_max, y_min, y_max), default=(-50, 50, -50, 50)
        Metric bounds of the grid the tiles cover (:attr:`perception.BEVGrid.extent`).
    **settings
        Other :class:`~perception.calibration.PerceptionCalibrator` settings.
    """

    cs = paper_candidates() if candidates is None else candidates
    regions = region_tiles(extent) + list(cs.union.geometries)
    settings.setdefault("undetected_fit", "all")
    return PerceptionCalibrator(regions, **settings)


def _perceive_all(frame, methods, calibrator) -> dict:
    """Each method's Perception of one frame (:func:`calperun_plan.logs.perceive_methods`:
    obj-cal and roq-cal calibrate the uncal detections; a MultiClassCalibrator merges its
    classes)."""

    return logs.perceive_methods(frame, methods, calibrator)


@dataclass
class PlanningEvaluation:
    """Predicted collision probability against the logged label, per (frame, candidate).

    The method paper's downstream experiment (Table 1): every candidate of every frame is a
    binary event "collides along its N steps" (see :func:`collision_labels`), predicted by each
    predictor: the paper's cost maps for uncal / pw-cal and the ROQ risk under each perception
    method and bound.

    Attributes
    ----------
    predictions : dict of str to ndarray (F, M)
    labels : ndarray of bool (F, M)
    frames : ndarray of int (F,)
        Dataset positions of the frames.
    """

    predictions: dict[str, np.ndarray]
    labels: np.ndarray
    frames: np.ndarray

    @property
    def mixed(self) -> np.ndarray:
        """Frames where some candidates collide and some do not (where a ranking can be
        judged: the AUC is defined)."""
        rate = self.labels.mean(axis=1)
        return (rate > 0) & (rate < 1)

    def metrics(self) -> list[dict]:
        """NLL and Brier score over every (frame, candidate) pair and over the mixed frames
        only, and the AUC averaged over mixed frames (per-frame ranking of candidates), for each
        predictor."""

        y, mixed = self.labels.astype(float), self.mixed
        rows = []
        for name, p in self.predictions.items():
            _check_unit(p, name)
            clipped = np.clip(p, NLL_EPS, 1 - NLL_EPS)
            row = {
                "predictor": name,
                "nll": nll(clipped.ravel(), y.ravel()),
                "brier": brier(p.ravel(), y.ravel()),
                "mean_prediction": float(p.mean()),
                "collision_rate": float(y.mean()),
                "n_pairs": int(y.size),
                "n_mixed_frames": int(mixed.sum()),
            }
            if mixed.any():
                row["nll_mixed"] = nll(clipped[mixed].ravel(), y[mixed].ravel())
                row["brier_mixed"] = brier(p[mixed].ravel(), y[mixed].ravel())
                row["auc_mixed"] = float(np.mean([auc(p[i], y[i])
                                                  for i in np.flatnonzero(mixed)]))
            else:
                row["nll_mixed"] = row["brier_mixed"] = row["auc_mixed"] = float("nan")
            rows.append(row)
        return rows

    def table(self) -> str:
        """The metrics as a text table."""

        keys = ["nll", "brier", "nll_mixed", "brier_mixed", "auc_mixed", "mean_prediction"]
        rows = [[r["predictor"], *(float(r[k]) for k in keys)] for r in self.metrics()]
        return format_table(["predictor", "NLL", "Brier", "NLL (mixed)", "Brier (mixed)",
                             "AUC (mixed)", "mean p"], rows, floatfmt=".4f")

    def reliability_figure(self, names=None, n_bins: int = 10, strategy: str = "size",
                           log: bool = True):
        """Reliability diagrams (tilted-roof bars, count histogram) of the chosen predictors,
        over every (frame, candidate) pair."""
        from perception.plots import reliability_diagrams

        names = list(self.predictions) if names is None else list(names)
        y = self.labels.ravel().astype(float)
        # Log axes need positive predictions; 1e-6 stands for "no risk at all".
        panels = {n: (np.clip(self.predictions[n].ravel(), 1e-6, 1.0) if log
                      else self.predictions[n].ravel(), y) for n in names}
        return reliability_diagrams(panels, n_bins=n_bins, strategy=strategy, log=log,
                                    suptitle=f"collision along the trajectory: "
                                             f"{len(self.frames)} frames x "
                                             f"{self.labels.shape[1]} candidates")


def _check_unit(p, name):
    if not np.all(np.isfinite(p) & (p >= 0) & (p <= 1)):
        raise ValueError(f"predictions of {name!r} must be probabilities in [0, 1]")


@dataclass
class ValidationReport:
    """The Table-1 analogue and the risk sweep of one run over logged frames."""

    evaluation: PlanningEvaluation
    sweep: SweepResult
    settings: dict

    def to_dict(self) -> dict:
        return {"format": REPORT_FORMAT, "format_version": REPORT_VERSION,
                "settings": self.settings, "table": json_safe(self.evaluation.metrics()),
                "sweep": self.sweep.rows()}

    def save(self, directory) -> dict[str, Path]:
        """Write ``validation.json`` (versioned), ``validation.npz`` (per-frame arrays, no
        pickle) and the figures ``reliability.png`` (cost maps and union ROQs),
        ``reliability_boole.png`` and ``sweep.png``, each atomically."""
        directory = Path(directory)
        out = {"json": write_json(directory / "validation.json", self.to_dict())}
        arrays = {"frames": self.evaluation.frames, "labels": self.evaluation.labels,
                  "budgets": self.sweep.budgets}
        for name, p in self.evaluation.predictions.items():
            arrays[f"prediction/{name}"] = p
        for kind in ("collided", "fallback", "claimed", "progress"):
            for name, v in getattr(self.sweep, kind).items():
                arrays[f"sweep/{kind}/{name}"] = v
            oracle = getattr(self.sweep, f"oracle_{kind}", None)
            if oracle is not None:
                arrays[f"sweep/{kind}/{ORACLE}"] = oracle
        out["npz"] = atomic_write(directory / "validation.npz",
                                  lambda fh: np.savez_compressed(fh, **arrays))
        names = list(self.evaluation.predictions)
        for key, group in (("reliability", [n for n in names if not n.endswith("boole")]),
                           ("reliability_boole", [n for n in names if n.endswith("boole")])):
            if group:
                out[key] = save_figure(self.evaluation.reliability_figure(group),
                                       directory / f"{key}.png")
        out["sweep"] = save_figure(self.sweep.figure(), directory / "sweep.png")
        return out


def _check_calibrator(calibrator):
    """None, or an object with the calibrator protocol evaluate_logs uses (``perceive(frame,
    method)`` and ``calibrate_perception(raw)``, as a fitted
    :class:`~perception.calibration.PerceptionCalibrator` has)."""

    if calibrator is None or logs.is_multi_calibrator(calibrator):
        return calibrator
    if not all(callable(getattr(calibrator, a, None))
               for a in ("perceive", "calibrate_perception")):
        raise TypeError("calibrator must be a fitted PerceptionCalibrator (with perceive and "
                        f"calibrate_perception) or None, got {type(calibrator).__name__}")
    return calibrator


@dataclass(frozen=True)
class _LogJob:
    """What every frame of :func:`evaluate_logs` is planned with; picklable, sent with each
    task."""

    candidates: CorridorSet
    methods: tuple[str, ...]
    calibrator: object
    budgets: np.ndarray
    bound: str
    planner: str
    planner_settings: dict
    cost_maps: bool

    def __reduce__(self):
        # A CorridorSet keeps the corridors it has built once used (about 850 kB for the
        # paper's set): send its trajectories and footprint, and let each task rebuild it.
        fields = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        cs = fields.pop("candidates")
        return _rebuild_log_job, (cs.trajectories, cs.footprint, fields)


def _rebuild_log_job(trajectories, footprint, fields) -> _LogJob:
    return _LogJob(CorridorSet(trajectories, footprint), **fields)


def _frame_outcomes(job: _LogJob, frame, i: int) -> dict:
    """Labels, predictions and the plans of every budget of one frame (small arrays only).

    Returns a dict: ``labels`` (M,) bool; ``oracle`` (collided, fallback, progress);
    ``predictions`` name -> (M,); ``plans`` name -> (collided, fallback, claimed, progress),
    each (B,), in the order the names were first recorded.
    """

    logs.check_log_frame(frame)
    cs, budgets, bound = job.candidates, job.budgets, job.bound
    if frame.n_timesteps < cs.n_steps + 1:
        raise ValueError(f"frame {i} has {frame.n_timesteps} timesteps; the candidates "
                         f"need {cs.n_steps + 1}")
    progress_costs = objective_costs(cs.trajectories, "progress")
    progress_m = np.array([t.progress for t in cs.trajectories])
    position = {id(t): k for k, t in enumerate(cs.trajectories)}
    # The select planner's rule on a frame's risk table; other planners are called.
    table_rule = job.planner == "select" and not job.planner_settings
    n_b = budgets.size
    labels = frame_collision_labels(cs, frame).any(axis=1)
    j, fell_back = oracle_choice(labels, progress_m, cs.braking_index)
    out = {"labels": labels, "oracle": (bool(labels[j]), bool(fell_back), progress_m[j]),
           "predictions": {}, "plans": {}}
    predictions, plans = out["predictions"], out["plans"]

    def new_plans(name):
        plans[name] = (np.zeros(n_b, dtype=bool), np.zeros(n_b, dtype=bool), np.zeros(n_b),
                       np.zeros(n_b))
        return plans[name]

    def record_rule(name, risk):
        collided, fallback, claimed, prog = new_plans(name)
        # select_index for every budget at once (the same choices).
        j, fallback[:] = select_indices(risk, progress_costs, budgets, cs.braking_index)
        collided[:], claimed[:], prog[:] = labels[j], risk[j], progress_m[j]

    perceptions = _perceive_all(frame, job.methods, job.calibrator)
    # Both bounds' tables of every method from one batched pass over the corridors.
    all_tables = risk_tables([perceptions[m] for m in job.methods], cs, BOUNDS)
    for method, tables in zip(job.methods, all_tables):
        perc = perceptions[method]
        for b_name, table in tables.items():
            predictions[f"{method} ROQ {b_name}"] = table.total
        if job.cost_maps and method in ("uncal", "pw-cal"):
            risk = logs.cost_map_risk(perc, cs)  # every class's probabilities (logs)
            predictions[f"{method} cost map"] = risk
            record_rule(f"{method} cost map", risk)
        if table_rule:
            # select_trajectory's choice, claimed risk and progress, without building the
            # Plan (its per-step split is not recorded).
            record_rule(f"{method} ROQ", tables[bound].total)
            continue
        plan_fn = get_planner(job.planner)
        collided, fallback, claimed, prog = new_plans(f"{method} ROQ")
        for b, budget in enumerate(budgets):
            plan = plan_fn(perc, budget, candidates=cs, bound=bound, **job.planner_settings)
            k = position.get(id(plan.trajectory))
            if k is None:  # a planner that builds its own trajectory
                hit = frame_collision_labels([plan.trajectory], frame, cs.footprint).any()
            else:
                hit = labels[k]
            collided[b], fallback[b] = bool(hit), plan.status == "fallback"
            claimed[b], prog[b] = plan.risk.total, plan.progress
    return out


def _log_frame_task(job: _LogJob, dataset, i: int) -> dict:
    """The Dask task body of :func:`evaluate_logs`: frame ``i`` of the store."""
    return _frame_outcomes(job, dataset[i], i)


def _merge_outcomes(job: _LogJob, per_frame, n_f: int, confidence: float):
    """Stack per-frame outcomes in frame order into the labels, predictions and sweep."""
    n_b, m = job.budgets.size, len(job.candidates)
    labels = np.zeros((n_f, m), dtype=bool)
    preds: dict[str, np.ndarray] = {}
    sweep = SweepResult(job.budgets, confidence=confidence,
                        oracle_collided=np.zeros(n_f, dtype=bool),
                        oracle_fallback=np.zeros(n_f, dtype=bool),
                        oracle_progress=np.zeros(n_f))
    for f, result in enumerate(per_frame):
        labels[f] = result["labels"]
        (sweep.oracle_collided[f], sweep.oracle_fallback[f],
         sweep.oracle_progress[f]) = result["oracle"]
        for name, p in result["predictions"].items():
            if name not in preds:
                preds[name] = np.zeros((n_f, m))
            preds[name][f] = p
        for name, values in result["plans"].items():
            if name not in sweep.collided:
                sweep.collided[name] = np.zeros((n_b, n_f), dtype=bool)
                sweep.fallback[name] = np.zeros((n_b, n_f), dtype=bool)
                sweep.claimed[name] = np.zeros((n_b, n_f))
                sweep.progress[name] = np.zeros((n_b, n_f))
            for kind, v in zip(("collided", "fallback", "claimed", "progress"), values):
                getattr(sweep, kind)[name][:, f] = v
    return labels, preds, sweep


def evaluate_logs(dataset, frames=None, calibrator=None, *, methods=DEFAULT_METHODS,
                  budgets=DEFAULT_BUDGETS, bound: str = "union", candidates=None,
                  planner: str = "select", cost_maps: bool = True, confidence: float = 0.99,
                  progress: bool = True, client=None, chunk_size: int | None = None,
                  **planner_settings) -> ValidationReport:
    """Plan every frame with each perception method and judge it against the logged truth.

    For each frame: collision labels of every candidate (:func:`collision_labels`); each
    method's Perception; its ROQ risk of every candidate under both bounds (the Table-1
    predictors "<method> ROQ union" / "<method> ROQ boole") and the paper's cost maps
    ("uncal cost map", "pw-cal cost map"); for every budget, the plan of ``planner`` with
    that method ("<method> ROQ") and of the cost-map selection ("<method> cost map"); and the
    oracle's choice (:func:`calperun_plan.sweep.oracle_choice`), the yardstick of progress.

    Each frame's risk tables are computed once per method and bound; the select planner (with
    no extra settings) and the cost-map selection apply the decision rule
    (:func:`calperun_plan.select.select_index`) to them for every budget.

    Parameters
    ----------
    dataset : Dataset or sequence of Frame
    frames : array_like of int, optional
        Positions of the frames to evaluate (default all). Use frames the calibrator was not
        fitted on.
    calibrator : PerceptionCalibrator or MultiClassCalibrator, optional
        Fitted; needed for "pw-cal" and "obj-cal". A
        :class:`~perception.calibration.MultiClassCalibrator` (for a store of several classes)
        perceives each class on its layer and plans on the merged Perception; labels count an
        object of any class (:mod:`calperun_plan.logs`).
    methods : sequence of str, default=("uncal", "pw-cal", "obj-cal")
        From :data:`METHODS`; "roq-cal" needs a calibrator fitted with ``fit_roq`` (its
        plans and "roq-cal ROQ" predictions use the mapped ROQ, through ``query``).
    budgets : sequence of float, default=(0.001, 0.01, 0.05, 0.1, 0.2)
    bound : {"union", "boole"}, default="union"
        Bound the planner plans with.
    candidates : CorridorSet, optional
        Default: the paper's 25 trajectories plus braking.
    planner : str, default="select"
        From :func:`calperun_plan.plan.planner_names`.
    cost_maps : bool, default=True
        Also evaluate and plan with the paper's cost maps (uncal / pw-cal among ``methods``).
    confidence : float, default=0.99
        Of the Clopper-Pearson intervals.
    progress : bool, default=True
        Progress bar over frames.
    client : distributed.Client, optional
        Plan the frames as tasks on this cluster (:func:`perception.parallel.map_frames`;
        ``dataset`` must then be a Dataset, opened by path on the workers, and the calibrator
        and planner settings picklable). The per-frame outcomes are merged in frame order, so
        the report equals the serial run's exactly for any number of workers and chunk size.
        None (default): serially in this process, without importing Dask.
    chunk_size : int, optional
        Frames per task with a client (default: about four tasks per worker).
    **planner_settings
        Passed to the planner.

    Returns
    -------
    ValidationReport

    Raises
    ------
    TypeError
        For a ``dataset`` that is no Dataset or sequence of Frame, a ``calibrator`` without the
        calibrator protocol, or non-integer ``frames``.
    ValueError
        For bad methods, budgets, bound, planner, frames or candidates.
    perception.parallel.FrameTaskError
        With a client, when a frame fails (it names the frame and the error).
    """

    dataset = check_store(check_dataset(dataset), client)
    calibrator = _check_calibrator(calibrator)
    methods = _check_methods(methods, calibrator)
    bound = check_bound(bound)
    budgets = np.array([check_budget(b) for b in budgets], dtype=float)
    if budgets.size == 0:
        raise ValueError("budgets must hold at least one budget")
    confidence = real_number(confidence, "confidence")
    if not 0 < confidence < 1:
        raise ValueError(f"confidence must lie in (0, 1), got {confidence}")
    cs = paper_candidates() if candidates is None else candidates
    if not isinstance(cs, CorridorSet):
        cs = CorridorSet(cs)
    if cs.braking_index is None:
        raise ValueError("candidates must include a braking trajectory")
    get_planner(planner)  # checks the name
    indices = frame_indices(frames, len(dataset))
    if indices.size == 0:
        raise ValueError("frames must hold at least one frame index")
    n_f = indices.size
    job = _LogJob(cs, methods, calibrator, budgets, bound, planner, dict(planner_settings),
                  bool(cost_maps))
    if client is None:
        per_frame = (_frame_outcomes(job, dataset[int(i)], int(i))
                     for i in progress_bar(indices, desc="frames", enabled=progress,
                                           leave=False))
    else:
        per_frame = map_frames(partial(_log_frame_task, job), dataset, indices, client=client,
                               chunk_size=chunk_size, progress=progress, desc="frames")
    labels, preds, sweep = _merge_outcomes(job, per_frame, n_f, confidence)
    order = [f"{m} cost map" for m in methods if cost_maps and m in ("uncal", "pw-cal")]
    order += [f"{m} ROQ {b}" for b in ("union", "boole") for m in methods]
    evaluation = PlanningEvaluation({n: preds[n] for n in order}, labels, indices)
    settings = {"methods": list(methods), "budgets": budgets.tolist(), "bound": bound,
                "planner": planner, "n_frames": int(n_f), "n_candidates": len(cs),
                "confidence": confidence, "footprint": [cs.footprint.length,
                                                        cs.footprint.width],
                "label": "ego footprint at pose k meets a ground-truth object (disc, or box "
                         f"where logged) at timestep k, k = 1..{cs.n_steps}",
                "oracle": "per frame, the candidate with the most progress that meets no "
                          "logged pedestrian; braking when every candidate does"}
    return ValidationReport(evaluation, sweep, settings)
