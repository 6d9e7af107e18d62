"""Per-frame cost of the log validation on mixed traffic, against pedestrian-only frames.

One store simulated the way ``calperun demo`` does it (drives cycling through "default" and
"mixed-traffic"; the default drives' vehicle layer is a road without cars), a per-class
calibrator fitted on the first drives, then, interleaved in one process on the held-out
frames, what :func:`calperun_plan.validate.evaluate_logs` does per frame (3 methods × 2 bounds,
the cost maps and 5 budgets): the median time of a frame of a pedestrian-only drive and of a
mixed-traffic frame, and their ratio. The ratio is what to read (timings on a shared machine
are noisy); the demo's run time follows from it and the number of mixed-traffic frames.

Usage::

    python benchmarks/mixed_logs.py            # 4 + 4 frames (a few minutes)
    python benchmarks/mixed_logs.py --frames 2 # a smoke run
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

# Run as a script, this file's folder comes first on sys.path and the sibling benchmark named
# like the `perception` package would shadow it; drop the folder.
_HERE = Path(__file__).resolve().parent
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != _HERE]

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402

import numpy as np  # noqa: E402

from calperun_plan.demo import simulate_scene_mix  # noqa: E402
from calperun_plan.logs import log_calibrator  # noqa: E402
from calperun_plan.select import paper_candidates  # noqa: E402
from calperun_plan.validate import DEFAULT_BUDGETS, _frame_outcomes, _LogJob  # noqa: E402
from perception.io import open_dataset  # noqa: E402
from perception.scenes.eth_ucy import packaged_data_dir  # noqa: E402


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--frames", type=int, default=4, help="test frames of each kind")
    args = parser.parse_args(argv)
    n = max(1, args.frames)
    length = 4
    fit_drives, test_drives = 4, 2 * (-(-n // length))
    cs = paper_candidates()
    with tempfile.TemporaryDirectory() as tmp, warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ds = open_dataset(simulate_scene_mix(Path(tmp) / "ds", (fit_drives + test_drives) * length,
                                             ("default", "mixed-traffic"), seed=0,
                                             sequence_length=length,
                                             data_dir=packaged_data_dir()))
        cal = log_calibrator(ds, cs, progress=False).fit(ds, np.arange(fit_drives * length))
        job = _LogJob(cs, ("uncal", "pw-cal", "obj-cal"), cal, np.array(DEFAULT_BUDGETS),
                      "boole", "select", {}, True)
        test = range(fit_drives * length, len(ds))
        ped = [i for i in test if ds.sequences[i].startswith("default/")][:n]
        mixed = [i for i in test if ds.sequences[i].startswith("mixed-traffic/")][:n]
        _frame_outcomes(job, ds[ped[0]], ped[0])  # warm-up (imports, caches of the corridors)
        times = {"pedestrian-only drive": [], "mixed traffic": []}
        for a, b in zip(ped, mixed):
            for i, key in ((a, "pedestrian-only drive"), (b, "mixed traffic")):
                frame = ds[i]
                t0 = time.perf_counter()
                _frame_outcomes(job, frame, i)
                times[key].append(time.perf_counter() - t0)
        cars = [len(cal.for_class("vehicle").perceive(ds[i].for_class("vehicle"), "uncal")
                    .objects(0)) for i in mixed]
    med = {k: float(np.median(v)) for k, v in times.items()}
    for k, v in times.items():
        print(f"{k:>22}: median {med[k]:.3f} s per frame over {len(v)} frames "
              f"({', '.join(f'{x:.2f}' for x in v)})")
    ratio = med["mixed traffic"] / med["pedestrian-only drive"]
    print(f"ratio mixed / pedestrian-only: {ratio:.0f} (car detections at t=0 in the mixed "
          f"frames: {cars})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
