"""``calperun simulate``: write a simulated logged dataset (BEV probabilities + ground truth)."""

from __future__ import annotations

import argparse
import time

from calperun_plan.commands._common import (
    add_deprecated,
    add_progress_options,
    input_folder,
    output_store,
    progress_enabled,
    read_json,
)
from perception.io import open_dataset
from perception.scenes import SimulatorSettings, simulate_dataset
from perception.scenes.settings import VehicleSettings
from perception.scenes.simulator import SOURCES

DESCRIPTION = ("Simulate a probabilistic BEV segmentation (with the failure modes of a real "
               "model) over real ETH/UCY pedestrian tracks or synthetic random walkers, and "
               "write frames with ground truth as a Zarr dataset.")


def run(args) -> int:
    settings = SimulatorSettings()
    if args.settings is not None:
        data = read_json(args.settings, "--settings")
        if not isinstance(data, dict):
            raise ValueError(f"--settings {args.settings!r} must hold a JSON object, got "
                             f"{type(data).__name__}")
        try:
            settings = SimulatorSettings.from_dict(data)
        except (TypeError, ValueError) as exc:
            kind = TypeError if isinstance(exc, TypeError) else ValueError
            raise kind(f"--settings {args.settings!r}: {exc}") from exc
    if args.vehicles and settings.vehicles is None:
        settings = settings.replace(vehicles=VehicleSettings())
    if args.data_dir is not None:
        input_folder(args.data_dir, "--data-dir")
    out = output_store(args.out, "--out", overwrite=args.overwrite)
    out.parent.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    out = simulate_dataset(out, args.frames, source=args.source, seed=args.seed,
                           settings=settings, data_dir=args.data_dir,
                           progress=progress_enabled(args), overwrite=args.overwrite)
    elapsed = time.perf_counter() - start
    ds = open_dataset(out)
    n_seq = len(set(ds.sequences))
    print(f"wrote {len(ds)} frames ({n_seq} sequences, {ds.n_timesteps} timesteps each) to "
          f"{out} in {elapsed:.1f} s")
    return 0


def _integer_at_least(minimum: int, what: str):
    """An argparse type: an integer >= ``minimum``, else an error saying ``what`` was expected."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"expected {what}, got {value}")
        return value

    return parse


positive_int = _integer_at_least(1, "a positive integer")
seed_int = _integer_at_least(0, "a non-negative integer")


def add_arguments(p) -> None:
    p.add_argument("--source", choices=SOURCES, default=SOURCES[0],
                   help=f"pedestrian tracks: real ETH/UCY scenes or random walkers "
                        f"(default {SOURCES[0]})")
    p.add_argument("--frames", type=positive_int, default=1000,
                   help="number of frames (default 1000)")
    p.add_argument("--seed", type=seed_int, default=0, help="random seed (default 0)")
    p.add_argument("--out", required=True, help="dataset directory to create (e.g. sim.zarr)")
    p.add_argument("--settings", default=None,
                   help="JSON file of simulator settings (SimulatorSettings.to_dict() form)")
    p.add_argument("--data-dir", default=None,
                   help="folder of ETH/UCY track files (default: the full data set next to a "
                        "source checkout, else the packaged sample)")
    p.add_argument("--vehicles", action="store_true",
                   help="add cars (a lane each way, parked cars, crossing streets; "
                        "VehicleSettings defaults unless --settings has 'vehicles'): every "
                        "frame then holds a pedestrian and a vehicle class")
    p.add_argument("--overwrite", action="store_true", help="replace an existing dataset")
    progress = add_progress_options(p)
    add_deprecated(progress, "--quiet", "--no-progress", "progress", const=False)
