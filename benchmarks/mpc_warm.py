"""The MPC's warm calls: the current warm start and ipopt options against the previous ones.

One core (BLAS / OpenMP threads pinned to 1). Scenes and closed loop of
``benchmarks/planning_optimizers.py`` (N = 20, dt = 0.5 s, budget 0.05). The baseline is the
previous warm start, kept here: the shifted solution's last state repeated (a step's travel
short of the dynamics), the previous tightenings and slacks as they were (the rows are
re-linearised each frame, so the start violates the new ones), and ipopt warm-started with
``mu_init = 1e-4`` and its gradient-based scaling. Each scene's closed loop runs with both, in
alternating order; the plans may differ (ipopt stops at another point near the optimum), so
the rows compare the distributions of the two arms' warm calls (median and p90), not pairs.
The claims of both arms are the layer's exact re-check; the table also gives the progress and
the claimed risk of their plans.

Usage::

    python benchmarks/mpc_warm.py            # 10 scenes x 12 closed-loop steps
    python benchmarks/mpc_warm.py --quick
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import importlib.util  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from contextlib import contextmanager, nullcontext  # noqa: E402
from pathlib import Path  # noqa: E402

_HERE = Path(__file__).resolve().parent
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != _HERE]

import numpy as np  # noqa: E402

from calperun_plan import mpc, mpc_program  # noqa: E402
from calperun_plan.cache import BoundedCache  # noqa: E402
from calperun_plan.trajectories import Trajectory, constant_turn_poses  # noqa: E402
from perception.tables import format_table  # noqa: E402

_spec = importlib.util.spec_from_file_location("planning_optimizers",
                                               _HERE / "planning_optimizers.py")
scenes = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(scenes)

#: The previous warm-start options of ipopt.
PREVIOUS_OPTIONS = {"ipopt.warm_start_init_point": "yes", "ipopt.mu_init": 1e-4,
                    "ipopt.warm_start_bound_push": 1e-6,
                    "ipopt.warm_start_mult_bound_push": 1e-6}
_PREVIOUS_PROGRAMS = BoundedCache(16)


class _RepeatLast:
    """The previous new last state: the shifted solution's last state repeated."""

    def __call__(self, x, u):
        return np.asarray(x, dtype=float)


@contextmanager
def baseline():
    """The previous warm start in place of the current one (its own compiled programs)."""
    saved = (mpc_program.WARM_OPTIONS, mpc_program._PROGRAMS,
             mpc_program.MPCProgram.start_tightenings, mpc.bicycle_function)
    mpc_program.WARM_OPTIONS = PREVIOUS_OPTIONS
    mpc_program._PROGRAMS = _PREVIOUS_PROGRAMS
    mpc_program.MPCProgram.start_tightenings = lambda self, z0, *args: z0
    mpc.bicycle_function = lambda dt, wheelbase: _RepeatLast()
    try:
        yield
    finally:
        (mpc_program.WARM_OPTIONS, mpc_program._PROGRAMS,
         mpc_program.MPCProgram.start_tightenings, mpc.bicycle_function) = saved


def closed_loop(peds, und, ref, steps, rng_seed):
    """Warm calls of one scene: (whole, solver, iterations, progress, claim, ok) each."""
    rng = np.random.default_rng(rng_seed)
    state, prev, out = np.array([0.0, 0.0, 0.0, 10.0]), None, []
    for step in range(steps):
        perc = scenes.perception_at(peds, und, step, rng)
        t0 = time.perf_counter()
        plan = mpc.plan_mpc(perc, state, ref, scenes.BUDGET, scenes.N, warm_start=prev)
        wall = time.perf_counter() - t0
        if plan.info.get("warm_started"):
            out.append((wall, plan.info["solve_time"], plan.info["iterations"], plan.progress,
                        plan.risk.total, float(plan.status == "ok")))
        if plan.status != "ok" or "warm_start" not in plan.info:
            prev = None
            continue
        state, prev = plan.info["states"][:, 1], plan
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=10)
    parser.add_argument("--steps", type=int, default=12)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--quick", action="store_true", help="2 scenes, 4 steps")
    args = parser.parse_args(argv)
    if args.quick:
        args.scenes, args.steps = 2, 4
    # Compile both arms' programs before timing (start-up work on a vehicle).
    mpc_program.compile_sizes(scenes.N, scenes.DT)
    with baseline():
        mpc_program.compile_sizes(scenes.N, scenes.DT)
    rng = np.random.default_rng(args.seed)
    runs: dict = {"baseline": [], "current": []}
    for i in range(args.scenes):
        peds, und = scenes.scene(rng)
        ref = Trajectory(constant_turn_poses(10.0, float(rng.choice([0.0, 0.02])),
                                             2 * scenes.N, scenes.DT), scenes.DT)
        order = ("baseline", "current") if i % 2 == 0 else ("current", "baseline")
        for name in order:
            with baseline() if name == "baseline" else nullcontext():
                runs[name] += closed_loop(peds, und, ref, args.steps, args.seed + i)
    rows = []
    for name in ("baseline", "current"):
        a = np.array(runs[name])
        whole, solver, its, progress, claim, ok = a.T
        outside = whole - solver
        ratio = outside / np.maximum(solver, 1e-9)
        rows.append([name, len(a), 1e3 * np.median(whole), 1e3 * np.percentile(whole, 90),
                     1e3 * np.median(solver), 1e3 * np.percentile(solver, 90),
                     1e3 * np.median(outside), np.median(ratio), np.percentile(ratio, 90),
                     np.median(its), np.mean(its), np.mean(progress), np.median(claim),
                     int(ok.sum())])
    print(f"mpc warm, N = {scenes.N}, one core; warm calls of each arm, alternating by scene\n")
    print(format_table(["arm", "calls", "whole median ms", "whole p90 ms", "ipopt median ms",
                        "ipopt p90 ms", "outside median ms", "outside / ipopt median",
                        "outside / ipopt p90", "iterations median", "iterations mean",
                        "mean progress m", "median claim", "ok"], rows, ".3f"))
    b, c = rows
    print(f"\ncurrent / baseline: whole call median {c[2] / b[2]:.3f}, p90 {c[3] / b[3]:.3f}; "
          f"ipopt median {c[4] / b[4]:.3f}, p90 {c[5] / b[5]:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
