"""Frames per second of ``calperun validate`` (``evaluate_logs``) and ``calperun evaluate`` (its
calibrator fit and its test statistics), serially and on local Dask clusters of 1 and 2 worker
processes; the cost of one Dask task; where a worker's CPU goes.

One process runs everything, interleaved round by round (serial, 1 worker, 2 workers, for each
workload) so that load from other processes hits every mode alike; each mode's time per round
is one sample, and the table gives medians over ``--repeats`` rounds and the speed-up as the
ratio of medians against the serial run of the same rounds. Every distributed result is
checked to equal the serial one (``identical``). The clusters are started once, before the
rounds, and warmed up by one untimed run (their start-up and the workers' first imports are
reported apart: they are paid once per run, not per frame).

Workloads (frames simulated with the default settings: ETH/UCY tracks, 200×200 cells, t = 0..4;
the calibrator is fitted once, serially, on a separate part of the frames):

* ``validate``: ``evaluate_logs``, select planner, default budgets, the three methods and the
  cost maps;
* ``evaluate: statistics``: ``collect_statistics`` and ``summarise``, the test statistics of
  ``perception.evaluation.evaluate`` (the three methods at t = 0 and the last timestep, box and
  tiles, the pixels of every frame); ``summarise`` runs in this process in every mode;
* ``evaluate: fit``: ``PerceptionCalibrator.fit`` (tiles, no roq-cal) on the test frames, its
  statistics gathered on the cluster and fitted once in this process; compared as the fitted
  calibration's JSON;
* ``1 worker, Dask's env``: the baseline of the 1-worker row, a worker with the environment
  Dask's nanny gives it (``MALLOC_TRIM_THRESHOLD_=65536``, which freezes glibc's mmap
  threshold: every frame-sized array is mapped and page-faulted in afresh);
* ``task overhead``: ``map_frames`` of a task that only returns its frame index, one frame per
  task: the cost of scheduling, sending and gathering one task (per task, not per frame).

CPU milliseconds per frame are given for this process (the client, the local scheduler, the
merge and the summary) and for the workers apart; on a loaded machine they tell more work from
waiting for a core. Two more measurements say where a worker's CPU goes:

* ``task CPU per frame``: the thread CPU of the statistics' per-frame task over the same
  frames, run in this process and inside one task on a worker (what a frame costs there,
  without Dask's per-task work around it);
* ``result transfer``: the CPU of sending one chunk's per-frame statistics from a worker to
  the client, serialised by Dask as they are (one message frame per array) against packed in
  one buffer (``perception.parallel.pack_chunk``, what the tasks return).

A control measures what the machine can give two processes at the time (a busy loop in 2
processes against 1): on a shared machine the speed-up of 2 workers is bounded by it. The
numbers of a run on a machine shared with other work are noisy; compare speed-ups only with
the control and the load average printed beside them.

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

import perception.evaluation as evaluation  # noqa: E402
from calperun_plan.validate import evaluate_logs  # noqa: E402
from perception.calibration import PerceptionCalibrator, region_tiles  # noqa: E402
from perception.evaluation import collect_statistics, summarise  # noqa: E402
from perception.io import open_dataset  # noqa: E402
from perception.parallel import (  # noqa: E402
    dask_client,
    map_frames,
    open_store,
    pack_chunk,
    store_path,
    unpack_chunk,
)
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


def _minor_faults():
    """Minor page faults of this process so far (memory the kernel had to map: fresh pages
    are what makes a process that allocates and frees large arrays pay more CPU)."""
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt


def _cpu(client) -> tuple[float, float, float, float]:
    """CPU seconds and minor page faults of this process and, with a client, of its workers
    (else 0): (cpu here, cpu workers, faults here, faults workers)."""
    own, faults = _cpu_seconds(), _minor_faults()
    if client is None:
        return own, 0.0, faults, 0.0
    return (own, sum(client.run(_cpu_seconds).values()), faults,
            sum(client.run(_minor_faults).values()))


VALIDATE, STATISTICS, FIT = "validate", "evaluate: statistics", "evaluate: fit"
MODES = ("serial", "1 worker, Dask's env", "1 worker", "2 workers")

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

    return {VALIDATE: logs, STATISTICS: stats}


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


def _statistics_task(ds, cal, frames):
    """The per-frame task ``collect_statistics`` sends to a cluster (its job built as there)."""
    found = {}

    def capture(task, *args, **kwargs):
        found["task"] = task
        raise LookupError  # stop before any frame is evaluated

    real, evaluation.map_frames = evaluation.map_frames, capture
    try:
        collect_statistics(ds, frames, cal, max_pixel_frames=None, progress=False,
                           client=object())
    except LookupError:
        pass
    finally:
        evaluation.map_frames = real
    return found["task"]


def _task_cpu(task, path, frames):
    """Thread CPU seconds of ``task`` per frame over ``frames`` (after one warm-up frame)."""
    ds = open_store(path)
    task(ds, int(frames[0]))
    t0 = time.thread_time()
    for i in frames:
        task(ds, int(i))
    return (time.thread_time() - t0) / len(frames)


def _transfer_cpu(results, repeats: int = 5) -> dict:
    """CPU seconds of Dask's message serialisation of ``results`` (one chunk) as they are and
    packed in one buffer: (dumps on the worker, loads on the client, message frames). The
    message is built as a worker answers the client's request for a result."""
    from distributed.protocol import dumps, loads, to_serialize

    def timed(value):
        t0 = time.process_time()
        for _ in range(repeats):
            frames = dumps({"status": "OK", "data": {"key": to_serialize(value)}})
        t1 = time.process_time()
        for _ in range(repeats):
            loads(frames)
        t2 = time.process_time()
        return (t1 - t0) / repeats, (t2 - t1) / repeats, len(frames)

    t0 = time.process_time()
    packed = pack_chunk(results)
    pack = time.process_time() - t0
    t0 = time.process_time()
    unpack_chunk(packed)
    unpack = time.process_time() - t0
    dumps_raw, loads_raw, n_raw = timed(results)
    dumps_packed, loads_packed, n_packed = timed(packed)
    return {"as they are": (dumps_raw, loads_raw, n_raw),
            "packed": (pack + dumps_packed, unpack + loads_packed, n_packed),
            "bytes": len(packed)}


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
        workloads[FIT] = _fit_workload(ds, test)
        fit_bytes = _fit_task_bytes(ds, test[:12])
        stats_task = _statistics_task(ds, cal, test)
        chunk = test[:6]
        transfer = _transfer_cpu([stats_task(ds, int(i)) for i in chunk])
        transfer_frames = len(chunk)
        task_cpu = {}
        times: dict[tuple[str, str], list[float]] = {}
        cpu: dict[tuple[str, str], list[tuple[float, float]]] = {}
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
                        cpu1 = _cpu(c)
                        cpu.setdefault((name, mode), []).append(
                            tuple(b - a for a, b in zip(cpu0, cpu1)))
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
                # A frame's task CPU in this process and inside one task on a worker.
                path_s = store_path(ds)
                task_cpu.setdefault("serial", []).append(_task_cpu(stats_task, path_s, test))
                task_cpu.setdefault("1 worker", []).append(c1.submit(
                    _task_cpu, stats_task, path_s, test, pure=False).result())
                print(f"round {r + 1}/{repeats} done", file=sys.stderr)
            worker_rss = {mode: max(c.run(_peak_rss_mb).values())
                          for mode, c in clients.items() if c is not None}
    scaling.append(machine_scaling())
    load_after = os.getloadavg()

    rows = []
    for name in (VALIDATE, STATISTICS, FIT):
        base = float(np.median(times[(name, "serial")]))
        for mode in MODES:
            med = float(np.median(times[(name, mode)]))
            own, workers, faults_own, faults_workers = np.median(
                np.array(cpu[(name, mode)]), axis=0) / n_test
            rows.append({"workload": name, "mode": mode, "frames": n_test,
                         "median_s": med, "frames_per_s": n_test / med,
                         "speedup": base / med,
                         "cpu_s_per_frame_this_process": float(own),
                         "cpu_s_per_frame_workers": float(workers),
                         "cpu_s_per_frame": float(own + workers),
                         "minor_faults_per_frame_this_process": float(faults_own),
                         "minor_faults_per_frame_workers": float(faults_workers),
                         "identical": True if mode == "serial" else identical[(name, mode)]})
    overhead = {mode: float(np.median(times[("task overhead", mode)])) / n_test
                for mode in MODES}
    task_cpu = {m: float(np.median(v)) for m, v in task_cpu.items()}
    print(f"{n_test} test frames, {repeats} round(s), {os.cpu_count()} CPUs; load average "
          f"before {load_before[0]:.2f} / after {load_after[0]:.2f} (1 min; above 0 other "
          "processes shared the cores)")
    print("control: a busy loop in 2 processes ran "
          + " / ".join(f"{x:.2f}" for x in scaling)
          + "x as fast as in 1 (before / after the rounds): the most 2 workers could gain")
    print()
    print("speed-up: median wall time of the serial run / of this mode, the same rounds. CPU ms "
          "per frame: this process (client, local scheduler, merge, summary) | the workers | "
          "both; minor page faults per frame: here | the workers")
    print(f"{'workload':<21} {'mode':<21} {'median s':>8} {'frames/s':>8} {'speed-up':>8} "
          f"{'CPU here':>8} {'workers':>8} {'total':>8} {'faults':>7} {'workers':>7}  "
          "identical")
    for r in rows:
        print(f"{r['workload']:<21} {r['mode']:<21} {r['median_s']:8.2f} "
              f"{r['frames_per_s']:8.2f} {r['speedup']:8.2f} "
              f"{1e3 * r['cpu_s_per_frame_this_process']:8.1f} "
              f"{1e3 * r['cpu_s_per_frame_workers']:8.1f} {1e3 * r['cpu_s_per_frame']:8.1f} "
              f"{r['minor_faults_per_frame_this_process']:7.0f} "
              f"{r['minor_faults_per_frame_workers']:7.0f}  {r['identical']}")
    print()
    print("task CPU per frame (the statistics' per-frame task, thread CPU over the same "
          f"frames): this process {1e3 * task_cpu['serial']:.1f} ms, inside a task on a worker "
          f"{1e3 * task_cpu['1 worker']:.1f} ms (ratio "
          f"{task_cpu['1 worker'] / task_cpu['serial']:.2f})")
    raw, packed = transfer["as they are"], transfer["packed"]
    print(f"result transfer of one chunk of {transfer_frames} frames' statistics "
          f"({transfer['bytes'] / 1e3:.0f} kB), CPU ms per frame, worker (dumps) / client "
          f"(loads): as they are {1e3 * raw[0] / transfer_frames:.2f} / "
          f"{1e3 * raw[1] / transfer_frames:.2f} in {raw[2]} message frames; packed in one "
          f"buffer {1e3 * packed[0] / transfer_frames:.2f} / "
          f"{1e3 * packed[1] / transfer_frames:.2f} in {packed[2]}")
    print("task overhead (a task that returns its index, 1 frame per task), wall ms per task: "
          + ", ".join(f"{m} {1e3 * v:.2f}" for m, v in overhead.items()))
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
             "task_cpu_s_per_frame": task_cpu,
             "result_transfer_cpu_s": {"frames": transfer_frames, **transfer},
             "load_average": {"before": load_before, "after": load_after},
             "machine_scaling_2_over_1": scaling,
             "cpus": os.cpu_count(), "repeats": repeats}, indent=1))
    if not all(r["identical"] for r in rows):
        print("DISTRIBUTED RESULTS DIFFER FROM THE SERIAL ONES", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
