"""An external Dask scheduler and workers as processes on 127.0.0.1, for the cluster tests.

Started as a user would (``dask scheduler`` / ``dask worker``), bound to loopback, time-limited,
and always terminated on exit.
"""

import contextlib
import json
import subprocess
import sys
import time


def _start(args):
    return subprocess.Popen([sys.executable, "-m", "distributed.cli." + args[0], *args[1:]],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


@contextlib.contextmanager
def external_scheduler(folder, n_workers=2, worker_args=("--nworkers", "1"), timeout=60.0):
    """Yield the address of a scheduler with ``n_workers`` worker processes attached."""
    scheduler_file = folder / "scheduler.json"
    procs = [_start(["dask_scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
                     "--scheduler-file", str(scheduler_file)])]
    try:
        deadline = time.monotonic() + timeout
        while not scheduler_file.exists():
            assert time.monotonic() < deadline, "scheduler did not start"
            time.sleep(0.2)
        time.sleep(0.2)
        address = json.loads(scheduler_file.read_text())["address"]
        assert address.startswith("tcp://127.0.0.1:")
        for _ in range(n_workers):
            procs.append(_start(["dask_worker", address, "--nthreads", "1", "--host",
                                 "127.0.0.1", "--no-dashboard", *worker_args]))
        yield address
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
