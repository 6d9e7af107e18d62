"""``calperun evaluate``: the paper's calibration comparison on a logged dataset.

Splits the dataset by sequence, fits every calibration map on the validation part, compares
uncal / pw-cal / obj-cal on the test part and writes ``report.md``, ``metrics.json``,
``calibration.json`` and PNG figures into ``--out``; the tables are also printed. The ROQ
itself is judged too, over corridor families (swept corridors at t = 0, footprint boxes and
step corridors at every t), for each of ``--methods``; ``--methods ... roq-cal`` also fits the
region-level ROQ maps on the validation part (:mod:`perception.roq_reliability`).
"""

from __future__ import annotations

from calperun_plan.commands._common import (
    add_cluster_options,
    add_deprecated,
    add_progress_options,
    cluster_client,
    count,
    open_dataset,
    open_unit,
    output_folder,
    progress_enabled,
)
from perception.calibration import (
    METHODS,
    PAPER_METHODS,
    PerceptionCalibrator,
    default_region,
    region_tiles,
)
from perception.classes import CLASSES
from perception.evaluation import evaluate, report_tables
from perception.tables import format_table

DESCRIPTION = ("Split a logged dataset by sequence, fit every calibration map on the "
               "validation part and compare uncal / pw-cal / obj-cal on the test part; writes "
               "report.md, metrics.json, calibration.json and figures into --out.")


def run(args) -> int:
    fraction = open_unit(args.validation_fraction, "--validation-fraction")
    seed = count(args.seed, "--seed", minimum=0)
    n_bins = count(args.bins, "--bins", minimum=1)
    ds = open_dataset(args.dataset, "--dataset")
    if len(ds) == 0:
        raise ValueError(f"--dataset {args.dataset!r} holds no frames")
    out = output_folder(args.out, "--out")
    classes = ds.classes if args.object_class is None else (args.object_class,)
    if args.object_class is not None and args.object_class not in ds.classes:
        raise ValueError(f"--object-class {args.object_class!r} is not a class of --dataset "
                         f"{args.dataset!r}; it holds {list(ds.classes)}")
    several = len(ds.classes) > 1
    for name in classes:
        # A store of several classes: each class on its own layer, into out/<class>/.
        view = ds.for_class(name) if several else ds
        target = output_folder(out / name, "--out") if several else out
        _evaluate_one(args, view, target, name, fraction, seed, n_bins)
    return 0


def _evaluate_one(args, ds, out, object_class, fraction, seed, n_bins) -> None:
    if args.undetected_regions == "tiles":
        family = region_tiles(ds[0].grid().extent)
    else:
        family = [default_region()]
    progress = progress_enabled(args)
    methods = tuple(args.methods)
    calibrator = PerceptionCalibrator(family, undetected_fit=args.undetected_fit,
                                      progress=progress, roq="roq-cal" in methods,
                                      object_class=object_class)
    with cluster_client(args) as client:
        result = evaluate(ds, out, calibrator=calibrator, validation_fraction=fraction,
                          seed=seed, n_bins=n_bins, progress=progress, client=client,
                          roq_methods=methods if args.roq else None)
    split = result.metrics["split"]
    print(f"Calibration comparison of {object_class} on {args.dataset}: "
          f"{split['validation_frames']} validation frames, {split['test_frames']} test frames "
          f"(split by sequence, seed {seed})")
    for title, (headers, rows) in report_tables(result.metrics).items():
        print(f"\n{title}")
        print(format_table(headers, rows))
    print(f"\nWrote {result.files['report']} with {len(result.files) - 3} figures, "
          f"{result.files['metrics']} and {result.files['calibration']}")


def add_arguments(p) -> None:
    data = p.add_mutually_exclusive_group(required=True)
    data.add_argument("--dataset", help="logged dataset (calperun simulate --out ...)")
    add_deprecated(data, "--data", "--dataset", "dataset")
    p.add_argument("--out", required=True, help="folder for the report, figures and JSON")
    p.add_argument("--validation-fraction", type=float, default=0.2,
                   help="share of frames (whole sequences) to calibrate on (default 0.2)")
    p.add_argument("--seed", type=int, default=0, help="seed of the split (default 0)")
    p.add_argument("--bins", type=int, default=10, help="ECE bins for objects (default 10)")
    p.add_argument("--object-class", choices=sorted(CLASSES),
                   help="the class to evaluate in a store of several classes (default: each "
                        "of them, into --out/<class>/)")
    p.add_argument("--undetected-regions", choices=("tiles", "box"), default="tiles",
                   help="region family the undetected-object map is fitted on: copies of the "
                        "10x20 m box tiling the grid, or the one box ahead (default tiles)")
    p.add_argument("--undetected-fit", choices=("free", "all"), default="free",
                   help="fit the undetected map on regions free of detection masks (the "
                        "paper) or on all of them (default free)")
    p.add_argument("--methods", nargs="+", choices=METHODS, default=list(PAPER_METHODS),
                   help="perception methods whose ROQ reliability is reported (default: the "
                        "paper's three; roq-cal also fits the region-level ROQ maps)")
    p.add_argument("--no-roq", dest="roq", action="store_false",
                   help="skip the ROQ reliability over corridor families (it perceives every "
                        "test frame once more, serially)")
    add_progress_options(p)
    add_cluster_options(p)
