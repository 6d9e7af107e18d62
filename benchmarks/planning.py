"""Per-frame cost of planning: risk of 25 candidate corridors + selection, against perception.

On the same frames, one core, side by side:

* ``perceive``: :func:`perception.perceive` on a T = 5 frame (detection, presence, p_uo at every
  timestep): the cost planning is compared with.
* ``ROQ query``: one batched :meth:`Perception.query` of the 26 union corridors at t = 0, the
  part of the union selection that is perception's.
* ``select union`` / ``select boole``: :func:`calperun_plan.select.select_trajectory` on the
  paper's 25 trajectories + braking with a prepared :class:`CorridorSet` (corridors built once,
  reused across frames, as a planner running on a vehicle would): one batched ROQ at t = 0
  (union) or one per step (Boole), the decision, and the per-step split of the chosen plan.
* ``naive union``: the same risks one trajectory at a time with corridors rebuilt every frame
  (:func:`calperun_plan.risk.corridor_risk` per candidate), the baseline the batching is for.
* ``cost map``: the method paper's baseline for uncal / pw-cal, the sum of segmentation
  probabilities over each corridor's cells (25 prefix-sum cell sums).

Frames are 200×200×5 with 0-15 pedestrian-like blobs walking at 0-1.7 m/s, mostly in the 0-30 m
fan the corridors sweep, a 1e-6..1e-3 background and a few faint false positives.

Usage::

    python benchmarks/planning.py            # 40 generated frames (about a minute)
    python benchmarks/planning.py --quick    # a smoke run
    python benchmarks/planning.py --dataset PATH   # frames of a logged (e.g. simulated) dataset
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
import time  # noqa: E402

import numpy as np  # noqa: E402

import perception  # noqa: E402
from calperun_plan.risk import CorridorSet, corridor_risk  # noqa: E402
from calperun_plan.select import select_trajectory  # noqa: E402
from calperun_plan.trajectories import Footprint, paper_trajectories  # noqa: E402
from perception.regions import cell_sums, prefix_sums  # noqa: E402
from perception.scenes.generators import walking_frame  # noqa: E402
from perception.tables import format_table  # noqa: E402


def timed(fn, repeat: int) -> float:
    """Best-of-``repeat`` wall time of ``fn()`` in seconds (the least disturbed run)."""
    best = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def measure_frame(probs: np.ndarray, corridors: CorridorSet, repeat: int) -> tuple[int, dict]:
    """Number of detections at t = 0 and the time of each step on one frame."""
    perc = perception.perceive(probs)
    # Warm the per-frame caches that a first query fills (p_uo prefix sums).
    select_trajectory(perc, corridors, 0.05)
    select_trajectory(perc, corridors, 0.05, bound="boole")

    def naive():
        for t in paper_trajectories():  # new objects: no cached corridors
            corridor_risk(perc, t, corridors.footprint)

    def cost_map():
        grid = perc.grid
        return cell_sums(grid, None, corridors.union, prefix=prefix_sums(grid.probs[0]))

    times = {
        "perceive": timed(lambda: perception.perceive(probs), repeat),
        "ROQ query": timed(lambda: perc.query(corridors.union, 0), repeat),
        "select union": timed(lambda: select_trajectory(perc, corridors, 0.05), repeat),
        "select boole": timed(lambda: select_trajectory(perc, corridors, 0.05, bound="boole"),
                              repeat),
        "naive union": timed(naive, max(1, repeat // 2)),
        "cost map": timed(cost_map, repeat),
    }
    return len(perc.objects(0)), times


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=40)
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--quick", action="store_true", help="5 frames, 2 repeats")
    parser.add_argument("--dataset", help="time on the first --frames frames of this logged "
                                          "dataset instead of generated ones")
    args = parser.parse_args(argv)
    if args.quick:
        args.frames, args.repeat = 5, 2

    rng = np.random.default_rng(args.seed)
    trajectories = paper_trajectories()
    footprint = Footprint()
    corridors = CorridorSet(trajectories, footprint)
    t0 = time.perf_counter()
    _ = corridors.union, corridors.steps
    for i in range(len(corridors)):
        corridors.prefixes(i)
    build = time.perf_counter() - t0

    names = ["perceive", "ROQ query", "select union", "select boole", "naive union", "cost map"]
    times = {n: [] for n in names}
    n_objects = []
    source = None
    if args.dataset:
        from perception.io import open_dataset

        source = open_dataset(args.dataset)
        args.frames = min(args.frames, len(source))
    for f in range(args.frames):
        if source is None:
            probs = walking_frame(rng, int(rng.integers(0, 16)))
        else:
            probs = source[f].probs.astype(np.float64)
        n, frame_times = measure_frame(probs, corridors, args.repeat)
        n_objects.append(n)
        for name, t in frame_times.items():
            times[name].append(t)
        print(f"\rframe {f + 1}/{args.frames}", end="", file=sys.stderr, flush=True)
    print(file=sys.stderr)

    base = np.array(times["perceive"])
    rows = []
    for n in names:
        t = np.array(times[n])
        rows.append((n, f"{1e3 * np.median(t):.3f}", f"{1e3 * np.percentile(t, 90):.3f}",
                     f"{np.median(t / base):.4f}"))
    kind = f"logged frames of {args.dataset}" if source is not None else "generated frames"
    print(f"{args.frames} {kind} (200x200x5), {np.mean(n_objects):.1f} detections per frame "
          f"on average (max {max(n_objects)}); {len(trajectories)} candidates; "
          f"corridor set built once in {1e3 * build:.1f} ms")
    print(format_table(["step", "median ms", "p90 ms", "ratio to perceive"], rows))
    sel = np.array(times["select union"])
    print()
    for n in ("select union", "select boole"):
        med = np.median(times[n])
        print(f"{n}: median {1e3 * med:.3f} ms per frame (target < 1 ms: "
              f"{'met' if med < 1e-3 else 'NOT met'})")
    print(f"naive / batched = {np.median(np.array(times['naive union']) / sel):.1f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
