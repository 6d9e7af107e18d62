"""Store size per frame, float32 against the default logit16 encoding, and what it changes.

Simulates N frames (``perception.scenes.simulate_frames``: the packaged ETH/UCY tracks,
200×200 cells, t = 0..4, with their ground truth) once, writes them twice, with
``encoding="float32"`` (format version 1, the layout of earlier releases) and with the default
``"logit16"``, and reports:

* MB per frame of each store (every file, index arrays and metadata included), per array, and
  the ratio float32 / logit16;
* the relative error of the probabilities read back from the logit16 store against the
  originals, per decade of p, next to the documented bound;
* the time to read every frame of each store (medians over repeats, interleaved in one
  process, as a ratio: the machine is shared);
* ``perception.evaluation.evaluate`` run on both stores, as ``calperun evaluate`` runs it (the
  same split; each store's calibrator fitted on the same validation frames): the largest
  relative and absolute difference of every number of ``metrics.json`` (pixel ECE included),
  and whether all agree within 1 % relative or 1e-4 absolute; with ``--jitter``, next to the
  same metrics on the float32 frames times (1 + 1e-4 N(0, 1)), a perturbation 40× below the
  encoding's error, to tell numbers the encoding moves from numbers anything moves;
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

ENCODINGS = ("float32", "logit16")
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


def compare(a: dict, b: dict, title: str, jitter: dict | None = None) -> bool:
    """Print the largest differences between two metric trees; True if all within tolerance.

    ``jitter``: the same metrics on the float32 frames with a relative noise of 1e-4 (40×
    below the encoding's error), to show how far a number moves under any perturbation.
    """
    na, nb = numbers(a), numbers(b)
    nj = numbers(jitter) if jitter is not None else {}
    if set(na) != set(nb):
        print(f"{title}: the two runs report different fields: "
              f"{sorted(set(na) ^ set(nb))[:10]}")
        return False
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
    headers = ["number", "float32", "logit16", "abs diff", "rel diff"]
    if jitter is not None:
        headers.append("abs diff, 1e-4 noise")
    else:
        rows = [row[:5] for row in rows]
    print(f"\n{title}: {len(rows)} numbers; largest differences (float32 -> logit16):")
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
          f"absolute: {len(bad)}" + (f" ({bad[:5]})" if bad else ""))
    return not bad


def precision_table(frames, ds) -> None:
    p = np.concatenate([f.probs.ravel() for f in frames]).astype(np.float64)
    q = np.concatenate([ds[i].probs.ravel() for i in range(len(frames))]).astype(np.float64)
    rows = []
    edges = [0, 1e-8, 1e-7, 1e-6, 1e-5, 1e-4, 1e-3, 1e-2, 0.1, 0.5, 0.9, 0.99, 1.0]
    for lo, hi in zip(edges[:-1], edges[1:]):
        m = (p > lo) & (p <= hi) & (p < 1)
        if not m.any():
            continue
        rel = np.abs(q[m] - p[m]) / p[m]
        rel1 = np.abs(q[m] - p[m]) / (1 - p[m])
        rows.append((f"({lo:g}, {hi:g}]", int(m.sum()), rel.max(), rel1.max(),
                     relative_error_bound(p[m]).max()))
    print("\nlogit16 read back against the originals, per range of p:")
    print(format_table(["p", "cells", "max rel err p", "max rel err 1-p", "bound (max)"],
                       rows, floatfmt=".3g"))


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
    print(format_table(["array", "pedestrians float32 (v1)", "pedestrians logit16 (v2)",
                        "two classes float32 (v3)", "two classes logit16 (v3)"], rows,
                       floatfmt=".4f"))
    for enc in ENCODINGS:
        print(f"{enc}: two classes / pedestrians alone {totals[enc] / totals['ped-' + enc]:.2f}x")
    print(f"two classes, float32 / logit16: {totals['float32'] / totals['logit16']:.2f}x")
    ds = open_dataset(paths["logit16"])
    view = ds.for_class("vehicle")
    ds[0], view[0]  # warm up
    both, one = [], []
    for r in range(repeats):
        for which, sink in ((ds, both), (view, one)) if r % 2 == 0 else ((view, one), (ds, both)):
            start = time.perf_counter()
            for i in range(len(which)):
                which[i]
            sink.append((time.perf_counter() - start) / len(which))
    print(f"read per frame, logit16 (median of {repeats}): both classes "
          f"{np.median(both) * 1e3:.1f} ms, one class's view {np.median(one) * 1e3:.1f} ms, "
          f"ratio {np.median(both) / np.median(one):.2f}")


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
    args = parser.parse_args(argv)
    n = args.frames or (60 if args.quick else 200)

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
        sizes = {enc: store_bytes(p) for enc, p in paths.items()}
        names = sorted(set(sizes["float32"]) | set(sizes["logit16"]))
        rows = [(name, *(sizes[e].get(name, 0) / n / 1e6 for e in ENCODINGS)) for name in names]
        totals = {e: sum(sizes[e].values()) / n / 1e6 for e in ENCODINGS}
        rows.append(("total", totals["float32"], totals["logit16"]))
        print("\nMB per frame:")
        print(format_table(["array", "float32 (v1)", "logit16 (v2)"], rows, floatfmt=".4f"))
        print(f"ratio float32 / logit16: {totals['float32'] / totals['logit16']:.2f}x")

        precision_table(frames, open_dataset(paths["logit16"]))
        if args.mixed:
            mixed_sizes(frames, tmp, args.repeats)
            return 0
        rt = read_times(paths, args.repeats)
        print(f"\nread per frame (median of {args.repeats}): float32 {rt['float32'] * 1e3:.1f} "
              f"ms, logit16 {rt['logit16'] * 1e3:.1f} ms, ratio logit16 / float32 "
              f"{rt['logit16'] / rt['float32']:.2f}")

        metrics = {enc: run_evaluate(p, tmp / f"eval-{enc}") for enc, p in paths.items()}
        jitter = (run_evaluate(jittered(paths["float32"]), tmp / "eval-jitter")
                  if args.jitter else None)
        ok &= compare(metrics["float32"], metrics["logit16"], "evaluate (calperun evaluate)",
                      jitter)
        if args.demo:
            demo = {enc: run_demo_tables(p, tmp / f"demo-{enc}") for enc, p in paths.items()}
            for part in ("calibration", "table", "sweep"):
                ok &= compare(demo["float32"][part], demo["logit16"][part], f"demo: {part}")
    print(f"\nall numbers within 1 % relative or 1e-4 absolute: {'yes' if ok else 'NO'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
