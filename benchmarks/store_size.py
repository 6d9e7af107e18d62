"""Store size per frame, float32 against the logit16 and logit16x encodings, and what they change.

Simulates N frames (``perception.scenes.simulate_frames``: the packaged ETH/UCY tracks,
200×200 cells, t = 0..4, with their ground truth) once, writes them three times, with
``encoding="float32"`` (format version 1, the layout of earlier releases), ``"logit16"``
(float16 logits, version 2) and the default ``"logit16x"`` (float16 logits plus the exact
float32 values of the cells at or above the threshold, version 4), and reports:

* MB per frame of each store (every file, index arrays and metadata included), per array, and
  the ratio float32 / each;
* the relative error of the probabilities read back from the compact stores against the
  originals, per decade of p, next to the documented bound;
* whether the detections of each compact store (``perception.detect.detect_timesteps`` on the
  frames read back, every timestep of the first 20 frames) are those of the float32 store;
* the time to read every frame of each store (medians over repeats, interleaved in one
  process, as a ratio: the machine is shared);
* ``perception.evaluation.evaluate`` run on both stores, as ``calperun evaluate`` runs it (the
  same split; each store's calibrator fitted on the same validation frames): the largest
  relative and absolute difference of every number of ``metrics.json`` (pixel ECE included),
  and whether all agree within 1 % relative or 1e-4 absolute; with ``--jitter``, next to the
  same metrics on the float32 frames times (1 + 1e-4 N(0, 1)), a perturbation 40× below the
  logit16 error, to tell numbers the encoding moves from numbers anything moves;
* with ``--tau 0.001,0.004,...``: the trade-off of the logit16x threshold, a store per value:
  MB per frame, ratio to float32, and how many numbers of ``evaluate`` (and, with ``--demo``,
  of the demo's tables) leave the tolerance;
* with ``--mixed``: the size per frame of stores of two classes (format version 3): each
  simulated pedestrian frame with a vehicle layer (the probabilities of another simulated
  frame, for the simulator's model-like background, and its centre heatmap, with six
  rendered car blobs added as
  independent occupancy, ``1 - (1 - a)(1 - b)``; their boxes as ground truth, rasterised),
  written with both encodings, next to the pedestrian layer alone; and the time to read a
  frame of both classes against one class's view (``Dataset.for_class``);
* with ``--demo``: also the demo's pipeline (its planning calibrator, ``evaluate`` and the
  planning table and risk sweep of ``evaluate_logs``) on both stores, compared the same way.

Usage::

    python benchmarks/store_size.py               # 200 frames
    python benchmarks/store_size.py --quick       # 60 frames
    python benchmarks/store_size.py --demo        # plus the demo's tables (slower)
    python benchmarks/store_size.py --jitter      # plus evaluate under 1e-4 relative noise
    python benchmarks/store_size.py --mixed       # stores of two classes (sizes only)
    python benchmarks/store_size.py --tau 0.0005,0.001,0.002,0.004,0.01   # threshold curve
    python benchmarks/store_size.py --quick --demo --curve-only --tau 0.0005,0.001  # curve only
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import math  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402
from pathlib import Path  # noqa: E402

# Run as a script, this file's folder comes first on sys.path and the sibling benchmark named
# like the `perception` package would shadow it; drop the folder.
_HERE = Path(__file__).resolve().parent
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != _HERE]

import numpy as np  # noqa: E402

from perception.io import open_dataset, write_dataset  # noqa: E402
from perception.store.encoding import relative_error_bound  # noqa: E402
from perception.tables import format_table  # noqa: E402

ENCODINGS = ("float32", "logit16", "logit16x")
#: The format version each encoding writes for frames of one class.
VERSIONS = {"float32": 1, "logit16": 2, "logit16x": 4}
#: The compact encodings, each compared with float32.
COMPACT = ENCODINGS[1:]
REL, ABS = 0.01, 1e-4


def store_bytes(path: Path) -> dict[str, int]:
    """Bytes on disk per array folder (and '(metadata)' for the group's own files)."""
    out = {}
    for f in path.rglob("*"):
        if f.is_file():
            rel = f.relative_to(path).parts
            key = rel[0] if len(rel) > 1 else "(metadata)"
            out[key] = out.get(key, 0) + f.stat().st_size
    return out


def numbers(tree, prefix="") -> dict[str, float]:
    """Every number of a nested dict/list, keyed by its path."""
    out = {}
    if isinstance(tree, dict):
        for k, v in tree.items():
            out.update(numbers(v, f"{prefix}.{k}" if prefix else str(k)))
    elif isinstance(tree, list | tuple):
        for i, v in enumerate(tree):
            out.update(numbers(v, f"{prefix}[{i}]"))
    elif isinstance(tree, bool):
        out[prefix] = float(tree)
    elif isinstance(tree, int | float | np.integer | np.floating):
        out[prefix] = float(tree)
    return out


def compare(a: dict, b: dict, title: str, jitter: dict | None = None, name: str = "logit16",
            quiet: bool = False) -> list[str]:
    """Print the largest differences between two metric trees; the keys outside tolerance.

    ``jitter``: the same metrics on the float32 frames with a relative noise of 1e-4 (40×
    below the encoding's error), to show how far a number moves under any perturbation.
    """
    na, nb = numbers(a), numbers(b)
    nj = numbers(jitter) if jitter is not None else {}
    if set(na) != set(nb):
        print(f"{title}: the two runs report different fields: "
              f"{sorted(set(na) ^ set(nb))[:10]}")
        return sorted(set(na) ^ set(nb))
    rows, worst_rel, worst_abs, bad = [], 0.0, 0.0, []
    for key in sorted(na):
        x, y = na[key], nb[key]
        if (math.isnan(x) and math.isnan(y)) or x == y:
            d, r = 0.0, 0.0
        else:
            d = abs(x - y)
            r = d / abs(x) if x != 0 else math.inf
        if not (r <= REL or d <= ABS):
            bad.append(key)
        worst_rel = max(worst_rel, r if d > ABS else 0.0)
        worst_abs = max(worst_abs, d)
        j = nj.get(key, math.nan)
        dj = 0.0 if (math.isnan(x) and math.isnan(j)) or x == j else abs(x - j)
        rows.append((key, x, y, d, r, dj))
    rows.sort(key=lambda row: (-min(row[4], 1e9), -row[3]))
    if quiet:
        return bad
    headers = ["number", "float32", name, "abs diff", "rel diff"]
    if jitter is not None:
        headers.append("abs diff, 1e-4 noise")
    else:
        rows = [row[:5] for row in rows]
    print(f"\n{title}: {len(rows)} numbers; largest differences (float32 -> {name}):")
    print(format_table(headers, rows[:15], floatfmt=".6g"))
    pixel = [row for row in rows if "pixel" in row[0].lower() and "ece" in row[0].lower()]
    if pixel:
        print("pixel ECE:")
        print(format_table(headers, pixel, floatfmt=".6g"))
    if jitter is not None:
        moved = sum(1 for row in rows if row[0] in bad and row[5] > 0
                    and not (row[5] / max(abs(row[1]), 1e-300) <= REL or row[5] <= ABS))
        print(f"of the {len(bad)} numbers outside the tolerance, {moved} also leave it when "
              "the float32 probabilities get a relative noise of 1e-4 instead")
    print(f"largest absolute difference {worst_abs:.3g}; largest relative difference among "
          f"those above {ABS:g} absolute: {worst_rel:.3g}; outside 1 % relative and 1e-4 "
          f"absolute: {len(bad)}")
    if bad:
        outside = [row for row in rows if row[0] in bad]
        print(f"the {len(bad)} outside:")
        print(format_table(headers, outside, floatfmt=".6g"))
    return bad


def precision_table(frames, ds) -> None:
    p = np.concatenate([f.probs.ravel() for f in frames]).astype(np.float64)
    q = np.concatenate([ds[i].probs.ravel() for i in range(len(frames))]).astype(np.float64)
    rows = []
    tau = ds.exact_threshold
    edges = [0, 1e-8, 1e-7, 1e-6, 1e-5, 1e-4, 1e-3, 1e-2, 0.1, 0.5, 0.9, 0.99, 1.0]
    if tau is not None:
        edges = sorted(set(edges) | {float(np.float32(tau))})
    for lo, hi in zip(edges[:-1], edges[1:]):
        m = (p > lo) & (p <= hi) & (p < 1)
        if not m.any():
            continue
        rel = np.abs(q[m] - p[m]) / p[m]
        rel1 = np.abs(q[m] - p[m]) / (1 - p[m])
        bound = relative_error_bound(p[m].astype(np.float32), ds.encoding, tau)
        rows.append((f"({lo:g}, {hi:g}]", int(m.sum()), rel.max(), rel1.max(), bound.max(),
                     float(np.mean(q[m] == p[m]))))
    print(f"\n{ds.encoding} read back against the originals, per range of p:")
    print(format_table(["p", "cells", "max rel err p", "max rel err 1-p", "bound (max)",
                        "fraction exact"], rows, floatfmt=".3g"))


def same_detections(a: Path, b: Path, n: int = 20) -> tuple[int, int, int, float]:
    """How the detections of store ``b`` compare with those of store ``a`` (float32).

    Returns (frame-timesteps whose detections are as many with bit-identical means,
    covariances and masks, frame-timesteps compared, detections, the largest relative
    difference of a presence among those): a presence sums its mask's cells, background
    below the threshold included, so it carries that background's error.
    """
    from perception.detect import detect_timesteps

    da, db = open_dataset(a), open_dataset(b)
    same = total = count = 0
    worst = 0.0
    for i in range(min(n, len(da))):
        fa, fb = da[i], db[i]
        for xa, xb in zip(detect_timesteps(fa.grid(), fa.centres),
                          detect_timesteps(fb.grid(), fb.centres)):
            total += 1
            ok = len(xa) == len(xb) and all(
                np.array_equal(u.mean, v.mean) and np.array_equal(u.cov, v.cov)
                and np.array_equal(u.mask, v.mask) for u, v in zip(xa, xb))
            same += ok
            if ok:
                count += len(xa)
                for u, v in zip(xa, xb):
                    worst = max(worst, abs(u.presence - v.presence) / max(u.presence, 1e-300))
    return same, total, count, worst


def read_times(paths, repeats: int) -> dict[str, float]:
    times = {enc: [] for enc in paths}
    for path in paths.values():  # warm up: imports, codec set-up, file cache
        open_dataset(path)[0]
    for r in range(repeats):
        for enc, path in (paths.items() if r % 2 == 0 else reversed(paths.items())):
            ds = open_dataset(path)
            start = time.perf_counter()
            for i in range(len(ds)):
                ds[i]
            times[enc].append((time.perf_counter() - start) / len(ds))
    return {enc: float(np.median(t)) for enc, t in times.items()}


def jittered(path: Path, scale: float = 1e-4) -> list:
    """The frames of a store with probabilities times (1 + scale * N(0, 1)), seeded."""
    import dataclasses

    rng = np.random.default_rng(1)

    def noisy(p):
        if p is None:
            return None
        return np.clip(p * (1 + scale * rng.standard_normal(p.shape)), 0, 1).astype(np.float32)

    return [dataclasses.replace(f, probs=noisy(f.probs), centres=noisy(f.centres))
            for f in open_dataset(path)]


def run_evaluate(data, out: Path) -> dict:
    from perception.evaluation import evaluate

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ds = open_dataset(data) if isinstance(data, Path) else data
        return evaluate(ds, out, seed=0, progress=False).metrics


def run_demo_tables(path: Path, out: Path) -> dict:
    """The demo's steps 2 and 3 on a store: its calibrator, evaluate, evaluate_logs."""
    from calperun_plan.demo import QUICK
    from calperun_plan.select import paper_candidates
    from calperun_plan.validate import evaluate_logs, planning_calibrator
    from perception.evaluation import evaluate

    ds = open_dataset(path)
    candidates = paper_candidates()
    calibrator = planning_calibrator(candidates, ds[0].grid().extent, progress=False)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        calibration = evaluate(ds, out, calibrator=calibrator,
                               validation_fraction=QUICK.validation_fraction, seed=0,
                               progress=False)
        planning = evaluate_logs(ds, calibration.test_frames, calibration.calibrator,
                                 budgets=tuple(QUICK.budgets), bound=QUICK.bound,
                                 planner=QUICK.planner, candidates=candidates, progress=False)
    doc = planning.to_dict()
    return {"calibration": calibration.metrics, "table": doc["table"], "sweep": doc["sweep"]}


def vehicle_layer(rng, frame, texture):
    """A vehicle Frame for ``frame``'s drive: six car blobs over another frame's texture."""
    from perception.io import Frame
    from perception.scenes.render import render_gaussian_blobs

    t, h, w = frame.probs.shape
    grid = frame.grid()
    x0, x1, y0, y1 = grid.extent
    n = 6
    centre = np.column_stack([rng.uniform(x0 + 10, x1 - 10, n), rng.uniform(y0 + 10, y1 - 10, n)])
    heading = rng.uniform(-np.pi, np.pi, n)
    speed = rng.uniform(0, 12, n) * (rng.random(n) < 0.7)  # some parked
    length, width = rng.uniform(4.0, 5.0, n), rng.uniform(1.7, 2.0, n)
    xx, yy = np.meshgrid(grid.row_x(), grid.col_y(), indexing="ij")
    probs, occ, objects, boxes = [], [], [], []
    for k in range(t):
        c = centre + (speed * k * frame.dt)[:, None] * np.column_stack([np.cos(heading),
                                                                      np.sin(heading)])
        rot = np.stack([[np.cos(heading), -np.sin(heading)], [np.sin(heading), np.cos(heading)]])
        rot = rot.transpose(2, 0, 1)
        sd = np.stack([np.diag([(lk / 3.2) ** 2, (wk / 3.2) ** 2]) for lk, wk in
                       zip(length, width)])
        covs = rot @ sd @ rot.transpose(0, 2, 1) + 0.1 * np.eye(2) * (1 + k)
        # Each car a blob peaking below 1, combined with the texture as independent occupancy.
        free = 1 - texture.probs[k].astype(np.float64)
        for j in range(n):
            free *= 1 - render_gaussian_blobs(c[j:j + 1], covs[j:j + 1],
                                              [0.6 * length[j] * width[j] / grid.cell_area],
                                              (h, w), grid.resolution, grid.origin)
        probs.append(1 - free)
        inside = np.zeros((h, w), bool)
        for j in range(n):  # cells whose centre lies in the box
            u = (xx - c[j, 0]) * np.cos(heading[j]) + (yy - c[j, 1]) * np.sin(heading[j])
            v = -(xx - c[j, 0]) * np.sin(heading[j]) + (yy - c[j, 1]) * np.cos(heading[j])
            inside |= (np.abs(u) <= length[j] / 2) & (np.abs(v) <= width[j] / 2)
        occ.append(inside)
        objects.append(c)
        boxes.append(np.column_stack([heading, length, width]))
    return Frame(probs=np.stack(probs).astype(np.float32), gt_occupancy=np.stack(occ),
                 gt_objects=objects, sequence=frame.sequence, ego_speed=frame.ego_speed,
                 centres=texture.centres, gt_ids=[np.arange(n)] * t, ego_poses=frame.ego_poses,
                 resolution=frame.resolution, origin=frame.origin, dt=frame.dt,
                 object_class="vehicle", gt_boxes=boxes)


def mixed_sizes(frames, tmp: Path, repeats: int) -> None:
    """Size per frame of two-class stores against the pedestrian layer alone, both encodings."""
    from perception.io import MultiClassFrame

    rng = np.random.default_rng(0)
    n = len(frames)
    mixed = [MultiClassFrame([f, vehicle_layer(rng, f, frames[(i + 1) % n])])
             for i, f in enumerate(frames)]
    t, h, w = frames[0].probs.shape
    print(f"\n{n} frames of two classes (pedestrian, vehicle), T = {t}, {h}x{w} cells")
    paths, sizes = {}, {}
    for enc in ENCODINGS:
        paths[enc] = write_dataset(tmp / f"mixed-{enc}.zarr", mixed, encoding=enc)
        sizes[enc] = store_bytes(paths[enc])
        sizes[f"ped-{enc}"] = store_bytes(paths[enc].parent / f"{enc}.zarr")
    names = sorted(set().union(*sizes.values()))
    cols = [f"ped-{e}" for e in ENCODINGS] + list(ENCODINGS)
    rows = [(name, *(sizes[c].get(name, 0) / n / 1e6 for c in cols)) for name in names]
    totals = {c: sum(sizes[c].values()) / n / 1e6 for c in cols}
    rows.append(("total", *(totals[c] for c in cols)))
    print("MB per frame:")
    multi = {"float32": 3, "logit16": 3, "logit16x": 4}
    print(format_table(["array", *(f"pedestrians {e} (v{VERSIONS[e]})" for e in ENCODINGS),
                        *(f"two classes {e} (v{multi[e]})" for e in ENCODINGS)], rows,
                       floatfmt=".4f"))
    for enc in ENCODINGS:
        print(f"{enc}: two classes / pedestrians alone {totals[enc] / totals['ped-' + enc]:.2f}x")
    for enc in COMPACT:
        print(f"two classes, float32 / {enc}: {totals['float32'] / totals[enc]:.2f}x")
    ds = open_dataset(paths["logit16x"])
    view = ds.for_class("vehicle")
    ds[0], view[0]  # warm up
    both, one = [], []
    for r in range(repeats):
        for which, sink in ((ds, both), (view, one)) if r % 2 == 0 else ((view, one), (ds, both)):
            start = time.perf_counter()
            for i in range(len(which)):
                which[i]
            sink.append((time.perf_counter() - start) / len(which))
    print(f"read per frame, logit16x (median of {repeats}): both classes "
          f"{np.median(both) * 1e3:.1f} ms, one class's view {np.median(one) * 1e3:.1f} ms, "
          f"ratio {np.median(both) / np.median(one):.2f}")


def sizes_table(paths: dict, n: int) -> dict[str, float]:
    """Print MB per frame of each store, per array; return the totals."""
    sizes = {enc: store_bytes(p) for enc, p in paths.items()}
    names = sorted(set().union(*sizes.values()))
    rows = [(name, *(sizes[e].get(name, 0) / n / 1e6 for e in paths)) for name in names]
    totals = {e: sum(sizes[e].values()) / n / 1e6 for e in paths}
    rows.append(("total", *totals.values()))
    print("\nMB per frame:")
    print(format_table(["array", *(f"{e} (v{VERSIONS[e]})" for e in paths)], rows,
                       floatfmt=".4f"))
    for e in paths:
        if e != "float32":
            print(f"ratio float32 / {e}: {totals['float32'] / totals[e]:.2f}x")
    return totals


def tau_curve(frames, tmp: Path, taus, base: dict, base_demo: dict | None) -> None:
    """The trade-off of the logit16x threshold: size and numbers outside, per threshold."""
    rows = []
    f32 = sum(store_bytes(tmp / "float32.zarr").values())
    for tau in taus:
        path = write_dataset(tmp / f"tau-{tau:g}.zarr", frames, {"seed": 0},
                             encoding="logit16x", exact_threshold=tau)
        size = sum(store_bytes(path).values())
        bad = compare(base, run_evaluate(path, tmp / f"eval-tau-{tau:g}"), "", quiet=True)
        row = [tau, size / len(frames) / 1e6, f32 / size, len(bad)]
        if base_demo is not None:
            demo = run_demo_tables(path, tmp / f"demo-tau-{tau:g}")
            row.append(sum(len(compare(base_demo[part], demo[part], "", quiet=True))
                           for part in ("calibration", "table", "sweep")))
        rows.append(row)
        print(f"  tau {tau:g}: {row}", flush=True)
    headers = ["tau", "MB per frame", "float32 / it", "evaluate numbers outside"]
    if base_demo is not None:
        headers.append("demo numbers outside")
    print("\nlogit16x threshold trade-off (numbers outside 1 % relative and 1e-4 absolute "
          "of float32):")
    print(format_table(headers, rows, floatfmt=".4g"))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--frames", type=int, default=None, help="frames (default 200)")
    parser.add_argument("--quick", action="store_true", help="60 frames")
    parser.add_argument("--demo", action="store_true", help="also the demo's tables")
    parser.add_argument("--repeats", type=int, default=5, help="repeats of the read timing")
    parser.add_argument("--jitter", action="store_true",
                        help="also evaluate the float32 frames with 1e-4 relative noise")
    parser.add_argument("--mixed", action="store_true",
                        help="only the store sizes, of pedestrians and of two classes")
    parser.add_argument("--tau", default=None,
                        help="comma-separated logit16x thresholds for the trade-off curve")
    parser.add_argument("--curve-only", action="store_true",
                        help="with --tau: only the float32 baseline and the curve")
    args = parser.parse_args(argv)
    n = args.frames or (60 if args.quick else 200)
    taus = [float(x) for x in args.tau.split(",")] if args.tau else []

    from perception.scenes import SimulatorSettings, simulate_frames
    from perception.scenes.eth_ucy import packaged_data_dir

    settings = SimulatorSettings(sequence_length=8)
    frames = list(simulate_frames(n, "eth-ucy", 0, settings, packaged_data_dir()))
    t, h, w = frames[0].probs.shape
    print(f"{n} simulated frames, T = {t}, {h}x{w} cells, with ground truth")
    ok = True
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        paths = {enc: write_dataset(tmp / f"{enc}.zarr", frames, {"seed": 0}, encoding=enc)
                 for enc in ENCODINGS}
        sizes_table(paths, n)
        for enc in COMPACT:
            precision_table(frames, open_dataset(paths[enc]))
        if args.mixed:
            mixed_sizes(frames, tmp, args.repeats)
            return 0
        print("\ndetections against the float32 store (every timestep of the first 20 "
              "frames):")
        for enc in COMPACT:
            same, total, count, worst = same_detections(paths["float32"], paths[enc])
            print(f"{enc}: {same} of {total} frame-timesteps with the same detections "
                  f"(count, means, covariances, masks bit for bit; {count} detections), "
                  f"largest relative difference of their presences {worst:.3g}")
        rt = read_times(paths, args.repeats)
        print(f"\nread per frame (median of {args.repeats}): "
              + ", ".join(f"{e} {rt[e] * 1e3:.1f} ms" for e in ENCODINGS) + "; ratios to "
              "float32: " + ", ".join(f"{e} {rt[e] / rt['float32']:.2f}" for e in COMPACT))

        if args.curve_only and taus:
            base = run_evaluate(paths["float32"], tmp / "eval-float32")
            base_demo = (run_demo_tables(paths["float32"], tmp / "demo-float32")
                         if args.demo else None)
            tau_curve(frames, tmp, taus, base, base_demo)
            return 0
        metrics = {enc: run_evaluate(p, tmp / f"eval-{enc}") for enc, p in paths.items()}
        jitter = (run_evaluate(jittered(paths["float32"]), tmp / "eval-jitter")
                  if args.jitter else None)
        verdict = {}
        for enc in COMPACT:
            bad = compare(metrics["float32"], metrics[enc],
                          f"evaluate (calperun evaluate), {enc}", jitter, enc)
            verdict[enc] = len(bad)
        demo = None
        if args.demo:
            demo = {enc: run_demo_tables(p, tmp / f"demo-{enc}") for enc, p in paths.items()}
            for enc in COMPACT:
                for part in ("calibration", "table", "sweep"):
                    bad = compare(demo["float32"][part], demo[enc][part],
                                  f"demo: {part}, {enc}", name=enc)
                    verdict[enc] += len(bad)
        if taus:
            tau_curve(frames, tmp, taus, metrics["float32"],
                      demo["float32"] if demo is not None else None)
    for enc in COMPACT:
        print(f"\n{enc}: numbers outside 1 % relative and 1e-4 absolute of float32: "
              f"{verdict[enc]}")
    ok = verdict["logit16x"] == 0
    print(f"logit16x within 1 % relative or 1e-4 absolute everywhere: {'yes' if ok else 'NO'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
