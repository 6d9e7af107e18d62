"""Kill tests: SIGKILL a process that overwrites a store or a file, then look at the path.

A worker subprocess (a fresh interpreter that has imported the library but never touched a
store, so it forks cleanly) forks one child per write. The child overwrites the store (or the
file) at the path with the other of two known contents; the worker kills it with SIGKILL after a
random delay, or the child kills itself at a named step of the write protocol (exactly between
the two renames, among others). This process then opens the path, which first undoes a
replacement killed between its renames, and checks that it holds one of the two contents,
complete and passing every integrity check (each chunk's presence and checksum), never
nothing. Leftovers of killed writers must be gone after the next write.
"""

from __future__ import annotations

import os
import selectors
import signal
import subprocess
import sys
import textwrap
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from perception.io import Frame, open_dataset, write_dataset
from perception.store.encoding import DEFAULT_ENCODING, decode, encode


def stored(probs):
    """What a store of the default encoding reads back for ``probs``."""
    return decode(encode(probs, DEFAULT_ENCODING), DEFAULT_ENCODING)

pytestmark = pytest.mark.skipif(not hasattr(os, "fork"), reason="needs fork and SIGKILL")

ROOT = Path(__file__).resolve().parents[2]
T, H, W = 3, 10, 12
SIZES = {"A": 17, "B": 20}  # frames of the two contents; more than one write batch each
#: Steps of the write protocol where a child kills itself, and what the path must then hold.
STEPS = {"partial-created": "old", "frames-written": "old", "old-moved": "old",
         "new-moved": "new", "old-trashed": "new", "done": "new"}


def make_frames(tag: str) -> list[Frame]:
    """The frames of content ``tag``: the same in this process and in the worker."""
    rng = np.random.default_rng(1 if tag == "A" else 2)
    frames = []
    for i in range(SIZES[tag]):
        counts = rng.integers(0, 3, size=T)
        frames.append(Frame(
            probs=rng.random((T, H, W)).astype(np.float32),
            gt_occupancy=rng.random((T, H, W)) < 0.1,
            gt_objects=[rng.normal(size=(k, 2)) for k in counts], sequence=f"{tag}{i // 5}",
            ego_speed=float(rng.uniform(0, 10)),
            centres=rng.random((T, H, W)).astype(np.float32),
            gt_ids=[rng.integers(0, 1000, size=k) for k in counts],
            ego_poses=rng.normal(size=(T, 3)), origin=(4.5, 5.5)))
    return frames


def file_content(tag: str) -> bytes:
    return (tag.encode() * 4096) * (1024 if tag == "A" else 1280)  # 4 MiB / 5 MiB


WORKER = textwrap.dedent('''
    import os, signal, sys, time
    sys.path.insert(0, sys.argv[1])
    sys.path.insert(0, os.path.dirname(sys.argv[2]))
    import zarr, zarr.codecs, tqdm.auto  # imported before forking; no store touched here
    from perception import atomic
    from perception.io import open_dataset, write_dataset
    from perception.store import replace
    from test_kill import file_content, make_frames

    target = sys.argv[3]
    frames = {tag: make_frames(tag) for tag in "AB"}
    files = {tag: file_content(tag) for tag in "AB"}

    def child(kind, tag, step):
        if step != "-":
            def checkpoint(name):
                if name == step:
                    os.kill(os.getpid(), signal.SIGKILL)
            replace._checkpoint = checkpoint
        if kind == "store":
            write_dataset(target, frames[tag], {"content": tag}, overwrite=True)
        elif kind == "open":
            open_dataset(target)
        else:
            data = files[tag]
            def write(fh):  # a slow producer (as savefig is), so kills land inside it
                for k in range(0, len(data), 65536):
                    fh.write(data[k:k + 65536])
                    time.sleep(0.001)
            atomic.atomic_write(target, write)

    for line in sys.stdin:
        kind, tag, delay, step = line.split()
        delay = float(delay)
        start = time.perf_counter()
        pid = os.fork()
        if pid == 0:
            code = 0
            try:
                child(kind, tag, step)
            except BaseException as exc:
                print("child error:", repr(exc), file=sys.stderr, flush=True)
                code = 3
            os._exit(code)
        if delay >= 0:
            time.sleep(delay)
            os.kill(pid, signal.SIGKILL)
        _, status = os.waitpid(pid, 0)
        if os.WIFSIGNALED(status):
            outcome = "killed"
        else:
            outcome = "exit%d" % os.WEXITSTATUS(status)
        print(outcome, time.perf_counter() - start, flush=True)
''')


class Worker:
    """The forking worker subprocess, driven one command line at a time."""

    def __init__(self, target: Path):
        env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}
        self.proc = subprocess.Popen(
            [sys.executable, "-c", WORKER, str(ROOT), __file__, str(target)],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
            env=env)
        self.sel = selectors.DefaultSelector()
        self.sel.register(self.proc.stdout, selectors.EVENT_READ)

    def run(self, kind: str, tag: str, delay: float = -1.0, step: str = "-"):
        self.proc.stdin.write(f"{kind} {tag} {delay:.6f} {step}\n")
        self.proc.stdin.flush()
        if not self.sel.select(timeout=120):
            self.close()
            pytest.fail("the kill-test worker did not answer within 120 s")
        line = self.proc.stdout.readline()
        if not line:
            pytest.fail(f"the kill-test worker died: {self.proc.stderr.read()}")
        outcome, seconds = line.split()
        return outcome, float(seconds)

    def close(self) -> str:
        if self.proc.poll() is None:
            self.proc.stdin.close()
            try:
                self.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.proc.send_signal(signal.SIGKILL)
                self.proc.wait()
        return self.proc.stderr.read()


def store_content(path: Path, expected: dict[str, list[Frame]]) -> str:
    """Which content the store at ``path`` holds, checked frame by frame; fails otherwise."""
    ds = open_dataset(path)  # puts back a store that a killed replacement left beside it
    assert ds.verify() == len(ds)  # every chunk present and passing its checksum
    tag = ds.metadata["content"]
    frames = expected[tag]
    assert len(ds) == len(frames)
    for i in (0, len(ds) // 2, len(ds) - 1):
        got, want = ds[i], frames[i]
        # Read back as the default encoding stores them (bit for bit).
        np.testing.assert_array_equal(got.probs, stored(want.probs))
        np.testing.assert_array_equal(got.centres, stored(want.centres))
        np.testing.assert_array_equal(got.gt_occupancy, want.gt_occupancy)
        for t in range(T):
            np.testing.assert_array_equal(got.gt_objects[t], want.gt_objects[t])
            np.testing.assert_array_equal(got.gt_ids[t], want.gt_ids[t])
        np.testing.assert_array_equal(got.ego_poses, want.ego_poses)
        assert got.sequence == want.sequence and got.ego_speed == want.ego_speed
    return tag


def _delay(rng, seconds: float) -> float:
    """A random kill time: half anywhere in the write, half near its end (the renames)."""
    if rng.random() < 0.5:
        return float(rng.uniform(0.0, seconds))
    return float(rng.uniform(0.7 * seconds, 1.1 * seconds))


def hidden_siblings(path: Path) -> list[str]:
    return sorted(p.name for p in path.parent.iterdir() if p.name.startswith(f".{path.name}."))


def _kill_stores(tmp_path, n_random: int, seed: int) -> Counter:
    expected = {tag: make_frames(tag) for tag in "AB"}
    path = tmp_path / "d.zarr"
    write_dataset(path, expected["A"], {"content": "A"})
    worker = Worker(path)
    outcomes: Counter = Counter()
    try:
        current = "A"
        # Exactly at each step of the protocol, between the renames among them.
        for step, holds in STEPS.items():
            other = "B" if current == "A" else "A"
            outcome, _ = worker.run("store", other, step=step)
            assert outcome == "killed", step
            got = store_content(path, expected)
            assert got == (current if holds == "old" else other), step
            outcomes[f"store, killed at step {step!r}: path holds the {holds} store"] += 1
            current = got
        # Killed while putting back the store of a replacement killed between its renames.
        other = "B" if current == "A" else "A"
        assert worker.run("store", other, step="old-moved")[0] == "killed"
        assert not path.exists()  # the old store lies beside the path until the next open
        assert worker.run("open", "-", step="recovered")[0] == "killed"
        assert store_content(path, expected) == current
        outcomes["store, killed after putting back the old store: old store"] += 1
        # How long an unkilled write takes (median of three), then kills at random points.
        times = []
        for _ in range(3):
            other = "B" if current == "A" else "A"
            outcome, seconds = worker.run("store", other)
            assert outcome == "exit0"
            assert store_content(path, expected) == other
            current = other
            times.append(seconds)
        seconds = float(np.median(times))
        rng = np.random.default_rng(seed)
        for _ in range(n_random):
            other = "B" if current == "A" else "A"
            outcome, _ = worker.run("store", other, delay=_delay(rng, seconds))
            got = store_content(path, expected)
            assert got in (current, other)
            finished = outcome != "killed"
            if finished:
                assert outcome == "exit0" and got == other
            state = "finished" if finished else "killed"
            outcomes[f"store, {state} at a random time: path holds the "
                     f"{'old' if got == current else 'new'} store"] += 1
            current = got
        # The next complete write removes every leftover of the killed writers.
        other = "B" if current == "A" else "A"
        assert worker.run("store", other)[0] == "exit0"
        assert store_content(path, expected) == other
        assert hidden_siblings(path) == []
    finally:
        errors = worker.close()
    assert "child error" not in errors, errors
    return outcomes


def _kill_files(tmp_path, n_random: int, seed: int) -> Counter:
    path = tmp_path / "f.bin"
    path.write_bytes(file_content("A"))
    contents = {file_content(tag): tag for tag in "AB"}
    worker = Worker(path)
    outcomes: Counter = Counter()
    try:
        current = "A"
        times = []
        for _ in range(3):  # how long an unkilled write takes (median of three)
            other = "B" if current == "A" else "A"
            outcome, seconds = worker.run("file", other)
            assert outcome == "exit0" and contents[path.read_bytes()] == other
            current = other
            times.append(seconds)
        seconds = float(np.median(times))
        rng = np.random.default_rng(seed)
        for _ in range(n_random):
            other = "B" if current == "A" else "A"
            outcome, _ = worker.run("file", other, delay=_delay(rng, seconds))
            got = contents.get(path.read_bytes())  # never a mix, never missing
            assert got in (current, other)
            state = "killed" if outcome == "killed" else "finished"
            outcomes[f"file, {state} at a random time: path holds the "
                     f"{'old' if got == current else 'new'} file"] += 1
            current = got
        other = "B" if current == "A" else "A"
        assert worker.run("file", other)[0] == "exit0"
        assert contents[path.read_bytes()] == other
        assert hidden_siblings(path) == []  # the killed writers' temporary files are gone
    finally:
        errors = worker.close()
    assert "child error" not in errors, errors
    return outcomes


def _report(outcomes: Counter) -> None:
    for case, count in sorted(outcomes.items()):
        print(f"{count:5d}  {case}")


def test_killed_store_overwrites_leave_the_old_or_the_new_store(tmp_path):
    _report(_kill_stores(tmp_path, n_random=16, seed=0))


def test_killed_file_writes_leave_the_old_or_the_new_file(tmp_path):
    _report(_kill_files(tmp_path, n_random=24, seed=0))


@pytest.mark.slow
def test_many_killed_overwrites(tmp_path):
    for sub in ("stores", "files"):
        (tmp_path / sub).mkdir()
    _report(_kill_stores(tmp_path / "stores", n_random=400, seed=1))
    _report(_kill_files(tmp_path / "files", n_random=400, seed=1))
