"""Plans against ground truth: sampled worlds and logged scenes.

Two kinds of ground truth:

* **Sampled** (:func:`simulate_collisions`): worlds drawn from a Perception's own generative
  model (:mod:`perception.sampling`), for checking a claimed risk by simulation.
* **Logged**: ground-truth pedestrian centres per timestep of a recorded scene (see
  :func:`collision_labels`).

An object collides with a region when its disc footprint meets it:
``distance(region, centre) <= radius``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import shapely
from scipy import stats

from calperun_plan.risk import BOUNDS, CorridorSet, candidate_risks, check_bound
from perception.atomic import atomic_write, save_figure, write_json


def clopper_pearson(k, n, confidence: float = 0.99) -> tuple[np.ndarray, np.ndarray]:
    """Exact (Clopper-Pearson) two-sided confidence interval for a binomial rate.

    Parameters
    ----------
    k : int or array_like
        Number of events.
    n : int or array_like
        Number of trials (> 0).
    confidence : float, default=0.99

    Returns
    -------
    lower, upper : ndarray
        ``lower = Beta(alpha/2; k, n-k+1)`` (0 when k = 0), ``upper = Beta(1-alpha/2; k+1, n-k)``
        (1 when k = n).
    """
    k = np.asarray(k, dtype=float)
    n = np.asarray(n, dtype=float)
    if np.any(n <= 0) or np.any(k < 0) or np.any(k > n) or np.any(k != np.round(k)):
        raise ValueError(f"k must be integers in [0, n] and n > 0, got k={k}, n={n}")
    if not 0 < confidence < 1:
        raise ValueError(f"confidence must lie in (0, 1), got {confidence}")
    alpha = 1.0 - confidence
    with np.errstate(invalid="ignore"):
        lower = np.where(k > 0, stats.beta.ppf(alpha / 2, k, n - k + 1), 0.0)
        upper = np.where(k < n, stats.beta.ppf(1 - alpha / 2, k + 1, n - k), 1.0)
    return lower, upper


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
    Gaussian centre, footprint radius; coupled across timesteps along ``track_id``); undetected
    objects with ``undetected.sample`` (e.g. a :class:`perception.sampling.PoissonUndetected`,
    static over the horizon).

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
    from perception.sampling import sample_detected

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
        s = detected[t]
        world, obj = np.nonzero(s.present)
        out = _world_hits(region, s.centres[world, obj], s.radii[world, obj], world, n_worlds)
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
REPORT_VERSION = 1
#: Perception methods (DESIGN §4 / the method paper §5).
METHODS = ("uncal", "pw-cal", "obj-cal")
#: Budgets of the risk sweep (the issue's list).
DEFAULT_BUDGETS = (0.001, 0.01, 0.05, 0.1, 0.2)
#: NLL is computed on predictions clipped to [EPS, 1 - EPS], as scikit-learn's ``log_loss``
#: did in the method paper's reference code: a cost map of exactly 0 next to a collision would
#: otherwise score infinity and hide every other difference.
NLL_EPS = 1e-15


def collision_labels(trajectories, gt_objects, gt_radii, footprint=None) -> np.ndarray:
    """Which trajectories collide with logged pedestrians, per step.

    Step k = 1..N collides when the ego footprint at pose k meets the disc of a ground-truth
    pedestrian at timestep k (``distance(footprint, centre) <= radius``). Pose 0 (now) is left
    out: every candidate shares it, so a pedestrian already touching the ego is no outcome of
    the plan.

    Parameters
    ----------
    trajectories : sequence of Trajectory or CorridorSet
        All with N steps.
    gt_objects : sequence of array_like (n_t, 2)
        Ground-truth centres per timestep t = 0..T-1 (ego frame at t = 0), T >= N + 1.
    gt_radii : sequence of array_like (n_t,)
        Their disc radii, metres.
    footprint : Footprint, optional
        Default: the CorridorSet's, or 4.5 × 2.0 m.

    Returns
    -------
    ndarray of bool, shape (M, N)
    """
    from calperun_plan.trajectories import Footprint

    if isinstance(trajectories, CorridorSet):
        footprint = trajectories.footprint if footprint is None else footprint
        trajectories = trajectories.trajectories
    footprint = Footprint() if footprint is None else footprint
    cs = CorridorSet(trajectories, footprint)  # validates the candidates
    n = cs.n_steps
    if len(gt_objects) < n + 1 or len(gt_radii) != len(gt_objects):
        raise ValueError(f"gt_objects and gt_radii must hold one entry per timestep 0..{n} "
                         f"(at least {n + 1}), got {len(gt_objects)} and {len(gt_radii)}")
    poses = np.stack([t.poses for t in cs.trajectories])  # (M, N+1, 3)
    boxes = shapely.polygons(footprint.corners(poses[:, 1:]))  # (M, N)
    out = np.zeros(boxes.shape, dtype=bool)
    for k in range(1, n + 1):
        centres = np.asarray(gt_objects[k], dtype=float).reshape(-1, 2)
        radii = np.asarray(gt_radii[k], dtype=float).reshape(-1)
        if len(radii) != len(centres):
            raise ValueError(f"gt_radii[{k}] must have one radius per object of gt_objects[{k}]")
        if len(centres) == 0:
            continue
        if not np.all(np.isfinite(centres)) or not np.all(radii > 0):
            raise ValueError(f"gt_objects[{k}] / gt_radii[{k}] must be finite, radii > 0")
        d = shapely.distance(boxes[:, k - 1, None], shapely.points(centres)[None, :])
        out[:, k - 1] = np.any(d <= radii[None, :], axis=1)
    return out


def cost_map_sums(grid, corridors: CorridorSet, t: int = 0) -> np.ndarray:
    """The method paper's baseline: the sum of segmentation probabilities over the cells of
    each union corridor at timestep ``t`` (a cell counts when its centre is inside).

    The sum is no probability (it can exceed 1); :func:`cost_map_risk` clips it.
    """
    from perception.regions import cell_sums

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
    return methods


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
    from calperun_plan.select import paper_candidates
    from perception.calibration import PerceptionCalibrator, region_tiles

    cs = paper_candidates() if candidates is None else candidates
    regions = region_tiles(extent) + list(cs.union.geometries)
    settings.setdefault("undetected_fit", "all")
    return PerceptionCalibrator(regions, **settings)


def _perceive_all(frame, methods, calibrator) -> dict:
    """Each method's Perception of one frame; obj-cal calibrates the uncal detections instead
    of detecting again (both detect on the raw probabilities)."""
    import perception

    if calibrator is None:
        return {"uncal": perception.perceive(frame.grid(), frame.centres, dt=frame.dt)}
    out = {}
    raw = None
    for method in methods:
        if method in ("uncal", "obj-cal"):
            if raw is None:
                raw = calibrator.perceive(frame, "uncal")
            out[method] = raw if method == "uncal" else calibrator.calibrate_perception(raw)
        else:
            out[method] = calibrator.perceive(frame, method)
    return out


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
        from perception.metrics import auc, brier, nll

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
        from perception.tables import format_table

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
class SweepResult:
    """Plans of every frame under each budget and planning method, judged on logged labels.

    Attributes
    ----------
    budgets : ndarray (B,)
    collided, fallback : dict of str to ndarray of bool (B, F)
        Whether the chosen plan collides (any step) and whether it is the braking fallback.
    claimed, progress : dict of str to ndarray (B, F)
        The plan's claimed risk and forward progress (metres).
    confidence : float
        Of the Clopper-Pearson intervals.
    """

    budgets: np.ndarray
    collided: dict[str, np.ndarray] = field(default_factory=dict)
    fallback: dict[str, np.ndarray] = field(default_factory=dict)
    claimed: dict[str, np.ndarray] = field(default_factory=dict)
    progress: dict[str, np.ndarray] = field(default_factory=dict)
    confidence: float = 0.99

    @property
    def names(self) -> list[str]:
        return list(self.collided)

    def summary(self) -> list[dict]:
        """Per (planning method, budget): realized collision rate with its Clopper-Pearson
        interval, over all plans and over the plans that met the budget ("ok"), mean claimed
        risk, mean progress and fallback rate."""
        rows = []
        for name in self.names:
            for b, budget in enumerate(self.budgets):
                hit, fb = self.collided[name][b], self.fallback[name][b]
                n, k = hit.size, int(hit.sum())
                lo, hi = clopper_pearson(k, n, self.confidence)
                ok = ~fb
                row = {"method": name, "budget": float(budget), "n": int(n), "collisions": k,
                       "rate": k / n, "rate_lo": float(lo), "rate_hi": float(hi),
                       "n_ok": int(ok.sum()),
                       "mean_claimed": float(self.claimed[name][b].mean()),
                       "mean_progress": float(self.progress[name][b].mean()),
                       "fallback_rate": float(fb.mean())}
                if ok.any():
                    k_ok = int(hit[ok].sum())
                    lo_ok, hi_ok = clopper_pearson(k_ok, int(ok.sum()), self.confidence)
                    row.update(ok_collisions=k_ok, ok_rate=k_ok / ok.sum(),
                               ok_rate_lo=float(lo_ok), ok_rate_hi=float(hi_ok),
                               ok_mean_claimed=float(self.claimed[name][b][ok].mean()))
                else:
                    row.update(ok_collisions=0, ok_rate=float("nan"), ok_rate_lo=float("nan"),
                               ok_rate_hi=float("nan"), ok_mean_claimed=float("nan"))
                # The promise: among plans that claim to meet the budget, the collision rate
                # is at most the budget. Refuted when the interval lies above it.
                row["ok_within_budget"] = bool(not ok.any() or row["ok_rate_lo"] <= budget)
                rows.append(row)
        return rows

    def table(self) -> str:
        """The summary as a text table."""
        from perception.tables import format_table

        pct = int(round(100 * self.confidence))
        rows = []
        for r in self.summary():
            rows.append([r["method"], f"{r['budget']:g}",
                         f"{r['rate']:.4f} [{r['rate_lo']:.4f}, {r['rate_hi']:.4f}]",
                         f"{r['ok_rate']:.4f} [{r['ok_rate_lo']:.4f}, {r['ok_rate_hi']:.4f}]",
                         "yes" if r["ok_within_budget"] else "NO",
                         f"{r['mean_claimed']:.4f}", f"{r['mean_progress']:.2f}",
                         f"{r['fallback_rate']:.3f}"])
        return format_table(["method", "budget", f"realized rate [{pct}% CP]",
                             f"ok plans: rate [{pct}% CP]", "ok <= budget", "mean claimed",
                             "mean progress", "fallback"], rows)

    def figure(self):
        """Budget against realized collision rate (all plans; plans that met the budget), mean
        progress and fallback rate, one line per planning method."""
        from matplotlib.figure import Figure

        fig = Figure(figsize=(11, 8), layout="constrained")
        (ax_rate, ax_ok), (ax_prog, ax_fb) = fig.subplots(2, 2)
        rows = self.summary()
        b = np.asarray(self.budgets, dtype=float)
        floor = 1e-4
        n_lines = len(self.names)
        for i, name in enumerate(self.names):
            r = [row for row in rows if row["method"] == name]
            style = {"color": f"C{i}", "ms": 4, "lw": 1.2, "label": name}
            # Spread the points of the methods sideways so the intervals stay readable.
            shift = b * 1.08 ** (i - (n_lines - 1) / 2)
            for ax, key in ((ax_rate, "rate"), (ax_ok, "ok_rate")):
                v = np.array([x[key] for x in r], dtype=float)
                lo = np.array([x[key + "_lo"] for x in r], dtype=float)
                hi = np.array([x[key + "_hi"] for x in r], dtype=float)
                shown = np.maximum(v, floor)
                ax.errorbar(shift, shown, yerr=[np.maximum(shown - np.maximum(lo, floor), 0),
                                                np.maximum(hi - shown, 0)],
                            fmt="o-", capsize=2, **style)
            ax_prog.plot(b, [x["mean_progress"] for x in r], "o-", **style)
            ax_fb.plot(b, [x["fallback_rate"] for x in r], "o-", **style)
        n = rows[0]["n"] if rows else 0
        pct = int(round(100 * self.confidence))
        for ax, title in ((ax_rate, f"all {n} plans"), (ax_ok, "plans that met the budget")):
            ax.plot(b, b, "k--", lw=1, label="rate = budget")
            ax.set_xscale("log")
            ax.set_yscale("log")
            ax.set_ylim(floor / 1.5, 1)
            ax.set_xlabel("risk budget")
            ax.set_ylabel(f"realized collision rate ({pct}% Clopper-Pearson)")
            ax.set_title(f"realized collision rate, {title}", fontsize=9)
            ax.text(0.02, 0.98, f"no collisions drawn at {floor:g}", transform=ax.transAxes,
                    fontsize=7, va="top")
        ax_ok.legend(fontsize=7, loc="lower right")
        for ax, label in ((ax_prog, "mean progress [m]"), (ax_fb, "fallback rate")):
            ax.set_xscale("log")
            ax.set_xlabel("risk budget")
            ax.set_ylabel(label)
        ax_prog.set_title("mean forward progress of the plan", fontsize=9)
        ax_fb.set_title("share of frames planned with the braking fallback", fontsize=9)
        ax_fb.set_ylim(-0.02, 1.02)
        ax_prog.legend(fontsize=7, loc="lower right")
        return fig


@dataclass
class ValidationReport:
    """The Table-1 analogue and the risk sweep of one run over logged frames."""

    evaluation: PlanningEvaluation
    sweep: SweepResult
    settings: dict

    def to_dict(self) -> dict:
        return {"format": REPORT_FORMAT, "format_version": REPORT_VERSION,
                "settings": self.settings, "table": json_safe(self.evaluation.metrics()),
                "sweep": json_safe(self.sweep.summary())}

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


def json_safe(rows):
    """NaN (undefined metrics) as None, since JSON has no NaN."""
    def fix(v):
        return None if isinstance(v, float) and not np.isfinite(v) else v
    return [{k: fix(v) for k, v in r.items()} for r in rows]


def evaluate_logs(dataset, frames=None, calibrator=None, *, methods=METHODS,
                  budgets=DEFAULT_BUDGETS, bound: str = "union", candidates=None,
                  planner: str = "select", cost_maps: bool = True, confidence: float = 0.99,
                  progress: bool = True, **planner_settings) -> ValidationReport:
    """Plan every frame with each perception method and judge it against the logged truth.

    For each frame: collision labels of every candidate (:func:`collision_labels`); each
    method's Perception; its ROQ risk of every candidate under both bounds (the Table-1
    predictors "<method> ROQ union" / "<method> ROQ boole") and the paper's cost maps
    ("uncal cost map", "pw-cal cost map"); and, for every budget, the plan of ``planner`` with
    that method ("<method> ROQ") and of the cost-map selection ("<method> cost map").

    Parameters
    ----------
    dataset : Dataset or sequence of Frame
    frames : array_like of int, optional
        Positions of the frames to evaluate (default all). Use frames the calibrator was not
        fitted on.
    calibrator : PerceptionCalibrator, optional
        Fitted; needed for "pw-cal" and "obj-cal".
    methods : sequence of str, default=("uncal", "pw-cal", "obj-cal")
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
    **planner_settings
        Passed to the planner.

    Returns
    -------
    ValidationReport
    """
    from tqdm.auto import tqdm

    from calperun_plan.chance import check_budget
    from calperun_plan.plan import get_planner
    from calperun_plan.select import (
        objective_costs,
        paper_candidates,
        select_index,
        select_trajectory,
    )

    methods = _check_methods(methods, calibrator)
    bound = check_bound(bound)
    budgets = np.array([check_budget(b) for b in budgets], dtype=float)
    if budgets.size == 0:
        raise ValueError("budgets must hold at least one budget")
    cs = paper_candidates() if candidates is None else candidates
    if not isinstance(cs, CorridorSet):
        cs = CorridorSet(cs)
    if cs.braking_index is None:
        raise ValueError("candidates must include a braking trajectory")
    plan_fn = get_planner(planner)
    indices = np.arange(len(dataset)) if frames is None else np.asarray(frames)
    if indices.ndim != 1 or indices.size == 0 or not np.issubdtype(indices.dtype, np.integer):
        raise ValueError("frames must be a non-empty 1-D array of frame indices")
    if indices.min() < 0 or indices.max() >= len(dataset):
        raise ValueError(f"frames holds indices outside [0, {len(dataset) - 1}]")
    progress_costs = objective_costs(cs.trajectories, "progress")
    position = {id(t): i for i, t in enumerate(cs.trajectories)}

    n_f, n_b = indices.size, budgets.size
    labels = np.zeros((n_f, len(cs)), dtype=bool)
    preds: dict[str, np.ndarray] = {}
    sweep = SweepResult(budgets, confidence=confidence)

    def record(name, f, b, collided, fallback, claimed, prog):
        if name not in sweep.collided:
            sweep.collided[name] = np.zeros((n_b, n_f), dtype=bool)
            sweep.fallback[name] = np.zeros((n_b, n_f), dtype=bool)
            sweep.claimed[name] = np.zeros((n_b, n_f))
            sweep.progress[name] = np.zeros((n_b, n_f))
        sweep.collided[name][b, f] = collided
        sweep.fallback[name][b, f] = fallback
        sweep.claimed[name][b, f] = claimed
        sweep.progress[name][b, f] = prog

    def predict(name, f, p):
        if name not in preds:
            preds[name] = np.zeros((n_f, len(cs)))
        preds[name][f] = p

    for f, i in enumerate(tqdm(indices, desc="frames", disable=not progress, leave=False)):
        frame = dataset[int(i)]
        if frame.n_timesteps < cs.n_steps + 1:
            raise ValueError(f"frame {int(i)} has {frame.n_timesteps} timesteps; the candidates "
                             f"need {cs.n_steps + 1}")
        per_step = collision_labels(cs, frame.gt_objects, frame.gt_radii)
        labels[f] = per_step.any(axis=1)
        perceptions = _perceive_all(frame, methods, calibrator)
        for method in methods:
            perc = perceptions[method]
            tables = {b_name: candidate_risks(perc, cs, b_name) for b_name in BOUNDS}
            for b_name, table in tables.items():
                predict(f"{method} ROQ {b_name}", f, table.total)
            if cost_maps and method in ("uncal", "pw-cal"):
                risk = cost_map_risk(perc.grid, cs)
                predict(f"{method} cost map", f, risk)
                for b, budget in enumerate(budgets):
                    j, status = select_index(risk, progress_costs, budget, cs.braking_index)
                    record(f"{method} cost map", f, b, labels[f, j], status == "fallback",
                           risk[j], cs.trajectories[j].progress)
            for b, budget in enumerate(budgets):
                if planner == "select" and not planner_settings:
                    # The risks do not depend on the budget: reuse this frame's table.
                    plan = select_trajectory(perc, cs, budget, bound=bound, table=tables[bound])
                else:
                    plan = plan_fn(perc, budget, candidates=cs, bound=bound, **planner_settings)
                j = position.get(id(plan.trajectory))
                if j is None:  # a planner that builds its own trajectory
                    hit = collision_labels([plan.trajectory], frame.gt_objects,
                                           frame.gt_radii, cs.footprint).any()
                else:
                    hit = labels[f, j]
                record(f"{method} ROQ", f, b, bool(hit), plan.status == "fallback",
                       plan.risk.total, plan.progress)
    order = [f"{m} cost map" for m in methods if cost_maps and m in ("uncal", "pw-cal")]
    order += [f"{m} ROQ {b}" for b in ("union", "boole") for m in methods]
    evaluation = PlanningEvaluation({n: preds[n] for n in order}, labels, indices)
    settings = {"methods": list(methods), "budgets": budgets.tolist(), "bound": bound,
                "planner": planner, "n_frames": int(n_f), "n_candidates": len(cs),
                "confidence": confidence, "footprint": [cs.footprint.length,
                                                        cs.footprint.width],
                "label": "ego footprint at pose k meets a ground-truth disc at timestep k, "
                         f"k = 1..{cs.n_steps}"}
    return ValidationReport(evaluation, sweep, settings)
