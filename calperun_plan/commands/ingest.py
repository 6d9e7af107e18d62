"""``calperun ingest``: real logs in. ``calperun ingest nuscenes`` reads a nuScenes-format release
and a folder of FIERY-style model-output files (one per sample token) into a logged dataset that
``calperun evaluate`` and ``calperun validate`` read.
"""

from __future__ import annotations

import argparse

from calperun_plan.commands._common import add_progress_options, output_store, progress_enabled
from perception.nuscenes import ingest_nuscenes

DESCRIPTION = ("Read a logged dataset from real logs. Sources: nuscenes (nuScenes-format tables "
               "+ FIERY-style model-output files). See calperun ingest nuscenes --help.")


def run(args) -> int:
    if getattr(args, "source", None) is None:
        raise ValueError("name a source: calperun ingest nuscenes ... (see calperun ingest "
                         "--help)")
    return run_nuscenes(args)


def run_nuscenes(args) -> int:
    progress = progress_enabled(args)
    output_store(args.out, "--out", overwrite=args.overwrite)
    summary = ingest_nuscenes(
        args.dataroot, args.version, args.predictions, args.out, classes=tuple(args.classes),
        n_future=args.future, layout=args.layout, raster=args.raster, radius=args.radius,
        scenes=args.scenes, missing="skip" if args.skip_missing else "error",
        centres=False if args.no_centres else None, overwrite=args.overwrite,
        progress=progress)
    for line in summary.lines():
        print(line)
    return 0


def _future(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a non-negative integer, got {text!r}") \
            from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected a non-negative integer, got {value}")
    return value


def add_arguments(p) -> None:
    sources = p.add_subparsers(dest="source", metavar="SOURCE")
    n = sources.add_parser(
        "nuscenes", help="nuScenes-format tables + FIERY-style prediction files",
        description="Ground truth from the nuScenes JSON tables of DATAROOT/VERSION (boxes "
                    "rasterised per class in each keyframe's ego frame, future keyframes in "
                    "the present frame, FIERY's visibility filter) and model outputs from "
                    "PREDICTIONS/<sample_token>.npz or .pt ('segmentation': logits (S, 2, H, W) "
                    "or probabilities (S, H, W), optional 'instance_center'), written as one "
                    "store for one class.")
    n.add_argument("--dataroot", required=True, help="folder holding the release folder")
    n.add_argument("--version", required=True, help="release folder, e.g. v1.0-mini")
    n.add_argument("--predictions", required=True,
                   help="folder of <sample_token>.npz / .pt model-output files")
    n.add_argument("--out", required=True, help="dataset directory to create (e.g. nusc.zarr)")
    n.add_argument("--classes", nargs="+", default=["pedestrian"],
                   help="the class to write (one for now; pedestrian or vehicle, default "
                        "pedestrian)")
    n.add_argument("--future", type=_future, default=4,
                   help="future keyframes per frame, 0.5 s apart (default 4)")
    n.add_argument("--layout", choices=("fiery", "calperun"), default="fiery",
                   help="array layout of the files (default fiery: row grows with x)")
    n.add_argument("--raster", choices=("overlap", "centre"), default="overlap",
                   help="cells a box marks: any positive-area overlap, or centre inside "
                        "(default overlap)")
    n.add_argument("--radius", choices=("equal_area", "inscribed", "circumscribed"),
                   default="equal_area", help="disc radius per box (default equal_area)")
    n.add_argument("--scenes", nargs="+", default=None, help="scene names (default all)")
    n.add_argument("--skip-missing", action="store_true",
                   help="skip keyframes without a prediction file instead of stopping")
    n.add_argument("--no-centres", action="store_true",
                   help="ignore the files' instance_center heatmaps (default: keep them when "
                        "the files have them)")
    n.add_argument("--overwrite", action="store_true", help="replace an existing dataset")
    add_progress_options(n)
