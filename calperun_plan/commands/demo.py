"""``calperun demo``: the whole pipeline on the embedded data (see :mod:`calperun_plan.demo`)."""

from __future__ import annotations

import dataclasses

from calperun_plan.commands._common import (
    add_cluster_options,
    add_progress_options,
    cluster_client,
    library_names,
    output_folder,
    progress_enabled,
)
from calperun_plan.demo import QUICK, DemoSettings, check_settings, run_demo
from calperun_plan.plan import planner_names
from calperun_plan.risk import BOUNDS

DESCRIPTION = ("Run the whole pipeline on mixed traffic simulated from the packaged pedestrian "
               "tracks and the simulator's cars: calibration tables per class, the Table-1 "
               "planning comparison and a risk budget sweep against both classes, validated "
               "against the logged ground truth; writes report.md, figures and the fitted "
               "calibrations.")

#: Settings fields and the options that set them (to name the option in an error).
OPTIONS = {"n_frames": "--frames", "seed": "--seed", "planner": "--planner", "bound": "--bound"}


def add_arguments(p) -> None:
    default = DemoSettings()
    p.add_argument("--out", default="demo-output", help="output folder (default demo-output)")
    p.add_argument("--quick", action="store_true", help="a small run (a few minutes)")
    p.add_argument("--frames", type=int, help=f"frames to simulate (default {default.n_frames}, "
                                              f"quick {QUICK.n_frames})")
    p.add_argument("--seed", type=int,
                   help=f"seed of simulation and split (default {default.seed})")
    p.add_argument("--planner", choices=planner_names(),
                   help=f"planner of the sweep (default {default.planner})")
    p.add_argument("--bound", choices=BOUNDS,
                   help=f"risk bound of the planner (default {default.bound})")
    add_progress_options(p)
    add_cluster_options(p)


def run(args) -> int:
    base = QUICK if args.quick else DemoSettings()
    changes = {field: getattr(args, option[2:]) for field, option in OPTIONS.items()
               if getattr(args, option[2:]) is not None}
    settings = dataclasses.replace(base, **changes)
    with library_names(OPTIONS):
        check_settings(settings)
    out = output_folder(args.out, "--out")
    with cluster_client(args) as client:
        result = run_demo(out, settings, progress=progress_enabled(args), client=client)
    total = sum(result.timings.values())
    print(f"\nDone in {total:.0f} s. Report: {result.files['report']}")
    return 0
