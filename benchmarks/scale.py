"""Frames per second of ``evaluate_logs`` and of the evaluation's test statistics, serially
and on local Dask clusters of 1 and 2 worker processes, and the cost of one Dask task.

One process runs everything, interleaved round by round (serial, 1 worker, 2 workers, for each
workload) so that load from other processes hits every mode alike; each mode's time per round
is one sample, and the table gives medians over ``--repeats`` rounds and the speed-up as the
ratio of medians against the serial run of the same rounds. Every distributed result is
checked to equal the serial one (``identical``). The clusters are started once, before the
rounds, and warmed up by one untimed run (their start-up and the workers' first imports are
reported apart: they are paid once per run, not per frame).

Workloads (frames simulated with the default settings: ETH/UCY tracks, 200×200 cells, t = 0..4;
the calibrator is fitted once, serially, on a separate part of the frames):

* ``evaluate_logs``: select planner, default budgets, the three methods and the cost maps;
* ``collect_statistics``: the test statistics of ``perception.evaluation.evaluate`` (the
  three methods at t = 0 and the last timestep, box and tiles, the pixels of every frame);
* ``1 worker, Dask's env``: the baseline of the 1-worker row, a worker with the environment
  Dask's nanny gives it (``MALLOC_TRIM_THRESHOLD_=65536``, which freezes glibc's mmap
  threshold: every frame-sized array is mapped and page-faulted in afresh);
* ``calibrator fit``: ``PerceptionCalibrator.fit`` (tiles, no roq-cal) on the test frames, its
  statistics gathered on the cluster and fitted once in this process; compared as the fitted
  calibration's JSON. The bytes one task returns (its chunk's compact statistics) are reported
  per frame;
* ``task overhead``: ``map_frames`` of a task that only returns its frame index, one frame per
  task: the cost of scheduling, sending and gathering one task (per task, not per frame).

A control measures what the machine can give two processes at the time (a busy loop in 2
processes against 1): on a shared machine the speed-up of 2 workers is bounded by it.

CPU seconds per frame (this process, which also runs the local scheduler, plus its workers)
tell more work apart from waiting for a core on a loaded machine; the peak memory of a worker
process is reported for sizing clusters.

Usage::

    python benchmarks/scale.py            # 48 frames, 3 rounds (several minutes)
    python benchmarks/scale.py --quick    # 12 frames, 1 round (a smoke run)
    python benchmarks/scale.py --json out.json
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

# Run as a script, this file's folder comes first on sys.path and the sibling perception.py
# would shadow the `perception` package; drop it.
_HERE = Path(__file__).resolve().parent
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != _HERE]

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402

import numpy as np  # noqa: E402

from calperun_plan.validate import evaluate_logs  # noqa: E402
from perception.calibration import PerceptionCalibrator, region_tiles  # noqa: E402
from perception.evaluation import collect_statistics, summarise  # noqa: E402
from perception.io import open_dataset  # noqa: E402
from perception.parallel import dask_client, map_frames  # noqa: E402
from perception.scenes import simulate_dataset  # noqa: E402


def frame_index(dataset, i):
    """The cheapest task: no reading, no computing (measures the per-task overhead)."""
    return i


def spin(n: int) -> float:
    """A pure-Python busy loop; its seconds."""
    t0, acc = time.perf_counter(), 0
    for i in range(n):
        acc += i * i
    return time.perf_counter() - t0


def machine_scaling(n: int = 10_000_000) -> float:
    """Throughput of the same busy loop in 2 processes over 1: what this machine can give two
    workers right now (about 2 on two idle cores; near 1 when other load takes the second)."""
    import multiprocessing

    t0 = time.perf_counter()
    spin(n)
    one = time.perf_counter() - t0
    with multiprocessing.get_context("spawn").Pool(2) as pool:
        pool.map(spin, [1000, 1000])  # start-up outside the timing
        t0 = time.perf_counter()
        pool.map(spin, [n, n])
        two = time.perf_counter() - t0
    return 2 * one / two


def _trim_threshold():
    """MALLOC_TRIM_THRESHOLD_ in this (worker) process's environment, or None."""
    return os.environ.get("MALLOC_TRIM_THRESHOLD_")


def _cpu_seconds():
    """CPU time of this process (user + system), seconds."""
    t = os.times()
    return t.user + t.system


def _peak_rss_mb():
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # kB on Linux


def _cpu(client) -> float:
    """CPU seconds of this process plus, with a client, of its workers."""
    own = _cpu_seconds()
    if client is None:
        return own
    return own + sum(client.run(_cpu_seconds).values())


#: The baseline cluster: one worker with Dask's own environment for it (its nanny sets
#: MALLOC_TRIM_THRESHOLD_=65536), as ``dask_client`` started workers before it lifted that.
BASELINE = "1 worker, Dask's env"


def _dask_default_client():
    """A one-worker local cluster as ``dask_client(workers=1)`` but with Dask's worker
    environment, a client to it (a context manager)."""
    import contextlib

    import dask
    from distributed import Client, LocalCluster

    @contextlib.contextmanager
    def started():
        # Set explicitly: dask_client's own setting is in force while its clusters run.
        with dask.config.set({"distributed.worker.profile.enabled": False,
                              "distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_":
                                  65536}), \
                LocalCluster(n_workers=1, threads_per_worker=1, processes=True,
                             host="127.0.0.1", dashboard_address=None,
                             scheduler_kwargs={"dashboard_address": "127.0.0.1:0"}) as cluster, \
                Client(cluster) as client:
            yield client

    return started()


def _workloads(ds, cal, test):
    """name -> (run(client) -> comparable result)."""

    def logs(client):
        rep = evaluate_logs(ds, test, cal, progress=False, client=client)
        return json.dumps(rep.to_dict(), sort_keys=True)

    def stats(client):
        s = collect_statistics(ds, test, cal, max_pixel_frames=None, progress=False,
                               client=client)
        return json.dumps(summarise(s, cal), sort_keys=True, default=str)

    return {"evaluate_logs": logs, "collect_statistics": stats}


def _fit_workload(ds, frames):
    """The calibrator fit as a workload: run(client) -> the fitted calibration's JSON."""

    def fit(client):
        cal = PerceptionCalibrator(region_tiles(ds[0].grid().extent), progress=False)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # pooled fallbacks, if any, are the same each run
            cal.fit(ds, frames, client=client)
        return json.dumps(cal.to_dict(), sort_keys=True)

    return fit


def _fit_task_bytes(ds, frames) -> float:
    """Pickled bytes per frame of what one fit task returns for ``frames`` (one chunk)."""
    import pickle

    from perception.calibration.gather import _fit_chunk, fit_job

    cal = PerceptionCalibrator(region_tiles(ds[0].grid().extent), progress=False)
    job, _ = fit_job(cal, ds[int(frames[0])])
    stats = _fit_chunk(job, str(ds.path), None, np.asarray(frames))
    return len(pickle.dumps(stats)) / len(frames)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="12 frames, 1 round")
    ap.add_argument("--frames", type=int, default=None, help="test frames (default 48)")
    ap.add_argument("--repeats", type=int, default=None, help="rounds (default 3)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path, default=None, help="also write the numbers here")
    args = ap.parse_args(argv)
    n_test = args.frames or (12 if args.quick else 48)
    repeats = args.repeats or (1 if args.quick else 3)
    load_before = os.getloadavg()
    scaling = [machine_scaling()]

    with tempfile.TemporaryDirectory() as tmp:
        n_val = 8
        path = simulate_dataset(Path(tmp) / "ds.zarr", n_val + n_test, seed=args.seed)
        ds = open_dataset(path)
        val, test = np.arange(n_val), np.arange(n_val, n_val + n_test)
        cal = PerceptionCalibrator(region_tiles(ds[0].grid().extent), progress=False)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # pooled fallbacks on few validation frames
            cal.fit(ds, val)
        workloads = _workloads(ds, cal, test)
        workloads["calibrator fit"] = _fit_workload(ds, test)
        fit_bytes = _fit_task_bytes(ds, test[:12])
        times: dict[tuple[str, str], list[float]] = {}
        cpu: dict[tuple[str, str], list[float]] = {}
        startup = {}
        trim = {}
        identical = {}
        with dask_client(workers=1) as c1, dask_client(workers=2) as c2, \
                _dask_default_client() as c0:
            clients = {"serial": None, BASELINE: c0, "1 worker": c1, "2 workers": c2}
            for mode, c in clients.items():
                if c is None:
                    continue
                t0 = time.perf_counter()
                c.wait_for_workers(int(mode[0]), timeout=120)
                # Warm-up: the workers import the packages and open the store once.
                warm = test[:2]
                evaluate_logs(ds, warm, cal, progress=False, client=c)
                collect_statistics(ds, warm, cal, progress=False, client=c)
                startup[mode] = time.perf_counter() - t0
                trim[mode] = set(c.run(_trim_threshold).values())
            reference = {}
            for r in range(repeats):
                for name, run in workloads.items():
                    for mode, c in clients.items():
                        cpu0, t0 = _cpu(c), time.perf_counter()
                        out = run(c)
                        times.setdefault((name, mode), []).append(time.perf_counter() - t0)
                        cpu.setdefault((name, mode), []).append(_cpu(c) - cpu0)
                        if c is None:
                            reference.setdefault(name, out)
                        else:
                            identical[(name, mode)] = identical.get((name, mode), True) and (
                                out == reference[name])
                # Per-task overhead: one frame per task, a task that does nothing.
                for mode, c in clients.items():
                    t0 = time.perf_counter()
                    got = map_frames(frame_index, ds, test, client=c, chunk_size=1)
                    times.setdefault(("task overhead", mode), []).append(
                        time.perf_counter() - t0)
                    assert got == list(test)
                print(f"round {r + 1}/{repeats} done", file=sys.stderr)
            worker_rss = {mode: max(c.run(_peak_rss_mb).values())
                          for mode, c in clients.items() if c is not None}
    scaling.append(machine_scaling())
    load_after = os.getloadavg()

    rows = []
    for name in ("evaluate_logs", "collect_statistics", "calibrator fit"):
        base = float(np.median(times[(name, "serial")]))
        for mode in ("serial", BASELINE, "1 worker", "2 workers"):
            med = float(np.median(times[(name, mode)]))
            rows.append({"workload": name, "mode": mode, "frames": n_test,
                         "median_s": med, "frames_per_s": n_test / med,
                         "speedup": base / med,
                         "cpu_s_per_frame": float(np.median(cpu[(name, mode)])) / n_test,
                         "identical": True if mode == "serial" else identical[(name, mode)]})
    overhead = {mode: float(np.median(times[("task overhead", mode)])) / n_test
                for mode in ("serial", BASELINE, "1 worker", "2 workers")}
    print(f"{n_test} test frames, {repeats} round(s), {os.cpu_count()} CPUs; load average "
          f"before {load_before[0]:.2f} / after {load_after[0]:.2f} (1 min)")
    print("control: a busy loop in 2 processes ran "
          + " / ".join(f"{x:.2f}" for x in scaling)
          + "x as fast as in 1 (before / after the rounds): the most 2 workers could gain")
    print(f"{'workload':<20} {'mode':<22} {'median s':>9} {'frames/s':>9} {'speed-up':>9} "
          f"{'CPU s/frame':>12} identical")
    for r in rows:
        print(f"{r['workload']:<20} {r['mode']:<22} {r['median_s']:9.2f} "
              f"{r['frames_per_s']:9.2f} {r['speedup']:9.2f} {r['cpu_s_per_frame']:12.3f} "
              f"{r['identical']}")
    print("task overhead (a task that returns its index, 1 frame per task): "
          + ", ".join(f"{m} {1e3 * v:.2f} ms/task" for m, v in overhead.items()))
    print("MALLOC_TRIM_THRESHOLD_ in the workers: "
          + ", ".join(f"{m} {sorted(v, key=str)}" for m, v in trim.items()))
    print(f"calibrator fit: a task returns {fit_bytes / 1e3:.1f} kB per frame (a chunk of 12 "
          "frames: its cells as one histogram, its samples)")
    print("cluster start + warm-up (once per run): "
          + ", ".join(f"{m} {v:.1f} s" for m, v in startup.items()))
    print("peak memory of one worker process: "
          + ", ".join(f"{m} {v:.0f} MB" for m, v in worker_rss.items())
          + f"; this process {_peak_rss_mb():.0f} MB")
    if args.json is not None:
        args.json.write_text(json.dumps(
            {"rows": rows, "task_overhead_s": overhead, "startup_s": startup,
             "worker_peak_rss_mb": worker_rss, "fit_task_bytes_per_frame": fit_bytes,
             "load_average": {"before": load_before, "after": load_after},
             "machine_scaling_2_over_1": scaling,
             "cpus": os.cpu_count(), "repeats": repeats}, indent=1))
    if not all(r["identical"] for r in rows):
        print("DISTRIBUTED RESULTS DIFFER FROM THE SERIAL ONES", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
