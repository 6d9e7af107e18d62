"""The MPC's undetected-object tube and its warm calls: batched construction against the old.

One core (BLAS / OpenMP threads pinned to 1). Scenes and closed loop of
``benchmarks/planning_optimizers.py`` (N = 20, dt = 0.5 s, budget 0.05). The baseline is the
previous code, kept here: each swept area grown on its own (simplify, grow back, check
containment, one region at a time), the corridors validated and prepared one by one by
:class:`perception.RegionSet`, and the admission of clear events looping over numpy scalars.
Both give the same polygons and events, so the plans are the same (checked) and the calls pair
up: each closed-loop scene is run with the baseline and with the current code (which first
alternates by scene; the shared caches are emptied before each run), and every warm call's
time is compared with its twin's.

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
from contextlib import contextmanager, nullcontext  # noqa: E402
from pathlib import Path  # noqa: E402

_HERE = Path(__file__).resolve().parent
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != _HERE]

import numpy as np  # noqa: E402
import shapely  # noqa: E402

from calperun_plan import swept, tube  # noqa: E402
from calperun_plan.chance import tail  # noqa: E402
from calperun_plan.mpc import plan_mpc  # noqa: E402
from calperun_plan.mpc_frame import _CORRIDORS, MPCFrame  # noqa: E402
from calperun_plan.mpc_program import compile_sizes  # noqa: E402
from calperun_plan.mpc_settings import MPCSettings  # noqa: E402
from calperun_plan.trajectories import Trajectory, constant_turn_poses  # noqa: E402
from perception import prepared, regions  # noqa: E402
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


def previous_event_keys(pairs) -> list:
    """The previous keys of identical clear events (tuples of numpy scalars)."""
    means = np.round(np.stack([p.obj.mean for p in pairs]), 9)
    covs = np.round(np.stack([p.obj.cov for p in pairs]).reshape(len(pairs), -1), 12)
    return [(p.obj.unit, tuple(m), tuple(v)) for p, m, v in zip(pairs, means, covs)]


def previous_admit_clear(self, pairs):
    """The previous admission of clear events (its loop on numpy scalars)."""
    cap = self.settings.clear_fraction * self.budget
    if not pairs:
        return
    c = np.array([p.clear_c for p in pairs])
    presence = np.array([p.obj.presence for p in pairs])
    q = tail(c)
    order = np.argsort(presence * q, kind="stable")
    keys = previous_event_keys(pairs)
    events: dict = {}
    spent = 0.0
    for i in order:
        if not np.isfinite(c[i]):
            continue
        pmax, cmin, qmin = events.get(keys[i], (0.0, np.inf, 0.0))
        old = pmax * qmin if pmax > 0 else 0.0
        if c[i] < cmin:
            cmin, qmin = c[i], q[i]
        pmax = max(pmax, presence[i])
        new = pmax * qmin
        if spent + new - old <= cap:
            spent += new - old
            events[keys[i]] = (pmax, cmin, qmin)
            pairs[i].mode = "clear"


@contextmanager
def baseline():
    """The previous construction in place of the current one."""
    saved = swept._grow_many, tube.corridor_set, MPCFrame._admit_clear
    swept._grow_many = lambda regions, gap: [previous_grow(r, gap) for r in regions]
    tube.corridor_set = RegionSet
    MPCFrame._admit_clear = previous_admit_clear
    try:
        yield
    finally:
        swept._grow_many, tube.corridor_set, MPCFrame._admit_clear = saved


def fresh_caches(und) -> None:
    """Empty every cache the two arms share, so that each closed-loop run starts alike (the
    second run of a scene would otherwise find the first one's identical plan corridors)."""
    for cache in (prepared._CACHE, regions._SETS, und._areas):
        cache.clear()
    for cache in (tube._CORRIDORS, _CORRIDORS):
        cache.clear()


def closed_loop(peds, und, ref, steps, rng_seed):
    """Warm calls of one scene: (whole, solver, plan) per warm call, and the frames."""
    rng = np.random.default_rng(rng_seed)
    fresh_caches(und)
    state, prev, out, frames = np.array([0.0, 0.0, 0.0, 10.0]), None, [], []
    for step in range(steps):
        perc = scenes.perception_at(peds, und, step, rng)
        t0 = time.perf_counter()
        plan = plan_mpc(perc, state, ref, scenes.BUDGET, scenes.N, warm_start=prev)
        wall = time.perf_counter() - t0
        if plan.info.get("warm_started"):
            out.append((wall, plan.info["solve_time"],
                        (plan.status, plan.risk.total, plan.progress)))
            frames.append((perc, state))
        if plan.status != "ok" or "warm_start" not in plan.info:
            prev = None
            continue
        state, prev = plan.info["states"][:, 1], plan
    return out, frames


def tube_times(frames, ref, und):
    """The tube alone on each frame, (current, baseline) seconds: its corridors and their
    areas not known before (as on a new frame); the current code first, as it does not leave
    its corridors in the shared prepared-region cache."""
    settings = MPCSettings()
    fresh_caches(und)
    out = []
    for perc, state in frames:
        frame = MPCFrame(perc, state, ref, scenes.N, scenes.DT, scenes.BUDGET, settings)
        row = []
        for arm in ("current", "baseline"):
            _CORRIDORS.clear()
            und._areas.clear()
            with baseline() if arm == "baseline" else nullcontext():
                t0 = time.perf_counter()
                frame._tube(perc)
                row.append(time.perf_counter() - t0)
        out.append(row)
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
    tubes = []
    for i in range(args.scenes):
        peds, und = scenes.scene(rng)
        ref = Trajectory(constant_turn_poses(10.0, float(rng.choice([0.0, 0.02])),
                                             2 * scenes.N, scenes.DT), scenes.DT)
        order = ("baseline", "current") if i % 2 == 0 else ("current", "baseline")
        for name in order:
            with baseline() if name == "baseline" else nullcontext():
                calls, frames = closed_loop(peds, und, ref, args.steps, i)
            runs[name] += calls
        tubes += tube_times(frames, ref, und)
    if any(a[2] != b[2] for a, b in zip(runs["baseline"], runs["current"])) or \
            len(runs["baseline"]) != len(runs["current"]):
        raise SystemExit("the baseline and the current code planned differently")
    old, new = (np.array([r[:2] for r in runs[k]]) for k in ("baseline", "current"))
    tube_new, tube_old = np.array(tubes).T
    rows = []
    for label, o, n in (("tube", tube_old, tube_new), ("whole call", old[:, 0], new[:, 0]),
                        ("outside ipopt", old[:, 0] - old[:, 1], new[:, 0] - new[:, 1])):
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
