"""The whole pipeline on embedded data, end to end: what ``calperun demo`` runs.

1. **Simulate** a logged dataset from the real pedestrian tracks packaged with the library
   (ETH/UCY sample; no network, no files outside the package).
2. **Calibrate and evaluate perception**: split by sequence, fit every calibrator on the
   validation drives only, and compare uncalibrated, pixel-wise and object-wise calibrated
   uncertainty on the test drives (the method paper's calibration tables).
3. **Plan and validate**: on the test drives, the Table-1 comparison (predicted collision
   probability of the 25 candidate trajectories against the logged collisions) and a risk
   budget sweep, whose plans are judged against the logged ground truth.
4. **Report**: ``report.md`` with every table, the figures (PNG) and the fitted calibrations
   (JSON) in one folder.

The same seed gives the same numbers.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

from calperun_plan.sweep import ORACLE
from calperun_plan.validate import DEFAULT_BUDGETS

#: Budgets of the risk sweep: the validation's defaults.
BUDGETS = DEFAULT_BUDGETS


def simulate_scene_mix(path, n_frames: int, presets=("default",), *, source: str = "eth-ucy",
                       seed: int = 0, sequence_length: int | None = None, data_dir=None,
                       progress: bool = False) -> Path:
    """Simulate a dataset whose drives cycle through simulator presets, and write it.

    Drive k is drive k of :func:`perception.scenes.simulator.simulate_sequence` under preset
    ``presets[k % len(presets)]`` (so it is the same drive whatever else is simulated), its
    sequence name prefixed with the preset (``"dense-crowd/eth-ucy-s0-0003"``). The default
    preset's sparse sidewalks rarely make a budget bind; "dense-crowd" and "crossing-traffic"
    put pedestrians in the candidates' way, so fallback and collision rates move with the
    budget.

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
    from perception.io import write_dataset
    from perception.scenes import SimulatorSettings
    from perception.scenes.eth_ucy import load_scenes
    from perception.scenes.simulator import simulate_sequence
    from perception.validation import integer

    n_frames = integer(n_frames, "n_frames", minimum=1)
    presets = tuple(presets)
    if not presets:
        raise ValueError("presets must name at least one preset")
    changes = {} if sequence_length is None else {"sequence_length": sequence_length}
    settings = [SimulatorSettings.preset(name, **changes) for name in presets]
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
        good as the number of validation drives, so the demo uses short drives (5 s) to have
        many of them.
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
    """

    n_frames: int = 700
    sequence_length: int = 10
    validation_fraction: float = 0.3
    seed: int = 0
    budgets: tuple = BUDGETS
    bound: str = "boole"
    planner: str = "select"


#: A small run for a first look and for CI (about a minute on two cores).
QUICK = DemoSettings(n_frames=160, sequence_length=8)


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
    """

    out_dir: Path
    calibration: object
    planning: object
    files: dict = field(default_factory=dict)
    timings: dict = field(default_factory=dict)


def run_demo(out_dir, settings: DemoSettings = DemoSettings(), *, progress: bool = True,
             echo: Callable[[str], None] = print) -> DemoResult:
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

    Returns
    -------
    DemoResult
    """
    import warnings

    from calperun_plan.select import paper_candidates
    from calperun_plan.validate import evaluate_logs, planning_calibrator
    from perception.atomic import atomic_write_text
    from perception.evaluation import evaluate
    from perception.io import open_dataset
    from perception.scenes import SimulatorSettings, simulate_dataset
    from perception.scenes.eth_ucy import packaged_data_dir
    from perception.tables import format_table

    check_settings(settings)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    timings = {}

    # 1. Simulate ------------------------------------------------------------------------
    echo(f"[1/4] Simulating {settings.n_frames} frames over the packaged ETH/UCY tracks "
         f"(seed {settings.seed})")
    start = time.perf_counter()
    sim = SimulatorSettings(sequence_length=settings.sequence_length)
    path = simulate_dataset(out / "dataset", settings.n_frames, source="eth-ucy",
                            seed=settings.seed, settings=sim, data_dir=packaged_data_dir(),
                            progress=progress, overwrite=True)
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
    calibrator = planning_calibrator(candidates, ds[0].grid().extent, progress=progress)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        calibration = evaluate(ds, out / "calibration", calibrator=calibrator,
                               validation_fraction=settings.validation_fraction,
                               seed=settings.seed, progress=progress)
    timings["calibrate"] = time.perf_counter() - start
    split = calibration.metrics["split"]
    echo(f"      validation: {split['validation_frames']} frames in "
         f"{split['validation_sequences']} drives; test: {split['test_frames']} frames in "
         f"{split['test_sequences']} drives")
    for w in caught:
        echo(f"      note: {w.message}")
    echo(format_table(*_calibration_summary(calibration.metrics), floatfmt=".4f"))

    # 3. Plan and validate -------------------------------------------------------------------
    echo(f"[3/4] Planning the test frames ({settings.planner} planner, {settings.bound} bound) "
         "and checking every plan against the logged ground truth")
    start = time.perf_counter()
    planning = evaluate_logs(ds, calibration.test_frames, calibration.calibrator,
                             budgets=tuple(settings.budgets), bound=settings.bound,
                             planner=settings.planner, candidates=candidates,
                             progress=progress)
    timings["plan"] = time.perf_counter() - start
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
    files["report"] = out / "report.md"
    timings["report"] = time.perf_counter() - start
    atomic_write_text(files["report"], _report(settings, ds, calibration, planning, files, out,
                                               timings))
    echo(f"      {files['report']}")
    return DemoResult(out, calibration, planning, files, timings)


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
    from calperun_plan.chance import check_budget
    from calperun_plan.plan import planner_names
    from calperun_plan.risk import check_bound
    from perception.validation import integer

    if not isinstance(settings, DemoSettings):
        raise TypeError(f"settings must be a DemoSettings, got {type(settings).__name__}")
    integer(settings.n_frames, "n_frames", minimum=20)
    integer(settings.sequence_length, "sequence_length", minimum=1)
    integer(settings.seed, "seed", minimum=0)
    if not 0 < settings.validation_fraction < 1:
        raise ValueError("validation_fraction must lie in (0, 1), "
                         f"got {settings.validation_fraction!r}")
    if settings.n_frames // settings.sequence_length < 4:
        raise ValueError(f"n_frames must give at least 4 drives of sequence_length="
                         f"{settings.sequence_length} frames (to split validation and test by "
                         f"drive), got {settings.n_frames}")
    if len(settings.budgets) == 0:
        raise ValueError("budgets must hold at least one budget")
    for b in settings.budgets:
        try:
            check_budget(b)
        except ValueError:
            raise ValueError(f"budgets must lie in (0, 1), got {b!r}") from None
    check_bound(settings.bound)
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
        gap = (max(loc["distance"]["max_gap"], loc["direction"]["max_gap"]) if loc
               else math.nan)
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
            for r in summary if r["method"].endswith("ROQ") or r["method"] == ORACLE]
    return (["method", "budget", "fallback", "progress [m]", "share of oracle",
             f"collision rate of ok plans [{pct}% CP]", "verdict"], rows)


def _markdown(headers, rows, floatfmt=".4g") -> str:
    from perception.tables import format_table

    return format_table(headers, rows, floatfmt, markdown=True)


def _report(settings, ds, calibration, planning, files, out, timings) -> str:
    from perception.evaluation import report_tables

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
        f"the library. Split by drive: {split['validation_frames']} validation frames "
        f"({split['validation_sequences']} drives) to fit every calibration, "
        f"{split['test_frames']} test frames ({split['test_sequences']} drives) for every "
        "number below. Dataset: `dataset/`.",
        "",
        "## 1. Calibration of perception uncertainty",
        "",
        "uncal: extracted from the raw segmentation; pw-cal: from pixel-wise (isotonic) "
        "calibrated probabilities; obj-cal: object-wise calibration (beta calibration of "
        "presence and undetected probability, quantile remapping of location).",
        "",
    ]
    for title, (headers, rows) in report_tables(calibration.metrics).items():
        lines += [f"### {title}", "", _markdown(headers, rows), ""]
    figs = [k for k in rel if k.startswith("calibration_") and rel[k].endswith(".png")]
    lines += ["Figures: " + ", ".join(f"[{k[len('calibration_'):]}]({rel[k]})" for k in figs),
              "", f"Calibration: [{rel['calibration_calibration']}]"
              f"({rel['calibration_calibration']}); full report: "
              f"[{rel['calibration_report']}]({rel['calibration_report']}).", ""]

    ev = planning.evaluation
    rows = [[r["predictor"], r["nll"], r["brier"], r["nll_mixed"], r["brier_mixed"],
             r["auc_mixed"], r["mean_prediction"]] for r in ev.metrics()]
    lines += [
        "## 2. Trajectory collision probability (Table-1 analogue)",
        "",
        f"{len(ev.frames)} test frames × {ev.labels.shape[1]} candidate trajectories (the "
        "paper's 25 plus braking); label: the ego footprint meets a logged pedestrian at the "
        f"same timestep (rate {ev.labels.mean():.4f}). 'mixed' metrics use the "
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
        "progress that meets no logged pedestrian (braking when every candidate does).",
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
              "## Run time", "",
              _markdown(["stage", "seconds"], [[k, v] for k, v in timings.items()],
                        floatfmt=".1f"), ""]
    return "\n".join(lines)
