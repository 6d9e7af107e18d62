"""Per-frame work over a logged dataset, serially or on a Dask cluster, merged in frame order.

The heavy commands (evaluation of calibration, validation of plans, risk sweeps) do the same thing
to every frame of a store and then combine the per-frame results. :func:`map_frames` is that loop,
once for both packages: without a client it runs in this process, frame by frame; with a
``distributed.Client`` it splits the frames into chunks, sends each chunk to a worker as one task
that opens the store *by its path* and returns the chunk's compact per-frame results (never frame
arrays through the scheduler), and returns the results in the order of ``frames`` whatever order the
tasks finished in. So a run on any number of workers, with any chunk size, returns the same list as
the serial run, provided ``task`` is a deterministic function of the frame.

What travels (:func:`submit_chunks`): the task with its job (a calibrator, a region family) goes
to each worker once, as a task of its own that the chunks depend on, and each chunk's results come
back as one pickled buffer (:func:`pack_chunk`), not as one message frame per array. So a frame
costs a worker the CPU it costs this process (``benchmarks/scale.py``).

Faults: a worker that dies mid-run has its tasks re-run on another worker by the scheduler (the
result is the same, since tasks are pure); a task that raises stops the run with
:class:`FrameTaskError` naming the frame and the original error, and cancels the tasks not yet run.

Clusters (see :func:`dask_client`): ``workers=N`` starts a local cluster of N single-threaded
worker processes bound to 127.0.0.1 and shuts it down on exit (also on Ctrl-C);
``scheduler=ADDRESS`` connects to a running scheduler (``dask scheduler`` on one machine,
``dask worker ADDRESS`` on each). Every worker must be able to open the store at the same path:
on several machines, a shared file system mounted at the same place.

dask and distributed are imported only when a client is used (``pip install
'calperun-plan[dask]'``); the serial path never imports them.
"""

from __future__ import annotations

import contextlib
import os
import pickle
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from perception.io import open_dataset
from perception.progress import progress_bar
from perception.store.location import store_location
from perception.validation import frame_indices, integer

__all__ = ["FrameTaskError", "chunk_frames", "chunk_results", "dask_client", "map_frames",
           "pack_chunk", "submit_chunks", "unpack_chunk"]


class FrameTaskError(RuntimeError):
    """The per-frame task raised on one frame; ``frame`` is its index in the store."""

    def __init__(self, frame: int, message: str):
        super().__init__(f"frame {frame}: {message}")
        self.frame = frame
        self.message = message

    def __reduce__(self):  # travels back from a worker intact
        return type(self), (self.frame, self.message)


def chunk_frames(frames: Sequence[int], chunk_size: int | None) -> list[np.ndarray]:
    """Split ``frames`` into consecutive chunks of ``chunk_size`` (``None``: one chunk)."""
    frames = np.asarray(frames, dtype=np.int64)
    if chunk_size is None or frames.size == 0:
        return [frames]
    size = integer(chunk_size, "chunk_size", minimum=1)
    return [frames[i:i + size] for i in range(0, frames.size, size)]


# One opened store per worker process: opening reads the small arrays of the whole store, which
# should happen once per worker, not once per task. The key includes the folder's inode and time,
# so a store rewritten at the same path (an atomic replace is a new folder) is opened afresh.
_OPENED: dict[tuple, object] = {}


def open_store(path: str, object_class: str | None = None):
    """The store at ``path`` (a class view with ``object_class``), opened once per process.

    Tasks call this on the worker: the dataset is reopened by path, and kept while the store
    is unchanged (same inode and modification time), so the chunks of one run open it once.
    """
    if "://" in path:  # a store opened by URL (object storage): read-only, kept as opened
        key = (path,)
    else:
        st = os.stat(path)
        key = (path, st.st_ino, st.st_mtime_ns)
    ds = _OPENED.get(key)
    if ds is None:
        _OPENED.clear()
        ds = _OPENED[key] = open_dataset(path)
    # A view of one class of a multi-class store travels as its class (Dataset.object_class).
    return ds if object_class is None else ds.for_class(object_class)


def pack_chunk(result) -> bytes:
    """A chunk task's ``result`` as one pickled buffer, the form it travels back to the client.

    Per-frame statistics are many small arrays (about 60 per frame of the evaluation).
    Returned as they are, Dask serialises a chunk's result into hundreds of message frames
    (404 for 6 frames) that the client's event loop reads one by one: about 3 ms of worker CPU
    per frame to serialise, against 0.3 ms packed (``benchmarks/scale.py``, "result
    transfer"), and the client's loop (which also runs a local scheduler, on the workers'
    cores) about twice as busy. Pickling is exact, so the unpacked result equals the task's.
    """
    return pickle.dumps(result, protocol=pickle.HIGHEST_PROTOCOL)


def unpack_chunk(packed: bytes):
    """The result :func:`pack_chunk` packed."""
    if not isinstance(packed, bytes):
        raise TypeError(f"packed must be the bytes of pack_chunk, got {type(packed).__name__}")
    return pickle.loads(packed)


def _run_chunk(task: Callable, path: str, chunk: np.ndarray,
               object_class: str | None = None) -> list:
    """Run ``task(dataset, i)`` for each frame ``i`` of ``chunk`` (the body of one Dask task)."""
    dataset = open_store(path, object_class)
    out = []
    for i in chunk:
        try:
            out.append(task(dataset, int(i)))
        except Exception as exc:  # re-raised with the frame that failed
            raise FrameTaskError(int(i), f"{type(exc).__name__}: {exc}") from exc
    return out


def _frames_body(shared: tuple, chunk: np.ndarray) -> list:
    task, path, object_class = shared
    return _run_chunk(task, path, chunk, object_class)


class _Shared:
    """What every chunk of a run is processed with, unpickled once in each worker process.

    It travels (scheduler to worker, worker to worker) as the buffer it was built from, so
    Dask never pickles the unpickled object again.
    """

    __slots__ = ("blob", "value")

    def __init__(self, blob: bytes):
        self.blob = blob
        self.value = pickle.loads(blob)

    def __reduce__(self):
        return type(self), (self.blob,)


def _chunk_task(body: Callable, shared: _Shared, chunk: np.ndarray) -> bytes:
    return pack_chunk(body(shared.value, chunk))


def submit_chunks(client, body: Callable, shared, chunks: Sequence[np.ndarray]) -> list:
    """Submit one Dask task per chunk, ``body(shared, chunk)``, with ``shared`` sent once.

    ``shared`` is what every chunk is processed with (the per-frame task with its job, the
    store's path). It is pickled here into one buffer and submitted as a task of its own, on
    which every chunk's task depends: a worker fetches and unpickles it once, and every chunk it
    runs receives the same object, so what a job caches by identity (region masks, prepared
    regions' dilations and row crossings) stays warm from chunk to chunk as in the serial loop.
    Sent inside each task instead, it went into the graph once per task, and the scheduler
    (which unpickles the graphs it receives) unpickled and pickled it again for every task. If
    the worker that holds it dies, the scheduler recomputes it from the buffer like any lost
    result.

    Parameters
    ----------
    client : distributed.Client
    body : callable
        ``body(shared, chunk) -> result`` (a module-level function), run on a worker.
    shared : object
        Picklable (``cloudpickle``: functions of a module registered by value travel too).
    chunks : sequence of ndarray of int
        Frame indices in the store, one task each.

    Returns
    -------
    list of distributed.Future
        One per chunk, in chunk order; each resolves to ``body``'s result packed by
        :func:`pack_chunk`. Collect them with :func:`chunk_results`.
    """
    import cloudpickle  # a dependency of distributed; only the client path needs it

    blob = cloudpickle.dumps(shared, protocol=pickle.HIGHEST_PROTOCOL)
    # pure=False: identical chunks of two runs must not be served from the scheduler's memory of
    # an earlier run with a different task body.
    held = client.submit(_Shared, blob, pure=False)
    return [client.submit(_chunk_task, body, held, chunk, pure=False, retries=0)
            for chunk in chunks]


def store_path(dataset) -> str:
    """The path (or URL) a task reopens ``dataset`` by: absolute, as every worker must see it.

    Raises
    ------
    TypeError
        Naming ``dataset`` when it is neither a Dataset nor a path.
    """
    path = getattr(dataset, "path", None)
    if path is None:
        if not isinstance(dataset, str | os.PathLike):
            raise TypeError("dataset must be a Dataset (perception.io.open_dataset) or the path "
                            f"of a store, got {type(dataset).__name__}")
        path = dataset

    where = store_location(path, "dataset")  # a local Path, or a URL kept as it is
    return os.fspath(where.resolve()) if isinstance(where, Path) else str(where)


def map_frames(task: Callable, dataset, frames=None, *, client=None,
               chunk_size: int | None = None, progress: bool | None = None,
               desc: str = "frames") -> list:
    """Apply ``task(dataset, i)`` to every frame index ``i`` and return the results in order.

    Parameters
    ----------
    task : callable
        ``task(dataset, i) -> result`` for one frame index ``i`` of the whole store. With a client
        it must be picklable (a module-level function or a ``functools.partial`` of one) and its
        result small (statistics, not frame arrays).
    dataset : perception.io.Dataset, path-like or URL
        The store. Workers open it again by its path (or URL, e.g. ``s3://...``), so it must be
        readable from every worker. A view of one class (``Dataset.for_class``) stays that
        class's view: ``task`` receives the whole store's view of that class.
    frames : sequence of int, optional
        Positions of the frames in ``dataset`` (all when omitted). ``task`` always receives the
        whole store and the frame's index in it, so a view (``ds[10:20]``) and the store give
        the same results for the same frames.
    client : distributed.Client, optional
        Run on this cluster; ``None`` runs serially in this process.
    chunk_size : int, optional
        Frames per task with a client. Default: about four tasks per worker.
    progress : bool, optional
        Show a progress bar; default: only when stderr is a terminal.
    desc : str
        Label of the progress bar.

    Returns
    -------
    list
        ``[task(store, i) for i in store_indices]``, in the order of ``frames``.

    Raises
    ------
    FrameTaskError
        If ``task`` raised on a frame (serially or on a worker); names the frame.
    """
    if not callable(task):
        raise TypeError(f"task must be callable, got {type(task).__name__}")
    show = sys.stderr.isatty() if progress is None else bool(progress)
    path = store_path(dataset)
    if not hasattr(dataset, "indices"):
        dataset = open_store(path)
    object_class = getattr(dataset, "object_class", None)
    store_frames = dataset.indices[frame_indices(frames, len(dataset))]
    if client is None:
        # In-process: a view whose frames are the store's first ones indexes like the store.
        whole = np.array_equal(dataset.indices, np.arange(len(dataset)))
        store = dataset if whole else open_store(path, object_class)
        return [_serial_one(task, store, int(i))
                for i in progress_bar(store_frames, desc=desc, enabled=show)]

    frames = store_frames
    if chunk_size is None:
        n_workers = max(len(client.scheduler_info().get("workers", {})), 1)
        chunk_size = max(1, -(-frames.size // (4 * n_workers)))
    chunks = chunk_frames(frames, chunk_size)
    return _gather_in_order(client, task, (path, object_class), chunks, show, desc,
                            frames.size)


def _serial_one(task, dataset, i):
    try:
        return task(dataset, i)
    except Exception as exc:
        raise FrameTaskError(i, f"{type(exc).__name__}: {exc}") from exc


def _gather_in_order(client, task, store, chunks, show, desc, n_frames) -> list:
    path, object_class = store
    futures = submit_chunks(client, _frames_body, (task, path, object_class), chunks)
    results = chunk_results(futures, chunks, progress_bar(total=n_frames, desc=desc,
                                                          enabled=show))
    return [r for chunk in results for r in chunk]


def chunk_results(futures, chunks, bar) -> list:
    """The results of one future per chunk of frames, in chunk order, as they complete.

    Each future's result is a chunk's result packed by :func:`pack_chunk` (as
    :func:`submit_chunks` submits them); it is unpacked here as it arrives. The first task that
    fails stops the run: its ``FrameTaskError`` (or the error, named by the chunk's first frame)
    is raised and the futures not done are cancelled. ``bar`` (a
    :func:`perception.progress.progress_bar`) advances by each chunk's frames and is closed.
    """
    from distributed import as_completed

    position = {f.key: k for k, f in enumerate(futures)}
    results: list = [None] * len(futures)
    try:
        for future in as_completed(futures):
            k = position[future.key]
            if future.status == "error":
                exc = future.exception()
                raise exc if isinstance(exc, FrameTaskError) else FrameTaskError(
                    int(chunks[k][0]), f"{type(exc).__name__}: {exc}")
            results[k] = unpack_chunk(future.result())
            bar.update(len(chunks[k]))
    finally:
        bar.close()
        for future in futures:
            if not future.done():
                future.cancel()
    return results


@contextlib.contextmanager
def dask_client(workers: int | None = None, scheduler: str | None = None, *,
                timeout: float = 30.0):
    """A ``distributed.Client`` for ``map_frames``, or ``None`` when neither option is given.

    Parameters
    ----------
    workers : int, optional
        Start a local cluster of this many worker processes (one thread each, bound to
        127.0.0.1, no dashboard, no profiler); it is shut down when the block exits, also on
        Ctrl-C.
    scheduler : str, optional
        Address of a running scheduler, e.g. ``tcp://10.0.0.5:8786``.
    timeout : float
        Seconds to wait for the scheduler.

    Yields
    ------
    distributed.Client or None
    """
    if workers is not None and scheduler is not None:
        raise ValueError("give workers or scheduler, not both")
    if workers is None and scheduler is None:
        yield None
        return
    try:
        import dask
        from distributed import Client, LocalCluster
    except ImportError as exc:  # the extra is optional
        raise ValueError("a Dask cluster needs the dask extra: pip install "
                         "'calperun-plan[dask]'") from exc
    if scheduler is not None:
        if not isinstance(scheduler, str) or not scheduler:
            raise TypeError(f"scheduler must be an address string, got {scheduler!r}")
        try:
            client = Client(scheduler, timeout=timeout)
        except OSError as exc:
            raise ValueError(f"scheduler {scheduler!r} could not be reached: {exc}") from exc
        try:
            yield client
        finally:
            client.close()
        return
    n = integer(workers, "workers", minimum=1)
    # No dashboard; the scheduler's HTTP routes (health checks) still listen, on a free port of
    # 127.0.0.1 rather than 8787, so that several clusters on one machine do not collide. The
    # workers' statistical profiler (it feeds the dashboard) samples every thread each 10 ms
    # and cost about a fifth of a worker's CPU time on evaluate_logs (benchmarks/scale.py).
    # Dask's nanny sets MALLOC_TRIM_THRESHOLD_ in its workers, so that they hand freed memory
    # back to the system at once. Setting it also freezes glibc's mmap threshold at 128 kB:
    # every frame-sized array is then mapped, page-faulted in and unmapped, which made a
    # worker's task about 1.4x slower than the same frames in this process (collect_statistics,
    # benchmarks/scale.py). The workers started here keep glibc's default, like this process.
    # A nanny also writes the variable into *this* process's environment (a cluster started
    # earlier leaves it there, and child processes inherit it), so it is lifted for the block.
    # One thread per worker also for BLAS and OpenMP: Dask's default, set here so that a
    # user's Dask configuration cannot put N workers x cores threads on the cores.
    threads = {f"distributed.nanny.pre-spawn-environ.{v}": 1 for v in _THREAD_VARIABLES}
    with dask.config.set({"distributed.worker.profile.enabled": False,
                          f"distributed.nanny.pre-spawn-environ.{_TRIM}": None, **threads}), \
            _without_env(_TRIM), \
            LocalCluster(n_workers=n, threads_per_worker=1, processes=True, host="127.0.0.1",
                         dashboard_address=None,
                         scheduler_kwargs={"dashboard_address": "127.0.0.1:0"}) as cluster, \
            Client(cluster) as client:
        yield client


_TRIM = "MALLOC_TRIM_THRESHOLD_"
_THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


@contextlib.contextmanager
def _without_env(name: str):
    """Remove the environment variable ``name`` for the block, then restore its value."""
    saved = os.environ.pop(name, None)
    try:
        yield
    finally:
        os.environ.pop(name, None)
        if saved is not None:
            os.environ[name] = saved
