"""The logged dataset format: Frame validation, round trips, atomic writes, damaged stores."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
import zarr

from perception.grid import BEVGrid
from perception.io import (
    FORMAT_VERSION,
    Dataset,
    Frame,
    StoreError,
    open_dataset,
    split_by_sequence,
    write_dataset,
    write_model_outputs,
)
from perception.store.encoding import relative_error_bound
from perception.store.layout import READ_VERSIONS

T, H, W = 3, 12, 16


def make_frame(rng, sequence="seq-a", *, centres=True, poses=True, n_objects=(2, 0, 3)):
    probs = rng.random((T, H, W)).astype(np.float32) ** 4
    occ = rng.random((T, H, W)) < 0.05
    objects = [rng.normal(0.0, 2.0, size=(n, 2)) for n in n_objects]
    radii = [rng.uniform(0.2, 0.4, size=n) for n in n_objects]
    ids = [rng.integers(0, 100, size=n) for n in n_objects]
    return Frame(
        probs=probs, gt_occupancy=occ, gt_objects=objects, sequence=sequence,
        ego_speed=float(rng.uniform(3, 12)),
        centres=rng.random((T, H, W)).astype(np.float32) if centres else None,
        gt_radii=radii, gt_ids=ids,
        ego_poses=rng.normal(size=(T, 3)) if poses else None,
        resolution=0.5, origin=(5.5, 7.5), dt=0.5,
    )


def assert_within_documented_error(read, original):
    """``read`` is within the logit16 bound of ``original``, in p and in 1 - p."""
    p = np.asarray(original, dtype=np.float64)
    q = np.asarray(read, dtype=np.float64)
    assert q.shape == p.shape
    bound = relative_error_bound(p)
    err = np.abs(q - p)
    with np.errstate(invalid="ignore"):  # inf * 0 at p = 0 and p = 1, which must be exact
        ok = (err <= bound * p) & (err <= bound * (1 - p) + 2.0 ** -25)
    ok |= (p == q)  # 0 and 1 are exact (their bound is infinite times zero)
    assert ok.all(), f"{(~ok).sum()} values outside the documented error, e.g. " \
                     f"{p[~ok][:3]} read as {q[~ok][:3]}"


def assert_same_frame(a: Frame, b: Frame, exact: bool = False):
    """Frame ``a`` read back equals ``b``: probabilities exactly or within the logit16 bound."""
    same = np.testing.assert_array_equal if exact else assert_within_documented_error
    assert a.probs.dtype == np.float32
    same(a.probs, b.probs)
    np.testing.assert_array_equal(a.gt_occupancy, b.gt_occupancy)
    assert (a.centres is None) == (b.centres is None)
    if a.centres is not None:
        same(a.centres, b.centres)
    assert len(a.gt_objects) == len(b.gt_objects)
    for t in range(a.n_timesteps):
        np.testing.assert_array_equal(a.gt_objects[t], b.gt_objects[t])
        np.testing.assert_array_equal(a.gt_radii[t], b.gt_radii[t])
        np.testing.assert_array_equal(a.gt_ids[t], b.gt_ids[t])
    assert a.sequence == b.sequence
    assert a.ego_speed == b.ego_speed
    if a.ego_poses is None:
        assert b.ego_poses is None
    else:
        np.testing.assert_array_equal(a.ego_poses, b.ego_poses)
    assert (a.resolution, a.origin, a.dt) == (b.resolution, b.origin, b.dt)


@pytest.fixture
def frames():
    rng = np.random.default_rng(0)
    seqs = ["a", "a", "b", "b", "b", "c", "d", "d"]
    return [make_frame(rng, s, n_objects=tuple(rng.integers(0, 4, size=T))) for s in seqs]


# ---- Frame -------------------------------------------------------------------------------------
def test_frame_defaults_and_grid():
    rng = np.random.default_rng(1)
    f = Frame(rng.random((T, H, W)), np.zeros((T, H, W), bool),
              [np.zeros((0, 2)), [[1.0, 2.0]], np.zeros((0, 2))], "s", 5.0,
              origin=(5.5, 7.5))
    assert f.probs.dtype == np.float32
    assert [len(r) for r in f.gt_radii] == [0, 1, 0]
    assert f.gt_ids[1].tolist() == [-1]
    g = f.grid()
    assert isinstance(g, BEVGrid)
    assert g.shape == (H, W) and g.n_timesteps == T
    # the cell holding the ego origin (5.5, 7.5) sits between cells 5/6 and 7/8
    np.testing.assert_allclose(g.to_metric([[5.5, 7.5]]), [[0.0, 0.0]])
    assert f.centre_grid() is None


@pytest.mark.parametrize("change, name", [
    (dict(probs=np.full((T, H, W), 1.5)), "probs"),
    (dict(probs=np.full((T, H, W), np.nan)), "probs"),
    (dict(probs=np.zeros((H, W))), "probs"),
    (dict(gt_occupancy=np.zeros((T, H, W))), "gt_occupancy"),
    (dict(gt_occupancy=np.zeros((T, H, W + 1), bool)), "gt_occupancy"),
    (dict(gt_objects=[np.zeros((0, 2))] * (T - 1)), "gt_objects"),
    (dict(gt_objects=[np.zeros((1, 3))] * T), "gt_objects"),
    (dict(gt_objects=[np.array([[np.inf, 0.0]])] * T), "gt_objects"),
    (dict(gt_radii=[np.ones(2)] * T), "gt_radii"),
    (dict(gt_ids=[np.array([0.5])] * T), "gt_ids"),
    (dict(sequence=""), "sequence"),
    (dict(ego_speed=-1.0), "ego_speed"),
    (dict(centres=np.full((T, H, W), 2.0)), "centres"),
    (dict(ego_poses=np.zeros((T, 2))), "ego_poses"),
    (dict(resolution=0.0), "resolution"),
])
def test_frame_rejects_bad_input_naming_the_argument(change, name):
    base = dict(probs=np.zeros((T, H, W)), gt_occupancy=np.zeros((T, H, W), bool),
                gt_objects=[np.zeros((1, 2))] * T, sequence="s", ego_speed=1.0)
    base.update(change)
    with pytest.raises(ValueError, match=name):
        Frame(**base)


@pytest.mark.parametrize("resolution, origin", [
    (1e-200, (5.5, 7.5)), (1e300, (5.5, 7.5)), (1.0, (1e200, 0.0)), (0.5, (1.0, np.nan)),
    (-0.5, (5.5, 7.5)), (0.5, (1.0, 2.0, 3.0)),
])
def test_frame_refuses_the_geometry_a_grid_refuses_with_the_same_message(resolution, origin):
    # One home for the geometry checks: a Frame whose grid() would fail is refused when built.
    probs = np.zeros((T, H, W))
    with pytest.raises(ValueError) as grid_error:
        BEVGrid(probs, resolution, origin)
    with pytest.raises(ValueError) as frame_error:
        Frame(probs, np.zeros((T, H, W), bool), [np.zeros((0, 2))] * T, "s", 1.0,
              resolution=resolution, origin=origin)
    assert str(frame_error.value) == str(grid_error.value)
    assert "resolution" in str(frame_error.value) or "origin" in str(frame_error.value)


@pytest.mark.parametrize("change, name", [
    (dict(sequence=3), "sequence"),
    (dict(gt_objects=None), "gt_objects"),
    (dict(gt_radii=5.0), "gt_radii"),
    (dict(gt_ids="abc"), "gt_ids"),
])
def test_frame_rejects_wrong_types_naming_the_argument(change, name):
    base = dict(probs=np.zeros((T, H, W)), gt_occupancy=np.zeros((T, H, W), bool),
                gt_objects=[np.zeros((1, 2))] * T, sequence="s", ego_speed=1.0)
    base.update(change)
    with pytest.raises(TypeError, match=name):
        Frame(**base)


# ---- round trip -----------------------------------------------------------------------------
def test_round_trip_is_exact_and_lazy_views_work(tmp_path, frames):
    meta = {"simulator": {"a": 1, "b": [1.5, 2.5]}, "seed": 7}
    path = write_dataset(tmp_path / "d.zarr", iter(frames), meta)
    ds = open_dataset(path)
    assert len(ds) == len(frames)
    for i, f in enumerate(frames):
        assert_same_frame(ds[i], f)
    assert_same_frame(ds[-1], frames[-1])
    assert ds.sequences == [f.sequence for f in frames]
    np.testing.assert_array_equal(ds.ego_speeds, [f.ego_speed for f in frames])
    m = ds.metadata
    assert m["format_version"] == FORMAT_VERSION
    assert m["grid"] == {"shape": [H, W], "resolution": 0.5, "origin": [5.5, 7.5]}
    assert m["dt"] == 0.5 and m["n_timesteps"] == T
    assert m["simulator"] == meta["simulator"] and m["seed"] == 7

    view = ds[2:6]
    assert isinstance(view, Dataset) and len(view) == 4
    assert view.sequences == [f.sequence for f in frames[2:6]]
    assert_same_frame(view[1], frames[3])
    sub = view[[3, 0]]
    assert_same_frame(sub[0], frames[5])
    assert_same_frame(sub[1], frames[2])
    assert [f.sequence for f in ds[::3]] == [f.sequence for f in frames[::3]]
    with pytest.raises(IndexError):
        ds[len(frames)]
    with pytest.raises(TypeError, match="key"):
        ds["a"]
    with pytest.raises(TypeError, match="key"):
        ds[[0.5]]
    with pytest.raises(IndexError, match="outside"):
        ds[[0, len(frames)]]


def test_frames_without_optional_arrays(tmp_path):
    rng = np.random.default_rng(2)
    fs = [make_frame(rng, "x", centres=False, poses=False) for _ in range(3)]
    ds = open_dataset(write_dataset(tmp_path / "d.zarr", fs))
    for a, b in zip(ds, fs):
        assert_same_frame(a, b)
    assert ds.metadata["has_centres"] is False


def test_store_is_chunked_by_frame_and_compressed(tmp_path):
    rng = np.random.default_rng(3)
    # Sparse probabilities compress well: the store must be far below the raw size.
    fs = []
    for _ in range(4):
        f = make_frame(rng, "x")
        f.probs[f.probs < 0.9] = 0.0
        fs.append(f)
    path = write_dataset(tmp_path / "d.zarr", fs)
    root = zarr.open_group(path, mode="r")
    assert root["probs"].chunks == (1, T, H, W)
    assert root["gt_occupancy"].chunks == (1, T, H, W)
    on_disk = sum(p.stat().st_size for p in (path / "probs").rglob("*") if p.is_file())
    assert on_disk < 0.5 * root["probs"].nbytes


def test_inconsistent_frames_and_bad_metadata_are_rejected(tmp_path, frames):
    rng = np.random.default_rng(4)
    odd = make_frame(rng, "z", centres=False)
    with pytest.raises(ValueError, match=r"frames\[2\].*centres"):
        write_dataset(tmp_path / "a.zarr", [frames[0], frames[1], odd])
    with pytest.raises(TypeError, match=r"frames\[1\] must be a Frame"):
        write_dataset(tmp_path / "b.zarr", [frames[0], "nope"])
    with pytest.raises(TypeError, match=r"frames\[0\] must be a Frame"):
        write_dataset(tmp_path / "b.zarr", [1, 2, 3])
    with pytest.raises(TypeError, match="frames"):
        write_dataset(tmp_path / "b.zarr", None)
    with pytest.raises(TypeError, match="metadata"):
        write_dataset(tmp_path / "b.zarr", frames, ["not", "a", "dict"])
    with pytest.raises(TypeError, match="path"):
        write_dataset(None, frames)
    with pytest.raises(ValueError, match="at least one"):
        write_dataset(tmp_path / "c.zarr", [])
    with pytest.raises(ValueError, match="reserved"):
        write_dataset(tmp_path / "d.zarr", frames, {"format_version": 3})
    with pytest.raises(ValueError, match="JSON"):
        write_dataset(tmp_path / "e.zarr", frames, {"x": object()})
    with pytest.raises(ValueError, match="JSON"):
        write_dataset(tmp_path / "f.zarr", frames, {"x": float("nan")})
    assert not any(tmp_path.iterdir())  # nothing left behind by the failures


def test_existing_path_needs_overwrite(tmp_path, frames):
    path = write_dataset(tmp_path / "d.zarr", frames[:2])
    with pytest.raises(ValueError, match="already exists"):
        write_dataset(path, frames[2:4])
    write_dataset(path, frames[2:5], overwrite=True)
    ds = open_dataset(path)
    assert len(ds) == 3
    assert_same_frame(ds[0], frames[2])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d.zarr"]


# ---- atomicity and damaged stores ----------------------------------------------------------
def test_interrupted_write_leaves_no_store(tmp_path, frames):
    def broken():
        # more than one write batch before the failure
        for i in range(40):
            yield frames[i % len(frames)]
        raise RuntimeError("model crashed")

    path = tmp_path / "d.zarr"
    with pytest.raises(RuntimeError, match="crashed"):
        write_dataset(path, broken())
    assert not path.exists()
    assert list(tmp_path.iterdir()) == []


def test_interrupted_overwrite_keeps_the_old_store(tmp_path, frames):
    path = write_dataset(tmp_path / "d.zarr", frames[:2])

    def broken():
        yield frames[3]
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        write_dataset(path, broken(), overwrite=True)
    ds = open_dataset(path)
    assert len(ds) == 2
    assert_same_frame(ds[1], frames[1])


def _write_then(tmp_path, frames, damage):
    path = write_dataset(tmp_path / "d.zarr", frames)
    damage(path)
    return path


def _set_attr(path, key, value):
    meta = json.loads((path / "zarr.json").read_text())
    if value is None:
        meta["attributes"].pop(key)
    else:
        meta["attributes"][key] = value
    (path / "zarr.json").write_text(json.dumps(meta))


@pytest.mark.parametrize("damage, message", [
    (lambda p: _set_attr(p, "format_version", max(READ_VERSIONS) + 1), "format version"),
    (lambda p: _set_attr(p, "format", "something-else"), "not a calperun-dataset"),
    (lambda p: _set_attr(p, "complete", None), "incomplete"),
    (lambda p: (p / "zarr.json").unlink(), "not a Zarr store"),
    (lambda p: (p / "probs" / "c" / "3" / "0" / "0" / "0").unlink(), "chunks"),
    (lambda p: zarr.open_array(p / "gt_occupancy", mode="r+").resize((5, T, H, W)),
     "gt_occupancy.*shape"),
    (lambda p: _set_attr(p, "n_frames", 9), "shape"),
    (lambda p: os.rename(p / "gt_offsets", p / "renamed"), "gt_offsets"),
])
def test_damaged_stores_give_clear_errors(tmp_path, frames, damage, message):
    path = _write_then(tmp_path, frames, damage)
    with pytest.raises(ValueError, match=message) as info:
        open_dataset(path)
    assert str(path) in str(info.value)


def test_corrupted_chunk_is_reported_when_read(tmp_path, frames):
    path = write_dataset(tmp_path / "d.zarr", frames)
    chunk = path / "probs" / "c" / "2" / "0" / "0" / "0"
    chunk.write_bytes(chunk.read_bytes()[: len(chunk.read_bytes()) // 2])
    ds = open_dataset(path)
    assert_same_frame(ds[1], frames[1])
    with pytest.raises(ValueError, match="frame 2"):
        ds[2]


# Every array of a store (with the optional ones), and whether it is chunked by frame.
ALL_ARRAYS = {"probs": True, "gt_occupancy": True, "centres": True, "gt_offsets": False,
              "gt_centres": False, "gt_radii": False, "gt_ids": False, "ego_speed": False,
              "sequence": False, "ego_poses": False,
              # the default encoding's exact values of the cells above its threshold
              "probs_exact": True, "centres_exact": True}
DAMAGED_FRAME = 2


def chunk_of(path, name):
    """The chunk file of frame DAMAGED_FRAME (frame arrays) or the first chunk of an array."""
    files = sorted(p for p in (path / name / "c").rglob("*") if p.is_file())
    assert files, name
    if ALL_ARRAYS[name]:
        return path / name / "c" / str(DAMAGED_FRAME) / "0" / "0" / "0"
    return files[0]


def delete(chunk):
    chunk.unlink()


def flip(chunk):
    data = bytearray(chunk.read_bytes())
    data[len(data) // 2] ^= 0xFF
    chunk.write_bytes(bytes(data))


def truncate(chunk):
    data = chunk.read_bytes()
    chunk.write_bytes(data[: len(data) - 3])


def test_every_array_is_non_empty_in_the_damage_fixture(tmp_path, frames):
    path = write_dataset(tmp_path / "d.zarr", frames)
    assert sorted(zarr.open_group(path, mode="r").array_keys()) == sorted(ALL_ARRAYS)
    for name in ALL_ARRAYS:
        assert chunk_of(path, name).is_file()


@pytest.mark.parametrize("damage", [delete, flip, truncate])
@pytest.mark.parametrize("name", list(ALL_ARRAYS))
def test_damage_to_any_array_is_an_error_naming_it(tmp_path, frames, name, damage):
    path = write_dataset(tmp_path / "d.zarr", frames)
    damage(chunk_of(path, name))
    if ALL_ARRAYS[name] and damage is not delete:
        # A frame's chunks are checked when that frame is read: the others still read.
        ds = open_dataset(path)
        assert_same_frame(ds[DAMAGED_FRAME - 1], frames[DAMAGED_FRAME - 1])
        with pytest.raises(StoreError) as info:
            ds[DAMAGED_FRAME]
        with pytest.raises(StoreError):
            ds.verify()
    else:
        # Missing chunks of any array, and damaged index arrays, are found on opening.
        with pytest.raises(StoreError) as info:
            open_dataset(path)
    err = info.value
    assert isinstance(err, ValueError)
    message = str(err)
    assert str(path) in message and repr(name) in message, message
    assert err.path == str(path) and err.array == name
    if ALL_ARRAYS[name]:
        assert err.frame == DAMAGED_FRAME and "frame" in message
        assert str(DAMAGED_FRAME) in message


@pytest.mark.parametrize("name", ["probs", "gt_occupancy", "centres"])
def test_a_chunk_deleted_after_opening_is_not_read_as_fill_values(tmp_path, frames, name):
    path = write_dataset(tmp_path / "d.zarr", frames)
    ds = open_dataset(path)
    chunk_of(path, name).unlink()
    with pytest.raises(StoreError, match=rf"'{name}'.*frame {DAMAGED_FRAME}") as info:
        ds[DAMAGED_FRAME]
    assert info.value.frame == DAMAGED_FRAME


def test_deleted_ground_truth_no_longer_reads_as_zeros(tmp_path, frames):
    # The reported bug: gt_centres and gt_ids chunks deleted, the values came back as zeros.
    for name in ("gt_centres", "gt_ids"):
        path = write_dataset(tmp_path / f"{name}.zarr", frames)
        for chunk in (path / name / "c").rglob("*"):
            if chunk.is_file():
                chunk.unlink()
        with pytest.raises(StoreError, match=f"'{name}' is missing"):
            open_dataset(path)


def _attrs(path):
    return json.loads((path / "zarr.json").read_text())


def _edit_attr(path, dotted, value=None, remove=False):
    meta = _attrs(path)
    node = meta["attributes"]
    *parents, key = dotted.split(".")
    for p in parents:
        node = node[p]
    if remove:
        node.pop(key)
    else:
        node[key] = value
    (path / "zarr.json").write_text(json.dumps(meta))


FIELDS = ["n_frames", "n_timesteps", "grid", "grid.shape", "grid.resolution", "grid.origin",
          "dt", "sequences", "has_centres", "has_ego_poses"]


@pytest.mark.parametrize("field", FIELDS)
def test_a_missing_metadata_field_is_an_error_naming_it(tmp_path, frames, field):
    path = write_dataset(tmp_path / "d.zarr", frames[:3])
    _edit_attr(path, field, remove=True)
    with pytest.raises(StoreError, match=f"metadata field '{field}' is missing") as info:
        open_dataset(path)
    assert info.value.field == field and str(path) in str(info.value)


@pytest.mark.parametrize("field, value", [
    ("n_frames", "3"), ("n_frames", 0), ("n_frames", True), ("n_timesteps", 1.5),
    ("grid", [1, 2]), ("grid.shape", [H]), ("grid.shape", [0, W]), ("grid.resolution", -0.5),
    ("grid.origin", ["a", 1.0]), ("dt", 0), ("dt", "0.5"), ("sequences", []),
    ("sequences", ["a", "a"]), ("sequences", [3]), ("has_centres", "yes"),
    ("has_ego_poses", 1),
])
def test_an_invalid_metadata_field_is_an_error_naming_it(tmp_path, frames, field, value):
    path = write_dataset(tmp_path / "d.zarr", frames[:3])
    _edit_attr(path, field, value)
    with pytest.raises(StoreError, match=f"metadata field '{field}' must be") as info:
        open_dataset(path)
    assert info.value.field == field


def _edit_array_meta(path, name, edit):
    file = path / name / "zarr.json"
    meta = json.loads(file.read_text())
    edit(meta)
    file.write_text(json.dumps(meta))


@pytest.mark.parametrize("name, edit, message", [
    ("gt_ids", lambda m: m.update(data_type="int32"), "dtype"),
    ("probs", lambda m: m.update(data_type="float64"), "dtype"),
    ("gt_radii", lambda m: m.update(codecs=m["codecs"][:-1]), "no checksum"),
    ("gt_occupancy", lambda m: m["chunk_grid"]["configuration"].update(
        chunk_shape=[2, T, H, W]), "chunks"),
    ("ego_speed", lambda m: m.update(shape=[3]), "shape"),
])
def test_damaged_array_metadata_is_an_error_naming_the_array(tmp_path, frames, name, edit,
                                                            message):
    path = write_dataset(tmp_path / "d.zarr", frames)
    _edit_array_meta(path, name, edit)
    with pytest.raises(StoreError, match=rf"'{name}'.*{message}") as info:
        open_dataset(path)
    assert info.value.array == name


@pytest.mark.parametrize("name", ["gt_centres", "sequence", "centres"])
def test_unreadable_or_missing_array_metadata_is_an_error(tmp_path, frames, name):
    path = write_dataset(tmp_path / "d.zarr", frames)
    (path / name / "zarr.json").write_text("{not json")
    with pytest.raises(StoreError, match=f"metadata of array '{name}'"):
        open_dataset(path)
    (path / name / "zarr.json").unlink()
    with pytest.raises(StoreError, match=f"lacks the array '{name}'"):
        open_dataset(path)


def test_open_dataset_rejects_a_wrong_path_type():
    with pytest.raises(TypeError, match="path"):
        open_dataset(None)
    with pytest.raises(TypeError, match="path"):
        open_dataset(["d.zarr"])


def test_missing_directory_is_an_error(tmp_path):
    with pytest.raises(ValueError, match="not a Zarr store"):
        open_dataset(tmp_path / "absent.zarr")
    with pytest.raises(ValueError, match="parent directory"):
        write_dataset(tmp_path / "no" / "such" / "d.zarr", [])


# ---- splits ------------------------------------------------------------------------------------
def test_split_by_sequence_never_shares_a_sequence():
    rng = np.random.default_rng(5)
    sizes = rng.integers(20, 45, size=30)
    seqs = [f"s{k}" for k, n in enumerate(sizes) for _ in range(n)]
    val, test = split_by_sequence(seqs, (0.2, 0.8), seed=3)
    assert len(val) + len(test) == len(seqs)
    assert not set(val) & set(test)
    assert {seqs[i] for i in val}.isdisjoint({seqs[i] for i in test})
    # whole sequences only, so the share is off by at most one sequence's frames
    assert abs(len(val) - 0.2 * len(seqs)) <= sizes.max()
    again = split_by_sequence(seqs, (0.2, 0.8), seed=3)
    assert all(np.array_equal(a, b) for a, b in zip(again, (val, test)))
    other = split_by_sequence(seqs, (0.2, 0.8), seed=4)
    assert not np.array_equal(other[0], val)
    three = split_by_sequence(seqs, (0.5, 0.25, 0.25))
    assert sum(len(p) for p in three) == len(seqs) and all(len(p) for p in three)


def test_split_by_sequence_on_a_dataset(tmp_path, frames):
    ds = open_dataset(write_dataset(tmp_path / "d.zarr", frames))
    parts = split_by_sequence(ds, (0.5, 0.5), seed=0)
    views = [ds[p] for p in parts]
    assert set(views[0].sequences).isdisjoint(views[1].sequences)
    assert sorted(views[0].sequences + views[1].sequences) == sorted(ds.sequences)


@pytest.mark.parametrize("fractions", [(0.5, 0.6), (1.2, -0.2), (), (0.5, float("nan"))])
def test_split_rejects_bad_fractions(fractions):
    with pytest.raises(ValueError, match="fractions"):
        split_by_sequence(["a", "b", "c"], fractions)


def test_split_needs_enough_sequences():
    with pytest.raises(ValueError, match="sequences"):
        split_by_sequence(["a", "a"], (0.5, 0.5))


# ---- user model outputs --------------------------------------------------------------------
class FakeTensor:
    """Stands in for a torch tensor on a GPU: only .detach().cpu().numpy() gives an array."""

    def __init__(self, array):
        self._array = np.asarray(array)
        self.calls = []

    def detach(self):
        self.calls.append("detach")
        return self

    def cpu(self):
        self.calls.append("cpu")
        return self

    def numpy(self):
        self.calls.append("numpy")
        return self._array

    def __array__(self, *args, **kwargs):  # pragma: no cover - must not be needed
        raise AssertionError("converted without detach/cpu")


def test_write_model_outputs_from_tensors(tmp_path):
    rng = np.random.default_rng(6)
    n = 5
    probs = rng.random((n, T, H, W)).astype(np.float32)
    occ = rng.random((n, T, H, W)) < 0.1
    objects = [[rng.normal(size=(k, 2)) for k in rng.integers(0, 3, size=T)] for _ in range(n)]
    tensor = FakeTensor(probs)
    path = write_model_outputs(tmp_path / "m.zarr", tensor, occ, objects,
                               sequences=[0, 0, 1, 1, 2], ego_speeds=np.arange(n) + 1.0,
                               centres=FakeTensor(probs[::-1].copy()), origin=(5.5, 7.5),
                               metadata={"model": "mine"})
    assert tensor.calls == ["detach", "cpu", "numpy"]
    ds = open_dataset(path)
    assert len(ds) == n and ds.sequences == ["0", "0", "1", "1", "2"]
    assert ds.metadata["model"] == "mine"
    for i in range(n):
        f = ds[i]
        assert_within_documented_error(f.probs, probs[i])
        assert_within_documented_error(f.centres, probs[n - 1 - i])
        np.testing.assert_array_equal(f.gt_occupancy, occ[i])
        for t in range(T):
            np.testing.assert_array_equal(f.gt_objects[t], objects[i][t])
        assert f.ego_speed == i + 1.0


def test_write_model_outputs_single_timestep_and_errors(tmp_path):
    probs = np.zeros((2, H, W))
    occ = np.zeros((2, H, W), bool)
    path = write_model_outputs(tmp_path / "one.zarr", probs, occ,
                               [np.zeros((0, 2)), np.ones((1, 2))], ["a", "b"], [1.0, 2.0])
    ds = open_dataset(path)
    assert ds.n_timesteps == 1
    np.testing.assert_array_equal(ds[1].gt_objects[0], [[1.0, 1.0]])
    with pytest.raises(ValueError, match="gt_occupancy"):
        write_model_outputs(tmp_path / "x.zarr", probs, occ[:, :-1], [[]] * 2, ["a", "b"],
                            [1.0, 2.0])
    with pytest.raises(ValueError, match="sequences"):
        write_model_outputs(tmp_path / "x.zarr", probs, occ, [np.zeros((0, 2))] * 2, ["a"],
                            [1.0, 2.0])
    with pytest.raises(ValueError, match="probs"):
        write_model_outputs(tmp_path / "x.zarr", probs + 2.0, occ, [np.zeros((0, 2))] * 2,
                            ["a", "b"], [1.0, 2.0])
    assert not (tmp_path / "x.zarr").exists()


def _model_arrays(rng, n=3, t=T):
    probs = rng.random((n, t, H, W)).astype(np.float32)
    occ = rng.random((n, t, H, W)) < 0.1
    objects = [[rng.normal(size=(k, 2)) for k in rng.integers(0, 3, size=t)] for _ in range(n)]
    return probs, occ, objects, [f"s{i}" for i in range(n)], np.arange(n) + 1.0


@pytest.mark.parametrize("order", [(1, 0, 2, 3), (0, 2, 3, 1), (0, 1, 3, 2)])
def test_write_model_outputs_refuses_axes_in_another_order(tmp_path, order):
    rng = np.random.default_rng(7)
    probs, occ, objects, seqs, speeds = _model_arrays(rng, n=4)
    moved_p, moved_o = probs.transpose(order), occ.transpose(order)
    kwargs = dict(grid_shape=(H, W)) if order == (0, 1, 3, 2) else {}
    with pytest.raises(ValueError, match=r"\(N, T, H, W\)"):
        write_model_outputs(tmp_path / "m.zarr", moved_p, moved_o, objects, seqs, speeds,
                            **kwargs)
    assert not (tmp_path / "m.zarr").exists()


def test_write_model_outputs_never_reshapes_centres_or_occupancy(tmp_path):
    rng = np.random.default_rng(8)
    probs, occ, objects, seqs, speeds = _model_arrays(rng)
    # Same number of elements, axes in another order: was silently reshaped before.
    with pytest.raises(ValueError, match=r"centres has shape .*\(N, T, H, W\)"):
        write_model_outputs(tmp_path / "m.zarr", probs, occ, objects, seqs, speeds,
                            centres=probs.transpose(0, 1, 3, 2))
    with pytest.raises(ValueError, match="gt_occupancy has shape"):
        write_model_outputs(tmp_path / "m.zarr", probs, occ.reshape(3, T, W, H), objects,
                            seqs, speeds)
    with pytest.raises(ValueError, match="gt_occupancy has shape"):
        write_model_outputs(tmp_path / "m.zarr", probs[:, 0], occ, [o[:1] for o in objects],
                            seqs, speeds)
    assert not (tmp_path / "m.zarr").exists()


def test_write_model_outputs_checks_timesteps_and_grid_when_given(tmp_path):
    rng = np.random.default_rng(9)
    probs, occ, objects, seqs, speeds = _model_arrays(rng)
    with pytest.raises(ValueError, match=r"n_timesteps = 4.*\(N, T, H, W\)"):
        write_model_outputs(tmp_path / "m.zarr", probs, occ, objects, seqs, speeds,
                            n_timesteps=4)
    with pytest.raises(ValueError, match=r"grid_shape = \(16, 12\)"):
        write_model_outputs(tmp_path / "m.zarr", probs, occ, objects, seqs, speeds,
                            grid_shape=(W, H))
    with pytest.raises(ValueError, match=r"gt_objects\[1\] has 2 timesteps.*T = 3"):
        write_model_outputs(tmp_path / "m.zarr", probs, occ,
                            [objects[0], objects[1][:2], objects[2]], seqs, speeds)
    with pytest.raises(ValueError, match=r"ego_poses has shape \(3, 2, 3\)"):
        write_model_outputs(tmp_path / "m.zarr", probs, occ, objects, seqs, speeds,
                            ego_poses=np.zeros((3, 2, 3)))
    path = write_model_outputs(tmp_path / "m.zarr", probs, occ, objects, seqs, speeds,
                               n_timesteps=T, grid_shape=(H, W), origin=(5.5, 7.5),
                               encoding="float32")
    np.testing.assert_array_equal(open_dataset(path)[2].probs, probs[2])


def test_uint64_ids_round_trip_exactly_or_are_refused(tmp_path):
    rng = np.random.default_rng(10)
    probs, occ, _, seqs, speeds = _model_arrays(rng, n=2, t=1)
    objects = [[np.zeros((2, 2))], [np.ones((1, 2))]]
    top = np.iinfo(np.int64).max
    ids = [[np.array([top, 0], dtype=np.uint64)], [np.array([2**40 + 3], dtype=np.uint64)]]
    path = write_model_outputs(tmp_path / "ok.zarr", probs, occ, objects, seqs, speeds,
                               gt_ids=ids, origin=(5.5, 7.5))
    ds = open_dataset(path)
    assert ds[0].gt_ids[0].tolist() == [top, 0]  # 2**63 - 1 exactly, not negative
    assert ds[1].gt_ids[0].tolist() == [2**40 + 3]
    too_big = [[np.array([2**63 + 5, 1], dtype=np.uint64)], [np.array([0], dtype=np.uint64)]]
    with pytest.raises(ValueError, match=r"gt_ids\[0\] holds the id 9223372036854775813"):
        write_model_outputs(tmp_path / "big.zarr", probs, occ, objects, seqs, speeds,
                            gt_ids=too_big)
    assert not (tmp_path / "big.zarr").exists()


@pytest.mark.parametrize("change, name", [
    (dict(probs=None), "probs"),
    (dict(probs=[[1, 2], [3]]), "probs"),
    (dict(gt_occupancy=None), "gt_occupancy"),
    (dict(gt_objects=None), "gt_objects"),
    (dict(gt_objects=[1, 2, 3]), r"gt_objects\[0\]"),
    (dict(gt_objects=5), "gt_objects"),
    (dict(sequences=None), "sequences"),
    (dict(sequences="abc"), "sequences"),
    (dict(sequences=[0.5, 1.5, 2.5]), r"sequences\[0\]"),
    (dict(ego_speeds=None), "ego_speeds"),
    (dict(path=None), "path"),
    (dict(grid_shape=12), "grid_shape"),
    (dict(n_timesteps=2.5), "n_timesteps"),
])
def test_write_model_outputs_wrong_types_raise_type_error(tmp_path, change, name):
    rng = np.random.default_rng(12)
    probs, occ, objects, seqs, speeds = _model_arrays(rng)
    args = dict(path=tmp_path / "m.zarr", probs=probs, gt_occupancy=occ, gt_objects=objects,
                sequences=seqs, ego_speeds=speeds)
    args.update(change)
    with pytest.raises(TypeError, match=name):
        write_model_outputs(**args)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("dataset", [None, 5, "abc", [1, 2, 3]])
def test_split_by_sequence_wrong_types(dataset):
    with pytest.raises(TypeError, match="dataset"):
        split_by_sequence(dataset, (0.5, 0.5))


# ---- stores addressed by URL -----------------------------------------------------------------
@pytest.fixture
def memory_fs():
    fsspec = pytest.importorskip("fsspec")
    fs = fsspec.filesystem("memory")
    made = []

    def upload(local, name):
        fs.put(str(local), f"/{name}", recursive=True)
        made.append(f"/{name}")
        return f"memory://{name}"

    yield fs, upload
    for key in made:
        if fs.exists(key):
            fs.rm(key, recursive=True)


def test_file_urls_read_and_write_like_paths(tmp_path, frames):
    url = "file://" + str(tmp_path / "u.zarr")
    path = write_dataset(url, frames[:3])
    assert path == tmp_path / "u.zarr"
    ds = open_dataset(url)
    assert ds.path == path
    for a, b in zip(ds, frames[:3]):
        assert_same_frame(a, b)
    with pytest.raises(ValueError, match="file:// URL must name a local path"):
        open_dataset("file://elsewhere/u.zarr")


def test_a_store_copied_to_object_storage_opens_by_url_with_every_check(tmp_path, frames,
                                                                        memory_fs):
    import pickle

    from perception.parallel import map_frames

    fs, upload = memory_fs
    local = write_dataset(tmp_path / "d.zarr", frames)
    url = upload(local, "copy-a.zarr")
    ds = open_dataset(url)
    assert str(ds.path) == url and ds.verify() == len(frames)
    for a, b in zip(ds, frames):
        assert_same_frame(a, b)
    back = pickle.loads(pickle.dumps(ds[2:5]))
    assert str(back.path) == url and back.indices.tolist() == [2, 3, 4]
    assert map_frames(_speed, ds) == [f.ego_speed for f in frames]
    # Damage in the object store: a missing chunk found on opening, a flipped one when read.
    url_b = upload(local, "copy-b.zarr")
    fs.rm(f"/copy-b.zarr/gt_occupancy/c/{DAMAGED_FRAME}/0/0/0")
    with pytest.raises(StoreError, match=rf"'gt_occupancy' is missing .*: {DAMAGED_FRAME} "):
        open_dataset(url_b)
    url_c = upload(local, "copy-c.zarr")
    key = f"/copy-c.zarr/probs/c/{DAMAGED_FRAME}/0/0/0"
    data = bytearray(fs.cat_file(key))
    data[len(data) // 2] ^= 0xFF
    fs.pipe_file(key, bytes(data))
    damaged = open_dataset(url_c)
    assert_same_frame(damaged[0], frames[0])
    with pytest.raises(StoreError, match=rf"'probs', frame {DAMAGED_FRAME}") as info:
        damaged[DAMAGED_FRAME]
    assert info.value.path == url_c


def _speed(dataset, i):
    return dataset[i].ego_speed


def test_urls_that_cannot_be_used_are_errors_naming_the_path(tmp_path, frames, memory_fs):
    with pytest.raises(ValueError, match="path 'memory://new.zarr': stores are written to "
                                         "local folders"):
        write_dataset("memory://new.zarr", frames)
    with pytest.raises(ValueError, match="path 'nosuch://x.zarr': its protocol"):
        open_dataset("nosuch://x.zarr")
    with pytest.raises(StoreError, match="not a Zarr store"):
        open_dataset("memory://absent.zarr")
    assert not memory_fs[0].exists("/new.zarr")
