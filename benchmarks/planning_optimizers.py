"""Solve times of the optimising planners: convex speed profile and warm-started MPC, N = 20.

One core (BLAS / OpenMP threads pinned to 1 before numpy, cvxpy and casadi load). Scenes are
synthetic streets in a fixed world frame: 3-6 tracked pedestrians (standing on the lane,
crossing it, walking beside it) with growing prediction uncertainty, a few untracked
low-presence detections, and a Poisson field of undetected pedestrians over the road; dt =
0.5 s, N = 20 steps (10 s), budget 0.05, straight or gently curved reference.

* ``speed``: :func:`calperun_plan.speed.optimize_speed` from the same start on each scene.
* ``mpc warm``: :func:`calperun_plan.mpc.plan_mpc` in closed loop: each step the world moves on
  by dt, the ego starts from the previous plan's second state and the solver is warm-started
  from the previous plan (primal and dual). The first (cold) step of every run, and any step
  after a fallback or a speed-profile plan, is reported as ``mpc cold``.

For each line: the solver's own time (clarabel's solve time summed over a call's solves:
its setup and solve timers for a fresh solver, the solve alone for a re-solve that updated
the call's solver; ipopt's wall time summed over a call's passes), the whole call, and the
time outside the solver, each as median and p90 over the calls and as the median and p90 of
its ratio to the same call's solver time (ratios are what compare across machines and
loads). Programs are compiled before timing for every size the scenes can need (start-up
work on a vehicle).
``--claims FILE`` writes every plan's status, claimed risk and progress, to compare two
checkouts on the same scenes; ``--monte-carlo WORLDS`` checks every speed plan's and every
cold MPC plan's claim against the realized collision rate in that many worlds drawn from the
perception's own generative model (with the scene's undetected field): realized <= claim +
3 SE for each.

Usage::

    python benchmarks/planning_optimizers.py           # 10 scenes x 12 closed-loop steps
    python benchmarks/planning_optimizers.py --quick   # a smoke run
    python benchmarks/planning_optimizers.py --claims claims.json
    python benchmarks/planning_optimizers.py --monte-carlo 20000   # also checks the claims
    python benchmarks/planning_optimizers.py --claims after.json --compare before.json
    python benchmarks/planning_optimizers.py --scenes 40 --steps 0   # 40 speed calls only
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import importlib  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

# Run as a script, this file's folder comes first on sys.path and the sibling benchmark named
# like the `perception` package would shadow it; drop the folder.
_HERE = Path(__file__).resolve().parent
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != _HERE]

import numpy as np  # noqa: E402
from shapely.geometry import box  # noqa: E402

from calperun_plan.mpc import plan_mpc  # noqa: E402
from calperun_plan.speed import optimize_speed  # noqa: E402
from calperun_plan.trajectories import Trajectory, constant_turn_poses  # noqa: E402
from perception import Detection, Perception  # noqa: E402
from perception.sampling import PoissonUndetected  # noqa: E402
from perception.tables import format_table  # noqa: E402

N, DT, BUDGET = 20, 0.5, 0.05


def scene(rng: np.random.Generator):
    """A world: pedestrians as (start, velocity, covariance, presence) and an undetected
    field."""
    peds = []
    for _ in range(int(rng.integers(3, 7))):
        kind = rng.choice(["standing", "crossing", "beside"])
        if kind == "standing":
            start, vel = [rng.uniform(25, 60), rng.uniform(-1, 1)], [0.0, 0.0]
        elif kind == "crossing":
            side = rng.choice([-1.0, 1.0])
            start, vel = [rng.uniform(15, 50), 6.0 * side], [0.0, -side * rng.uniform(0.5, 1.5)]
        else:
            start, vel = [rng.uniform(5, 60), rng.choice([-1, 1]) * rng.uniform(3, 5)], \
                [rng.uniform(-1.5, 1.5), 0.0]
        sd = rng.uniform(0.2, 0.8, 2)
        peds.append((np.array(start), np.array(vel), np.diag(sd**2), rng.uniform(0.5, 1.0)))
    und = PoissonUndetected(box(-10, -5, 120, 5), 2e-5)
    return peds, und


def perception_at(peds, und, step: int, rng: np.random.Generator) -> Perception:
    """The perception after ``step`` steps of the world: predictions for timesteps 0..N."""
    per_t = []
    for t in range(N + 1):
        tt = (step + t) * DT
        dets = [Detection(start + vel * tt, cov * (1 + 0.05 * t), p, t=t, track_id=i)
                for i, (start, vel, cov, p) in enumerate(peds)]
        if t in (2, 5):
            dets.append(Detection([rng.uniform(10, 40), rng.uniform(-3, 3)],
                                  np.diag([0.5, 0.5]), 0.05, t=t))
        per_t.append(dets)
    return Perception(per_t, und, dt=DT)


def _row(name, values, solver):
    """Median and p90 of a timing (ms) and of its ratio to the same calls' solver time."""
    v = np.asarray(values) * 1e3
    r = np.asarray(values) / np.maximum(np.asarray(solver), 1e-9)
    return [name, v.size, float(np.median(v)), float(np.percentile(v, 90)),
            float(np.median(r)), float(np.percentile(r, 90))]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=10)
    parser.add_argument("--steps", type=int, default=12, help="closed-loop MPC steps")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--quick", action="store_true", help="2 scenes, 4 steps")
    parser.add_argument("--claims", type=Path, default=None,
                        help="write every plan's status, claimed risk and progress (JSON)")
    parser.add_argument("--compare", type=Path, default=None, metavar="CLAIMS",
                        help="compare this run's claims with another run's --claims file")
    parser.add_argument("--monte-carlo", type=int, default=0, metavar="WORLDS",
                        help="check the speed and cold MPC claims in this many sampled worlds")
    args = parser.parse_args(argv)
    checks = []  # (planner, scene, perception, plan, undetected field) to check
    if args.quick:
        args.scenes, args.steps = 2, 4
    rng = np.random.default_rng(args.seed)
    # Per call: (solver time, whole call); "solver" is clarabel's / ipopt's own solve time.
    calls = {"speed": [], "mpc cold": [], "mpc warm": []}
    iters = {"speed": [], "mpc cold": [], "mpc warm": []}
    claims = []
    # Compile the programs once (not timed: a planner on a vehicle compiles at start-up),
    # for every size the scenes can need where the planners say how.
    for module in ("calperun_plan.speed_program", "calperun_plan.mpc_program"):
        try:  # (an older checkout, run for comparison, compiles during the calls instead)
            importlib.import_module(module).compile_sizes(N, DT)
        except ImportError:
            pass
    peds, und = scene(np.random.default_rng(12345))
    warm_perc = perception_at(peds, und, 0, rng)
    ref = Trajectory(constant_turn_poses(10.0, 0.0, 2 * N, DT), DT)
    optimize_speed(warm_perc, ref, BUDGET, N)
    plan_mpc(warm_perc, [0, 0, 0, 10.0], ref, BUDGET, N)
    for i in range(args.scenes):
        peds, und = scene(rng)
        turn = float(rng.choice([0.0, 0.02]))
        ref = Trajectory(constant_turn_poses(10.0, turn, 2 * N, DT), DT)
        perc = perception_at(peds, und, 0, rng)
        t0 = time.perf_counter()
        plan = optimize_speed(perc, ref, BUDGET, N)
        calls["speed"].append((plan.info["solve_time"], time.perf_counter() - t0))
        iters["speed"].append(plan.info["iterations"])
        claims.append({"planner": "speed", "scene": i, "step": 0, "status": plan.status,
                       "risk": plan.risk.total, "progress": plan.progress})
        checks.append(("speed", i, perc, plan, und))
        state, prev = np.array([0.0, 0.0, 0.0, 10.0]), None
        for step in range(args.steps):
            perc = perception_at(peds, und, step, rng)
            t0 = time.perf_counter()
            plan = plan_mpc(perc, state, ref, BUDGET, N, warm_start=prev)
            wall = time.perf_counter() - t0
            key = "mpc warm" if plan.info.get("warm_started") else "mpc cold"
            if key == "mpc cold":
                checks.append((key, i, perc, plan, und))
            calls[key].append((plan.info["solve_time"], wall))
            iters[key].append(plan.info["iterations"])
            claims.append({"planner": key, "scene": i, "step": step, "status": plan.status,
                           "source": plan.info.get("source"), "risk": plan.risk.total,
                           "progress": plan.progress})
            if plan.status != "ok" or "warm_start" not in plan.info:
                state, prev = state, None  # braking fallback or guide: start cold next step
                continue
            state, prev = plan.info["states"][:, 1], plan
    table = []
    for key, values in calls.items():
        if not values:
            continue
        solver, whole = np.array(values).T
        table.append(_row(f"{key}: solver", solver, solver))
        table.append(_row(f"{key}: whole call", whole, solver))
        table.append(_row(f"{key}: outside the solver", whole - solver, solver))
    print(f"N = {N}, dt = {DT} s, budget = {BUDGET}, one core "
          f"(OMP_NUM_THREADS={os.environ['OMP_NUM_THREADS']})\n")
    print(format_table(["timing", "calls", "median ms", "p90 ms", "median / solver",
                        "p90 / solver"], table, ".2f"))
    print()
    for key, values in iters.items():
        if values:
            print(f"{key}: median solver iterations {np.median(values):.0f}")
    for key in ("speed", "mpc"):
        st = [c["status"] for c in claims if c["planner"].startswith(key)]
        print(f"{key}: {st.count('ok')} ok / {len(st)} plans")
    if args.claims is not None:
        args.claims.write_text(json.dumps(claims, indent=1))
    if args.monte_carlo:
        monte_carlo(checks, args.monte_carlo, np.random.default_rng(args.seed + 1))
    if args.compare is not None:
        compare(json.loads(args.compare.read_text()), claims)
        compare_speed_progress(json.loads(args.compare.read_text()), claims)
    return 0


def compare(before, after) -> None:
    """Claims of two runs on the same scenes: status changes and, for plans "ok" in both,
    the change of the claimed risk (after - before). The first step of each scene starts
    from the same state in both runs; later MPC steps follow each run's own plans."""
    if len(before) != len(after):
        raise SystemExit("--compare: the runs have different numbers of plans")
    for key in ("speed", "mpc"):
        pairs = [(b, a) for b, a in zip(before, after) if a["planner"].startswith(key)]
        changed = sum(b["status"] != a["status"] for b, a in pairs)
        for label, rows in (("all", pairs), ("first step", [p for p in pairs
                                                          if p[1]["step"] == 0])):
            ok = [(b, a) for b, a in rows if b["status"] == a["status"] == "ok"]
            if not ok:
                continue
            d = np.array([a["risk"] - b["risk"] for b, a in ok])
            print(f"{key} ({label}): {len(ok)} plans ok in both; claim change median "
                  f"{np.median(d):+.4g}, largest decrease {d.min():+.4g}, largest increase "
                  f"{d.max():+.4g}; median claim {np.median([b['risk'] for b, _ in ok]):.4g} "
                  f"-> {np.median([a['risk'] for _, a in ok]):.4g}")
        n_ok = [sum(r["status"] == "ok" for r in rows) for rows in
                ([b for b, _ in pairs], [a for _, a in pairs])]
        print(f"{key}: ok plans {n_ok[0]} -> {n_ok[1]} of {len(pairs)}, {changed} statuses "
              "changed")


def compare_speed_progress(before, after) -> None:
    """The speed plans' progress in two runs on the same scenes (every speed plan starts
    from the same state in both): the largest change, for plans "ok" in both."""
    pairs = [(b, a) for b, a in zip(before, after) if a["planner"] == "speed"
             and b["status"] == a["status"] == "ok"]
    if pairs:
        d = np.array([a["progress"] - b["progress"] for b, a in pairs])
        print(f"speed: progress change over {len(pairs)} plans ok in both: largest "
              f"|change| {np.abs(d).max():.3g} m (median {np.median(d):+.3g} m)")


def monte_carlo(checks, n_worlds: int, rng) -> None:
    """Realized collision rate of each plan in worlds sampled from its perception's model,
    against its claim (the sampler of the optimisers' tests)."""
    from tests.calperun_plan.test_speed import sampled_collisions

    worst, failed = -np.inf, 0
    for planner, scene_i, perc, plan, und in checks:
        hits = sampled_collisions(perc, plan.trajectory, n_worlds, rng, und)
        rate = float(hits.mean())
        se = float(np.sqrt(max(rate * (1 - rate), 1e-6) / n_worlds))
        z = (rate - plan.risk.total) / se
        worst = max(worst, z)
        failed += int(rate > plan.risk.total + 3 * se)
        print(f"{planner} scene {scene_i}: {plan.status}, claim {plan.risk.total:.4f}, "
              f"realized {rate:.4f} +- {se:.4f}")
    print(f"Monte Carlo ({n_worlds} worlds each): {len(checks) - failed} of {len(checks)} "
          f"claims >= realized - 3 SE; largest (realized - claim) / SE {worst:.2f}")


if __name__ == "__main__":
    sys.exit(main())
