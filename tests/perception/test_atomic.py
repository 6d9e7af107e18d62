"""Atomic writes: the target is replaced whole or not at all, and no temporary file is left."""

import json
import math

import numpy as np
import pytest
from matplotlib.figure import Figure

from perception.atomic import (
    atomic_write,
    atomic_write_bytes,
    atomic_write_text,
    save_figure,
    write_json,
)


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
