"""``calperun simulate``: write a simulated logged dataset (BEV probabilities + ground truth)."""

from __future__ import annotations

import json
import time
from pathlib import Path


def run(args) -> int:
    from perception.io import open_dataset
    from perception.scenes import SimulatorSettings, simulate_dataset

    settings = SimulatorSettings()
    if args.settings is not None:
        path = Path(args.settings)
        if not path.is_file():
            raise ValueError(f"--settings {str(path)!r} is not a file")
        try:
            data = json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise ValueError(f"--settings {str(path)!r} is not valid JSON: {exc}") from exc
        settings = SimulatorSettings.from_dict(data)
    start = time.perf_counter()
    out = simulate_dataset(args.out, args.frames, source=args.source, seed=args.seed,
                           settings=settings, data_dir=args.data_dir,
                           progress=not args.quiet, overwrite=args.overwrite)
    elapsed = time.perf_counter() - start
    ds = open_dataset(out)
    n_seq = len(set(ds.sequences))
    print(f"wrote {len(ds)} frames ({n_seq} sequences, {ds.n_timesteps} timesteps each) to "
          f"{out} in {elapsed:.1f} s")
    return 0


def _integer_at_least(minimum: int, what: str):
    """An argparse type: an integer >= ``minimum``, else an error saying ``what`` was expected."""
    def parse(text: str) -> int:
        import argparse

        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"expected {what}, got {value}")
        return value

    return parse


_positive_int = _integer_at_least(1, "a positive integer")
_seed = _integer_at_least(0, "a non-negative integer")


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "simulate",
        help="simulate BEV perception over pedestrian tracks and write a dataset",
        description="Simulate a probabilistic BEV segmentation (with the failure modes of a real "
                    "model) over real ETH/UCY pedestrian tracks or synthetic random walkers, "
                    "and write frames with ground truth as a Zarr dataset.",
    )
    p.add_argument("--source", choices=("eth-ucy", "synthetic"), default="eth-ucy",
                   help="pedestrian tracks: real ETH/UCY scenes or random walkers "
                        "(default eth-ucy)")
    p.add_argument("--frames", type=_positive_int, default=1000,
                   help="number of frames (default 1000)")
    p.add_argument("--seed", type=_seed, default=0, help="random seed (default 0)")
    p.add_argument("--out", required=True, help="dataset directory to create (e.g. sim.zarr)")
    p.add_argument("--settings", default=None,
                   help="JSON file of simulator settings (SimulatorSettings.to_dict() form)")
    p.add_argument("--data-dir", default=None,
                   help="folder of ETH/UCY track files (default: the full data set next to a "
                        "source checkout, else the packaged sample)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing dataset")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)
