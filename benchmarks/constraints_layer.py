"""The constraints layer's DPP re-solve against building the user's problem afresh.

A user's double integrator (N = 4) with :class:`calperun_plan.constraints.ChanceConstraints`
on random scenes of one to three tracked pedestrians: per scene, (a) build the problem and
solve it, (b) refill the problem built once (``cc.update``) and re-solve. Both give the same
optimum (checked); reported are medians over all repeats, in one process, and their ratio.

``--horizon 20 --objects 8`` makes the problem the size of the built-in optimisers' (N = 20,
up to eight tracked pedestrians); then the build, the first (compiling) solve and the re-solve
are what the layer's parameter layout costs (a slot-to-group matrix of (N x slots)^2 entries
before, vectors of N x slots now).

``--along-path`` does the same for the along-path form (``cc.cvxpy_path`` on a gently curved
reference path, 0.05 rad/s at 10 m/s), each solve being the layer's re-anchoring loop
(``PathConstraints.solve``): (a) build and solve, (b) ``PathConstraints.update`` and re-solve.

Run::

    python benchmarks/constraints_layer.py [--scenes 15] [--repeats 3]
    python benchmarks/constraints_layer.py --horizon 20 --objects 8 --scenes 5 --repeats 2
    python benchmarks/constraints_layer.py --along-path
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

# Run as a script, this file's folder comes first on sys.path and the sibling benchmark named
# perception.py would shadow the package.
_HERE = Path(__file__).resolve().parent
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != _HERE]

import cvxpy as cp  # noqa: E402
import numpy as np  # noqa: E402

from calperun_plan.constraints import ChanceConstraints  # noqa: E402
from calperun_plan.trajectories import constant_turn_poses  # noqa: E402
from perception import Detection, Perception  # noqa: E402

N, DT, V0 = 4, 0.5, 6.0
OBJECTS = 3


def scene(rng) -> Perception:
    tracks = [(rng.uniform(8, 25 + 3 * N), rng.uniform(-5, 5), rng.uniform(-1.5, 1.5),
               np.diag(rng.uniform(0.1, 2.0, size=2)), rng.uniform(0.3, 1.0))
              for _ in range(int(rng.integers(1, OBJECTS + 1)))]
    per_t = [[Detection([x, y + vy * DT * t], cov * (1 + 0.1 * t), p, t=t, track_id=i)
              for i, (x, y, vy, cov, p) in enumerate(tracks)] for t in range(N + 1)]
    return Perception(per_t, dt=DT)


def build(perc):
    cc = ChanceConstraints(perc, 0.05)
    s, a = cp.Variable(N), cp.Variable(N)
    v = V0 + DT * cp.cumsum(a)
    cons = [a >= -6, a <= 2.5, v >= 0, s[0] == V0 * DT + 0.5 * DT**2 * a[0]]
    cons += [s[k] == s[k - 1] + DT * v[k - 1] + 0.5 * DT**2 * a[k] for k in range(1, N)]
    cons += cc.cvxpy(s, 0 * s, np.zeros(N), start=(0.0, 0.0, 0.0),
                     slots=max(4, 1 << (OBJECTS - 1).bit_length()))
    return cc, cp.Problem(cp.Maximize(s[N - 1]), cons)


def build_path(perc):
    """The same double integrator along a curved path, with the along-path constraints."""
    cc = ChanceConstraints(perc, 0.05)
    s, a = cp.Variable(N), cp.Variable(N)
    v = V0 + DT * cp.cumsum(a)
    cons = [a >= -6, a <= 2.5, v >= 0, v <= 10, s[0] == V0 * DT + 0.5 * DT**2 * a[0]]
    cons += [s[k] == s[k - 1] + DT * v[k - 1] + 0.5 * DT**2 * a[k] for k in range(1, N)]
    cons += cc.cvxpy_path(s, constant_turn_poses(10.0, 0.05, 2 * N, DT),
                          reach=6.0 * np.arange(1, N + 1),
                          groups=max(4, 1 << (OBJECTS * N - 1).bit_length()))
    return cc, cp.Problem(cp.Maximize(s[N - 1]), cons)


def main_path(scenes, repeats) -> None:
    t = time.perf_counter()
    cc, problem = build_path(scenes[0])
    first = cc.path_constraints.solve(problem)  # compiles once
    t_first = time.perf_counter() - t
    print(f"along the path, N = {N}, up to {OBJECTS} objects: build + first solve (compiles) "
          f"{1e3 * t_first:.1f} ms, {first is not None and 'solved' or 'no plan'}")
    fresh, reuse = [], []
    for _ in range(repeats):
        for perc in scenes:
            t = time.perf_counter()
            occ, other = build_path(perc)
            a = occ.path_constraints.solve(other)
            fresh.append(time.perf_counter() - t)
            t = time.perf_counter()
            cc.path_constraints.update(perc)
            b = cc.path_constraints.solve(problem)
            reuse.append(time.perf_counter() - t)
            if a is not None:
                assert b is not None and abs(a.objective - b.objective) < 1e-5, (a, b)
    f, r = np.median(fresh), np.median(reuse)
    print(f"median over {len(fresh)}: build + solve {1e3 * f:.1f} ms, update + re-solve "
          f"{1e3 * r:.1f} ms, ratio {f / r:.2f}")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenes", type=int, default=15)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--horizon", type=int, default=4, help="steps N (default 4)")
    parser.add_argument("--objects", type=int, default=3,
                        help="largest number of tracked pedestrians per scene (default 3)")
    parser.add_argument("--along-path", action="store_true",
                        help="the along-path form (cc.cvxpy_path) on a curved path")
    args = parser.parse_args(argv)
    global N, OBJECTS
    N, OBJECTS = args.horizon, args.objects
    rng = np.random.default_rng(0)
    scenes = [scene(rng) for _ in range(args.scenes)]
    if args.along_path:
        main_path(scenes, args.repeats)
        return 0
    t = time.perf_counter()
    cc, problem = build(scenes[0])
    t_build = time.perf_counter() - t
    t = time.perf_counter()
    problem.solve(solver=cp.CLARABEL)  # compile once
    t_first = time.perf_counter() - t
    size = sum(p.size for p in problem.parameters())
    print(f"N = {N}, up to {OBJECTS} objects: build {1e3 * t_build:.1f} ms, first solve "
          f"(compiles) {1e3 * t_first:.1f} ms, {size} parameter entries")
    fresh, reuse = [], []
    for _ in range(args.repeats):
        for perc in scenes:
            t = time.perf_counter()
            _, other = build(perc)
            other.solve(solver=cp.CLARABEL)
            fresh.append(time.perf_counter() - t)
            t = time.perf_counter()
            cc.update(perc)
            problem.solve(solver=cp.CLARABEL)
            reuse.append(time.perf_counter() - t)
            if other.status == cp.OPTIMAL:
                assert abs(problem.value - other.value) < 1e-6, (problem.value, other.value)
    f, r = np.median(fresh), np.median(reuse)
    print(f"median over {len(fresh)}: build + solve {1e3 * f:.1f} ms, update + re-solve "
          f"{1e3 * r:.1f} ms, ratio {f / r:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
