"""``calperun evaluate``: the paper's calibration comparison on a logged dataset.

Splits the dataset by sequence, fits every calibration map on the validation part, compares
uncal / pw-cal / obj-cal on the test part and writes ``report.md``, ``metrics.json``,
``calibration.json`` and PNG figures into ``--out``; the tables are also printed.
"""

from __future__ import annotations

from perception.tables import format_table


def run(args) -> int:
    from perception.calibration import PerceptionCalibrator, default_region, region_tiles
    from perception.evaluation import evaluate, report_tables
    from perception.io import open_dataset

    ds = open_dataset(args.data)
    if len(ds) == 0:
        raise ValueError(f"--data {args.data} holds no frames")
    if args.undetected_regions == "tiles":
        family = region_tiles(ds[0].grid().extent)
    else:
        family = [default_region()]
    calibrator = PerceptionCalibrator(family, undetected_fit=args.undetected_fit,
                                      progress=not args.no_progress)
    result = evaluate(ds, args.out, calibrator=calibrator,
                      validation_fraction=args.validation_fraction, seed=args.seed,
                      n_bins=args.bins, progress=not args.no_progress)
    split = result.metrics["split"]
    print(f"Calibration comparison on {args.data}: {split['validation_frames']} validation "
          f"frames, {split['test_frames']} test frames (split by sequence, seed {args.seed})")
    for title, (headers, rows) in report_tables(result.metrics).items():
        print(f"\n{title}")
        print(format_table(headers, rows))
    print(f"\nWrote {result.files['report']} with {len(result.files) - 3} figures, "
          f"{result.files['metrics']} and {result.files['calibration']}")
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "evaluate", help="compare uncalibrated, pixel-wise and object-wise calibrated perception")
    p.add_argument("--data", required=True, help="logged dataset (calperun simulate --out ...)")
    p.add_argument("--out", required=True, help="folder for the report, figures and JSON")
    p.add_argument("--validation-fraction", type=float, default=0.2,
                   help="share of frames (whole sequences) to calibrate on (default 0.2)")
    p.add_argument("--seed", type=int, default=0, help="seed of the split (default 0)")
    p.add_argument("--bins", type=int, default=10, help="ECE bins for objects (default 10)")
    p.add_argument("--undetected-regions", choices=("tiles", "box"), default="tiles",
                   help="region family the undetected-object map is fitted on: copies of the "
                        "10x20 m box tiling the grid, or the one box ahead (default tiles)")
    p.add_argument("--undetected-fit", choices=("free", "all"), default="free",
                   help="fit the undetected map on regions free of detection masks (the "
                        "paper) or on all of them (default free)")
    p.add_argument("--no-progress", action="store_true", help="hide progress bars")
    p.set_defaults(func=run)
