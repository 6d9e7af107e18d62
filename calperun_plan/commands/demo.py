"""``calperun demo``: the whole pipeline on the embedded data (see :mod:`calperun_plan.demo`)."""

from __future__ import annotations

import dataclasses


def run(args) -> int:
    from calperun_plan.demo import QUICK, DemoSettings, run_demo

    base = QUICK if args.quick else DemoSettings()
    changes = {k: v for k, v in (("n_frames", args.frames), ("seed", args.seed),
                                 ("planner", args.planner), ("bound", args.bound))
               if v is not None}
    settings = dataclasses.replace(base, **changes)
    result = run_demo(args.out, settings, progress=not args.no_progress)
    total = sum(result.timings.values())
    print(f"\nDone in {total:.0f} s. Report: {result.files['report']}")
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "demo", help="simulate, calibrate, evaluate, plan and validate on embedded data",
        description="Run the whole pipeline on data simulated from the packaged pedestrian "
                    "tracks: calibration tables, the Table-1 planning comparison, a risk "
                    "budget sweep validated against the logged ground truth; writes "
                    "report.md, figures and the fitted calibrations.")
    p.add_argument("--out", default="demo-output", help="output folder (default demo-output)")
    p.add_argument("--quick", action="store_true", help="a small run (about a minute)")
    p.add_argument("--frames", type=int, help="frames to simulate (default 700, quick 160)")
    p.add_argument("--seed", type=int, help="seed of simulation and split (default 0)")
    p.add_argument("--planner", choices=("select", "speed", "mpc"),
                   help="planner of the sweep (default select)")
    p.add_argument("--bound", choices=("union", "boole"),
                   help="risk bound of the planner (default boole)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.set_defaults(func=run)
