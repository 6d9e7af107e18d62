"""map_frames: serial and Dask runs return the same per-frame results in frame order.

Clusters are bound to 127.0.0.1, time-limited and shut down by the fixtures.
"""

import os
import signal
import sys
import threading
import time

import numpy as np
import pytest

from perception.io import open_dataset
from perception.parallel import (
    FrameTaskError,
    chunk_frames,
    chunk_results,
    dask_client,
    map_frames,
    pack_chunk,
    submit_chunks,
    unpack_chunk,
)
from perception.progress import progress_bar
from perception.scenes import SimulatorSettings, simulate_dataset
from tests.cluster import external_scheduler

distributed = pytest.importorskip("distributed")
cloudpickle = pytest.importorskip("cloudpickle")

# The tasks below live in this test module, which worker processes cannot import: send them by
# value.
cloudpickle.register_pickle_by_value(sys.modules[__name__])

N_FRAMES = 12


def frame_summary(dataset, i):
    """A deterministic per-frame statistic read from the store (what real tasks return)."""
    frame = dataset[i]
    return i, float(np.asarray(frame.probs, dtype=np.float64).sum()), frame.sequence


def slow_summary(dataset, i):
    time.sleep(0.15)
    return frame_summary(dataset, i)


def fails_on_five(dataset, i):
    if i == 5:
        raise ArithmeticError("bad frame")
    return frame_summary(dataset, i)


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    path = tmp_path_factory.mktemp("parallel") / "ds.zarr"
    simulate_dataset(path, N_FRAMES, seed=3, settings=SimulatorSettings(sequence_length=4))
    return open_dataset(path)


@pytest.fixture(scope="module")
def client():
    with dask_client(workers=2) as c:
        c.wait_for_workers(2, timeout=60)
        yield c


def reference(store, indices):
    # The independent reference: the plain loop over the store.
    return [frame_summary(store, int(i)) for i in indices]


def test_serial_run_is_the_plain_loop_and_views_keep_store_indices(store):
    assert map_frames(frame_summary, store) == reference(store, range(N_FRAMES))
    assert map_frames(frame_summary, store, [7, 2]) == reference(store, [7, 2])
    view = store[3:8]
    assert map_frames(frame_summary, view) == reference(store, range(3, 8))
    assert map_frames(frame_summary, str(store.path), [1]) == reference(store, [1])


@pytest.mark.parametrize("chunk_size", [1, 7, N_FRAMES, None])
def test_local_cluster_equals_serial_for_any_chunk_size(store, client, chunk_size):
    got = map_frames(frame_summary, store, client=client, chunk_size=chunk_size)
    assert got == reference(store, range(N_FRAMES))
    got = map_frames(frame_summary, store[2:9], [4, 0, 3], client=client, chunk_size=chunk_size)
    assert got == reference(store, [6, 2, 5])


def remember_chunk(shared, chunk):
    """Appends to the shared list: it grows from chunk to chunk only if a worker keeps one
    unpickled copy of it (test only: real tasks never mutate what they share)."""
    shared.append(int(chunk[0]))
    return os.getpid(), list(shared), np.asarray(chunk) * 2


def test_pack_chunk_round_trip_is_exact():
    result = [{"p": (np.array([0.1, np.nan, -0.0, 1e-300]), np.array([True, False]))},
              (np.float16([6.1e-5, 65504.0]), np.arange(3, dtype=np.int64)), "frame", None]
    packed = pack_chunk(result)
    assert isinstance(packed, bytes)
    back = unpack_chunk(packed)
    for a, b in ((result[0]["p"][0], back[0]["p"][0]), (result[0]["p"][1], back[0]["p"][1]),
                 (result[1][0], back[1][0]), (result[1][1], back[1][1])):
        assert a.dtype == b.dtype and a.tobytes() == b.tobytes()  # bit for bit, NaN and -0.0
    assert back[2:] == ["frame", None]
    with pytest.raises(TypeError, match="packed must be the bytes"):
        unpack_chunk(result)


def test_submit_chunks_sends_the_shared_part_once_per_worker(client):
    chunks = chunk_frames(np.arange(12), 2)
    futures = submit_chunks(client, remember_chunk, [], chunks)
    assert all(isinstance(f.result(), bytes) for f in futures)  # one buffer per chunk
    got = chunk_results(futures, chunks, progress_bar(total=12, enabled=False))
    for (_, _, doubled), chunk in zip(got, chunks):
        assert doubled.tolist() == (2 * chunk).tolist()
    # Each worker appended every chunk it ran to one list: the lists seen last on each worker
    # hold all six chunks between them (unpickled per task, each would hold one).
    last = {}
    for pid, seen, _ in got:
        last[pid] = max(last.get(pid, []), seen, key=len)
    assert sorted(i for seen in last.values() for i in seen) == [int(c[0]) for c in chunks]


def _malloc_trim_threshold():
    return os.environ.get("MALLOC_TRIM_THRESHOLD_")


def test_local_workers_keep_glibcs_default_allocator_settings(client):
    # Dask's nanny would set MALLOC_TRIM_THRESHOLD_=65536 in every worker, which freezes glibc's
    # mmap threshold and page-faults every frame-sized array (1.4x the CPU of a frame).
    assert set(client.run(_malloc_trim_threshold).values()) == {None}


def _thread_pools():
    import scipy.ndimage  # noqa: F401  (the libraries the tasks load: numpy's BLAS, scipy's)
    from threadpoolctl import threadpool_info

    return sorted({(pool["internal_api"], pool["num_threads"]) for pool in threadpool_info()})


def test_local_workers_run_blas_and_openmp_with_one_thread(client):
    pytest.importorskip("threadpoolctl")
    pools = client.run(_thread_pools)
    assert len(pools) == 2 and all(found for found in pools.values())
    assert {n for found in pools.values() for _, n in found} == {1}


def test_task_error_names_the_frame_serially_and_on_a_cluster(store, client):
    for kwargs in ({}, {"client": client, "chunk_size": 2}):
        with pytest.raises(FrameTaskError, match="frame 5: ArithmeticError: bad frame") as info:
            map_frames(fails_on_five, store, **kwargs)
        assert info.value.frame == 5


def test_bad_arguments(store):
    with pytest.raises(TypeError, match="task must be callable"):
        map_frames(None, store)
    with pytest.raises(TypeError, match="dataset must be a Dataset"):
        map_frames(frame_summary, 3)
    with pytest.raises(ValueError, match=r"frames must lie in \[0, 11\]"):
        map_frames(frame_summary, store, [12])
    with pytest.raises(ValueError, match="chunk_size must be a positive integer"):
        chunk_frames([1, 2], 0)
    with pytest.raises(ValueError, match="not both"), dask_client(workers=1, scheduler="x"):
        pass
    with pytest.raises(ValueError, match="workers must be a positive integer"), dask_client(
            workers=0):
        pass


def test_a_killed_worker_changes_nothing(store):
    with dask_client(workers=2) as c:
        c.wait_for_workers(2, timeout=60)
        pids = list(c.run(os.getpid).values())
        killer = threading.Timer(0.6, os.kill, (pids[0], signal.SIGKILL))
        killer.start()
        try:
            got = map_frames(slow_summary, store, client=c, chunk_size=2)
        finally:
            killer.cancel()
        assert got == reference(store, range(N_FRAMES))
        # The kill really happened during the run (the nanny started a new process).
        assert pids[0] not in c.run(os.getpid).values()


def test_external_scheduler_and_workers_as_processes(store, tmp_path):
    with external_scheduler(tmp_path) as address, dask_client(scheduler=address) as c:
        c.wait_for_workers(2, timeout=60)
        got = map_frames(frame_summary, store, client=c, chunk_size=3)
    assert got == reference(store, range(N_FRAMES))
