"""The MPC's undetected-object tube and its warm calls: batched construction against the old.

One core (BLAS / OpenMP threads pinned to 1). Scenes and closed loop of
``benchmarks/planning_optimizers.py`` (N = 20, dt = 0.5 s, budget 0.05). The baseline is the
previous construction, kept here: each swept area grown on its own (simplify, grow back, check
containment, one region at a time) and the corridors validated and prepared one by one by
:class:`perception.RegionSet`. Both give the same polygons, so the plans are the same and the
calls pair up: each closed-loop scene is run with the baseline and with the current code
alternately, and every warm call's time is compared with its twin's.

Rows: the tube alone (:func:`calperun_plan.tube.undetected_tube` on each warm frame) and the
warm ``plan_mpc`` call (whole call and outside ipopt), medians and p90 in ms, and the median
and p90 of the paired ratio current / baseline.

Usage::

    python benchmarks/mpc_tube.py            # 10 scenes x 12 closed-loop steps
    python benchmarks/mpc_tube.py --quick
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import importlib.util  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from contextlib import contextmanager  # noqa: E402
from pathlib import Path  # noqa: E402

_HERE = Path(__file__).resolve().parent
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != _HERE]

import numpy as np  # noqa: E402
import shapely  # noqa: E402

from calperun_plan import swept, tube  # noqa: E402
from calperun_plan.mpc import plan_mpc  # noqa: E402
from calperun_plan.mpc_frame import _CORRIDORS, MPCFrame  # noqa: E402
from calperun_plan.mpc_program import compile_sizes  # noqa: E402
from calperun_plan.mpc_settings import MPCSettings  # noqa: E402
from calperun_plan.trajectories import Trajectory, constant_turn_poses  # noqa: E402
from perception.regions import RegionSet  # noqa: E402
from perception.tables import format_table  # noqa: E402

_spec = importlib.util.spec_from_file_location("planning_optimizers",
                                               _HERE / "planning_optimizers.py")
scenes = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(scenes)


def previous_grow(region, gap: float):
    """The previous growth of one swept area (the baseline)."""
    tol = swept.SWEEP_MARGIN / 4
    target = region if gap <= 0 else shapely.buffer(region, gap, join_style="mitre")
    simple = shapely.simplify(region, tol, preserve_topology=True)
    for grow in (gap + 1e-9, gap + tol):
        grown = shapely.buffer(simple, grow, join_style="mitre")
        if shapely.covers(grown, target):
            return grown
    return shapely.buffer(region, gap + 1e-9, join_style="mitre")


@contextmanager
def baseline():
    """The previous construction in place of the current one."""
    saved = swept._grow_many, tube.corridor_set
    swept._grow_many = lambda regions, gap: [previous_grow(r, gap) for r in regions]
    tube.corridor_set = RegionSet
    try:
        yield
    finally:
        swept._grow_many, tube.corridor_set = saved


def closed_loop(peds, und, ref, steps, rng_seed):
    """Warm calls of one scene: (whole, solver, tube, plan) per warm call."""
    rng = np.random.default_rng(rng_seed)
    settings = MPCSettings()
    state, prev, out = np.array([0.0, 0.0, 0.0, 10.0]), None, []
    for step in range(steps):
        perc = scenes.perception_at(peds, und, step, rng)
        t0 = time.perf_counter()
        plan = plan_mpc(perc, state, ref, scenes.BUDGET, scenes.N, warm_start=prev)
        wall = time.perf_counter() - t0
        if plan.info.get("warm_started"):
            # The tube alone on the same frame, its corridors and their areas not yet known
            # (as on a new frame).
            frame = MPCFrame(perc, state, ref, scenes.N, scenes.DT, scenes.BUDGET, settings)
            _CORRIDORS.clear()
            und._areas.clear()
            t1 = time.perf_counter()
            frame._tube(perc)
            out.append((wall, plan.info["solve_time"], time.perf_counter() - t1,
                        (plan.status, plan.risk.total, plan.progress)))
        if plan.status != "ok" or "warm_start" not in plan.info:
            prev = None
            continue
        state, prev = plan.info["states"][:, 1], plan
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=10)
    parser.add_argument("--steps", type=int, default=12)
    parser.add_argument("--quick", action="store_true", help="2 scenes, 4 steps")
    args = parser.parse_args(argv)
    if args.quick:
        args.scenes, args.steps = 2, 4
    compile_sizes(scenes.N, scenes.DT)
    rng = np.random.default_rng(0)
    runs = {"baseline": [], "current": []}
    for i in range(args.scenes):
        peds, und = scenes.scene(rng)
        ref = Trajectory(constant_turn_poses(10.0, float(rng.choice([0.0, 0.02])),
                                             2 * scenes.N, scenes.DT), scenes.DT)
        order = ("baseline", "current") if i % 2 == 0 else ("current", "baseline")
        for name in order:
            if name == "baseline":
                with baseline():
                    runs[name] += closed_loop(peds, und, ref, args.steps, i)
            else:
                runs[name] += closed_loop(peds, und, ref, args.steps, i)
    old, new = (np.array([r[:3] for r in runs[k]]) for k in ("baseline", "current"))
    if len(old) != len(new) or any(a[3] != b[3] for a, b in zip(runs["baseline"],
                                                                  runs["current"])):
        raise SystemExit("the baseline and the current code planned differently")
    rows = []
    for label, f in (("tube", lambda a: a[:, 2]), ("whole call", lambda a: a[:, 0]),
                     ("outside ipopt", lambda a: a[:, 0] - a[:, 1])):
        o, n = f(old), f(new)
        r = n / o
        rows.append([label, len(o), 1e3 * np.median(o), 1e3 * np.median(n),
                     1e3 * np.percentile(o, 90), 1e3 * np.percentile(n, 90),
                     np.median(r), np.percentile(r, 90)])
    print(f"mpc warm, N = {scenes.N}, one core; {len(old)} paired calls, identical plans\n")
    print(format_table(["timing", "calls", "baseline median ms", "current median ms",
                        "baseline p90 ms", "current p90 ms", "median current/baseline",
                        "p90 current/baseline"], rows, ".3f"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
