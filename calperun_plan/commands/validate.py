"""``calperun validate``: plans against logged ground truth (Table-1 analogue and risk sweep).

Steps: open a logged dataset (``--dataset``) or simulate one (``--simulate N``, written under
``--out``); split it by sequence into calibration and test frames; fit the perception
calibration on the calibration frames (its undetected-object map on the candidates' own
corridors, the region family the planner queries, and on 10x20 m tiles over the grid: see
:func:`calperun_plan.validate.planning_calibrator`) or load one (``--calibration``); then, on the
test frames only, evaluate every candidate's predicted collision probability against the
logged labels and plan each frame under every budget with each perception method. Tables are
printed; ``validation.json``, ``validation.npz`` and the figures are written under ``--out``.
"""

from __future__ import annotations

from pathlib import Path

from calperun_plan.commands._common import (
    add_deprecated,
    add_progress_options,
    budgets,
    count,
    load_calibration,
    open_dataset,
    open_unit,
    output_folder,
    progress_enabled,
)

HELP = "plans vs logged ground truth: Table-1 analogue and sweep"
DESCRIPTION = ("Predicted collision probability of every candidate against the logged "
               "collisions (the Table-1 analogue), and a risk-budget sweep whose plans are "
               "judged against the logged ground truth, on a logged or simulated dataset.")


def calibrator_class():
    """:class:`perception.calibration.PerceptionCalibrator` (imported on use: the calibration
    stack is only needed when a method other than "uncal" is evaluated)."""
    from perception.calibration import PerceptionCalibrator

    return PerceptionCalibrator


def check(args) -> None:
    """Every argument of ``validate`` / ``sweep``, before any work is done.

    Sets ``args.budgets`` to a tuple of checked floats.
    """
    if (args.dataset is None) == (args.simulate is None):
        raise ValueError("give exactly one of --dataset PATH and --simulate N_FRAMES")
    if args.simulate is not None:
        count(args.simulate, "--simulate", minimum=1)
    count(args.seed, "--seed", minimum=0)
    open_unit(args.validation_fraction, "--validation-fraction")
    open_unit(args.confidence, "--confidence")
    args.budgets = budgets(args.budgets, "--budgets")


def prepare(args):
    """Dataset, test frames and calibrator the arguments ask for.

    Returns
    -------
    dataset, test_frames, calibrator (or None when only "uncal" is evaluated), notes (list of
    str describing what was done)
    """
    import numpy as np

    from calperun_plan.select import paper_candidates
    from calperun_plan.validate import planning_calibrator
    from perception.io import split_by_sequence

    check(args)
    progress = progress_enabled(args)
    methods = tuple(args.methods)
    needs_fit = not args.calibration and any(m != "uncal" for m in methods)
    calibrator = load_calibration(args.calibration) if args.calibration else None
    ds = None if args.dataset is None else open_dataset(args.dataset, "--dataset")
    out = output_folder(args.out, "--out")
    notes = []
    if ds is None:
        from perception.scenes.simulator import simulate_dataset

        path = out / "dataset"
        out.mkdir(parents=True, exist_ok=True)
        simulate_dataset(path, args.simulate, source=args.source, seed=args.seed,
                         progress=progress, overwrite=True)
        notes.append(f"simulated {args.simulate} frames ({args.source}, seed {args.seed}) "
                     f"into {path}")
        ds = open_dataset(path, "--simulate")
    fraction = args.validation_fraction
    if needs_fit or len(set(ds.sequences)) > 1:
        fit_part, test = split_by_sequence(ds, (fraction, 1 - fraction), seed=args.seed)
    else:  # nothing to fit and a single sequence: every frame is a test frame
        fit_part, test = np.zeros(0, dtype=np.int64), np.arange(len(ds))
    if calibrator is not None:
        notes.append(f"loaded calibration {args.calibration}")
    elif needs_fit:
        calibrator = planning_calibrator(paper_candidates(), ds[0].grid().extent,
                                         progress=progress)
        calibrator.fit(ds, fit_part)
        saved = calibrator.save(Path(out) / "calibration.json")
        notes.append(f"fitted calibration on {len(fit_part)} frames "
                     f"({len(set(ds.sequences[i] for i in fit_part))} sequences), saved {saved}")
    notes.append(f"test frames: {len(test)} of {len(ds)} "
                 f"({len(set(ds.sequences[i] for i in test))} sequences)")
    return ds, test, calibrator, notes


def evaluate(args):
    """Run :func:`calperun_plan.validate.evaluate_logs` as the arguments say."""
    from calperun_plan.validate import evaluate_logs

    ds, test, calibrator, notes = prepare(args)
    for n in notes:
        print(n)
    return evaluate_logs(ds, test, calibrator, methods=tuple(args.methods),
                         budgets=args.budgets, bound=args.bound, planner=args.planner,
                         confidence=args.confidence, progress=progress_enabled(args))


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
    from calperun_plan.plan import planner_names
    from calperun_plan.risk import BOUNDS
    from calperun_plan.validate import DEFAULT_BUDGETS
    from perception.calibration.bundle import METHODS
    from perception.scenes.simulator import SOURCES

    src = p.add_argument_group("data")
    src.add_argument("--dataset", help="logged dataset to validate on")
    src.add_argument("--simulate", type=int, metavar="N_FRAMES",
                     help="simulate a dataset of this many frames instead")
    src.add_argument("--source", choices=SOURCES, default=SOURCES[0],
                     help=f"pedestrian tracks of the simulation (default {SOURCES[0]})")
    src.add_argument("--seed", type=int, default=0,
                     help="seed of the simulation and of the sequence split")
    src.add_argument("--calibration", help="saved calibration to use instead of fitting one")
    fraction = src.add_mutually_exclusive_group()
    fraction.add_argument("--validation-fraction", type=float, default=0.3,
                          help="share of frames (whole sequences) to fit the calibration on "
                               "(default 0.3)")
    add_deprecated(fraction, "--calibration-fraction", "--validation-fraction",
                   "validation_fraction", type=float)
    p.add_argument("--methods", nargs="+", choices=METHODS, default=list(METHODS),
                   help="perception methods")
    p.add_argument("--budgets", nargs="+", type=float, default=list(DEFAULT_BUDGETS),
                   help="risk budgets")
    p.add_argument("--bound", choices=BOUNDS, default="union", help="risk bound of the planner")
    p.add_argument("--planner", choices=planner_names(), default="select", help="planner")
    p.add_argument("--confidence", type=float, default=0.99,
                   help="of the Clopper-Pearson intervals (default 0.99)")
    p.add_argument("--out", default=out, help=f"output folder (default {out})")
    add_progress_options(p)
