"""Replacing stores safely: only our own stores, recovery after a kill, leftovers, OS errors."""

from __future__ import annotations

import errno
import json
import os
import uuid

import numpy as np
import pytest
import zarr

from perception.io import StoreError, WriteError, open_dataset, write_dataset
from perception.store import replace
from perception.store.locks import open_dir, try_lock
from tests.perception.test_io import assert_same_frame, make_frame


@pytest.fixture
def two():
    rng = np.random.default_rng(11)
    old = [make_frame(rng, s) for s in ("a", "a", "b")]
    new = [make_frame(rng, s) for s in ("c", "d")]
    return old, new


def names(folder):
    return sorted(p.name for p in folder.iterdir())


def tree(folder):
    """Every file under ``folder`` with its bytes."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*"))
            if p.is_file()}


def assert_holds(path, frames):
    ds = open_dataset(path)
    assert len(ds) == len(frames) and ds.verify() == len(frames)
    for got, want in zip(ds, frames):
        assert_same_frame(got, want)


# ---- overwrite replaces only our own stores -----------------------------------------------
def _user_folder(path):
    path.mkdir()
    (path / "thesis.tex").write_text("years of work")
    (path / "data").mkdir()
    (path / "data" / "x.csv").write_text("1,2\n")


def _plain_file(path):
    path.write_text("not a folder")


def _other_zarr(path):
    zarr.open_group(path, mode="w").attrs["format"] = "someone-elses"


def _store_with_extra_file(path, frames):
    write_dataset(path, frames)
    (path / "notes.txt").write_text("mine")


def _store_with_extra_file_in_an_array(path, frames):
    write_dataset(path, frames)
    (path / "probs" / "README").write_text("mine")


def _symlink_to_a_store(path, frames):
    target = path.parent / "real.zarr"
    write_dataset(target, frames)
    path.symlink_to(target, target_is_directory=True)


@pytest.mark.parametrize("make, why", [
    (lambda p, f: _user_folder(p), "no readable zarr.json"),
    (lambda p, f: _plain_file(p), "not a directory"),
    (lambda p, f: _other_zarr(p), "does not name the format"),
    (_store_with_extra_file, "notes.txt"),
    (_store_with_extra_file_in_an_array, "README"),
    (_symlink_to_a_store, "symbolic link"),
])
def test_overwrite_never_deletes_what_is_not_our_store(tmp_path, two, make, why):
    old, new = two
    path = tmp_path / "target.zarr"
    make(path, old)
    before = {p.name: tree(p) if p.is_dir() else p.read_bytes() for p in tmp_path.iterdir()}
    with pytest.raises(ValueError, match=why) as info:
        write_dataset(path, new, overwrite=True)
    assert str(path) in str(info.value) and "left untouched" in str(info.value)
    after = {p.name: tree(p) if p.is_dir() else p.read_bytes() for p in tmp_path.iterdir()}
    assert after == before  # nothing changed, nothing left behind


def test_simulate_overwrite_refuses_a_user_folder(tmp_path, capsys):
    from calperun_plan.cli import main

    path = tmp_path / "results"
    _user_folder(path)
    before = tree(path)
    code = main(["simulate", "--source", "synthetic", "--frames", "2", "--out", str(path),
                 "--overwrite", "--quiet"])
    assert code == 2
    assert "not a calperun-dataset store" in capsys.readouterr().err
    assert tree(path) == before


def test_overwrite_replaces_our_damaged_or_incomplete_store(tmp_path, two):
    old, new = two
    path = write_dataset(tmp_path / "d.zarr", old)
    meta = json.loads((path / "zarr.json").read_text())
    del meta["attributes"]["complete"]
    (path / "zarr.json").write_text(json.dumps(meta))
    (path / "probs" / "c" / "0" / "0" / "0" / "0").unlink()
    with pytest.raises(StoreError, match="incomplete"):
        open_dataset(path)
    write_dataset(path, new, overwrite=True)
    assert_holds(path, new)
    assert names(tmp_path) == ["d.zarr"]


# ---- recovery after a replacement killed between its renames --------------------------------
def _killed_between_renames(path):
    """What a replacement killed between its renames leaves: the old store beside the path."""
    old = path.parent / f".{path.name}.old-{uuid.uuid4().hex[:12]}"
    os.replace(path, old)
    return old


def test_open_puts_back_the_old_store(tmp_path, two):
    old, _ = two
    path = write_dataset(tmp_path / "d.zarr", old)
    _killed_between_renames(path)
    assert not path.exists()
    assert_holds(path, old)
    assert names(tmp_path) == ["d.zarr"]


def test_write_puts_back_the_old_store_first(tmp_path, two):
    old, new = two
    path = write_dataset(tmp_path / "d.zarr", old)
    _killed_between_renames(path)
    with pytest.raises(ValueError, match="already exists"):
        write_dataset(path, new)  # the old store is back, so the path exists
    assert_holds(path, old)
    _killed_between_renames(path)
    write_dataset(path, new, overwrite=True)
    assert_holds(path, new)
    assert names(tmp_path) == ["d.zarr"]


def test_recover_does_nothing_without_a_leftover(tmp_path, two):
    old, _ = two
    path = write_dataset(tmp_path / "d.zarr", old)
    assert replace.recover(path) is False
    assert replace.recover(tmp_path / "absent.zarr") is False
    assert names(tmp_path) == ["d.zarr"]


def test_leftovers_of_dead_writers_are_removed_but_live_ones_and_user_files_kept(tmp_path,
                                                                              two):
    old, new = two
    path = write_dataset(tmp_path / "d.zarr", old)
    dead = [tmp_path / ".d.zarr.partial-0123456789ab", tmp_path / ".d.zarr.trash-0123456789ab",
            tmp_path / ".d.zarr.old-0123456789ab"]
    for folder in dead:
        folder.mkdir()
        (folder / "zarr.json").write_text("{}")
    live = tmp_path / ".d.zarr.partial-ba9876543210"
    live.mkdir()
    user = [tmp_path / ".d.zarr.partial-notes", tmp_path / ".d.zarr.backup",
            tmp_path / ".other.zarr.partial-0123456789ab"]
    for folder in user:
        folder.mkdir()
    fd = open_dir(live)
    try:
        assert try_lock(fd)  # a live writer holds the lock of its partial folder
        write_dataset(path, new, overwrite=True)
        assert all(not d.exists() for d in dead)
        assert live.is_dir() and all(u.is_dir() for u in user)
    finally:
        os.close(fd)
    write_dataset(path, old, overwrite=True)  # its writer gone, the partial is a leftover
    assert not live.exists()
    assert names(tmp_path) == sorted(["d.zarr", *(u.name for u in user)])
    assert_holds(path, old)


# ---- errors of the operating system name the path ---------------------------------------------
def test_a_path_under_a_file_is_an_error_naming_it(tmp_path, two):
    (tmp_path / "file").write_text("x")
    path = tmp_path / "file" / "sub" / "d.zarr"
    with pytest.raises(ValueError, match="is a file, not a folder") as info:
        write_dataset(path, two[0])
    assert str(path) in str(info.value)


def _refuse(monkeypatch, name, errno_code):
    real = getattr(os, name)

    def refuse(target, *args, **kwargs):
        if ".partial-" in str(target) or str(target).endswith(".tmp"):
            raise OSError(errno_code, os.strerror(errno_code), str(target))
        return real(target, *args, **kwargs)

    monkeypatch.setattr(os, name, refuse)


def test_a_read_only_folder_is_a_write_error_naming_the_path(tmp_path, two, monkeypatch):
    path = tmp_path / "d.zarr"
    if os.geteuid() != 0:  # a real read-only folder (root writes there anyway)
        tmp_path.chmod(0o500)
    else:
        _refuse(monkeypatch, "mkdir", errno.EACCES)
    try:
        with pytest.raises(WriteError) as info:
            write_dataset(path, two[0])
    finally:
        tmp_path.chmod(0o700)
    err = info.value
    assert isinstance(err, OSError) and isinstance(err, ValueError)
    assert err.errno == errno.EACCES and err.filename == str(path)
    assert str(path) in str(err) and "creating the store" in str(err)
    assert names(tmp_path) == []


def test_a_full_disk_while_writing_keeps_the_old_store(tmp_path, two, monkeypatch):
    old, new = two
    path = write_dataset(tmp_path / "d.zarr", old)
    from perception.store import writer

    def full(self, *args):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(writer._Writer, "finish", full)
    with pytest.raises(WriteError, match="No space left") as info:
        write_dataset(path, new, overwrite=True)
    assert info.value.errno == errno.ENOSPC and str(path) in str(info.value)
    assert names(tmp_path) == ["d.zarr"]
    assert_holds(path, old)


def test_a_failed_second_rename_puts_the_old_store_back(tmp_path, two, monkeypatch):
    old, new = two
    path = write_dataset(tmp_path / "d.zarr", old)
    real = os.replace

    def refuse_new(src, dst):
        if os.path.basename(src).startswith(".d.zarr.partial-"):
            raise OSError(errno.EIO, "Input/output error", str(src))
        return real(src, dst)

    monkeypatch.setattr(os, "replace", refuse_new)
    with pytest.raises(WriteError, match="moving the finished store into place"):
        write_dataset(path, new, overwrite=True)
    monkeypatch.undo()
    assert names(tmp_path) == ["d.zarr"]
    assert_holds(path, old)
