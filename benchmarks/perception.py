"""Per-frame cost of perception: detect + presence + p_uo + ROQ of 25 trajectory corridors.

Runs this library and a faithful reference of the method paper's implementation side by side in
one process, on the same frames, on one core:

* reference: scikit-learn ``GaussianMixture`` on duplicated samples (``round(100 p)`` copies of
  each cell), per-cell pdf masks over the whole grid (cells inside the 99% iso-contour), presence
  and p_uo by masked sums, and the ROQ overlap as the per-cell pdf mass inside each dilated
  corridor. Frame-independent work (corridor rasters) is precomputed for it, as for us.
* this library: ``perception.perceive`` + ``Perception.query`` on a prepared ``RegionSet``
  (default settings: the mixture is fitted on cells connected to a centre; the fit comparison
  uses ``support="all"``, the paper's sampling).

Frames are 200×200 with 0-15 pedestrian-like blobs (blurred, some faint), a 1e-6..1e-3 background
and a few false-positive specks. Two layouts: objects anywhere on the grid ("spread"), and objects
concentrated in the 0-30 m fan the corridors sweep ("ahead", the worst case for the ROQ).

A second table times the calls users make: ``Perception.occupancy`` on 25 fresh polygon
objects one by one (equal coordinates every frame, as a planner builds them: the preparation
cache hits; and with the cache cleared, truly new geometry), and on a list of them, each as a
ratio against the reference and the batched prepared path in the same process (the rows on the
same frames timed in turns, frame by frame). With ``--against PATH`` its rows are also timed
against the ``perception`` package of another checkout (the previous version), both imported in
this process and taking turns frame by frame, with the largest difference of their ROQs.

A third table times two classes: 5 vehicles (rendered 4.5 x 1.9 m boxes, blurred) on a vehicle
grid and 5 pedestrians on a pedestrian grid, in the corridors' fan: ``perceive`` of each with
its class, ``Perception.merge`` and the ROQ of the 25 corridors (batched and one by one), as a
ratio against the pedestrian grid alone in the same process.

Usage::

    python benchmarks/perception.py            # full run (about two minutes)
    python benchmarks/perception.py --quick    # a smoke run
    python benchmarks/perception.py --vehicles # the two-class table only
    python benchmarks/perception.py --user-calls  # the second table only
    python benchmarks/perception.py --detection   # detection, previous code against this
    python benchmarks/perception.py --user-calls --against OLD_CHECKOUT  # both, one process
    python benchmarks/perception.py --user-calls --cpu-time  # thread CPU time (a busy machine)
    python benchmarks/perception.py --user-calls --save-roq before.npz    # on the old code,
    python benchmarks/perception.py --user-calls --compare-roq before.npz # then on the new
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

# Run as a script, this file's folder comes first on sys.path and its name would shadow the
# `perception` package; drop it.
_HERE = Path(__file__).resolve().parent
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != _HERE]

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402

import numpy as np  # noqa: E402
import shapely  # noqa: E402
from scipy import ndimage  # noqa: E402
from scipy.stats import multivariate_normal  # noqa: E402
from sklearn.mixture import GaussianMixture  # noqa: E402

import perception  # noqa: E402
from calperun_plan.trajectories import Footprint, paper_trajectories  # noqa: E402
from perception.detect import find_centres, mahalanobis_threshold, stratified_samples  # noqa: E402
from perception.scenes.render import render_gaussian_blobs  # noqa: E402

#: The clock every row is timed with: wall time, or with ``--cpu-time`` this thread's CPU time
#: (on a machine shared with other work, waiting for a core then does not count).
CLOCK = [time.perf_counter]


def make_frame(rng, n_objects, layout):
    if layout == "ahead":
        means = np.column_stack([rng.uniform(2, 30, n_objects), rng.uniform(-9, 9, n_objects)])
    else:
        means = rng.uniform(-45, 45, (n_objects, 2))
    sds = rng.uniform(0.5, 1.0, (n_objects, 2))
    rho = rng.uniform(-0.5, 0.5, n_objects)
    covs = np.array([[[a * a, r * a * b], [r * a * b, b * b]] for (a, b), r in zip(sds, rho)])
    masses = rng.uniform(0.3, 4.0, n_objects)
    probs = render_gaussian_blobs(means, covs, masses) if n_objects else np.zeros((200, 200))
    probs += rng.uniform(1e-6, 1e-3, probs.shape)
    specks = rng.integers(0, 200, (5, 2))
    probs[specks[:, 0], specks[:, 1]] = rng.uniform(0.005, 0.05, 5)
    return np.clip(probs, 0, 1)


class Reference:
    """The paper's method as its published code computes it, vectorised where that is free.

    Duplicated samples, scikit-learn ``GaussianMixture`` (initial means at the centres), a
    frozen ``scipy.stats.multivariate_normal`` evaluated on every cell of the grid per component
    (masks = cells inside the 99% iso-contour; per-cell probability mass = pdf × cell area),
    presence and p_uo as masked sums, and the ROQ overlap as the per-cell mass inside each
    dilated corridor. Corridor rasters are precomputed (they do not depend on the frame).
    """

    def __init__(self, grid_shape, corridors, radius=0.25):
        self.grid = perception.BEVGrid(np.zeros(grid_shape))
        xx, yy = np.meshgrid(self.grid.row_x(), self.grid.col_y(), indexing="ij")
        self.centres = np.stack([xx, yy], -1)
        self.corridor_masks = np.array([shapely.contains_xy(c, xx, yy)
                                        for c in corridors]).reshape(len(corridors), -1)
        self.dilated_masks = np.array([shapely.contains_xy(c.buffer(radius), xx, yy)
                                       for c in corridors]).reshape(len(corridors), -1)

    def fit(self, probs):
        """Gaussian mixture on duplicated samples; returns metric means and covariances."""
        peaks = find_centres(probs, 0.1)
        if len(peaks) == 0:
            return np.empty((0, 2)), np.empty((0, 2, 2))
        cells, counts = stratified_samples(probs, 100)
        samples = np.repeat(cells, counts.astype(int), axis=0)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            gmm = GaussianMixture(len(peaks), means_init=peaks, random_state=0).fit(samples)
        return self.grid.to_metric(gmm.means_), self.grid.cov_to_metric(gmm.covariances_)

    def run(self, probs):
        """ROQ of each corridor, and the fitted Gaussians."""
        means, covs = self.fit(probs)
        union = np.zeros(probs.size, dtype=bool)
        level = np.exp(-0.5 * mahalanobis_threshold(0.99))
        presences, masses = [], []
        for mean, cov in zip(means, covs):
            rv = multivariate_normal(mean, cov, allow_singular=True)  # one-cell components
            pdf = rv.pdf(self.centres).ravel()
            mask = pdf >= level * rv.pdf(mean)  # inside the 99% iso-contour
            union |= mask
            presences.append(min(probs.ravel()[mask].sum() / 5.0, 1.0))
            masses.append(pdf * self.grid.cell_area)
        p_uo = np.minimum(self.corridor_masks @ (probs.ravel() * ~union) / 5.0, 1.0)
        p_free = 1.0 - p_uo
        for presence, mass in zip(presences, masses):
            p_free *= 1.0 - presence * np.minimum(self.dilated_masks @ mass, 1.0)
        return 1.0 - p_free, means, covs


def time_stats(fn, frames, repeat=3):
    """Median and p90 over frames of the best of ``repeat`` runs per frame, in seconds."""
    best = []
    for f in frames:
        times = []
        for _ in range(repeat):
            t0 = CLOCK[0]()
            fn(f)
            times.append(CLOCK[0]() - t0)
        best.append(min(times))
    return float(np.median(best)), float(np.percentile(best, 90))


def interleaved_stats(rows):
    """:func:`time_stats` of several rows, item i of every row timed before item i + 1 of any
    (each still the best of its ``repeat`` runs), so that load from other processes falls on
    all rows alike: rows are ``(name, fn, items, repeat)``."""
    best = {name: [] for name, *_ in rows}
    for i in range(max(len(items) for _, _, items, _ in rows)):
        for name, fn, items, repeat in rows:
            if i >= len(items):
                continue
            times = []
            for _ in range(repeat):
                t0 = CLOCK[0]()
                fn(items[i])
                times.append(CLOCK[0]() - t0)
            best[name].append(min(times))
    return {name: (float(np.median(b)), float(np.percentile(b, 90))) for name, b in best.items()}


def fresh_copies(polygons):
    """New shapely objects with the same coordinates (what a planner builds every frame)."""
    return [shapely.from_wkb(shapely.to_wkb(p)) for p in polygons]


def user_paths(frames, corridors, regions, ref, save_roq=None, compare_roq=None):
    """The two calls users make, against the batched RegionSet path and the reference.

    ``save_roq``: a path to write every ROQ of these frames to (one-by-one, list and batched,
    ``.npz``); ``compare_roq``: such a file, written by another version of the library on the
    same frames, to print the largest difference from."""
    from perception import prepared

    # New polygon objects per frame, built outside the timed calls (building them is the
    # caller's cost); the cache is keyed on coordinates, so object identity plays no part.
    copies = {id(f): fresh_copies(corridors) for f in frames}

    def loop(probs):
        per = perception.perceive(probs)
        return [per.occupancy(c) for c in copies[id(probs)]]

    def loop_new(probs):  # truly new geometry: nothing prepared before
        prepared.clear_cache()
        return loop(probs)

    def batched(probs):
        return perception.perceive(probs).query(regions).occupancy

    perceptions = [perception.perceive(f) for f in frames]
    lists = {id(p): fresh_copies(corridors) for p in perceptions}
    rows = [
        ("perceive + 25 x occupancy(fresh polygon), cached", loop, frames, 3),
        # Every layout and object count, a few frames each (each frame re-dilates 25 polygons).
        ("perceive + 25 x occupancy(new polygon), no cache", loop_new,
         frames[::max(len(frames) // 8, 1)], 1),
        ("perceive + query(prepared RegionSet) (batched)", batched, frames, 3),
        ("reference extraction (paper's code)", lambda f: ref.run(f), frames, 1),
        ("occupancy(list of 25 fresh polygons)",
         lambda p: p.occupancy(lists[id(p)]), perceptions, 3),
        ("query(prepared RegionSet).occupancy",
         lambda p: p.query(regions).occupancy, perceptions, 3),
    ]
    loop(frames[0])  # warm the preparation cache, as a planner's first frame does
    # The rows on the same items interleaved (the reference takes ~30 ms, so once per frame);
    # the no-cache row clears the cache, so it runs on its own.
    timed = interleaved_stats([r for r in rows if r[2] is frames])
    timed.update(interleaved_stats([r for r in rows if r[2] is perceptions]))
    timed.update({name: time_stats(fn, data, rep) for name, fn, data, rep in rows
                  if name not in timed})
    loop(frames[0])
    results = {name: timed[name] for name, *_ in rows}
    t_ref = results["reference extraction (paper's code)"][0]
    t_batch = results["perceive + query(prepared RegionSet) (batched)"][0]
    t_set = results["query(prepared RegionSet).occupancy"][0]
    print(f"\n{'call':<52} {'median [ms]':>11} {'p90 [ms]':>9} {'vs reference':>13} "
          f"{'vs batched':>11}")
    for name, (med, p90) in results.items():
        base = t_set if name.startswith(("occupancy(list", "query(")) else t_batch
        print(f"{name:<52} {med * 1e3:>11.3f} {p90 * 1e3:>9.3f} {t_ref / med:>12.1f}x "
              f"{med / base:>10.2f}x")
    # Same answers: one-by-one fresh polygons against the batched prepared path.
    worst = max(np.abs(np.array(loop(f)) - batched(f)).max() for f in frames)
    print(f"max |ROQ one-by-one - ROQ batched| over these frames: {worst:.2e}")
    fresh = perception.perceive
    answers = {"one_by_one": np.array([loop(f) for f in frames]),
               "list": np.array([fresh(f).occupancy(fresh_copies(corridors)) for f in frames]),
               "batched": np.array([batched(f) for f in frames])}
    if save_roq:
        np.savez(save_roq, **answers)
        print(f"ROQs of these frames written to {save_roq}")
    if compare_roq:
        with np.load(compare_roq) as before:
            diffs = {k: float(np.abs(v - before[k]).max()) for k, v in answers.items()}
        print("max |ROQ - ROQ of " + str(compare_roq) + "|: "
              + ", ".join(f"{k} {v:.2e}" for k, v in diffs.items()))
    print("vs reference: reference median / this median (perception rows only; the list rows "
          "exclude perceive);\nvs batched: this / the batched prepared RegionSet row of the "
          "same kind (one thread, same process).")


def _own_modules(prefix="perception"):
    return {k: m for k, m in sys.modules.items() if k == prefix or k.startswith(prefix + ".")}


def load_version(path):
    """The ``perception`` package of another checkout (its folder ``path``), imported beside
    this one: a dict of its modules. This process's own modules are put back afterwards;
    :func:`using` swaps either set in (functions that import lazily find their own)."""
    own = _own_modules()
    for name in own:
        del sys.modules[name]
    sys.path.insert(0, str(path))
    try:
        import perception as other  # noqa: F401

        theirs = _own_modules()
    finally:
        sys.path.remove(str(path))
        for name in _own_modules():
            del sys.modules[name]
        sys.modules.update(own)
    return theirs


def using(modules):
    """Make ``modules`` (from :func:`load_version` or :func:`_own_modules`) the imported
    ``perception``, and return its top package."""
    sys.modules.update(modules)
    return modules["perception"]


def against_rows(frames, corridors, path):
    """The user-call rows of this library against the version at ``path``, in one process:
    on each frame the two versions take turns (each row the best of 3 runs per frame), so
    load from other processes falls on both alike. Also the largest difference of their ROQs.
    """
    versions = {"previous": load_version(path), "this": _own_modules()}
    rows = {}
    answers = {}
    for name, modules in versions.items():
        lib = using(modules)
        regions = lib.RegionSet(corridors)
        regions.dilated(0.25)
        copies = {id(f): fresh_copies(corridors) for f in frames}
        perceptions = {id(f): lib.perceive(f) for f in frames}
        lists = {id(f): fresh_copies(corridors) for f in frames}

        def loop(f, lib=lib, copies=copies):
            per = lib.perceive(f)
            return [per.occupancy(c) for c in copies[id(f)]]

        def batched(f, lib=lib, regions=regions):
            return lib.perceive(f).query(regions).occupancy

        def listed(f, perceptions=perceptions, lists=lists):
            return perceptions[id(f)].occupancy(lists[id(f)])

        def prepared_query(f, perceptions=perceptions, regions=regions):
            return perceptions[id(f)].query(regions).occupancy

        rows[name] = {"perceive + 25 x occupancy(fresh polygon), cached": loop,
                      "perceive + query(prepared RegionSet) (batched)": batched,
                      "occupancy(list of 25 fresh polygons)": listed,
                      "query(prepared RegionSet).occupancy": prepared_query}
        loop(frames[0])  # the planner's first frame: preparation caches warm
        answers[name] = {k: np.array([fn(f) for f in frames]) for k, fn in rows[name].items()}
    best = {(v, k): [] for v in rows for k in rows[v]}
    for f in frames:
        for k in rows["this"]:
            for v, modules in versions.items():
                using(modules)
                times = []
                for _ in range(3):
                    t0 = CLOCK[0]()
                    rows[v][k](f)
                    times.append(CLOCK[0]() - t0)
                best[v, k].append(min(times))
    using(versions["this"])
    print(f"\n{'call (this against ' + str(path) + ')':<52} {'previous':>17} {'this':>17} "
          f"{'speed-up':>9}")
    print(f"{'':<52} {'median':>8} {'p90':>8} {'median':>8} {'p90':>8} {'median':>9}")
    for k in rows["this"]:
        (m0, p0), (m1, p1) = ((np.median(best[v, k]) * 1e3, np.percentile(best[v, k], 90) * 1e3)
                              for v in ("previous", "this"))
        print(f"{k:<52} {m0:>8.3f} {p0:>8.3f} {m1:>8.3f} {p1:>8.3f} {m0 / m1:>8.2f}x")
    worst = max(float(np.abs(answers["this"][k] - answers["previous"][k]).max())
                for k in rows["this"])
    print(f"times in ms ({'CPU' if CLOCK[0] is time.thread_time else 'wall'} time, one "
          f"thread); max |ROQ this - ROQ previous| over all rows and frames: {worst:.2e}")


def render_cars(cars, shape=(200, 200), resolution=0.5, origin=(99.5, 99.5), blur=0.4, sub=4):
    """Cars (x, y, heading, length, width) as supersampled cell coverage, Gaussian-blurred."""
    offs = ((np.arange(sub) + 0.5) / sub - 0.5) * resolution
    xs = ((origin[0] - np.arange(shape[0]))[:, None] * resolution - offs).ravel()
    ys = ((origin[1] - np.arange(shape[1]))[:, None] * resolution - offs).ravel()
    cover = np.zeros((xs.size, ys.size))
    for x, y, heading, length, width in cars:
        c, s = np.cos(heading), np.sin(heading)
        dx, dy = xs[:, None] - x, ys[None, :] - y
        cover = np.maximum(cover, (np.abs(dx * c + dy * s) <= length / 2)
                           & (np.abs(dy * c - dx * s) <= width / 2))
    cells = cover.reshape(shape[0], sub, shape[1], sub).mean(axis=(1, 3))
    return np.clip(ndimage.gaussian_filter(cells, blur / resolution, mode="constant"), 0, 1)


def vehicle_frames(rng, n_frames):
    """(pedestrian grid, vehicle grid) pairs: 5 of each in the corridors' 0-30 m fan."""
    out = []
    for _ in range(n_frames):
        # Cars on a jittered lattice so that no two touch; pedestrians anywhere in the fan.
        slots = rng.permutation([(x, y) for x in (6.0, 14.0, 22.0, 30.0) for y in (-7.0, 0.0, 7.0)])
        cars = [(x + rng.uniform(-1, 1), y + rng.uniform(-1, 1), rng.uniform(-np.pi, np.pi),
                 rng.uniform(4.0, 5.0), rng.uniform(1.7, 2.1)) for x, y in slots[:5]]
        veh = render_cars(cars) + rng.uniform(1e-6, 1e-3, (200, 200))
        means = np.column_stack([rng.uniform(2, 30, 5), rng.uniform(-9, 9, 5)])
        sds = rng.uniform(0.5, 1.0, (5, 2))
        covs = np.array([np.diag(sd**2) for sd in sds])
        ped = render_gaussian_blobs(means, covs, rng.uniform(0.3, 4.0, 5))
        ped += rng.uniform(1e-6, 1e-3, ped.shape)
        out.append((np.clip(ped, 0, 1), np.clip(veh, 0, 1)))
    return out


def vehicle_rows(rng, n_frames, corridors, regions):
    """Two classes against the pedestrian grid alone, timed side by side in this process."""
    frames = vehicle_frames(rng, n_frames)
    copies = {id(f): fresh_copies(corridors) for f in frames}

    def ped_only(f):
        return perception.perceive(f[0]).query(regions).occupancy

    def both(f):
        ped = perception.perceive(f[0], object_class=perception.PEDESTRIAN)
        veh = perception.perceive(f[1], object_class=perception.VEHICLE, box_blur=0.4)
        return perception.Perception.merge([ped, veh])

    def merged_batched(f):
        return both(f).query(regions).occupancy

    def merged_loop(f):
        per = both(f)
        return [per.occupancy(c) for c in copies[id(f)]]

    def veh_perceive(f):
        return perception.perceive(f[1], object_class=perception.VEHICLE, box_blur=0.4)

    rows = [
        ("pedestrians only: perceive + query(25) (baseline)", ped_only),
        ("vehicles only: perceive(VEHICLE)", veh_perceive),
        ("both: perceive x2 + merge + query(25)", merged_batched),
        ("both: perceive x2 + merge + 25 x occupancy(fresh)", merged_loop),
    ]
    merged_loop(frames[0])  # warm the preparation caches, as a planner's first frame does
    results = {name: time_stats(fn, frames, 3) for name, fn in rows}
    base = results[rows[0][0]][0]
    print(f"\n{'5 vehicles + 5 pedestrians, 25 corridors':<52} {'median [ms]':>11} "
          f"{'p90 [ms]':>9} {'vs baseline':>12}")
    for name, (med, p90) in results.items():
        print(f"{name:<52} {med * 1e3:>11.3f} {p90 * 1e3:>9.3f} {med / base:>11.2f}x")
    found = [len(veh_perceive(f).objects(0)) for f in frames]
    worst = max(np.abs(np.array(merged_loop(f)) - merged_batched(f)).max() for f in frames)
    print(f"vehicles detected per frame (5 rendered): min {min(found)}, max {max(found)}; "
          f"max |ROQ one-by-one - batched|: {worst:.2e}")


def detection_rows(frames, repeat=3):
    """Detection per frame (``detect_objects``, default settings), the previous code (its EM
    before the restructuring, ``baseline_detect.py`` next to this file) against the library's,
    in turns on each frame; medians and p90 over frames of the best of ``repeat`` runs, and
    the largest relative differences of the detections."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("baseline_detect", _HERE / "baseline_detect.py")
    baseline = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = baseline
    spec.loader.exec_module(baseline)
    times = {"previous": [], "this": []}
    worst = {"mean": 0.0, "cov": 0.0, "presence": 0.0}
    for probs in frames:
        grid = perception.BEVGrid(probs)
        best = {}
        for _ in range(repeat):
            for name, detect in (("previous", baseline.detect_timesteps),
                                 ("this", perception.detect.detect_timesteps)):
                t0 = CLOCK[0]()
                (out,) = detect(grid)
                best[name] = min(best.get(name, np.inf), CLOCK[0]() - t0)
                best[name + " out"] = out
        for name in times:
            times[name].append(best[name] * 1e3)
        a, b = best["previous out"], best["this out"]
        assert len(a) == len(b)
        for d, e in zip(a, b):
            for key in worst:
                x, y = np.asarray(getattr(d, key)), np.asarray(getattr(e, key))
                scale = max(float(np.max(np.abs(x))), 1e-300)
                worst[key] = max(worst[key], float(np.max(np.abs(x - y))) / scale)
    print(f"\n{'detection per frame [ms]':<32} {'median':>8} {'p90':>8}")
    for name, ms in times.items():
        print(f"{name:<32} {np.median(ms):>8.3f} {np.percentile(ms, 90):>8.3f}")
    old, new = np.asarray(times["previous"]), np.asarray(times["this"])
    print(f"{'speed-up (ratio)':<32} {np.median(old) / np.median(new):>8.2f} "
          f"{np.percentile(old, 90) / np.percentile(new, 90):>8.2f}")
    print("largest relative difference of a detection's mean {mean:.1e}, covariance {cov:.1e}, "
          "presence {presence:.1e}".format(**worst))


def median_time(fn, frames, repeat=3):
    best = []
    for f in frames:
        times = []
        for _ in range(repeat):
            t0 = CLOCK[0]()
            fn(f)
            times.append(CLOCK[0]() - t0)
        best.append(min(times))
    return float(np.median(best))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="few frames, for a smoke run")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--vehicles", action="store_true", help="only the two-class table")
    ap.add_argument("--user-calls", action="store_true",
                    help="only the table of the calls users make")
    ap.add_argument("--detection", action="store_true",
                    help="only the detection table (previous code against this)")
    ap.add_argument("--against", metavar="PATH",
                    help="with --user-calls: also time its rows against the perception "
                         "package of another checkout at PATH, in this process")
    ap.add_argument("--cpu-time", action="store_true",
                    help="time with this thread's CPU time instead of wall time")
    ap.add_argument("--save-roq", metavar="PATH",
                    help="write the user-call table's ROQs to PATH (.npz)")
    ap.add_argument("--compare-roq", metavar="PATH",
                    help="print the largest difference of the user-call table's ROQs from "
                         "those --save-roq wrote (e.g. by the previous version)")
    args = ap.parse_args(argv)
    if args.cpu_time:
        CLOCK[0] = time.thread_time
    n_frames = 4 if args.quick else 30
    rng = np.random.default_rng(args.seed)

    corridors = [t.corridor(Footprint()) for t in paper_trajectories(include_braking=False)]
    regions = perception.RegionSet(corridors)
    regions.dilated(0.25)
    if args.vehicles:
        vehicle_rows(rng, max(n_frames // 3, 2), corridors, regions)
        return
    if args.detection:
        detection_rows([make_frame(rng, n_obj, layout) for layout in ("spread", "ahead")
                        for n_obj in (1, 5, 10, 15) for _ in range(max(n_frames // 3, 1))])
        return
    ref = Reference((200, 200), corridors)
    if args.user_calls:
        frames = [make_frame(rng, n_obj, layout) for layout in ("spread", "ahead")
                  for n_obj in (1, 5, 10, 15) for _ in range(max(n_frames // 6, 1))]
        user_paths(frames, corridors, regions, ref, args.save_roq, args.compare_roq)
        if args.against:
            against_rows(frames, corridors, args.against)
        return

    def ours(probs):
        return perception.perceive(probs).query(regions).occupancy

    def ours_on_fit(probs, means, covs):
        """Our exact ROQ of the reference's own Gaussians: isolates the integration error."""
        grid = perception.BEVGrid(probs)
        k2 = mahalanobis_threshold(0.99)
        fitted = []
        for mean, cov in zip(means, covs):
            diff = ref.centres - mean
            inside = np.einsum("...i,ij,...j->...", diff, np.linalg.inv(cov), diff) <= k2
            fitted.append(perception.Detection(mean, cov, probs[inside].sum() / 5.0,
                                               mask=inside))
        p_uo = perception.undetected_probability(grid, fitted, regions)
        return perception.region_occupancy(regions, fitted, p_uo)

    print(f"{'layout':>7} {'objects':>7} {'ours [ms]':>10} {'perceive':>9} {'query':>7} "
          f"{'reference [ms]':>15} {'speed-up':>9} {'same fit':>9} {'max |dROQ|':>11}")
    for layout in ("spread", "ahead"):
        for n_obj in (0, 1, 5, 10, 15):
            frames = [make_frame(rng, n_obj, layout) for _ in range(n_frames)]
            perceptions = [perception.perceive(f) for f in frames]
            t_ours = median_time(ours, frames)
            t_perceive = median_time(perception.perceive, frames)
            t_query = median_time(lambda p: p.query(regions).occupancy, perceptions)
            t_ref = median_time(ref.run, frames, repeat=1)
            agree, diffs = 0, [0.0]
            for f in frames:
                roq_ref, means, covs = ref.run(f)
                # Same sampling as the reference (the paper's): every sampled cell.
                paper_dets = perception.detect_objects(perception.BEVGrid(f), support="all")
                ours_means = [d.mean for d in paper_dets]
                agree += len(ours_means) == len(means) and all(
                    np.min(np.linalg.norm(means - m, axis=1)) < 0.05 * 0.5 for m in ours_means)
                diffs.append(np.abs(ours_on_fit(f, means, covs) - roq_ref).max())
            print(f"{layout:>7} {n_obj:>7} {t_ours * 1e3:>10.3f} {t_perceive * 1e3:>9.3f} "
                  f"{t_query * 1e3:>7.3f} {t_ref * 1e3:>15.1f} {t_ref / t_ours:>8.0f}x "
                  f"{agree / len(frames):>9.0%} {max(diffs):>11.2e}")
    print("\nsame fit: share of frames where both mixtures agree (means within 0.05 cells);")
    print("max |dROQ|: our exact ROQ of the reference's own Gaussians minus its per-cell ROQ.")

    frames = [make_frame(rng, n_obj, layout) for layout in ("spread", "ahead")
              for n_obj in (1, 5, 10, 15) for _ in range(max(n_frames // 6, 1))]
    user_paths(frames, corridors, regions, ref, args.save_roq, args.compare_roq)
    vehicle_rows(rng, max(n_frames // 3, 2), corridors, regions)
    detection_rows(frames)


if __name__ == "__main__":
    main()
