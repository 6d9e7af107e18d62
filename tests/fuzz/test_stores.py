"""Store fuzz suite: random stores, random damage to any array or metadata field, crashes.

Each case asserts the right answer (the frames written, where nothing was damaged) or a clear
error: a :class:`StoreError` naming the store, and the array (with the frame, for arrays chunked
by frame) or the metadata field. Nothing damaged may come back as numbers. The crash cases
stop a write at a random step of the protocol with no clean-up run (as a kill would; the real
SIGKILL tests are in ``test_kill.py``) and check that the path holds the old or the new store.
"""

from __future__ import annotations

import json
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, event, given, settings
from hypothesis import strategies as st

from perception.io import Frame, MultiClassFrame, StoreError, open_dataset, write_dataset
from perception.store import replace
from perception.store.encoding import decode, encode

FRAME_ARRAYS = ("probs", "gt_occupancy", "centres", "probs_exact", "centres_exact")
FUZZ = settings(max_examples=20, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.too_slow])


@st.composite
def store_specs(draw):
    return {
        "n": draw(st.integers(1, 19)),  # sometimes more than one write batch
        "t": draw(st.integers(1, 3)),
        "h": draw(st.integers(2, 6)),
        "w": draw(st.integers(2, 6)),
        "centres": draw(st.booleans()),
        "poses": draw(st.booleans()),
        "max_objects": draw(st.integers(0, 3)),
        "seed": draw(st.integers(0, 2**32 - 1)),
        # logit16x: format version 4, with or without the class axis.
        "encoding": draw(st.sampled_from(["logit16", "float32", "logit16x"])),
        # None: single-class Frames (format version 1 or 2); a tuple: MultiClassFrames of
        # these classes (version 3), vehicles with boxes.
        "classes": draw(st.sampled_from([None, None, ("pedestrian", "vehicle"),
                                         ("vehicle", "pedestrian"), ("vehicle",)])),
    }


def stored(probs, encoding):
    """What a store of ``encoding`` reads back for ``probs`` (bit for bit)."""
    return decode(encode(probs, encoding), encoding)


def _layer(rng, spec, i, object_class, speed, poses) -> Frame:
    t, h, w = spec["t"], spec["h"], spec["w"]
    counts = rng.integers(0, spec["max_objects"] + 1, size=t)
    boxes = None
    if object_class == "vehicle":
        boxes = [np.column_stack([rng.uniform(-4, 4, k), rng.uniform(0.5, 6, k),
                                  rng.uniform(0.5, 3, k)]) for k in counts]
    return Frame(
        probs=rng.random((t, h, w)).astype(np.float32),
        gt_occupancy=rng.random((t, h, w)) < 0.3,
        gt_objects=[rng.normal(size=(k, 2)) for k in counts], sequence=f"s{i % 3}",
        ego_speed=speed,
        centres=rng.random((t, h, w)).astype(np.float32) if spec["centres"] else None,
        gt_radii=[rng.uniform(0.1, 1.0, size=k) for k in counts],
        gt_ids=[rng.integers(-1, 2**62, size=k) for k in counts],
        ego_poses=poses, origin=(h / 2, w / 2), object_class=object_class, gt_boxes=boxes)


def make_frames(spec) -> list:
    rng = np.random.default_rng(spec["seed"])
    frames = []
    for i in range(spec["n"]):
        speed = float(rng.uniform(0, 10))
        poses = rng.normal(size=(spec["t"], 3)) if spec["poses"] else None
        if spec["classes"] is None:
            frames.append(_layer(rng, spec, i, "pedestrian", speed, poses))
        else:
            frames.append(MultiClassFrame([_layer(rng, spec, i, c, speed, poses)
                                           for c in spec["classes"]]))
    return frames


def layers(frame) -> tuple[Frame, ...]:
    return frame.layers if isinstance(frame, MultiClassFrame) else (frame,)


def same(a, b, encoding: str) -> bool:
    """Frame ``a``, read back from a store of ``encoding``, is frame ``b`` as it was written."""
    if type(a) is not type(b) or len(layers(a)) != len(layers(b)):
        return False
    return all(_same_layer(x, y, encoding) for x, y in zip(layers(a), layers(b)))


def _same_layer(a: Frame, b: Frame, encoding: str) -> bool:
    arrays = [(a.probs, stored(b.probs, encoding)), (a.gt_occupancy, b.gt_occupancy)]
    arrays += list(zip(a.gt_objects, b.gt_objects)) + list(zip(a.gt_radii, b.gt_radii))
    arrays += list(zip(a.gt_ids, b.gt_ids))
    b_centres = None if b.centres is None else stored(b.centres, encoding)
    for x, y in ((a.centres, b_centres), (a.ego_poses, b.ego_poses)):
        if (x is None) != (y is None):
            return False
        if x is not None:
            arrays.append((x, y))
    if (a.gt_boxes is None) != (b.gt_boxes is None):
        return False
    if b.gt_boxes is not None:
        arrays += list(zip(a.gt_boxes, b.gt_boxes))
    return (all(np.array_equal(x, y) for x, y in arrays) and a.sequence == b.sequence
            and a.ego_speed == b.ego_speed and a.object_class == b.object_class)


def read_all(path: Path) -> list[Frame]:
    ds = open_dataset(path)
    return [ds[i] for i in range(len(ds))]


def chunk_files(path: Path, name: str) -> list[Path]:
    return sorted(p for p in (path / name / "c").rglob("*") if p.is_file())


@FUZZ
@given(spec=store_specs(), data=st.data())
def test_damaged_chunks_of_any_array_are_errors_naming_it(spec, data):
    frames = make_frames(spec)
    with tempfile.TemporaryDirectory() as tmp:
        path = write_dataset(Path(tmp) / "d.zarr", frames, encoding=spec["encoding"])
        assert all(same(a, b, spec["encoding"]) for a, b in zip(read_all(path), frames))
        arrays = sorted(p.name for p in path.iterdir()
                        if p.is_dir() and chunk_files(path, p.name))
        name = data.draw(st.sampled_from(arrays), label="array")
        chunk = data.draw(st.sampled_from(chunk_files(path, name)), label="chunk")
        kind = data.draw(st.sampled_from(["delete", "flip", "truncate"]), label="damage")
        raw = chunk.read_bytes()
        if kind == "delete":
            chunk.unlink()
        elif kind == "flip":
            at = data.draw(st.integers(0, len(raw) - 1), label="byte")
            mask = data.draw(st.integers(1, 255), label="mask")
            chunk.write_bytes(raw[:at] + bytes([raw[at] ^ mask]) + raw[at + 1:])
        else:
            chunk.write_bytes(raw[:data.draw(st.integers(0, len(raw) - 1), label="length")])
        frame = int(chunk.relative_to(path / name / "c").parts[0])
        event(f"{'several classes' if spec['classes'] else 'one class'}, {spec['encoding']}")
        with pytest.raises(StoreError) as info:
            read_all(path)
        err = info.value
        found = "on opening" if err.frame is None or kind == "delete" else "reading the frame"
        event(f"{kind} a chunk of a {'frame' if name in FRAME_ARRAYS else 'index'} array: "
              f"StoreError naming it, {found}")
        assert str(path) in str(err) and repr(name) in str(err), str(err)
        assert err.array == name
        if name in FRAME_ARRAYS:
            assert err.frame == frame and str(frame) in str(err), str(err)
            if kind != "delete":  # found when read: every other frame still reads right
                ds = open_dataset(path)
                others = [i for i in range(len(ds)) if i != frame]
                assert all(same(ds[i], frames[i], spec["encoding"]) for i in others)


WRONG_VALUES = st.one_of(st.none(), st.booleans(), st.integers(-3, 3), st.floats(-2, 2),
                         st.text(max_size=3), st.lists(st.integers(-1, 3), max_size=3),
                         st.dictionaries(st.text(max_size=2), st.integers(), max_size=2))
FIELDS = ["n_frames", "n_timesteps", "grid", "grid.shape", "grid.resolution", "grid.origin",
          "dt", "sequences", "has_centres", "has_ego_poses", "format", "format_version",
          "complete", "encoding", "object_classes", "box_classes", "exact_threshold",
          "class_axis"]


@FUZZ
@given(spec=store_specs(), field=st.sampled_from(FIELDS), remove=st.booleans(),
       value=WRONG_VALUES)
def test_missing_or_changed_metadata_is_right_or_a_clear_error(spec, field, remove, value):
    # Version 1 has no encoding field; single-class pedestrian stores of versions 1 and 2 have
    # no class fields; only version 4 has the fields of exact values and of the class axis.
    v4 = spec["encoding"] == "logit16x"
    assume(field != "encoding" or spec["encoding"] != "float32" or spec["classes"])
    assume(field not in ("object_classes", "box_classes") or spec["classes"] or v4)
    assume(field not in ("exact_threshold", "class_axis") or v4)
    frames = make_frames(spec)
    event(f"{'several classes' if spec['classes'] else 'one class'}, {spec['encoding']}")
    with tempfile.TemporaryDirectory() as tmp:
        path = write_dataset(Path(tmp) / "d.zarr", frames, encoding=spec["encoding"])
        meta = json.loads((path / "zarr.json").read_text())
        node = meta["attributes"]
        *parents, key = field.split(".")
        for p in parents:
            node = node[p]
        before = node[key]
        if remove:
            node.pop(key)
        else:
            node[key] = value
        (path / "zarr.json").write_text(json.dumps(meta))
        try:
            got = read_all(path)
        except StoreError as err:
            assert str(path) in str(err)
            if remove:  # a missing field is named
                assert err.field == field or field in str(err), str(err)
            named = "the field" if err.field else "an array" if err.array else "the store"
            event(f"metadata {'removed' if remove else 'changed'}: StoreError naming {named}")
            return
        event("metadata changed to a valid value: read back as the store now states")
        # It read: the change left a valid store. The data must be what was written, read
        # with the metadata the store now states.
        assert not remove  # every field is required
        assert len(got) == len(frames)
        for a, b in zip(got, frames):
            for x, y in zip(layers(a), layers(b), strict=True):
                assert np.array_equal(x.probs, stored(y.probs, spec["encoding"]))
                assert np.array_equal(x.gt_occupancy, y.gt_occupancy)
        if field == "dt":
            assert all(f.dt == float(value) for f in got)
        elif field in ("grid.resolution",):
            assert all(f.resolution == float(value) for f in got)
        elif field == "has_centres":
            assert value is False and all(g.centres is None for f in got for g in layers(f))
        elif field == "has_ego_poses":
            assert value is False and all(f.ego_poses is None for f in got)
        elif field == "box_classes":  # boxes dropped: every object reads as a disc
            assert value == [] and all(g.gt_boxes is None for f in got for g in layers(f))
        elif field == "exact_threshold":  # the values read do not depend on it
            assert 0 < value <= 1
        elif field == "grid.origin":
            assert all(list(f.origin) == [float(v) for v in value] for f in got)
        elif field == "sequences":
            assert [f.sequence for f in got] == [value[before.index(g.sequence)]
                                                 for g in frames]
        else:
            assert value == before, (field, value)


STEPS = ["partial-created", "frames-written", "old-moved", "new-moved", "old-trashed", "done"]
HOLDS = {"partial-created": "old", "frames-written": "old", "old-moved": "old",
         "new-moved": "new", "old-trashed": "new", "done": "new"}


class Killed(BaseException):
    """Stands in for SIGKILL: raised at a checkpoint, with the clean-up switched off."""


@settings(max_examples=8, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(specs=st.lists(store_specs(), min_size=2, max_size=2),
       crashes=st.lists(st.one_of(st.none(), st.sampled_from(STEPS)), min_size=1, max_size=4))
def test_crashed_overwrites_leave_the_old_or_the_new_store(monkeypatch, specs, crashes):
    contents = [make_frames(s) for s in specs]
    state = {"step": None}

    def checkpoint(step):
        if step == state["step"]:
            raise Killed(step)

    def dead_abort(self):  # a killed process runs no clean-up; the kernel drops its locks
        self._release()

    with tempfile.TemporaryDirectory() as tmp, monkeypatch.context() as m:
        m.setattr(replace, "_checkpoint", checkpoint)
        m.setattr(replace.Partial, "abort", dead_abort)
        path = Path(tmp) / "d.zarr"
        write_dataset(path, contents[0], {"k": 0}, encoding=specs[0]["encoding"])
        current = 0
        for k, step in enumerate(crashes):
            other = 1 - current
            state["step"] = step
            try:
                write_dataset(path, contents[other], {"k": other}, overwrite=True,
                              encoding=specs[other]["encoding"])
                assert step is None or step == "recovered"
            except Killed:
                assert step is not None
            state["step"] = None
            ds = open_dataset(path)  # puts back an old store left beside the path
            held = ds.metadata["k"]
            want = other if step is None or HOLDS[step] == "new" else current
            assert held == want, (k, step)
            event(f"overwrite {'crashed at ' + step if step else 'finished'}: path holds the "
                  f"{'new' if held == other else 'old'} store")
            assert ds.verify() == len(contents[held])
            assert all(same(ds[i], contents[held][i], specs[held]["encoding"])
                       for i in range(len(ds)))
            current = held
        write_dataset(path, contents[1 - current], {"k": 1 - current}, overwrite=True)
        assert sorted(p.name for p in Path(tmp).iterdir()) == ["d.zarr"]
