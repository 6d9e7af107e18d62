"""Stores of several object classes (format version 3), class views, and old stores unchanged."""

from __future__ import annotations

import json
import pickle

import numpy as np
import pytest
import zarr

from perception.io import (
    Dataset,
    Frame,
    MultiClassFrame,
    StoreError,
    open_dataset,
    write_dataset,
    write_model_outputs,
)
from perception.parallel import map_frames
from perception.store.encoding import decode, encode
from tests.perception.legacy_stores import (
    LEGACY,
    LEGACY_METADATA,
    legacy_frames,
    store_files,
    write_legacy,
)

T, H, W = 3, 10, 12
ENCODINGS = ("logit16", "float32")
#: The encoding of the version 2 and 3 layouts these tests are about (the default encoding,
#: "logit16x", writes version 4: tests/perception/test_store_logit16x.py).
LOGIT16 = "logit16"


def stored(probs, encoding):
    """What a store of ``encoding`` reads back for ``probs``, bit for bit."""
    return decode(encode(probs, encoding), encoding)


def layer(rng, object_class, sequence, speed, poses, *, boxes=None, centres=True,
          counts=None):
    """One class's Frame with random data; ``boxes`` True gives every object a box."""
    counts = rng.integers(0, 4, size=T) if counts is None else counts
    probs = (rng.random((T, H, W)) ** 3).astype(np.float32)
    probs[0, 0, :3] = (0.0, 1.0, 1e-7)
    gt_boxes = None
    if boxes:
        gt_boxes = [np.column_stack([rng.uniform(-np.pi, np.pi, n), rng.uniform(3.5, 5.0, n),
                                     rng.uniform(1.6, 2.1, n)]) for n in counts]
    return Frame(probs=probs, gt_occupancy=rng.random((T, H, W)) < 0.2,
                 gt_objects=[rng.normal(0, 3, size=(n, 2)) for n in counts],
                 sequence=sequence, ego_speed=speed,
                 centres=rng.random((T, H, W)).astype(np.float32) if centres else None,
                 gt_ids=[rng.integers(0, 1000, size=n) for n in counts],
                 ego_poses=poses, resolution=0.5, origin=(4.5, 5.5), dt=0.5,
                 object_class=object_class, gt_boxes=gt_boxes)


def mixed_frames(n=5, seed=0, classes=("pedestrian", "vehicle"), centres=True):
    """Frames of several classes; vehicles carry boxes, pedestrians are discs."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        speed, poses = float(rng.uniform(0, 10)), rng.normal(size=(T, 3))
        seq = f"drive-{i // 2}"
        out.append(MultiClassFrame([layer(rng, c, seq, speed, poses, boxes=c == "vehicle",
                                          centres=centres) for c in classes]))
    return out


def assert_same_layer(a: Frame, b: Frame, encoding: str):
    """``a`` read back is ``b`` as written: probabilities as the encoding keeps them."""
    assert a.object_class == b.object_class
    np.testing.assert_array_equal(a.probs, stored(b.probs, encoding))
    np.testing.assert_array_equal(a.gt_occupancy, b.gt_occupancy)
    assert (a.centres is None) == (b.centres is None)
    if b.centres is not None:
        np.testing.assert_array_equal(a.centres, stored(b.centres, encoding))
    for name in ("gt_objects", "gt_radii", "gt_ids"):
        for x, y in zip(getattr(a, name), getattr(b, name), strict=True):
            np.testing.assert_array_equal(x, y)
    assert (a.gt_boxes is None) == (b.gt_boxes is None)
    if b.gt_boxes is not None:
        for x, y in zip(a.gt_boxes, b.gt_boxes, strict=True):
            np.testing.assert_array_equal(x, y)
    np.testing.assert_array_equal(a.ego_poses, b.ego_poses)
    assert (a.sequence, a.ego_speed, a.resolution, a.origin, a.dt) == \
        (b.sequence, b.ego_speed, b.resolution, b.origin, b.dt)


def assert_same(a, b, encoding):
    assert type(a) is type(b)
    if isinstance(b, MultiClassFrame):
        assert a.classes == b.classes
        for x, y in zip(a.layers, b.layers):
            assert_same_layer(x, y, encoding)
    else:
        assert_same_layer(a, b, encoding)


# ---- old stores --------------------------------------------------------------------------------
@pytest.mark.parametrize("encoding", ENCODINGS)
def test_stores_of_format_versions_1_and_2_open_unchanged(encoding):
    # Written by the library before version 3 existed (tests/perception/legacy_stores.py).
    ds = open_dataset(LEGACY[encoding])
    assert ds.metadata["format_version"] == {"float32": 1, "logit16": 2}[encoding]
    assert ds.encoding == encoding
    assert ds.classes == ("pedestrian",) and ds.object_class == "pedestrian"
    assert ds.metadata["note"] == LEGACY_METADATA["note"]
    frames = legacy_frames()
    assert len(ds) == len(frames) and ds.verify() == len(frames)
    for a, b in zip(ds, frames):
        assert isinstance(a, Frame) and a.gt_boxes is None
        assert_same_layer(a, b, encoding)
    assert ds.for_class("pedestrian").indices.tolist() == ds.indices.tolist()


@pytest.mark.parametrize("encoding", ENCODINGS)
def test_single_class_writing_is_byte_for_byte_what_it_was(tmp_path, encoding):
    # The same frames written now give the same files as the fixture written before.
    new = store_files(write_legacy(tmp_path / "again", encoding))
    old = store_files(LEGACY[encoding])
    assert sorted(new) == sorted(old)
    differ = [name for name in old if new[name] != old[name]]
    assert not differ, differ


def test_write_model_outputs_still_writes_a_pedestrian_store(tmp_path):
    probs = np.zeros((2, 1, 4, 4), dtype=np.float32)
    path = write_model_outputs(tmp_path / "m.zarr", probs, probs > 0, [[np.ones((1, 2))]] * 2,
                               ["a", "b"], [1.0, 2.0], origin=(1.5, 1.5), encoding=LOGIT16)
    attrs = json.loads((path / "zarr.json").read_text())["attributes"]
    assert attrs["format_version"] == 2
    assert "object_classes" not in attrs and "box_classes" not in attrs
    ds = open_dataset(path)
    assert ds.classes == ("pedestrian",) and ds[1].object_class == "pedestrian"


def test_write_model_outputs_of_a_vehicle_model_with_boxes(tmp_path):
    rng = np.random.default_rng(2)
    probs = rng.random((3, T, H, W)).astype(np.float32)
    counts = [[1, 0, 2], [0, 0, 0], [2, 1, 1]]
    objects = [[rng.normal(size=(k, 2)) for k in c] for c in counts]
    boxes = [[np.column_stack([rng.uniform(-1, 1, k), np.full(k, 4.5), np.full(k, 1.9)])
              for k in c] for c in counts]
    path = write_model_outputs(tmp_path / "v.zarr", probs, probs > 0.5, objects, ["a"] * 3,
                               [1.0, 2.0, 3.0], gt_boxes=boxes, object_class="vehicle",
                               encoding=LOGIT16,
                               origin=(4.5, 5.5))
    ds = open_dataset(path)
    assert ds.classes == ("vehicle",) and ds.metadata["format_version"] == 2
    for i, f in enumerate(ds):
        assert f.object_class == "vehicle"
        for t in range(T):
            np.testing.assert_array_equal(f.gt_boxes[t], boxes[i][t])
            np.testing.assert_allclose(f.gt_radii[t], 0.5 * np.hypot(4.5, 1.9))
    args = (probs, probs > 0.5, objects, ["a"] * 3, [1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="object_class 'cyclist'"):
        write_model_outputs(tmp_path / "x.zarr", *args, object_class="cyclist")
    with pytest.raises(TypeError, match="object_class"):
        write_model_outputs(tmp_path / "x.zarr", *args, object_class=3)
    with pytest.raises(ValueError, match="gt_boxes has 2 entries"):
        write_model_outputs(tmp_path / "x.zarr", *args, gt_boxes=boxes[:2])
    assert not (tmp_path / "x.zarr").exists()


# ---- single-class stores of another class ------------------------------------------------------
@pytest.mark.parametrize("encoding", ENCODINGS)
def test_a_single_class_vehicle_store_keeps_its_version_and_records_class_and_boxes(
        tmp_path, encoding):
    rng = np.random.default_rng(1)
    frames = [layer(rng, "vehicle", "s", 3.0, None, boxes=True) for _ in range(3)]
    path = write_dataset(tmp_path / "v.zarr", frames, encoding=encoding)
    attrs = json.loads((path / "zarr.json").read_text())["attributes"]
    assert attrs["format_version"] == {"float32": 1, "logit16": 2}[encoding]
    assert attrs["object_classes"] == ["vehicle"] and attrs["box_classes"] == ["vehicle"]
    ds = open_dataset(path)
    assert ds.classes == ("vehicle",) and ds.object_class == "vehicle"
    for a, b in zip(ds, frames):
        assert isinstance(a, Frame)
        assert_same_layer(a, b, encoding)
    with pytest.raises(ValueError, match=r"name 'pedestrian'.*\['vehicle'\]"):
        ds.for_class("pedestrian")


# ---- multi-class round trips -------------------------------------------------------------------
@pytest.mark.parametrize("encoding", ENCODINGS)
def test_mixed_frames_with_boxes_round_trip(tmp_path, encoding):
    frames = mixed_frames(n=19)  # more than one write batch
    path = write_dataset(tmp_path / "m.zarr", iter(frames), {"k": 1}, encoding=encoding)
    ds = open_dataset(path)
    m = ds.metadata
    assert m["format_version"] == 3 and m["encoding"] == encoding and m["k"] == 1
    assert m["object_classes"] == ["pedestrian", "vehicle"] and m["box_classes"] == ["vehicle"]
    assert ds.classes == ("pedestrian", "vehicle") and ds.object_class is None
    assert ds.encoding == encoding and len(ds) == 19
    for a, b in zip(ds, frames, strict=True):
        assert_same(a, b, encoding)
    assert_same(ds[-1], frames[-1], encoding)
    root = zarr.open_group(path, mode="r")
    assert root["probs"].shape == (19, 2, T, H, W)
    assert root["probs"].chunks == (1, 1, T, H, W)  # one chunk per frame and class
    # The class of every ground-truth row, as stored, against the frames written.
    want = np.concatenate([np.full(len(o), c) for f in frames for c, lay in enumerate(f.layers)
                           for o in lay.gt_objects])
    np.testing.assert_array_equal(root["gt_class"][:], want)
    assert np.isnan(root["gt_boxes"][:][want == 0]).all()  # pedestrians: discs


def test_a_multi_class_store_without_centres_or_boxes(tmp_path):
    frames = mixed_frames(n=3, classes=("vehicle", "pedestrian"), centres=False)
    frames = [MultiClassFrame([Frame(**{**vars(lay), "gt_boxes": None, "gt_radii": None})
                               for lay in f.layers]) for f in frames]
    ds = open_dataset(write_dataset(tmp_path / "m.zarr", frames, encoding=LOGIT16))
    assert ds.classes == ("vehicle", "pedestrian")  # the order written
    assert ds.metadata["box_classes"] == [] and ds.metadata["has_centres"] is False
    assert "gt_boxes" not in zarr.open_group(ds.path, mode="r")
    for a, b in zip(ds, frames):
        assert_same(a, b, "logit16")


def test_one_class_as_multi_class_frames_stays_multi_class(tmp_path):
    frames = mixed_frames(n=2, classes=("vehicle",))
    ds = open_dataset(write_dataset(tmp_path / "m.zarr", frames, encoding=LOGIT16))
    assert ds.metadata["format_version"] == 3 and ds.classes == ("vehicle",)
    assert isinstance(ds[0], MultiClassFrame) and ds.object_class is None
    assert_same_layer(ds.for_class("vehicle")[1], frames[1].for_class("vehicle"), "logit16")


# ---- class views -------------------------------------------------------------------------------
def test_for_class_view_equals_the_layer_everywhere(tmp_path):
    frames = mixed_frames(n=7)
    ds = open_dataset(write_dataset(tmp_path / "m.zarr", frames, encoding=LOGIT16))
    for name in ds.classes:
        view = ds.for_class(name)
        assert isinstance(view, Dataset)
        assert view.classes == (name,) and view.object_class == name
        assert len(view) == 7 and view.verify() == 7
        assert view.sequences == ds.sequences
        np.testing.assert_array_equal(view.ego_speeds, ds.ego_speeds)
        for a, f in zip(view, frames, strict=True):
            assert_same_layer(a, f.for_class(name), "logit16")
        sub = view[[5, 1]]
        assert sub.object_class == name and sub.indices.tolist() == [5, 1]
        assert_same_layer(sub[0], frames[5].for_class(name), "logit16")
        part = view[2:4]
        assert part.sequences == [f.sequence for f in frames[2:4]]
        assert_same_layer(part[1], frames[3].for_class(name), "logit16")
        assert view.for_class(name).indices.tolist() == view.indices.tolist()
    # A view of some frames, then of one class, is the same as the other way round.
    a, b = ds[3:6].for_class("vehicle"), ds.for_class("vehicle")[3:6]
    assert a.indices.tolist() == b.indices.tolist() == [3, 4, 5]
    assert_same_layer(a[2], b[2], "logit16")
    assert "classes=['pedestrian', 'vehicle']" in repr(ds)


@pytest.mark.parametrize("make", [lambda ds: ds, lambda ds: ds.for_class("vehicle")[1:4],
                                  lambda ds: ds[[4, 0]].for_class("pedestrian")])
def test_datasets_and_class_views_pickle_as_a_reopened_store(tmp_path, make):
    frames = mixed_frames(n=5)
    view = make(open_dataset(write_dataset(tmp_path / "m.zarr", frames, encoding=LOGIT16)))
    back = pickle.loads(pickle.dumps(view))
    assert back.path == view.path and back.classes == view.classes
    assert back.indices.tolist() == view.indices.tolist()
    for a, b in zip(back, view):
        assert_same(a, b, "float32")  # both read from the same store: identical


def _layer_sum(dataset, i):
    frame = dataset[i]
    return frame.object_class, float(frame.probs.sum(dtype=np.float64))


def test_map_frames_gives_the_task_the_class_view(tmp_path):
    frames = mixed_frames(n=6)
    ds = open_dataset(write_dataset(tmp_path / "m.zarr", frames, encoding=LOGIT16))
    for name in ds.classes:
        want = [(name, float(stored(f.for_class(name).probs, "logit16").sum(dtype=np.float64)))
                for f in frames]
        assert map_frames(_layer_sum, ds.for_class(name)) == want
        # A view of some frames: the task still gets the class view of the whole store.
        assert map_frames(_layer_sum, ds.for_class(name)[2:5]) == want[2:5]


def test_a_class_view_reads_only_its_own_chunks(tmp_path):
    path = write_dataset(tmp_path / "m.zarr", mixed_frames(n=4), encoding=LOGIT16)
    chunk = path / "probs" / "c" / "1" / "0" / "0" / "0" / "0"  # frame 1, pedestrian
    data = bytearray(chunk.read_bytes())
    data[len(data) // 2] ^= 0xFF
    chunk.write_bytes(bytes(data))
    ds = open_dataset(path)
    assert ds.for_class("vehicle").verify() == 4
    with pytest.raises(StoreError, match=r"'probs', frame 1, class 'pedestrian'") as info:
        ds[1]
    assert info.value.frame == 1 and info.value.array == "probs"
    with pytest.raises(StoreError, match="frame 1"):
        ds.for_class("pedestrian").verify()


@pytest.mark.parametrize("name, exc, match", [
    ("cyclist", ValueError, r"name 'cyclist'.*\['pedestrian', 'vehicle'\]"),
    ("Vehicle", ValueError, r"name 'Vehicle'.*\['pedestrian', 'vehicle'\]"),
    (None, TypeError, "name"),
    (1, TypeError, "name"),
])
def test_for_class_refuses_unknown_classes_naming_the_argument(tmp_path, name, exc, match):
    ds = open_dataset(write_dataset(tmp_path / "m.zarr", mixed_frames(n=2), encoding=LOGIT16))
    with pytest.raises(exc, match=match):
        ds.for_class(name)
    with pytest.raises(ValueError, match=r"name 'pedestrian'.*\['vehicle'\]"):
        ds.for_class("vehicle").for_class("pedestrian")


def test_for_class_takes_an_object_class(tmp_path):
    from perception.classes import VEHICLE

    ds = open_dataset(write_dataset(tmp_path / "m.zarr", mixed_frames(n=2), encoding=LOGIT16))
    assert ds.for_class(VEHICLE).object_class == "vehicle"


# ---- bad input to the writer -------------------------------------------------------------------
def _with(frame: MultiClassFrame, k: int, **change) -> MultiClassFrame:
    layers = list(frame.layers)
    layers[k] = Frame(**{**vars(layers[k]), **change})
    return MultiClassFrame(layers)


def test_writer_refuses_frames_that_do_not_match_naming_frames_and_the_index(tmp_path):
    mixed = mixed_frames(n=3)
    single = mixed[0].for_class("pedestrian")
    swapped = MultiClassFrame(mixed[2].layers[::-1])
    only = MultiClassFrame(mixed[2].layers[:1])
    no_boxes = _with(mixed[2], 1, gt_boxes=None)
    no_centres = _with(mixed[2], 0, centres=None)
    vehicle = mixed[1].for_class("vehicle")
    cases = [
        ([mixed[0], mixed[1], single], r"frames\[2\] is a Frame but frames\[0\] a "
                                       "MultiClassFrame"),
        ([single, mixed[1]], r"frames\[1\] is a MultiClassFrame but frames\[0\] a Frame"),
        ([mixed[0], mixed[1], swapped], r"frames\[2\] holds the classes \['vehicle', "
                                        r"'pedestrian'\] but frames\[0\] \['pedestrian', "),
        ([mixed[0], only], r"frames\[1\] holds the classes \['pedestrian'\]"),
        ([mixed[0], mixed[1], no_boxes], r"frames\[2\] differs .* gt_boxes .*'vehicle'"),
        ([mixed[0], mixed[1], no_centres], r"frames\[2\] differs .* centres .*'pedestrian'"),
        ([single, vehicle], r"frames\[1\] is of class 'vehicle' but frames\[0\] of "
                            "'pedestrian'"),
        ([no_centres], r"frames\[0\] has centres for some classes"),
    ]
    for frames, match in cases:
        with pytest.raises(ValueError, match=match):
            write_dataset(tmp_path / "d.zarr", frames)
    with pytest.raises(TypeError, match=r"frames\[1\] must be a Frame or a MultiClassFrame"):
        write_dataset(tmp_path / "d.zarr", [mixed[0], mixed[0].layers])
    with pytest.raises(TypeError, match="frames"):
        write_dataset(tmp_path / "d.zarr", mixed[0])
    with pytest.raises(ValueError, match="reserved"):
        write_dataset(tmp_path / "d.zarr", mixed, {"object_classes": ["x"]})
    assert not any(tmp_path.iterdir())  # nothing left behind


# ---- damaged version-3 stores ------------------------------------------------------------------
def _attrs_edit(path, key, value=None, remove=False):
    meta = json.loads((path / "zarr.json").read_text())
    if remove:
        meta["attributes"].pop(key)
    else:
        meta["attributes"][key] = value
    (path / "zarr.json").write_text(json.dumps(meta))


@pytest.mark.parametrize("key, value, remove, match", [
    ("object_classes", None, True, "'object_classes' is missing"),
    ("object_classes", ["pedestrian", "pedestrian"], False, "'object_classes' must be"),
    ("object_classes", ["pedestrian", "cyclist"], False, "'object_classes' must be"),
    ("object_classes", "vehicle", False, "'object_classes' must be"),
    ("object_classes", ["vehicle"], False, "'probs' has shape"),
    ("object_classes", ["vehicle", "pedestrian"], False, "'gt_boxes' holds values"),
    ("box_classes", None, True, "'box_classes' is missing"),
    ("box_classes", ["bus"], False, "'box_classes' must be"),
    ("box_classes", ["pedestrian", "vehicle"], False, "class 'pedestrian' is invalid"),
    ("box_classes", [], False, None),  # gt_boxes ignored: read as discs
    ("encoding", "float16", False, "'encoding' must be"),
])
def test_damaged_class_metadata_is_a_store_error_naming_the_field(tmp_path, key, value,
                                                                   remove, match):
    frames = mixed_frames(n=3)
    path = write_dataset(tmp_path / "m.zarr", frames, encoding=LOGIT16)
    _attrs_edit(path, key, value, remove)
    if match is None:
        ds = open_dataset(path)
        assert ds[0].for_class("vehicle").gt_boxes is None
        return
    with pytest.raises(StoreError, match=match) as info:
        open_dataset(path).verify()  # most on opening, NaN boxes when read
    assert str(path) in str(info.value)


def test_class_metadata_of_a_single_class_store_is_checked(tmp_path):
    path = write_legacy(tmp_path / "p", "logit16")
    _attrs_edit(path, "object_classes", ["pedestrian", "vehicle"])
    with pytest.raises(StoreError, match="'object_classes' must be .*exactly one") as info:
        open_dataset(path)
    assert info.value.field == "object_classes"
    _attrs_edit(path, "object_classes", ["vehicle"])
    assert open_dataset(path).classes == ("vehicle",)  # a valid relabelling reads as stated
    _attrs_edit(path, "box_classes", ["vehicle"])
    with pytest.raises(StoreError, match="lacks the array 'gt_boxes'"):
        open_dataset(path)


def _rewrite(path, name, data):
    arr = zarr.open_array(path / name, mode="r+")
    arr[...] = data


def test_index_arrays_that_disagree_are_store_errors(tmp_path):
    frames = mixed_frames(n=4)
    path = write_dataset(tmp_path / "m.zarr", frames, encoding=LOGIT16)
    classes = zarr.open_array(path / "gt_class", mode="r")[:]
    assert classes.size and (classes == 1).any()
    _rewrite(path, "gt_class", 1 - classes)
    with pytest.raises(StoreError, match="'gt_class' disagrees") as info:
        open_dataset(path)
    assert info.value.array == "gt_class"
    _rewrite(path, "gt_class", classes)
    boxes = zarr.open_array(path / "gt_boxes", mode="r")[:]
    bad = boxes.copy()
    bad[classes == 1, 1] = -1.0  # a vehicle of negative length
    _rewrite(path, "gt_boxes", bad)
    ds = open_dataset(path)  # found when its frame is read
    frame = int(np.searchsorted(np.cumsum([sum(len(o) for lay in f.layers for o in
                                                lay.gt_objects) for f in frames]),
                                int(np.flatnonzero(classes == 1)[0]), side="right"))
    with pytest.raises(StoreError, match=rf"frame {frame}, class 'vehicle' is invalid"):
        ds.verify()


@pytest.mark.parametrize("name", ["probs", "gt_occupancy", "centres"])
def test_a_missing_chunk_of_one_class_is_found_on_opening(tmp_path, name):
    path = write_dataset(tmp_path / "m.zarr", mixed_frames(n=4), encoding=LOGIT16)
    (path / name / "c" / "2" / "1" / "0" / "0" / "0").unlink()
    with pytest.raises(StoreError, match=rf"'{name}' is missing the chunks of 1 frame\(s\): 2"):
        open_dataset(path)
    ds_frames = mixed_frames(n=4)
    path2 = write_dataset(tmp_path / "n.zarr", ds_frames, encoding=LOGIT16)
    ds = open_dataset(path2)
    (path2 / name / "c" / "3" / "1" / "0" / "0" / "0").unlink()  # after opening
    assert_same(ds.for_class("pedestrian")[3], ds_frames[3].for_class("pedestrian"), "logit16")
    with pytest.raises(StoreError, match=rf"'{name}' is missing the chunk of frame 3, "
                                         "class 'vehicle'") as info:
        ds.for_class("vehicle")[3]
    assert info.value.frame == 3


def test_a_multi_class_store_converts_to_the_other_encoding_by_rewriting(tmp_path):
    frames = mixed_frames(n=3)
    old = open_dataset(write_dataset(tmp_path / "f32.zarr", frames, encoding="float32"))
    new = open_dataset(write_dataset(tmp_path / "l16.zarr", old, encoding=LOGIT16))
    assert (old.encoding, new.encoding) == ("float32", "logit16")
    assert new.classes == old.classes and new.metadata["format_version"] == 3
    for a, b in zip(new, frames):
        assert_same(a, b, "logit16")  # logit16 of the exact float32 values


def test_a_multi_class_store_opens_by_url(tmp_path):
    fsspec = pytest.importorskip("fsspec")
    fs = fsspec.filesystem("memory")
    frames = mixed_frames(n=3)
    fs.put(str(write_dataset(tmp_path / "m.zarr", frames, encoding=LOGIT16)), "/mixed-url.zarr",
           recursive=True)
    try:
        ds = open_dataset("memory://mixed-url.zarr")
        assert ds.classes == ("pedestrian", "vehicle") and ds.verify() == 3
        view = pickle.loads(pickle.dumps(ds.for_class("vehicle")))
        for a, f in zip(view, frames, strict=True):
            assert_same_layer(a, f.for_class("vehicle"), "logit16")
    finally:
        fs.rm("/mixed-url.zarr", recursive=True)


# Every array of a version-3 store (all optional ones present): chunked by frame or not.
V3_ARRAYS = {"probs": True, "gt_occupancy": True, "centres": True, "gt_offsets": False,
             "gt_centres": False, "gt_radii": False, "gt_ids": False, "gt_boxes": False,
             "gt_class": False, "ego_speed": False, "sequence": False, "ego_poses": False}


def _damage(chunk, kind):
    data = chunk.read_bytes()
    if kind == "delete":
        chunk.unlink()
    elif kind == "flip":
        chunk.write_bytes(data[:len(data) // 2] + bytes([data[len(data) // 2] ^ 0xFF])
                          + data[len(data) // 2 + 1:])
    else:
        chunk.write_bytes(data[:len(data) - 3])


def test_the_damage_fixture_has_every_version_3_array(tmp_path):
    path = write_dataset(tmp_path / "m.zarr", mixed_frames(n=4), encoding=LOGIT16)
    assert sorted(zarr.open_group(path, mode="r").array_keys()) == sorted(V3_ARRAYS)


@pytest.mark.parametrize("kind", ["delete", "flip", "truncate"])
@pytest.mark.parametrize("name", list(V3_ARRAYS))
def test_damage_to_any_version_3_array_is_a_store_error_naming_it(tmp_path, name, kind):
    frames = mixed_frames(n=4)
    path = write_dataset(tmp_path / "m.zarr", frames, encoding=LOGIT16)
    if V3_ARRAYS[name]:
        chunk = path / name / "c" / "2" / "1" / "0" / "0" / "0"  # frame 2, vehicle
    else:
        chunk = sorted(p for p in (path / name / "c").rglob("*") if p.is_file())[0]
    _damage(chunk, kind)
    if V3_ARRAYS[name] and kind != "delete":
        ds = open_dataset(path)  # found when the frame's vehicle layer is read
        assert_same(ds[1], frames[1], "logit16")
        assert_same_layer(ds.for_class("pedestrian")[2], frames[2].for_class("pedestrian"),
                          "logit16")
        with pytest.raises(StoreError) as info:
            ds[2]
    else:
        with pytest.raises(StoreError) as info:
            open_dataset(path)
    err = info.value
    assert str(path) in str(err) and repr(name) in str(err) and err.array == name, str(err)
    if V3_ARRAYS[name]:
        assert err.frame == 2 and "2" in str(err)


@pytest.mark.slow  # a local cluster's start: about 50 s on a loaded 2-core machine
def test_a_class_view_stays_one_class_on_dask_workers(tmp_path):
    # Workers open the store again by path: the class travels with it (Dataset.object_class).
    pytest.importorskip("distributed")
    from perception.parallel import dask_client

    frames = mixed_frames(n=5)
    ds = open_dataset(write_dataset(tmp_path / "m.zarr", frames, encoding=LOGIT16))
    with dask_client(workers=1) as client:
        for name in ds.classes:
            serial = map_frames(_layer_sum, ds.for_class(name))
            assert [c for c, _ in serial] == [name] * 5
            assert map_frames(_layer_sum, ds.for_class(name), client=client,
                              chunk_size=2) == serial
            assert map_frames(_layer_sum, ds.for_class(name)[1:4], client=client,
                              chunk_size=1) == serial[1:4]
