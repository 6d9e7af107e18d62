"""``calperun validate``: plans against logged ground truth (Table-1 analogue and risk sweep).

Steps: open a logged dataset (``--dataset``) or simulate one (``--simulate N``, written under
``--out``; ``--presets`` cycles its drives through simulator presets); split it by sequence into
calibration and test frames; fit the perception calibration on the calibration frames (its
undetected-object map on the candidates' own corridors, the region family the planner queries,
and on 10x20 m tiles over the grid: see :func:`calperun_plan.validate.planning_calibrator`) or
load one (``--calibration``); then, on the test frames only, evaluate every candidate's
predicted collision probability against the logged labels and plan each frame under every
budget with each perception method. Tables are printed; ``validation.json``,
``validation.npz`` and the figures are written under ``--out``.

With ``--conformal DELTA`` the calibration drives are split again by sequence
(:func:`calperun_plan.conformal_sweep.split_calibration`, ``--conformal-fraction`` of them):
one part fits the perception calibration, the other the distribution-free budget map of each
method (:mod:`calperun_plan.conformal`), whose plans become the ``<method> ROQ conformal`` rows.
The fitted guarantees are written to ``guarantee.json`` under ``--out`` and, when the
calibration is fitted here, to ``calibration.guarantee.json`` beside ``calibration.json``
(``calperun plan --calibration`` loads it).

``--plugin FILE.py|MODULE[:FUNCTION]`` (repeatable) imports a module of yours before the
arguments are parsed, so that the planners it registers (``register_planner``) join the
``--planner`` choices (:mod:`calperun_plan.registry`); with ``--workers`` / ``--scheduler``
every worker imports it too.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from calperun_plan.commands._common import (
    add_cluster_options,
    add_deprecated,
    add_progress_options,
    budgets,
    cluster_client,
    count,
    library_names,
    load_calibration,
    open_dataset,
    open_unit,
    output_folder,
    progress_enabled,
)
from calperun_plan.conformal_sweep import (
    add_conformal_rows,
    fit_guarantees,
    guarantee_path,
    save_guarantees,
    split_calibration,
    uncertified_notes,
)
from calperun_plan.demo import simulate_scene_mix
from calperun_plan.logs import log_calibrator
from calperun_plan.plan import planner_names
from calperun_plan.registry import load_plugins, plugins_in
from calperun_plan.risk import BOUNDS
from calperun_plan.select import paper_candidates
from calperun_plan.validate import DEFAULT_BUDGETS, evaluate_logs
from perception.calibration import METHODS, PAPER_METHODS, PerceptionCalibrator
from perception.io import split_by_sequence
from perception.scenes.settings import PRESETS
from perception.scenes.simulator import SOURCES

DESCRIPTION = ("Predicted collision probability of every candidate against the logged "
               "collisions (the Table-1 analogue), and a risk-budget sweep whose plans are "
               "judged against the logged ground truth, on a logged or simulated dataset.")


def calibrator_class():
    """:class:`perception.calibration.PerceptionCalibrator` (imported on use: the calibration
    stack is only needed when a method other than "uncal" is evaluated)."""

    return PerceptionCalibrator


PLUGIN = "--plugin"


def before_parsing(argv) -> None:
    """Import the ``--plugin`` modules named in ``argv`` (the command line, unparsed), so that
    the planners they register are among the ``--planner`` choices the parser is built with.
    Called by :func:`calperun_plan.cli.main`; errors name ``--plugin``."""

    load_plugins(plugins_in(argv, PLUGIN), PLUGIN)


def check(args) -> None:
    """Every argument of ``validate`` / ``sweep``, before any work is done.

    Sets ``args.budgets`` to a tuple of checked floats.
    """
    plugins = getattr(args, "plugin", None) or []
    if plugins:
        # Loaded already when the command line went through calperun_plan.cli.main (this
        # is idempotent); a parser built by hand gets them here.
        load_plugins(plugins, PLUGIN)
        if args.planner not in planner_names():
            raise ValueError(f"--planner must be one of {planner_names()}, got "
                             f"{args.planner!r}")
    if (args.dataset is None) == (args.simulate is None):
        raise ValueError("give exactly one of --dataset PATH and --simulate N_FRAMES")
    if args.simulate is not None:
        count(args.simulate, "--simulate", minimum=1)
    count(args.seed, "--seed", minimum=0)
    open_unit(args.validation_fraction, "--validation-fraction")
    open_unit(args.confidence, "--confidence")
    args.budgets = budgets(args.budgets, "--budgets")
    if args.conformal is not None:
        open_unit(args.conformal, "--conformal")
        open_unit(args.conformal_fraction, "--conformal-fraction")
        if args.planner != "select":
            # calibration_outcomes replays the select rule: its guarantee is about that
            # planner's decisions, not another's.
            raise ValueError(f"--conformal: the guarantee is fitted on the select planner's "
                             f"decisions; use --planner select, not {args.planner!r}")
    if args.sequence_length is not None:
        count(args.sequence_length, "--sequence-length", minimum=1)
    if args.dataset is not None and (args.presets != ["default"] or args.sequence_length):
        raise ValueError("--presets and --sequence-length set up --simulate; a --dataset is "
                         "used as logged")


@dataclass
class Prepared:
    """What :func:`prepare` set up: the dataset, its test frames, the calibrator (None when
    only "uncal" is evaluated), the guarantee's calibration frames (None without
    ``--conformal``), where the calibration was saved or loaded from, and notes (lines
    describing what was done)."""

    dataset: object
    test: object
    calibrator: object
    notes: list
    conformal_frames: object = None
    calibration_path: object = None


def _sequences(ds, frames) -> int:
    return len({ds.sequences[int(i)] for i in frames})


def prepare(args, client=None) -> Prepared:
    """Dataset, test frames, calibrator and guarantee frames the arguments ask for (a
    calibrator to fit is fitted on ``client`` when one is given)."""


    check(args)
    progress = progress_enabled(args)
    methods = tuple(args.methods)
    needs_fit = not args.calibration and any(m != "uncal" for m in methods)
    calibrator = load_calibration(args.calibration) if args.calibration else None
    ds = None if args.dataset is None else open_dataset(args.dataset, "--dataset")
    out = output_folder(args.out, "--out")
    notes = []
    if ds is None:
        path = out / "dataset"
        out.mkdir(parents=True, exist_ok=True)
        simulate_scene_mix(path, args.simulate, tuple(args.presets), source=args.source,
                           seed=args.seed, sequence_length=args.sequence_length,
                           progress=progress)
        notes.append(f"simulated {args.simulate} frames ({args.source}, presets "
                     f"{', '.join(args.presets)}, seed {args.seed}) into {path}")
        ds = open_dataset(path, "--simulate")
    fraction = args.validation_fraction
    conformal = args.conformal is not None
    if needs_fit or conformal or len(set(ds.sequences)) > 1:
        fit_part, test = split_by_sequence(ds, (fraction, 1 - fraction), seed=args.seed)
    else:  # nothing to fit and a single sequence: every frame is a test frame
        fit_part, test = np.zeros(0, dtype=np.int64), np.arange(len(ds))
    conformal_frames = None
    if conformal and needs_fit:
        with library_names({"frames": "--validation-fraction", "fraction":
                            "--conformal-fraction"}):
            fit_part, conformal_frames = split_calibration(ds.sequences, fit_part,
                                                           args.conformal_fraction, args.seed)
    elif conformal:  # nothing is fitted here: every calibration drive fits the guarantee
        conformal_frames = fit_part
    calibration_path = None
    if calibrator is not None:
        calibration_path = Path(args.calibration)
        notes.append(f"loaded calibration {args.calibration}")
    elif needs_fit:
        # one calibrator per class for a store of several (calperun_plan.logs)
        calibrator = log_calibrator(ds, paper_candidates(), progress=progress,
                                    roq="roq-cal" in methods)
        calibrator.fit(ds, fit_part, client=client)
        calibration_path = calibrator.save(Path(out) / "calibration.json")
        notes.append(f"fitted calibration on {len(fit_part)} frames "
                     f"({_sequences(ds, fit_part)} sequences), saved {calibration_path}")
    if conformal_frames is not None:
        why = ("drives disjoint from the perception calibration's and the test drives"
               if needs_fit else "the calibration drives (the loaded calibration must not have "
               "been fitted on them)" if calibrator is not None else "the calibration drives")
        notes.append(f"guarantee frames: {len(conformal_frames)} "
                     f"({_sequences(ds, conformal_frames)} sequences), {why}")
    notes.append(f"test frames: {len(test)} of {len(ds)} ({_sequences(ds, test)} sequences)")
    return Prepared(ds, test, calibrator, notes, conformal_frames,
                    calibration_path if needs_fit else None)


def evaluate(args):
    """Run :func:`calperun_plan.validate.evaluate_logs` as the arguments say; with
    ``--conformal``, fit the guarantees, add their rows and save them."""

    with cluster_client(args) as client:  # the calibrator's fit runs on it too
        if client is not None and getattr(args, "plugin", None):
            from calperun_plan.registry_cluster import install_plugins

            install_plugins(client, args.plugin, PLUGIN)
        prep = prepare(args, client)
        for n in prep.notes:
            print(n)
        progress = progress_enabled(args)
        report = evaluate_logs(prep.dataset, prep.test, prep.calibrator,
                               methods=tuple(args.methods), budgets=args.budgets,
                               bound=args.bound, planner=args.planner,
                               confidence=args.confidence, progress=progress, client=client)
    if args.conformal is not None:
        conformal(args, prep, report, progress)
    return report


def conformal(args, prep: Prepared, report, progress: bool) -> dict:
    """Fit one guarantee per method on the guarantee frames, print what each certifies (and
    why a budget is not), add the conformal rows to ``report`` and save the guarantees."""

    methods = tuple(args.methods)
    guarantees = fit_guarantees(prep.dataset, prep.conformal_frames, prep.calibrator,
                                methods=methods, budgets=args.budgets, delta=args.conformal,
                                bound=args.bound, progress=progress)
    for method, g in guarantees.items():
        print(f"\nGuarantee for {method} (delta {g.delta:g}, {g.metadata['n_units']} "
              f"{'drives' if g.metadata['unit'] == 'group' else 'frames'}):")
        print(g.table())
    for line in uncertified_notes(guarantees, args.budgets):
        print(f"note: {line}")
    add_conformal_rows(report, prep.dataset, prep.calibrator, guarantees,
                       planner=args.planner, progress=progress)
    extra = {"split": "guarantee frames: drives of the calibration split, disjoint by "
                      "sequence from the perception calibration's and the test frames",
             "guarantee_frames": [int(i) for i in prep.conformal_frames],
             "test_frames": [int(i) for i in prep.test]}
    saved = [save_guarantees(Path(args.out) / "guarantee.json", guarantees, **extra)]
    if prep.calibration_path is not None:
        saved.append(save_guarantees(guarantee_path(prep.calibration_path), guarantees,
                                     **extra))
    for path in saved:
        print(f"guarantee: {path}")
    return guarantees


def run(args) -> int:
    report = evaluate(args)
    ev = report.evaluation
    print(f"\nPredicted collision probability vs logged collisions: {len(ev.frames)} frames x "
          f"{ev.labels.shape[1]} candidates, collision rate {ev.labels.mean():.4f}, "
          f"{int(ev.mixed.sum())} frames with both labels")
    print(ev.table())
    print(f"\nRisk sweep ({report.settings['planner']} planner, {report.settings['bound']} "
          f"bound)")
    print(report.sweep.table())
    for kind, path in report.save(args.out).items():
        print(f"{kind}: {path}")
    return 0


def add_arguments(p, out: str = "validation") -> None:
    """The arguments ``validate`` and ``sweep`` share (``out``: the default folder)."""

    src = p.add_argument_group("data")
    src.add_argument("--dataset", help="logged dataset to validate on")
    src.add_argument("--simulate", type=int, metavar="N_FRAMES",
                     help="simulate a dataset of this many frames instead")
    src.add_argument("--source", choices=SOURCES, default=SOURCES[0],
                     help=f"pedestrian tracks of the simulation (default {SOURCES[0]})")
    src.add_argument("--presets", nargs="+", choices=sorted(PRESETS), default=["default"],
                     metavar="PRESET",
                     help="simulator presets the simulated drives cycle through (default "
                          "default; dense-crowd and crossing-traffic make budgets bind)")
    src.add_argument("--sequence-length", type=int, metavar="FRAMES",
                     help="frames per simulated drive (default: the simulator's)")
    src.add_argument("--seed", type=int, default=0,
                     help="seed of the simulation and of the sequence split")
    src.add_argument("--calibration", help="saved calibration to use instead of fitting one")
    fraction = src.add_mutually_exclusive_group()
    fraction.add_argument("--validation-fraction", type=float, default=0.3,
                          help="share of frames (whole sequences) to fit the calibration on "
                               "(default 0.3)")
    add_deprecated(fraction, "--calibration-fraction", "--validation-fraction",
                   "validation_fraction", type=float)
    p.add_argument("--methods", nargs="+", choices=METHODS, default=list(PAPER_METHODS),
                   help="perception methods (default: the paper's three; roq-cal fits or "
                        "needs the region-level ROQ maps)")
    p.add_argument("--budgets", nargs="+", type=float, default=list(DEFAULT_BUDGETS),
                   help="risk budgets")
    p.add_argument("--bound", choices=BOUNDS, default="union", help="risk bound of the planner")
    p.add_argument("--planner", choices=planner_names(), default="select",
                   help="planner (default select); a planner of yours joins these choices "
                        "through --plugin")
    p.add_argument(PLUGIN, action="append", default=[], metavar="FILE.py|MODULE[:FUNCTION]",
                   help="import this Python file or module first (repeatable), so that the "
                        "planners it registers with calperun_plan.plan.register_planner(NAME, "
                        "planner) can be named by --planner; with :FUNCTION that function is "
                        "registered under its own name. Example: --plugin "
                        "examples/your_own_planner.py --planner lane-change")
    p.add_argument("--confidence", type=float, default=0.99,
                   help="of the Clopper-Pearson intervals (default 0.99)")
    conf = p.add_argument_group("distribution-free budget")
    conf.add_argument("--conformal", type=float, metavar="DELTA",
                      help="also plan each method under a budget map certified with "
                           "probability 1 - DELTA (Learn-then-Test, drives as units) and add "
                           "'<method> ROQ conformal' rows; DELTA in (0, 1). The calibration "
                           "drives are split by sequence: --conformal-fraction of them fit "
                           "the map, the rest the perception calibration, so neither shares "
                           "a drive with the other or with the test drives")
    conf.add_argument("--conformal-fraction", type=float, default=0.5,
                      help="share of the calibration frames (whole drives) that fit the "
                           "budget map (default 0.5)")
    p.add_argument("--out", default=out, help=f"output folder (default {out})")
    add_progress_options(p)
    add_cluster_options(p)
