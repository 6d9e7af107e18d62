"""evaluate_logs on a Dask cluster gives exactly the serial report.

Reference: the serial run. Runs on a local cluster of two worker processes (any chunk size,
with a worker killed mid-run), and on an external scheduler with two workers started here as
processes on 127.0.0.1, must give an identical ``validation.json`` and identical arrays; a
failing frame stops the run naming the frame. Everything is bound to 127.0.0.1 and shut down.
"""

import os
import signal
import subprocess
import sys
import warnings

import numpy as np
import pytest

from calperun_plan.validate import evaluate_logs
from perception.calibration import PerceptionCalibrator, region_tiles
from perception.evaluation import collect_statistics, summarise
from perception.io import open_dataset
from perception.parallel import FrameTaskError, dask_client
from perception.scenes import SimulatorSettings, simulate_dataset
from tests.cluster import external_scheduler

distributed = pytest.importorskip("distributed")
cloudpickle = pytest.importorskip("cloudpickle")

# Tripwire lives in this test module, which workers cannot import: send it by value.
cloudpickle.register_pickle_by_value(sys.modules[__name__])

N_FRAMES = 12
SMALL = SimulatorSettings(sequence_length=4, grid_shape=(100, 100), origin=(49.5, 49.5))
BUDGETS = (0.01, 0.1)


class Tripwire:
    """A calibrator (the protocol evaluate_logs uses) that acts up on one frame.

    The frame is recognised by a fingerprint (the sum of its t = 0 probabilities), since a
    calibrator is never told frame indices. ``mode="raise"`` raises there; ``mode="kill"``
    kills the worker process running it the first time (a marker file remembers), so the
    scheduler must re-run the task on another worker.
    """

    def __init__(self, inner, fingerprint, mode, marker=None):
        self.inner, self.fingerprint, self.mode, self.marker = inner, fingerprint, mode, marker

    def perceive(self, frame, method):
        if float(frame.probs[0].sum()) == self.fingerprint:
            if self.mode == "raise":
                raise ArithmeticError("bad frame")
            if not os.path.exists(self.marker):
                with open(self.marker, "w"):
                    pass
                os.kill(os.getpid(), signal.SIGKILL)
        return self.inner.perceive(frame, method)

    def calibrate_perception(self, raw):
        return self.inner.calibrate_perception(raw)


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    path = tmp_path_factory.mktemp("validate_dask") / "ds.zarr"
    simulate_dataset(path, N_FRAMES, source="synthetic", seed=7, settings=SMALL)
    return open_dataset(path)


@pytest.fixture(scope="module")
def calibrator(store):
    cal = PerceptionCalibrator(region_tiles((-25.0, 25.0, -25.0, 25.0), 5.0, 5.0),
                               progress=False)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # pooled fallbacks on so little data
        cal.fit(store, [0, 1, 2, 3])
    return cal


FRAMES = np.arange(4, N_FRAMES)


@pytest.fixture(scope="module")
def serial(store, calibrator, tmp_path_factory):
    report = evaluate_logs(store, FRAMES, calibrator, budgets=BUDGETS, progress=False)
    return report, _saved(report, tmp_path_factory.mktemp("serial"))


@pytest.fixture(scope="module")
def client():
    with dask_client(workers=2) as c:
        c.wait_for_workers(2, timeout=60)
        yield c


def _saved(report, directory):
    files = report.save(directory)
    with np.load(files["npz"]) as npz:
        arrays = {k: npz[k] for k in npz.files}
    return files["json"].read_bytes(), arrays


def _assert_same(report, saved, directory):
    text, arrays = _saved(report, directory)
    assert text == saved[0]  # validation.json byte for byte
    assert list(arrays) == list(saved[1])
    for key, value in arrays.items():
        assert value.dtype == saved[1][key].dtype, key
        np.testing.assert_array_equal(value, saved[1][key], err_msg=key)


def test_serial_report_counts_the_frames_own_labels(store, serial):
    # The reference itself, checked against a direct count: the oracle never collides where
    # some candidate is free, and the labels are those of collision_labels per frame.
    from calperun_plan.select import paper_candidates
    from calperun_plan.validate import collision_labels

    report, _ = serial
    cs = paper_candidates()
    for f, i in enumerate(FRAMES):
        frame = store[int(i)]
        want = collision_labels(cs, frame.gt_objects, frame.gt_radii).any(axis=1)
        np.testing.assert_array_equal(report.evaluation.labels[f], want)
    free = ~report.evaluation.labels.all(axis=1)
    assert not report.sweep.oracle_collided[free].any()


@pytest.mark.parametrize("chunk_size", [1, 7, "all"])
def test_local_cluster_equals_serial_for_any_chunk_size(store, calibrator, serial, client,
                                                        chunk_size, tmp_path):
    size = FRAMES.size if chunk_size == "all" else chunk_size
    report = evaluate_logs(store, FRAMES, calibrator, budgets=BUDGETS, progress=False,
                           client=client, chunk_size=size)
    _assert_same(report, serial[1], tmp_path)


def test_a_planner_with_settings_runs_on_the_cluster(store, calibrator, client):
    # Settings force the planner call (not the shortcut on the risk table) on the workers.
    kwargs = {"budgets": BUDGETS, "progress": False, "methods": ("uncal", "obj-cal"),
              "objective": "progress"}
    want = evaluate_logs(store, FRAMES[:4], calibrator, **kwargs)
    got = evaluate_logs(store, FRAMES[:4], calibrator, client=client, chunk_size=3, **kwargs)
    assert got.to_dict() == want.to_dict()
    for kind in ("collided", "claimed", "progress"):
        for name, v in getattr(want.sweep, kind).items():
            np.testing.assert_array_equal(getattr(got.sweep, kind)[name], v)


def test_a_killed_worker_changes_nothing(store, calibrator, serial, client, tmp_path):
    pids = set(client.run(os.getpid).values())
    marker = tmp_path / "killed"
    victim = Tripwire(calibrator, float(store[int(FRAMES[3])].probs[0].sum()), "kill",
                      str(marker))
    report = evaluate_logs(store, FRAMES, victim, budgets=BUDGETS, progress=False,
                           client=client, chunk_size=2)
    assert marker.exists()  # the worker really died mid-run...
    client.wait_for_workers(2, timeout=60)
    assert set(client.run(os.getpid).values()) != pids  # ...and its nanny started a new one
    _assert_same(report, serial[1], tmp_path)


def test_a_failing_frame_is_named(store, calibrator, client):
    bad = int(FRAMES[5])
    sums = [float(store[i].probs[0].sum()) for i in range(N_FRAMES)]
    assert sums.count(sums[bad]) == 1
    wire = Tripwire(calibrator, sums[bad], "raise")
    with pytest.raises(FrameTaskError, match=f"frame {bad}: ArithmeticError: bad frame") as info:
        evaluate_logs(store, FRAMES, wire, budgets=BUDGETS, progress=False, client=client,
                      chunk_size=3)
    assert info.value.frame == bad
    # Serially the original error comes through unchanged.
    with pytest.raises(ArithmeticError, match="bad frame"):
        evaluate_logs(store, FRAMES, wire, budgets=BUDGETS, progress=False)


def test_a_client_needs_a_store_on_disk(store, client):
    with pytest.raises(TypeError, match="dataset must be a Dataset"):
        evaluate_logs([store[0]], None, None, methods=("uncal",), progress=False,
                      client=client)


def test_external_scheduler_gives_the_serial_results(store, calibrator, serial, tmp_path):
    """dask scheduler + two dask worker processes on loopback, for both evaluations."""
    few = FRAMES[:4]
    want_stats = collect_statistics(store, few, calibrator, max_pixel_frames=3,
                                    progress=False)
    # No nanny: each worker is one process (half the interpreters to start).
    with external_scheduler(tmp_path, worker_args=("--no-nanny",)) as address, \
            dask_client(scheduler=address) as c:
        c.wait_for_workers(2, timeout=60)
        report = evaluate_logs(store, few, calibrator, budgets=BUDGETS,
                               progress=False, client=c, chunk_size=1)
        stats = collect_statistics(store, few, calibrator, max_pixel_frames=3,
                                   progress=False, client=c, chunk_size=1)
    # Frames are independent: the first four frames' rows of the serial arrays.
    want = serial[0]
    np.testing.assert_array_equal(report.evaluation.labels, want.evaluation.labels[:4])
    for name, p in want.evaluation.predictions.items():
        np.testing.assert_array_equal(report.evaluation.predictions[name], p[:4])
    for kind in ("collided", "fallback", "claimed", "progress"):
        for name, v in getattr(want.sweep, kind).items():
            np.testing.assert_array_equal(getattr(report.sweep, kind)[name], v[:, :4])
    for kind in ("collided", "fallback", "progress"):
        np.testing.assert_array_equal(getattr(report.sweep, f"oracle_{kind}"),
                                      getattr(want.sweep, f"oracle_{kind}")[:4])
    assert summarise(stats, calibrator) == summarise(want_stats, calibrator)
    for key, value in want_stats.undetected.items():
        for a, b in zip(stats.undetected[key], value):
            np.testing.assert_array_equal(a, b)


def test_serial_evaluate_logs_does_not_import_dask(store):
    # Importing the evaluation and the parallel module, and a serial run, import no Dask.
    code = ("import sys, perception.evaluation, perception.parallel\n"
            "from calperun_plan.validate import evaluate_logs\n"
            "from perception.io import open_dataset\n"
            f"ds = open_dataset({str(store.path)!r})\n"
            "evaluate_logs(ds, [0], None, methods=('uncal',), progress=False)\n"
            "print(sorted(m for m in sys.modules if m.split('.')[0] in "
            "('dask', 'distributed')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, timeout=180)
    assert out.stdout.strip().splitlines()[-1] == "[]"
