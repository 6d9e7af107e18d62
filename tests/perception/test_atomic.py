"""Atomic writes: the target is replaced whole or not at all, and no temporary file is left."""

import errno
import json
import math
import os

import numpy as np
import pytest
from matplotlib.figure import Figure

from perception.atomic import (
    WriteError,
    atomic_write,
    atomic_write_bytes,
    atomic_write_text,
    remove_leftovers,
    save_figure,
    write_json,
)
from perception.store.locks import try_lock


def leftovers(folder):
    return [p.name for p in folder.iterdir() if p.name.endswith(".tmp")]


def test_writes_create_the_folder_and_return_the_path(tmp_path):
    target = tmp_path / "a" / "b" / "data.bin"
    assert atomic_write_bytes(target, b"\x00\x01") == target
    assert target.read_bytes() == b"\x00\x01"
    assert atomic_write_text(tmp_path / "t.md", "ü\n").read_bytes() == "ü\n".encode()
    assert leftovers(tmp_path) == [] and leftovers(target.parent) == []


def test_a_failed_write_keeps_the_old_file_and_leaves_no_temporary(tmp_path):
    target = atomic_write_text(tmp_path / "x.json", "old")

    def fail(fh):
        fh.write(b"half")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError, match="disk full"):
        atomic_write(target, fail)
    assert target.read_text() == "old"
    assert leftovers(tmp_path) == []


def test_write_json_is_strict_unless_told_otherwise(tmp_path):
    path = write_json(tmp_path / "d.json", {"a": [1, 2.5], "b": None})
    text = path.read_text()
    assert text.endswith("\n") and json.loads(text) == {"a": [1, 2.5], "b": None}
    with pytest.raises(ValueError):
        write_json(path, {"a": float("nan")})
    assert json.loads(path.read_text()) == {"a": [1, 2.5], "b": None}
    assert leftovers(tmp_path) == []
    write_json(path, {"a": float("nan")}, indent=1, allow_nan=True)
    assert math.isnan(json.loads(path.read_text())["a"])


@pytest.mark.parametrize("name, magic", [("f.png", b"\x89PNG"), ("f.pdf", b"%PDF"),
                                         ("f", b"\x89PNG")])
def test_save_figure_follows_the_suffix(tmp_path, name, magic):
    fig = Figure(figsize=(2, 2))
    fig.add_subplot().plot(np.arange(3))
    path = save_figure(fig, tmp_path / name, dpi=50)
    assert path.read_bytes().startswith(magic)
    assert leftovers(tmp_path) == []


def test_leftovers_of_killed_writers_are_removed_live_ones_kept(tmp_path):
    target = atomic_write_text(tmp_path / "r.json", "v1")
    dead = tmp_path / ".r.json.0123456789ab.tmp"
    dead.write_bytes(b"half")
    live = tmp_path / ".r.json.ba9876543210.tmp"
    live.write_bytes(b"being written")
    others = [tmp_path / ".r.json.notes.tmp", tmp_path / ".q.json.0123456789ab.tmp",
              tmp_path / "r.json.0123456789ab.tmp"]
    for other in others:
        other.write_bytes(b"user data")
    fd = os.open(live, os.O_RDONLY)
    try:
        assert try_lock(fd)  # a live writer holds the lock of its temporary file
        atomic_write_text(target, "v2")
        assert not dead.exists() and live.exists()
    finally:
        os.close(fd)
    assert remove_leftovers(target) == [live]  # its writer gone, it is a leftover
    assert target.read_text() == "v2"
    assert all(o.read_bytes() == b"user data" for o in others)


def test_os_errors_are_write_errors_naming_the_path(tmp_path, monkeypatch):
    (tmp_path / "folder.json").mkdir()
    with pytest.raises(WriteError, match="folder is in the way") as info:
        atomic_write_text(tmp_path / "folder.json", "x")
    assert info.value.filename == str(tmp_path / "folder.json")
    (tmp_path / "file").write_text("x")
    under = tmp_path / "file" / "deeper" / "out.json"
    with pytest.raises(WriteError, match="is not a folder") as info:
        write_json(under, {})
    assert str(under) in str(info.value) and isinstance(info.value, ValueError)
    real = os.open

    def read_only(path, flags, *args):
        if str(path).endswith(".tmp") and flags & os.O_CREAT:
            raise PermissionError(errno.EACCES, "Permission denied", str(path))
        return real(path, flags, *args)

    monkeypatch.setattr(os, "open", read_only)
    target = tmp_path / "ro.json"
    with pytest.raises(WriteError) as info:
        write_json(target, {"a": 1})
    assert info.value.errno == errno.EACCES and str(target) in str(info.value)
    assert "creating the temporary file" in str(info.value)
    assert not target.exists()


def test_an_os_error_while_writing_keeps_the_old_file(tmp_path):
    target = atomic_write_text(tmp_path / "x.bin", "old")

    def full(fh):
        fh.write(b"partial")
        raise OSError(errno.ENOSPC, "No space left on device")

    with pytest.raises(WriteError, match="No space left") as info:
        atomic_write(target, full)
    assert isinstance(info.value, OSError) and info.value.errno == errno.ENOSPC
    assert target.read_text() == "old" and leftovers(tmp_path) == []


@pytest.mark.parametrize("call, name", [
    (lambda p: atomic_write(None, lambda fh: None), "path"),
    (lambda p: atomic_write(p, b"not callable"), "write"),
    (lambda p: atomic_write_bytes(p, "text"), "data"),
    (lambda p: atomic_write_text(p, b"bytes"), "text"),
])
def test_wrong_types_raise_type_error(tmp_path, call, name):
    with pytest.raises(TypeError, match=name):
        call(tmp_path / "t.bin")
    assert list(tmp_path.iterdir()) == []
