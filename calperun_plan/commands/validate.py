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

import numpy as np

from calperun_plan.plan import planner_names
from calperun_plan.risk import BOUNDS
from calperun_plan.validate import DEFAULT_BUDGETS, METHODS


def calibrator_class():
    """:class:`perception.calibration.PerceptionCalibrator` (imported on use: the calibration
    stack is only needed when a method other than "uncal" is evaluated)."""
    from perception.calibration import PerceptionCalibrator

    return PerceptionCalibrator


def prepare(args):
    """Dataset, test frames and calibrator the arguments ask for.

    Returns
    -------
    dataset, test_frames, calibrator (or None when only "uncal" is evaluated), notes (list of
    str describing what was done)
    """
    from calperun_plan.select import paper_candidates
    from calperun_plan.validate import planning_calibrator
    from perception.io import open_dataset, split_by_sequence

    notes = []
    out = Path(args.out)
    if (args.dataset is None) == (args.simulate is None):
        raise ValueError("give exactly one of --dataset PATH and --simulate N_FRAMES")
    if args.simulate is not None:
        from perception.scenes.simulator import simulate_dataset

        path = out / "dataset"
        out.mkdir(parents=True, exist_ok=True)
        simulate_dataset(path, args.simulate, source=args.source, seed=args.seed,
                         progress=True, overwrite=True)
        notes.append(f"simulated {args.simulate} frames ({args.source}, seed {args.seed}) "
                     f"into {path}")
    else:
        path = Path(args.dataset)
    ds = open_dataset(path)
    methods = tuple(args.methods)
    if not 0 < args.calibration_fraction < 1:
        raise ValueError(f"--calibration-fraction must lie in (0, 1), "
                         f"got {args.calibration_fraction}")
    needs_fit = not args.calibration and any(m != "uncal" for m in methods)
    if needs_fit or len(set(ds.sequences)) > 1:
        fit_part, test = split_by_sequence(ds, (args.calibration_fraction,
                                                1 - args.calibration_fraction), seed=args.seed)
    else:  # nothing to fit and a single sequence: every frame is a test frame
        fit_part, test = np.zeros(0, dtype=np.int64), np.arange(len(ds))
    calibrator = None
    if args.calibration:
        calibrator = calibrator_class().load(args.calibration)
        notes.append(f"loaded calibration {args.calibration}")
    elif needs_fit:
        calibrator = planning_calibrator(paper_candidates(), ds[0].grid().extent)
        calibrator.fit(ds, fit_part)
        saved = calibrator.save(out / "calibration.json")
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
    report = evaluate_logs(ds, test, calibrator, methods=tuple(args.methods),
                           budgets=tuple(args.budgets), bound=args.bound,
                           planner=args.planner, confidence=args.confidence)
    return report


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


def add_arguments(p) -> None:
    """The arguments ``validate`` and ``sweep`` share."""
    src = p.add_argument_group("data")
    src.add_argument("--dataset", help="logged dataset to validate on")
    src.add_argument("--simulate", type=int, metavar="N_FRAMES",
                     help="simulate a dataset of this many frames instead")
    src.add_argument("--source", choices=("eth-ucy", "synthetic"), default="eth-ucy",
                     help="pedestrian tracks of the simulation (default eth-ucy)")
    src.add_argument("--seed", type=int, default=0,
                     help="seed of the simulation and of the sequence split")
    src.add_argument("--calibration", help="saved calibration to use instead of fitting one")
    src.add_argument("--calibration-fraction", type=float, default=0.3,
                     help="share of frames (whole sequences) to fit the calibration on")
    p.add_argument("--methods", nargs="+", choices=METHODS, default=list(METHODS),
                   help="perception methods")
    p.add_argument("--budgets", nargs="+", type=float, default=list(DEFAULT_BUDGETS),
                   help="risk budgets")
    p.add_argument("--bound", choices=BOUNDS, default="union", help="risk bound of the planner")
    p.add_argument("--planner", choices=planner_names(), default="select", help="planner")
    p.add_argument("--confidence", type=float, default=0.99,
                   help="of the Clopper-Pearson intervals")
    p.add_argument("--out", default="validation", help="output folder")


def register(subparsers) -> None:
    p = subparsers.add_parser("validate",
                              help="plans vs logged ground truth: Table-1 analogue and sweep")
    add_arguments(p)
    p.set_defaults(func=run)
