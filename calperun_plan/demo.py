"""The whole pipeline on embedded data, end to end: what ``calperun demo`` runs.

1. **Simulate** a logged dataset from the real pedestrian tracks packaged with the library
   (ETH/UCY sample; no network, no files outside the package), its drives cycling through the
   simulator presets "default", "dense-crowd", "crossing-traffic" and "mixed-traffic": on the
   default sidewalks alone budgets hardly bind, in the crowd and the crossings fallback and
   collision rates move with the budget, and mixed traffic adds cars (oncoming, parked,
   crossing) as a second class. Every frame holds a pedestrian and a vehicle layer; the
   pedestrian-only presets' vehicle layer is a road without cars (:data:`NO_CARS`).
2. **Calibrate and evaluate perception**, per class: split by sequence, fit every calibrator
   on the validation drives only (each class on its own layer and ground truth), and compare
   uncalibrated, pixel-wise and object-wise calibrated uncertainty on the test drives (the
   method paper's calibration tables, per class).
3. **Plan and validate** against both classes: on the test drives, the Table-1 comparison
   (predicted collision probability of the 25 candidate trajectories, from the merged
   per-class Perception, against the logged collisions with pedestrians' discs and cars'
   boxes) and a risk budget sweep, whose plans are judged against the logged ground truth;
   and the
   distribution-free budget (:mod:`calperun_plan.conformal`), fitted on test drives split off
   by sequence, its rows ``"<method> ROQ conformal"`` judged on the remaining ones.
4. **Report**: ``report.md`` with every table, the figures (PNG) and the fitted calibrations
   (JSON) in one folder.

The same seed gives the same numbers.
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from calperun_plan.chance import check_budget
from calperun_plan.conformal import check_delta
from calperun_plan.conformal_sweep import (
    add_conformal_rows,
    fit_guarantees,
    guarantee_path,
    save_guarantees,
    split_calibration,
    uncertified_notes,
)
from calperun_plan.plan import planner_names
from calperun_plan.risk import check_bound
from calperun_plan.select import paper_candidates
from calperun_plan.sweep import ORACLE
from calperun_plan.validate import DEFAULT_BUDGETS, evaluate_logs, planning_calibrator
from perception.atomic import atomic_write_text, write_json
from perception.calibration import MultiClassCalibrator
from perception.calibration.classes import class_table
from perception.evaluation import evaluate, report_tables
from perception.io import Frame, open_dataset, write_dataset
from perception.scenes import SimulatorSettings, VehicleSettings
from perception.scenes.eth_ucy import load_scenes, packaged_data_dir
from perception.scenes.settings import PRESETS
from perception.scenes.simulator import simulate_sequence
from perception.tables import format_table
from perception.validation import integer

#: Budgets of the risk sweep: the validation's defaults.
BUDGETS = DEFAULT_BUDGETS

#: The vehicle layer of a drive without cars, for pedestrian-only presets in a mix with
#: vehicles: no lanes, no parked cars, and crossing streets 10^9 m apart (the first one falls
#: within the few hundred metres a drive covers with probability below 10^-6), so the layer
#: holds the model's false positives and nothing else.
NO_CARS = VehicleSettings(same_direction_lanes=0, oncoming_lanes=0, parked_sides=0,
                          crossing_spacing=(1e9, 1e9))


def simulate_scene_mix(path, n_frames: int, presets=("default",), *, source: str = "eth-ucy",
                       seed: int = 0, sequence_length: int | None = None, data_dir=None,
                       progress: bool = False) -> Path:
    """Simulate a dataset whose drives cycle through simulator presets, and write it.

    Drive k is drive k of :func:`perception.scenes.simulator.simulate_sequence` under preset
    ``presets[k % len(presets)]`` (so it is the same drive whatever else is simulated), its
    sequence name prefixed with the preset (``"dense-crowd/eth-ucy-s0-0003"``). The default
    preset's sparse sidewalks rarely make a budget bind; "dense-crowd" and "crossing-traffic"
    put pedestrians in the candidates' way, so fallback and collision rates move with the
    budget. When a preset has cars ("mixed-traffic"), every frame is a
    :class:`~perception.io.MultiClassFrame`: the other presets' drives get the vehicle layer of
    :data:`NO_CARS` (their pedestrian layer is unchanged).

    Parameters
    ----------
    path : path-like
        Store to create (replaced when it exists).
    n_frames : int
        Frames in all; drives of ``sequence_length`` frames, the last one cut.
    presets : sequence of str, default=("default",)
        Names from :data:`perception.scenes.settings.PRESETS`.
    source : {"eth-ucy", "synthetic"}, default="eth-ucy"
    seed : int, default=0
    sequence_length : int, optional
        Frames per drive (default: the simulator's).
    data_dir : path-like, optional
        ETH/UCY files (default: the simulator's).
    progress : bool, default=False

    Returns
    -------
    pathlib.Path
    """

    n_frames = integer(n_frames, "n_frames", minimum=1)
    presets = tuple(presets)
    if not presets:
        raise ValueError("presets must name at least one preset")
    changes = {} if sequence_length is None else {"sequence_length": sequence_length}
    settings = [SimulatorSettings.preset(name, **changes) for name in presets]
    if any(st.vehicles is not None for st in settings):
        # One store holds one set of classes: a pedestrian-only preset's drives get a vehicle
        # layer of a road without cars (the model's false positives only); their pedestrian
        # layer is the frame the preset gives alone.
        settings = [st if st.vehicles is not None else st.replace(vehicles=NO_CARS)
                    for st in settings]
    length = settings[0].sequence_length
    scenes = load_scenes(settings[0].dt, data_dir) if source == "eth-ucy" else None

    def frames():
        for k in range(math.ceil(n_frames / length)):
            i = k % len(presets)
            for frame in simulate_sequence(k, min(length, n_frames - k * length), source, seed,
                                           settings[i], scenes):
                frame.sequence = f"{presets[i]}/{frame.sequence}"
                yield frame

    meta = {"source": source, "seed": seed, "presets": list(presets),
            "simulator": {name: st.to_dict() for name, st in zip(presets, settings)}}
    return write_dataset(path, frames(), meta, overwrite=True, progress=progress,
                         total=n_frames)


@dataclass(frozen=True)
class DemoSettings:
    """Size and seed of a demo run.

    Attributes
    ----------
    n_frames : int
        Frames to simulate.
    sequence_length : int
        Frames per drive. Calibration is judged on drives it never saw, and its maps are only as
        good as the number of validation drives, so the demo uses short drives (2.5 s) to have
        many of them; the guarantee takes drives as its units and needs many more.
    validation_fraction : float
        Share of the frames (whole drives) the calibrators are fitted on.
    seed : int
        Seed of the simulation and of the split.
    budgets : tuple of float
        Risk budgets of the sweep.
    bound : {"union", "boole"}
        How the planner turns region occupancy into trajectory risk. Default "boole": the
        logged pedestrians walk, and only the time-indexed bound covers an object that moves
        into the corridor (the union bound judges the world as it stands at t = 0).
    planner : str
        A name from the planner registry (:func:`calperun_plan.plan.planner_names`):
        ``"select"`` (discrete set), ``"speed"``, ``"mpc"`` or one registered by the user.
    presets : tuple of str
        Simulator presets the drives cycle through (:func:`simulate_scene_mix`). With one that
        has cars ("mixed-traffic"), the store has both classes and calibration, Table-1 and
        sweep are per class / against both classes; without, the pedestrian-only demo.
    conformal_delta : float or None
        δ of the distribution-free budget (None: no conformal rows). It is fitted on the
        select planner's decisions, so other planners get no conformal rows.
    conformal_fraction : float
        Share of the calibration comparison's test frames (whole drives) that fit the
        guarantee; the planning sweep runs on the rest. They are disjoint by drive from the
        drives the perception calibration was fitted on, as the guarantee needs.
    conformal_methods : tuple of str
        Perception methods that get a guarantee and conformal rows.
    """

    # 400 rather than the pedestrian-only demo's 700: a mixed-traffic frame costs 100-200
    # times a pedestrian frame to plan (the cars' box ROQs over every corridor and step;
    # benchmarks/mixed_logs.py),
    # so the frames were cut to keep the run in minutes.
    n_frames: int = 400
    sequence_length: int = 5
    validation_fraction: float = 0.3
    seed: int = 0
    budgets: tuple = BUDGETS
    bound: str = "boole"
    planner: str = "select"
    presets: tuple = ("default", "dense-crowd", "crossing-traffic", "mixed-traffic")
    conformal_delta: float | None = 0.1
    conformal_fraction: float = 0.5
    conformal_methods: tuple = ("uncal", "obj-cal")


#: A small run for a first look (a few minutes on two cores: its 5 mixed-traffic drives take
#: most of it).
QUICK = DemoSettings(n_frames=80, sequence_length=4)


@dataclass
class DemoResult:
    """What a demo run produced.

    Attributes
    ----------
    out_dir : Path
    calibration : perception.evaluation.Evaluation
        The calibration comparison (metrics, calibrator, validation/test frames, files).
    planning : calperun_plan.validate.ValidationReport
        The Table-1 analogue and the risk sweep.
    files : dict of str to Path
        Everything written, by name.
    timings : dict of str to float
        Seconds per stage.
    guarantees : dict of str to RiskGuarantee
        The distribution-free budget of each conformal method (empty without).
    """

    out_dir: Path
    calibration: object
    planning: object
    files: dict = field(default_factory=dict)
    timings: dict = field(default_factory=dict)
    guarantees: dict = field(default_factory=dict)


def run_demo(out_dir, settings: DemoSettings = DemoSettings(), *, progress: bool = True,
             echo: Callable[[str], None] = print, client=None) -> DemoResult:
    """Run the pipeline and write the report into ``out_dir``.

    Parameters
    ----------
    out_dir : path-like
        Output folder (created; files of an earlier run are replaced).
    settings : DemoSettings
    progress : bool, default=True
        Progress bars.
    echo : callable, default=print
        Where stage headers and summary tables go.
    client : distributed.Client, optional
        Run the per-frame evaluation and validation on this Dask cluster (the results are
        identical to the serial run); ``None``: serially, in this process.

    Returns
    -------
    DemoResult
    """

    check_settings(settings)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    timings = {}

    # 1. Simulate ------------------------------------------------------------------------
    echo(f"[1/4] Simulating {settings.n_frames} frames over the packaged ETH/UCY tracks "
         f"(seed {settings.seed}; presets {', '.join(settings.presets)})")
    start = time.perf_counter()
    path = simulate_scene_mix(out / "dataset", settings.n_frames, settings.presets,
                              source="eth-ucy", seed=settings.seed,
                              sequence_length=settings.sequence_length,
                              data_dir=packaged_data_dir(), progress=progress)
    ds = open_dataset(path)
    timings["simulate"] = time.perf_counter() - start
    n_seq = len(set(ds.sequences))
    echo(f"      {len(ds)} frames in {n_seq} drives -> {path}")

    # 2. Calibrate and evaluate ------------------------------------------------------------
    echo("[2/4] Fitting the calibrators on the validation drives and comparing uncal / "
         "pw-cal / obj-cal on the test drives")
    start = time.perf_counter()
    candidates = paper_candidates()
    # One calibration serves the evaluation and the planner. Its undetected-object map is
    # fitted on the 10x20 m tiles of the grid (missed objects in one box ahead are too rare to
    # fit on) and on the candidates' corridors (the regions the planner asks about), over all
    # of them: the planner also asks about regions that touch detections.
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        calibration = calibrate_classes(ds, out / "calibration", candidates, settings,
                                        progress=progress, client=client)
    timings["calibrate"] = time.perf_counter() - start
    split = calibration.metrics["split"]
    echo(f"      validation: {split['validation_frames']} frames in "
         f"{split['validation_sequences']} drives; test: {split['test_frames']} frames in "
         f"{split['test_sequences']} drives")
    for w in caught:
        echo(f"      note: {w.message}")
    for name, ev in calibration.by_class.items():
        if len(calibration.by_class) > 1:
            echo(f"      {name}:")
        echo(format_table(*_calibration_summary(ev.metrics), floatfmt=".4f"))

    # 3. Plan and validate -------------------------------------------------------------------
    echo(f"[3/4] Planning the test frames ({settings.planner} planner, {settings.bound} bound) "
         "and checking every plan against the logged ground truth")
    start = time.perf_counter()
    conformal = settings.conformal_delta is not None and settings.planner == "select"
    test_frames, guarantee_frames = calibration.test_frames, None
    if conformal:
        test_frames, guarantee_frames = split_calibration(
            ds.sequences, calibration.test_frames, settings.conformal_fraction, settings.seed)
        echo(f"      guarantee: {len(guarantee_frames)} frames in "
             f"{len({ds.sequences[i] for i in guarantee_frames})} drives; planning: "
             f"{len(test_frames)} frames in {len({ds.sequences[i] for i in test_frames})} "
             "drives (split by drive)")
    elif settings.conformal_delta is not None:
        echo(f"      note: no conformal rows: the guarantee is fitted on the select planner's "
             f"decisions, not {settings.planner!r}'s")
    planning = evaluate_logs(ds, test_frames, calibration.calibrator,
                             budgets=tuple(settings.budgets), bound=settings.bound,
                             planner=settings.planner, candidates=candidates,
                             progress=progress, client=client)
    timings["plan"] = time.perf_counter() - start
    guarantees = {}
    if conformal:
        start = time.perf_counter()
        guarantees = fit_guarantees(ds, guarantee_frames, calibration.calibrator,
                                    methods=settings.conformal_methods,
                                    budgets=settings.budgets, delta=settings.conformal_delta,
                                    bound=settings.bound, candidates=candidates,
                                    progress=progress)
        add_conformal_rows(planning, ds, calibration.calibrator, guarantees,
                           planner=settings.planner, candidates=candidates, progress=progress)
        timings["conformal"] = time.perf_counter() - start
        for line in uncertified_notes(guarantees, settings.budgets):
            echo(f"      note: {line}")
    ev = planning.evaluation
    echo(f"      {len(ev.frames)} frames x {ev.labels.shape[1]} candidates, logged collision "
         f"rate {ev.labels.mean():.4f}, {int(ev.mixed.sum())} frames with both outcomes")
    echo(ev.table())
    echo(format_table(*_sweep_summary(planning.sweep.summary(), planning.sweep.confidence)))

    # 4. Report ----------------------------------------------------------------------------
    echo("[4/4] Writing the report")
    start = time.perf_counter()
    files = {f"planning_{k}": v for k, v in planning.save(out / "planning").items()}
    files.update({f"calibration_{k}": v for k, v in calibration.files.items()})
    if guarantees:
        extra = {"split": "guarantee frames: test drives of the calibration comparison split "
                          "off by sequence; disjoint from the perception calibration's drives "
                          "and from the planning test drives",
                 "guarantee_frames": [int(i) for i in guarantee_frames],
                 "test_frames": [int(i) for i in test_frames]}
        files["planning_guarantee"] = save_guarantees(out / "planning" / "guarantee.json",
                                                      guarantees, **extra)
        files["calibration_guarantee"] = save_guarantees(
            guarantee_path(files["calibration_calibration"]), guarantees, **extra)
    files["report"] = out / "report.md"
    timings["report"] = time.perf_counter() - start
    atomic_write_text(files["report"], _report(settings, ds, calibration, planning, files, out,
                                               timings, guarantees))
    echo(f"      {files['report']}")
    return DemoResult(out, calibration, planning, files, timings, guarantees)


@dataclass
class ClassCalibration:
    """The calibration comparison of every class of a store, on one split by drive.

    Attributes
    ----------
    by_class : dict of str to perception.evaluation.Evaluation
        Each class's comparison (:func:`perception.evaluation.evaluate` on
        ``dataset.for_class(name)``), written under ``calibration/<name>/`` when the store has
        several classes, else into ``calibration/`` itself.
    calibrator : PerceptionCalibrator or MultiClassCalibrator
        What the planner uses: the one class's calibrator, or a
        :class:`~perception.calibration.MultiClassCalibrator` of every class's.
    validation_frames, test_frames : ndarray of int
        The split (the same for every class: the classes share the drives).
    metrics : dict
        The one class's metrics; with several classes ``{"split": ..., "classes": {name:
        metrics}}`` (also ``calibration/metrics.json``).
    files : dict of str to Path
        The one class's files; with several: the merged calibration (``calibration``), the
        metrics (``metrics``), and each class's files as ``"<class>_<name>"``.
    """

    by_class: dict
    calibrator: object
    validation_frames: object
    test_frames: object
    metrics: dict
    files: dict

    @property
    def classes(self) -> tuple[str, ...]:
        return tuple(self.by_class)


def calibrate_classes(ds, out_dir, candidates, settings: DemoSettings, *, progress=True,
                      client=None) -> ClassCalibration:
    """Fit and compare the calibration of every class of ``ds`` on the same split by drive.

    Each class gets :func:`calperun_plan.validate.planning_calibrator` of its own class (its
    undetected map on the grid's tiles and the candidates' corridors), fitted on the validation
    drives of its own layer and judged on the test drives by
    :func:`perception.evaluation.evaluate`.

    Parameters
    ----------
    ds : perception.io.Dataset
    out_dir : path-like
    candidates : CorridorSet
    settings : DemoSettings
    progress : bool, default=True
    client : distributed.Client, optional

    Returns
    -------
    ClassCalibration

    Raises
    ------
    RuntimeError
        If the classes' splits differ (they share the drives, so they cannot unless the store
        is inconsistent).
    """

    out = Path(out_dir)
    classes = tuple(ds.classes)
    first = ds[0]
    extent = (first if isinstance(first, Frame) else first.layers[0]).grid().extent
    multi = len(classes) > 1
    by_class = {}
    for name in classes:
        view = ds.for_class(name) if multi else ds
        calibrator = planning_calibrator(candidates, extent, object_class=name,
                                         progress=progress)
        by_class[name] = evaluate(view, out / name if multi else out, calibrator=calibrator,
                                  validation_fraction=settings.validation_fraction,
                                  seed=settings.seed, progress=progress, client=client)
    evs = list(by_class.values())
    val, test = evs[0].validation_frames, evs[0].test_frames
    for ev in evs[1:]:
        if not (np.array_equal(ev.validation_frames, val)
                and np.array_equal(ev.test_frames, test)):
            raise RuntimeError("the classes' splits by drive differ; the store's layers "
                               "disagree on their drives")
    if not multi:
        ev = evs[0]
        return ClassCalibration(by_class, ev.calibrator, val, test, ev.metrics, ev.files)
    calibrator = MultiClassCalibrator([ev.calibrator for ev in evs])
    metrics = {"split": evs[0].metrics["split"],
               "classes": {name: ev.metrics for name, ev in by_class.items()}}
    files = {"calibration": calibrator.save(out / "calibration.json"),
             "metrics": write_json(out / "metrics.json", metrics, indent=1, allow_nan=True)}
    for name, ev in by_class.items():
        files.update({f"{name}_{k}": v for k, v in ev.files.items()})
    return ClassCalibration(by_class, calibrator, val, test, metrics, files)


def check_settings(settings: DemoSettings) -> DemoSettings:
    """Raise ``TypeError`` / ``ValueError``, naming the field, unless ``settings`` can run.

    :func:`run_demo` calls it before writing anything; the CLI calls it before it checks the
    output folder.

    Parameters
    ----------
    settings : DemoSettings

    Returns
    -------
    DemoSettings
        ``settings``, unchanged.
    """

    if not isinstance(settings, DemoSettings):
        raise TypeError(f"settings must be a DemoSettings, got {type(settings).__name__}")
    integer(settings.n_frames, "n_frames", minimum=20)
    integer(settings.sequence_length, "sequence_length", minimum=1)
    integer(settings.seed, "seed", minimum=0)
    if not 0 < settings.validation_fraction < 1:
        raise ValueError("validation_fraction must lie in (0, 1), "
                         f"got {settings.validation_fraction!r}")
    drives = 6 if settings.conformal_delta is not None else 4
    if settings.n_frames // settings.sequence_length < drives:
        raise ValueError(f"n_frames must give at least {drives} drives of sequence_length="
                         f"{settings.sequence_length} frames (to split validation and test by "
                         f"drive, and with a guarantee the test drives again), got "
                         f"{settings.n_frames}")
    if len(settings.budgets) == 0:
        raise ValueError("budgets must hold at least one budget")
    for b in settings.budgets:
        try:
            check_budget(b)
        except ValueError:
            raise ValueError(f"budgets must lie in (0, 1), got {b!r}") from None
    check_bound(settings.bound)
    if not isinstance(settings.presets, tuple) or not settings.presets:
        raise ValueError(f"presets must be a non-empty tuple of preset names, got "
                         f"{settings.presets!r}")
    unknown = [p for p in settings.presets if p not in PRESETS]
    if unknown:
        raise ValueError(f"presets must be names from {sorted(PRESETS)}, got {unknown}")
    if settings.conformal_delta is not None:
        try:
            check_delta(settings.conformal_delta)
        except ValueError:
            raise ValueError(f"conformal_delta must lie in (0, 1) or be None, got "
                             f"{settings.conformal_delta!r}") from None
        if not 0 < settings.conformal_fraction < 1:
            raise ValueError("conformal_fraction must lie in (0, 1), "
                             f"got {settings.conformal_fraction!r}")
        bad = [m for m in settings.conformal_methods if m not in ("uncal", "pw-cal", "obj-cal")]
        if bad or not settings.conformal_methods:
            raise ValueError(f"conformal_methods must be a non-empty selection of uncal, "
                             f"pw-cal, obj-cal, got {settings.conformal_methods!r}")
    if settings.planner not in planner_names():
        raise ValueError(f"planner must be one of {planner_names()}, got {settings.planner!r}")
    return settings


# ---------------------------------------------------------------------------------------------
def _calibration_summary(metrics: dict):
    """Headers and rows of the terminal summary of the calibration comparison."""
    ts = [str(t) for t in metrics["timesteps"]]
    first, last = ts[0], ts[-1]
    rows = []
    for m in ("uncal", "pw-cal", "obj-cal"):
        pres = [metrics["presence"][m][t].get("ece_width", math.nan) for t in (first, last)]
        loc = metrics["location"].get(m, {}).get(first)
        # No matched detection at that timestep (e.g. no test vehicle): no gap to report.
        gap = (max(loc["distance"].get("max_gap", math.nan),
                   loc["direction"].get("max_gap", math.nan)) if loc else math.nan)
        und = metrics["undetected"].get("tiles", metrics["undetected"].get("box"))
        u = und[m][first]["free"].get("ece_width", math.nan) if und else math.nan
        px = (metrics["pixels"][first][m]["ece_width"] if m in metrics["pixels"][first]
              else math.nan)
        rows.append([m, px, pres[0], pres[1], gap, u])
    headers = ["method", "pixel ECE", f"presence ECE t={first}", f"presence ECE t={last}",
               f"location max gap t={first}", f"undetected ECE t={first}"]
    return headers, rows


def _sweep_summary(summary: list[dict], confidence: float):
    pct = int(round(100 * confidence))
    rows = [[r["method"], f"{r['budget']:g}", r["fallback_rate"], r["mean_progress"],
             r["progress_share"],
             f"{r['ok_rate']:.4f} [{r['ok_rate_lo']:.4f}, {r['ok_rate_hi']:.4f}]", r["verdict"]]
            for r in summary if r["method"].endswith(("ROQ", "ROQ conformal"))
            or r["method"] == ORACLE]
    return (["method", "budget", "fallback", "progress [m]", "share of oracle",
             f"collision rate of ok plans [{pct}% CP]", "verdict"], rows)


def _markdown(headers, rows, floatfmt=".4g") -> str:
    return format_table(headers, rows, floatfmt, markdown=True)


def _guarantee_section(settings, guarantees, rel) -> list[str]:
    """The report's section on the distribution-free budget."""
    if not guarantees:
        return []
    g0 = next(iter(guarantees.values()))
    unit = "drives" if g0.metadata.get("unit") == "group" else "frames"
    lines = [
        "## 4. Distribution-free budget (Learn-then-Test)",
        "",
        f"Fitted on {g0.n_frames} frames ({g0.metadata.get('n_units')} {unit}) split off the "
        "test drives by sequence, disjoint from the drives the perception calibration saw and "
        f"from the drives the sweep above is judged on. With probability at least "
        f"1 - δ = {1 - g0.delta:g} over the draw of those drives, ok plans under the certified "
        "internal budget collide at a rate of at most the requested budget (drives as the "
        "exchangeable units). A budget the drives cannot certify brakes on every frame: its "
        "*conformal* rows above are all fallback.",
        "",
    ]
    for method, g in guarantees.items():
        rows = []
        for i, b in enumerate(g.budgets):
            rows.append([f"{b:g}", f"{g.internal[i]:.4g}" if g.certified[i] else "none",
                         int(g.n_ok[i]), int(g.collisions[i]), f"{g.p_values[i]:.3g}",
                         "" if g.certified[i] else int(g.frames_needed[i])])
        lines += [f"### {method}", "",
                  _markdown(["budget", "certified internal budget", "ok plans", "collisions",
                             "p", f"{unit} needed"], rows), ""]
    lines += [f"Guarantee: [{rel['planning_guarantee']}]({rel['planning_guarantee']}), also "
              f"beside the calibration as [{rel['calibration_guarantee']}]"
              f"({rel['calibration_guarantee']}) (`calperun plan --calibration` loads it).", ""]
    return lines


def _calibration_section(calibration, rel) -> list[str]:
    """The report's calibration tables: one class as before; several classes with the per-class
    summary (presence ECE and location miscalibration area, uncal vs obj-cal) first, then each
    class's tables under its name."""

    lines = []
    multi = len(calibration.by_class) > 1
    if multi:
        header, rows = class_table({c: ev.metrics for c, ev in calibration.by_class.items()})
        lines += ["### Per class: presence ECE and location miscalibration area (test drives)",
                  "",
                  "Each class calibrated on its own layer and its own validation ground truth "
                  "(same drives for both classes); presence ECE with equal-width bins, location "
                  "miscalibration area of the distance / direction quantiles (0 is perfect); "
                  "TP / detections: uncal detections at that timestep that match a "
                  "ground-truth object.",
                  "", _markdown(list(header), rows), ""]
    for name, ev in calibration.by_class.items():
        for title, (headers, rows) in report_tables(ev.metrics).items():
            lines += [f"### {name}: {title}" if multi else f"### {title}", "",
                      _markdown(headers, rows), ""]
    figs = [k for k in rel if k.startswith("calibration_") and rel[k].endswith(".png")]
    reports = [k for k in rel if k.startswith("calibration_") and k.endswith("report")]
    lines += ["Figures: " + ", ".join(f"[{k[len('calibration_'):]}]({rel[k]})" for k in figs),
              "", f"Calibration: [{rel['calibration_calibration']}]"
              f"({rel['calibration_calibration']}); full report"
              + ("s: " if multi else ": ")
              + ", ".join(f"[{rel[k]}]({rel[k]})" for k in reports) + ".", ""]
    return lines


def _report(settings, ds, calibration, planning, files, out, timings, guarantees=None) -> str:
    rel = {k: Path(v).relative_to(out).as_posix() for k, v in files.items()}
    split = calibration.metrics["split"]
    lines = [
        "# calperun-plan demo report",
        "",
        "Produced by `calperun demo` with "
        + ", ".join(f"{k}={v}" for k, v in asdict(settings).items()) + ".",
        "",
        "## Data",
        "",
        f"{len(ds)} simulated frames in {len(set(ds.sequences))} drives of "
        f"{settings.sequence_length} frames, over the ETH/UCY pedestrian tracks packaged with "
        f"the library, the drives cycling through the simulator presets "
        f"{', '.join(settings.presets)}"
        + (f"; classes {', '.join(ds.classes)} (vehicles only in the drives of presets "
           "with cars; the others' vehicle layer is a road without cars: the model's false "
           "positives)" if len(ds.classes) > 1 else "")
        + f". Split by drive: {split['validation_frames']} "
        f"validation frames ({split['validation_sequences']} drives) to fit every "
        f"calibration, {split['test_frames']} test frames ({split['test_sequences']} drives) "
        "for every number below"
        + (f" ({len(planning.evaluation.frames)} of them for sections 2 and 3, the other "
           "drives fit the guarantee of section 4)" if guarantees else "")
        + ". Dataset: `dataset/`.",
        "",
        "## 1. Calibration of perception uncertainty",
        "",
        "uncal: extracted from the raw segmentation; pw-cal: from pixel-wise (isotonic) "
        "calibrated probabilities; obj-cal: object-wise calibration (beta calibration of "
        "presence and undetected probability, quantile remapping of location).",
        "",
    ]
    lines += _calibration_section(calibration, rel)

    ev = planning.evaluation
    rows = [[r["predictor"], r["nll"], r["brier"], r["nll_mixed"], r["brier_mixed"],
             r["auc_mixed"], r["mean_prediction"]] for r in ev.metrics()]
    lines += [
        "## 2. Trajectory collision probability (Table-1 analogue)",
        "",
        f"{len(ev.frames)} test frames × {ev.labels.shape[1]} candidate trajectories (the "
        "paper's 25 plus braking); label: the ego footprint meets a logged "
        + ("object of any class (a vehicle as its oriented box, a pedestrian as a disc) "
           if len(ds.classes) > 1 else "pedestrian ")
        + f"at the same timestep (rate {ev.labels.mean():.4f})"
        + ("; the predictors see every class (merged Perception, classes independent; the "
           "cost maps add the classes' probabilities)" if len(ds.classes) > 1 else "")
        + ". 'mixed' metrics use the "
        f"{int(ev.mixed.sum())} frames where some candidates collide and some do not.",
        "",
        _markdown(["predictor", "NLL", "Brier", "NLL (mixed)", "Brier (mixed)", "AUC (mixed)",
                   "mean p"], rows),
        "",
        f"![reliability]({rel['planning_reliability']})",
        "",
        "## 3. Risk-budget sweep, validated against the logged ground truth",
        "",
        f"Each test frame planned under each budget ({planning.settings['planner']} planner, "
        f"{planning.settings['bound']} bound). A plan is *ok* when it claims risk <= budget; "
        "otherwise the planner brakes (fallback). The promise checked: among ok plans the "
        "logged collision rate is at most the budget (Clopper-Pearson interval). Verdict: "
        "*held* when the interval's upper end is at most the budget, *violated* when its lower "
        "end is above it, *not refuted* otherwise (too few plans to tell), *no plans* when "
        "every frame fell back. The *oracle* takes, per frame, the candidate with most "
        f"progress that meets no logged {'object' if len(ds.classes) > 1 else 'pedestrian'} "
        "(braking when every candidate does).",
        "",
    ]
    rows = [[r["method"], f"{r['budget']:g}", r["n_ok"], r["ok_mean_claimed"], r["ok_rate"],
             f"[{r['ok_rate_lo']:.4f}, {r['ok_rate_hi']:.4f}]",
             r["verdict"] if r["verdict"] != "violated" else "**violated**",
             r["fallback_rate"], r["mean_progress"], r["progress_share"], r["rate"]]
            for r in planning.sweep.summary()]
    lines += [_markdown(["method", "budget", "ok plans", "mean claimed (ok)",
                         "collision rate (ok)", f"{int(100 * planning.sweep.confidence)}% CP",
                         "verdict", "fallback", "progress [m]", "share of oracle",
                         "collision rate (all plans)"], rows),
              "", f"![sweep]({rel['planning_sweep']})", "",
              *_guarantee_section(settings, guarantees or {}, rel),
              "## Run time", "",
              _markdown(["stage", "seconds"], [[k, v] for k, v in timings.items()],
                        floatfmt=".1f"), ""]
    return "\n".join(lines)
