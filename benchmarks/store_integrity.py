"""Cost of the store's integrity checks: opening and reading, against plain Zarr reads.

A store of N frames (T = 3, 200 x 200 cells, centre heatmaps, a few objects per timestep) is
written once. Then, alternating in one process (so load on the machine hits both alike):

* ``open``: :func:`perception.io.open_dataset` (metadata fields, every array's layout and
  codecs, every chunk's presence, the index arrays read with checksums) against the baseline
  ``zarr.open_group`` plus reading the same index arrays;
* ``read``: ``ds[i]`` for every frame (chunk presence, checksums, Frame validation) against
  the baseline reading the same three chunks of each frame with Zarr alone (checksums are
  verified by Zarr's codec in both).

Reported: medians over the repeats and the ratio checked / baseline.

Usage::

    python benchmarks/store_integrity.py            # 200 frames, 5 repeats
    python benchmarks/store_integrity.py --quick    # 30 frames, 3 repeats
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

# Run as a script, this file's folder comes first on sys.path and the sibling benchmark named
# like the `perception` package would shadow it; drop the folder.
_HERE = Path(__file__).resolve().parent
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != _HERE]

import numpy as np  # noqa: E402
import zarr  # noqa: E402

from perception.io import Frame, open_dataset, write_dataset  # noqa: E402
from perception.tables import format_table  # noqa: E402

INDEX = ("gt_offsets", "gt_centres", "gt_radii", "gt_ids", "ego_speed", "sequence")


def make_frames(n: int, t: int = 3, h: int = 200, w: int = 200):
    rng = np.random.default_rng(0)
    for i in range(n):
        counts = rng.integers(0, 6, size=t)
        yield Frame(probs=(rng.random((t, h, w)) ** 8).astype(np.float32),
                    gt_occupancy=rng.random((t, h, w)) < 0.02,
                    gt_objects=[rng.normal(size=(k, 2)) for k in counts],
                    sequence=f"s{i // 20}", ego_speed=3.0,
                    centres=(rng.random((t, h, w)) ** 8).astype(np.float32))


def plain_open(path):
    root = zarr.open_group(path, mode="r")
    return root, {name: root[name][...] for name in INDEX}


def plain_read(root, n):
    arrays = [root[name] for name in ("probs", "gt_occupancy", "centres")]
    for i in range(n):
        for arr in arrays:
            arr[i]


def checked_read(ds):
    for i in range(len(ds)):
        ds[i]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args(argv)
    n, repeats = (30, 3) if args.quick else (200, 5)
    times = {key: [] for key in ("open", "open plain", "read", "read plain")}
    with tempfile.TemporaryDirectory() as tmp:
        path = write_dataset(Path(tmp) / "bench.zarr", make_frames(n))
        for _ in range(repeats):
            t0 = time.perf_counter()
            ds = open_dataset(path)
            t1 = time.perf_counter()
            root, _ = plain_open(path)
            t2 = time.perf_counter()
            checked_read(ds)
            t3 = time.perf_counter()
            plain_read(root, n)
            t4 = time.perf_counter()
            for key, dt in zip(times, (t1 - t0, t2 - t1, t3 - t2, t4 - t3)):
                times[key].append(dt)
    med = {key: float(np.median(v)) for key, v in times.items()}
    rows = [["open", f"{med['open'] * 1e3:.1f}", f"{med['open plain'] * 1e3:.1f}",
             f"{med['open'] / med['open plain']:.2f}"],
            [f"read {n} frames", f"{med['read'] * 1e3:.1f}", f"{med['read plain'] * 1e3:.1f}",
             f"{med['read'] / med['read plain']:.2f}"]]
    print(f"{n} frames of 3 x 200 x 200, medians of {repeats} alternating repeats")
    print(format_table(["step", "checked (ms)", "plain zarr (ms)", "ratio"], rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
