"""Box ROQ: the vectorised quadrature against the per-node path it replaced, in one process.

Frames as in ``benchmarks/perception.py --vehicles``: 5 rendered, blurred 4.5 x 1.9 m cars in
the corridors' 0-30 m fan, perceived with ``perceive(..., object_class=VEHICLE)``; their box
overlaps with the 25 corridors of the method paper (``BoxGroup.overlap``, what
``Perception.query`` runs for box detections) against the path it replaced, kept here as
``per_node_overlap``: one Minkowski sum (``box_dilated``) and one Gaussian-mass call per
vehicle, corridor and heading node of the full quadrature.

Both run on the same detections, one after the other per frame, with the sum caches cleared
before every run ("cold": what a planner meets on every new frame, since the detections move)
and, separately, run once and then timed ("warm": the same frame queried again, the sums
cached; this is what ``benchmarks/perception.py --vehicles`` times, as it takes the best of
three runs of each frame). Medians over frames of the
best of ``--repeat`` runs; the ratio is before / after in this process. Also reported: the
largest difference between the two paths, with the estimated heading spreads and with every
heading fixed (sd = 0, where both are exact).

Usage::

    python benchmarks/box_overlap.py            # 8 frames
    python benchmarks/box_overlap.py --frames 3
"""

from __future__ import annotations

import importlib.util
import os
import sys
from pathlib import Path

_HERE = Path(__file__).resolve().parent
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != _HERE]

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import time  # noqa: E402
from functools import partial  # noqa: E402

import numpy as np  # noqa: E402

import perception  # noqa: E402
import perception.boxes as boxes  # noqa: E402
from calperun_plan.trajectories import Footprint, paper_trajectories  # noqa: E402
from perception.gaussian import GaussianBatch  # noqa: E402
from perception.regions import batch_mass  # noqa: E402


def _frames_module():
    spec = importlib.util.spec_from_file_location("_perception_bench", _HERE / "perception.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def per_node_overlap(means, covs, extents, regions) -> np.ndarray:
    """The overlap as computed before the vectorised quadrature: every node of
    :func:`perception.boxes.heading_nodes` one by one, one sum and one mass call each."""
    prepared = list(regions.prepared)
    bounds = np.stack([p.bounds for p in prepared])
    b = GaussianBatch(means, covs)
    out = np.zeros((len(extents), len(prepared)))
    for k, box in enumerate(extents):
        grow = 1.01 * box.circumscribed_radius
        near = np.flatnonzero((b.lox[k] <= bounds[:, 2] + grow)
                              & (b.hix[k] >= bounds[:, 0] - grow)
                              & (b.loy[k] <= bounds[:, 3] + grow)
                              & (b.hiy[k] >= bounds[:, 1] - grow))
        angles, weights = box.heading_nodes()
        window = (float(b.lox[k]), float(b.loy[k]), float(b.hix[k]), float(b.hiy[k]))
        single = GaussianBatch(means[k], covs[k])
        for m in near:
            total = 0.0
            for theta, w in zip(angles.tolist(), weights.tolist()):
                grown = boxes.box_dilated(prepared[m], box.length, box.width, theta, window)
                if grown is not None:
                    total += w * float(batch_mass(single, grown)[0, 0])
            out[k, m] = total
    return np.clip(out, 0.0, 1.0)


def groups(frames):
    """The BoxGroup of each frame's vehicle detections, and the same with fixed headings."""
    out = []
    for f in frames:
        dets = perception.perceive(f[1], object_class=perception.VEHICLE,
                                   box_blur=0.4).objects(0)
        means = np.stack([d.mean for d in dets])
        covs = np.stack([d.cov for d in dets])
        ext = [d.extent for d in dets]
        fixed = [dataclasses.replace(e, heading_sd=0.0) for e in ext]
        out.append(((means, covs, ext), (means, covs, fixed)))
    return out


def timed(fn, repeat, cold):
    best = np.inf
    for _ in range(repeat):
        if cold:
            boxes._CACHE.clear()
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    rng = np.random.default_rng(args.seed)
    corridors = [t.corridor(Footprint()) for t in paper_trajectories(include_braking=False)]
    regions = perception.RegionSet(corridors)
    frames = _frames_module().vehicle_frames(rng, args.frames)
    rows = {"cold: before": [], "cold: after": [], "warm: before": [], "warm: after": [],
            "fixed heading, cold: before": [], "fixed heading, cold: after": []}
    worst, worst_fixed, nodes_before, nodes_after = 0.0, 0.0, [], []
    for data, data_fixed in groups(frames):
        g, g_fixed = boxes.BoxGroup(*data), boxes.BoxGroup(*data_fixed)
        nodes_before.append(sum(len(b.heading_nodes()[0]) for b in g.boxes))
        nodes_after.append(sum(len(a) for a, _ in g.nodes))
        t, before = timed(partial(per_node_overlap, *data, regions), args.repeat, True)
        rows["cold: before"].append(t)
        t, after = timed(partial(g.overlap, regions), args.repeat, True)
        rows["cold: after"].append(t)
        worst = max(worst, float(np.abs(before - after).max()))
        # Warm: each path run once to fill the caches, then timed on the same frame.
        per_node_overlap(*data, regions)
        rows["warm: before"].append(timed(partial(per_node_overlap, *data, regions),
                                          args.repeat, False)[0])
        g.overlap(regions)
        rows["warm: after"].append(timed(partial(g.overlap, regions), args.repeat, False)[0])
        t, before = timed(partial(per_node_overlap, *data_fixed, regions), args.repeat, True)
        rows["fixed heading, cold: before"].append(t)
        t, after = timed(partial(g_fixed.overlap, regions), args.repeat, True)
        rows["fixed heading, cold: after"].append(t)
        worst_fixed = max(worst_fixed, float(np.abs(before - after).max()))
    med = {k: float(np.median(v)) for k, v in rows.items()}
    print(f"{'5 vehicles x 25 corridors, per frame':<40} {'median [ms]':>11} {'ratio':>8}")
    for name in rows:
        ratio = ""
        if name.endswith("after"):
            ratio = f"{med[name.replace('after', 'before')] / med[name]:>7.1f}x"
        print(f"{name:<40} {med[name] * 1e3:>11.1f} {ratio:>8}")
    print(f"heading nodes per frame: before {np.median(nodes_before):.0f}, after "
          f"{np.median(nodes_after):.0f} (median)")
    print(f"max |after - before|: {worst:.2e} (estimated heading spreads), {worst_fixed:.2e} "
          "(fixed headings)")


if __name__ == "__main__":
    main()
