"""The logit16x encoding (format version 4): exact cells, layout, checks, detections, size."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import zarr

from perception.io import (
    MultiClassFrame,
    StoreError,
    open_dataset,
    write_dataset,
    write_model_outputs,
)
from perception.store.encoding import (
    EXACT_THRESHOLD,
    PLACEHOLDER,
    consistent,
    decode,
    encode,
    relative_error_bound,
)
from tests.perception.legacy_stores import LEGACY, legacy_frames
from tests.perception.test_io import assert_within_documented_error, make_frame

TAU = EXACT_THRESHOLD


def _frames(n=4, seed=40):
    rng = np.random.default_rng(seed)
    return [make_frame(rng, f"s{i % 2}") for i in range(n)]


def _attrs(path):
    return json.loads((path / "zarr.json").read_text())["attributes"]


def _set_attr(path, key, value):
    meta = json.loads((path / "zarr.json").read_text())
    meta["attributes"][key] = value
    (path / "zarr.json").write_text(json.dumps(meta))


def test_cells_at_or_above_the_threshold_come_back_bit_for_bit(tmp_path):
    frames = _frames()
    frames[0].probs[0, 0, :5] = [0.0, 1.0, TAU, np.nextafter(np.float32(TAU), 0), 1e-30]
    ds = open_dataset(write_dataset(tmp_path / "x.zarr", frames, encoding="logit16x"))
    assert ds.encoding == "logit16x" and ds.exact_threshold == TAU
    assert (frames[0].probs < np.float32(TAU)).mean() > 0.1  # probabilities u**4: both kinds
    for a, b in zip(ds, frames):
        for got, want in ((a.probs, b.probs), (a.centres, b.centres)):
            high = want >= np.float32(TAU)
            assert high.any()
            np.testing.assert_array_equal(got[high], want[high])
            # Below: the logit16 value, within its documented bound (and not exact in general).
            np.testing.assert_array_equal(got[~high], decode(encode(want, "logit16"),
                                                             "logit16")[~high])
            assert_within_documented_error(got, want)
    row = ds[0].probs[0, 0, :5]
    assert row[0] == 0.0 and row[1] == 1.0 and row[2] == np.float32(TAU)
    assert 0 < row[4] < 1e-29  # nothing flushed to zero


def test_version_4_layout_and_attributes(tmp_path):
    path = write_dataset(tmp_path / "x.zarr", _frames(), {"k": 1}, encoding="logit16x")
    attrs = _attrs(path)
    assert attrs["format_version"] == 4 and attrs["encoding"] == "logit16x"
    assert attrs["exact_threshold"] == TAU and attrs["class_axis"] is False
    assert attrs["object_classes"] == ["pedestrian"] and attrs["box_classes"] == []
    root = zarr.open_group(path, mode="r")
    assert root["probs"].dtype == np.float16 and root["probs_exact"].dtype == np.float32
    assert root["centres_exact"].shape == root["centres"].shape == (4, 3, 12, 16)
    assert root["probs_exact"].chunks == (1, 3, 12, 16)
    # What is on disk: placeholder logits where an exact value is kept, zeros elsewhere.
    p = np.stack([f.probs for f in _frames()])
    logits, exact = root["probs"][...], root["probs_exact"][...]
    high = p >= np.float32(TAU)
    assert np.all(logits[high] == PLACEHOLDER) and np.all(exact[~high] == 0)
    np.testing.assert_array_equal(exact[high], p[high])
    assert "zstd" in json.dumps(json.loads((path / "probs_exact" / "zarr.json").read_text()))
    assert open_dataset(path).metadata["k"] == 1


def test_a_threshold_of_the_writer_is_recorded_and_kept(tmp_path):
    frames = _frames(2)
    ds = open_dataset(write_dataset(tmp_path / "x.zarr", frames, encoding="logit16x",
                                    exact_threshold=0.3))
    assert ds.exact_threshold == 0.3 and _attrs(ds.path)["exact_threshold"] == 0.3
    for a, b in zip(ds, frames):
        high = b.probs >= np.float32(0.3)
        np.testing.assert_array_equal(a.probs[high], b.probs[high])
        mid = (b.probs >= np.float32(TAU)) & ~high  # exact by default, not with 0.3
        assert np.any(a.probs[mid] != b.probs[mid])
        assert_within_documented_error(a.probs, b.probs)


def test_several_classes_with_exact_values_are_version_4_with_a_class_axis(tmp_path):
    frames = []
    for f in _frames(3):
        car = make_frame(np.random.default_rng(len(frames)), f.sequence)
        car.object_class, car.ego_speed, car.ego_poses = "vehicle", f.ego_speed, f.ego_poses
        frames.append(MultiClassFrame([f, car]))
    path = write_dataset(tmp_path / "m.zarr", frames, encoding="logit16x")
    attrs = _attrs(path)
    assert attrs["format_version"] == 4 and attrs["class_axis"] is True
    assert zarr.open_group(path, mode="r")["probs_exact"].shape == (3, 2, 3, 12, 16)
    ds = open_dataset(path)
    assert ds.classes == ("pedestrian", "vehicle") and ds.object_class is None
    for i, f in enumerate(frames):
        for name in ds.classes:
            got, want = ds.for_class(name)[i], f.for_class(name)
            np.testing.assert_array_equal(got.probs, decode(encode(want.probs, "logit16x"),
                                                            "logit16x"))
            high = want.centres >= np.float32(TAU)
            np.testing.assert_array_equal(got.centres[high], want.centres[high])
        assert isinstance(ds[i], MultiClassFrame)


def test_write_model_outputs_takes_the_encoding(tmp_path):
    probs = np.random.default_rng(41).random((2, 1, 4, 4)).astype(np.float32) ** 3
    path = write_model_outputs(tmp_path / "m.zarr", probs, probs > 0.5, [[np.ones((1, 2))]] * 2,
                               ["a", "b"], [1.0, 2.0], origin=(1.5, 1.5), encoding="logit16x")
    ds = open_dataset(path)
    assert ds.encoding == "logit16x"
    high = probs[1] >= np.float32(TAU)
    np.testing.assert_array_equal(ds[1].probs[high], probs[1][high])
    args = (probs, probs > 0.5, [[np.ones((1, 2))]] * 2, ["a", "b"], [1.0, 2.0])
    ds = open_dataset(write_model_outputs(tmp_path / "t.zarr", *args, origin=(1.5, 1.5),
                                          encoding="logit16x", exact_threshold=0.25))
    assert ds.exact_threshold == 0.25
    with pytest.raises(ValueError, match="exact_threshold"):
        write_model_outputs(tmp_path / "bad.zarr", *args, origin=(1.5, 1.5),
                            encoding="logit16x", exact_threshold=2.0)
    assert not (tmp_path / "bad.zarr").exists()


def test_older_versions_read_as_before():
    for encoding, version in (("float32", 1), ("logit16", 2)):
        ds = open_dataset(LEGACY[encoding])
        assert ds.metadata["format_version"] == version and ds.exact_threshold is None
        want = legacy_frames()
        for a, b in zip(ds, want):
            np.testing.assert_array_equal(a.probs, decode(encode(b.probs, encoding), encoding))


def test_old_stores_convert_to_logit16x_by_rewriting(tmp_path):
    old = open_dataset(LEGACY["float32"])
    new = open_dataset(write_dataset(tmp_path / "new.zarr", old, encoding="logit16x"))
    assert new.metadata["format_version"] == 4
    for a, b in zip(new, legacy_frames()):
        high = b.probs >= np.float32(TAU)
        np.testing.assert_array_equal(a.probs[high], b.probs[high])
        assert_within_documented_error(a.probs, b.probs)


@pytest.mark.parametrize("value, exc", [("0.1", TypeError), (None, None), (0.0, ValueError),
                                        (-0.1, ValueError), (1.5, ValueError),
                                        (float("nan"), ValueError), (True, TypeError)])
def test_a_wrong_threshold_is_refused_naming_it(tmp_path, value, exc):
    frames = _frames(1)
    if exc is None:  # None: the default threshold
        ds = open_dataset(write_dataset(tmp_path / "ok.zarr", frames, encoding="logit16x",
                                        exact_threshold=value))
        assert ds.exact_threshold == TAU
        return
    with pytest.raises(exc, match="exact_threshold"):
        write_dataset(tmp_path / "d.zarr", frames, encoding="logit16x", exact_threshold=value)
    assert not (tmp_path / "d.zarr").exists()


@pytest.mark.parametrize("encoding", ["logit16", "float32"])
def test_a_threshold_for_an_encoding_without_exact_values_is_refused(tmp_path, encoding):
    with pytest.raises(ValueError, match="exact_threshold.*keeps no exact values"):
        write_dataset(tmp_path / "d.zarr", _frames(1), encoding=encoding, exact_threshold=0.1)
    with pytest.raises(ValueError, match="exact_threshold"):
        relative_error_bound([0.5], encoding, 0.1)


@pytest.mark.parametrize("key", ["exact_threshold", "class_axis"])
def test_the_new_attributes_are_reserved(tmp_path, key):
    with pytest.raises(ValueError, match=f"reserved keys.*{key}"):
        write_dataset(tmp_path / "d.zarr", _frames(1), {key: 1})


@pytest.mark.parametrize("key, value, message", [
    ("exact_threshold", 0, "'exact_threshold' must be a number in \\(0, 1\\]"),
    ("exact_threshold", "0.002", "'exact_threshold' must be"),
    ("class_axis", 1, "'class_axis' must be true or false"),
    ("encoding", "logit16", "'encoding' must be 'logit16x'"),
    ("format_version", 3, "'encoding' must be 'logit16' or 'float32'"),
    ("format_version", 2, "'encoding' must be 'logit16'"),
])
def test_wrong_version_4_metadata_is_an_error_naming_the_field(tmp_path, key, value, message):
    path = write_dataset(tmp_path / "d.zarr", _frames(2), encoding="logit16x")
    _set_attr(path, key, value)
    with pytest.raises(StoreError, match=message) as info:
        open_dataset(path)
    assert str(path) in str(info.value)


def test_a_missing_class_axis_attribute_is_named(tmp_path):
    path = write_dataset(tmp_path / "d.zarr", _frames(2), encoding="logit16x")
    meta = json.loads((path / "zarr.json").read_text())
    meta["attributes"].pop("class_axis")
    (path / "zarr.json").write_text(json.dumps(meta))
    with pytest.raises(StoreError, match="'class_axis' is missing") as info:
        open_dataset(path)
    assert info.value.field == "class_axis"


def _chunk(path, name, frame):
    return path / name / "c" / str(frame) / "0" / "0" / "0"


@pytest.mark.parametrize("name", ["probs_exact", "centres_exact"])
@pytest.mark.parametrize("damage", ["delete", "flip"])
def test_damage_to_the_exact_arrays_is_an_error_naming_them(tmp_path, name, damage):
    frames = _frames()
    path = write_dataset(tmp_path / "d.zarr", frames, encoding="logit16x")
    chunk = _chunk(path, name, 2)
    if damage == "delete":
        chunk.unlink()
        with pytest.raises(StoreError, match=f"'{name}' is missing the chunks of 1 frame"):
            open_dataset(path)
        return
    data = bytearray(chunk.read_bytes())
    data[len(data) // 2] ^= 0xFF
    chunk.write_bytes(bytes(data))
    ds = open_dataset(path)
    ds[1]  # the other frames still read
    with pytest.raises(StoreError, match=f"'{name}', frame 2") as info:
        ds[2]
    assert info.value.array == name and info.value.frame == 2


@pytest.mark.parametrize("name", ["probs_exact", "probs", "centres_exact", "centres"])
def test_a_chunk_of_another_frame_passes_its_checksum_but_not_the_agreement(tmp_path, name):
    """A chunk copied from frame 0 into frame 2 is a valid chunk: only the check of the
    exact values against the logits catches it."""
    frames = _frames()
    path = write_dataset(tmp_path / "d.zarr", frames, encoding="logit16x")
    shutil.copyfile(_chunk(path, name, 0), _chunk(path, name, 2))
    ds = open_dataset(path)
    with pytest.raises(StoreError, match="disagree") as info:
        ds[2]
    err = info.value
    exact = name if name.endswith("_exact") else f"{name}_exact"
    assert err.frame == 2 and err.array == exact and str(path) in str(err)
    assert repr(exact) in str(err) and "frame 2" in str(err)


def test_the_agreement_check_names_each_inconsistency():
    p = np.array([0.5, 0.1, 1e-4, TAU, 1.0], dtype=np.float32)
    logits, exact = encode(p, "logit16x")
    assert consistent(logits, exact, TAU) is None
    bad = exact.copy()
    bad[1] = TAU / 2  # below the threshold
    assert "outside 0 and" in consistent(logits, bad, TAU)
    wrong = logits.copy()
    wrong[0] = 0.0  # an exact cell without the placeholder
    assert "not the placeholder" in consistent(wrong, exact, TAU)
    lost = exact.copy()
    lost[0] = 0  # the exact value lost: the placeholder decodes to 1
    assert "without an exact value" in consistent(logits, lost, TAU)
    # A cell just below the threshold, read back a little above it, is no inconsistency.
    just = np.array([np.nextafter(np.float32(TAU), 0)], dtype=np.float32)
    assert consistent(*encode(just, "logit16x"), TAU) is None


def test_the_bound_is_zero_from_the_threshold_on():
    p = np.array([1e-6, TAU / 2, TAU, 0.5, 1.0])
    got = relative_error_bound(p, "logit16x")
    np.testing.assert_array_equal(got[2:], 0.0)
    np.testing.assert_array_equal(got[:2], relative_error_bound(p[:2]))
    np.testing.assert_array_equal(relative_error_bound(p, "float32"), 0.0)


# ---- what it is for: detections as with float32 storage --------------------------------------
@pytest.fixture(scope="module")
def simulated(tmp_path_factory):
    from perception.scenes import SimulatorSettings, simulate_frames
    from perception.scenes.eth_ucy import packaged_data_dir

    frames = list(simulate_frames(4, "eth-ucy", 3, SimulatorSettings(sequence_length=4),
                                  packaged_data_dir()))
    tmp = tmp_path_factory.mktemp("simulated")
    stores = {enc: open_dataset(write_dataset(tmp / f"{enc}.zarr", frames, encoding=enc))
              for enc in ("float32", "logit16", "logit16x")}
    return frames, stores


def _detections(frame):
    from perception.detect import detect_timesteps

    return detect_timesteps(frame.grid(), frame.centres)


def _same_geometry(xs, ys) -> bool:
    return len(xs) == len(ys) and all(
        np.array_equal(u.mean, v.mean) and np.array_equal(u.cov, v.cov)
        and np.array_equal(u.mask, v.mask) for u, v in zip(xs, ys))


def test_detections_are_those_of_float32_storage(simulated):
    frames, stores = simulated
    n_detections = 0
    for i, original in enumerate(frames):
        ref, got = stores["float32"][i], stores["logit16x"][i]
        np.testing.assert_array_equal(ref.probs, original.probs)
        for t, (xs, ys) in enumerate(zip(_detections(ref), _detections(got))):
            assert _same_geometry(xs, ys), (i, t)
            for u, v in zip(xs, ys):
                # The presence sums its mask: the cells below the threshold carry at most
                # their documented error (an independent bound from the float32 values).
                p = ref.probs[t][u.mask].astype(np.float64)
                slack = (p * relative_error_bound(p.astype(np.float32), "logit16x")).sum()
                assert abs(u.presence - v.presence) * 5.0 <= slack * (1 + 1e-9) + 1e-12
                n_detections += 1
    assert n_detections > 20


def test_logit16_alone_moves_some_detections(simulated):
    """The comparison above can fail: the float16 logits alone do move detections."""
    frames, stores = simulated
    moved = sum(not _same_geometry(xs, ys)
                for i in range(len(frames))
                for xs, ys in zip(_detections(stores["float32"][i]),
                                  _detections(stores["logit16"][i])))
    assert moved > 0


def test_logit16x_costs_about_its_exact_values_over_logit16(simulated):
    """The zeros of the exact arrays are nearly free: beyond logit16 a store pays at most
    4.5 bytes per exact cell (4 of float32), and it stays well below float32. (The 2.5x of
    the benchmark's 60 and 200 frames is a measurement, ``benchmarks/store_size.py``; a few
    busy frames, as here, come to about 2.45x.)"""
    frames, stores = simulated
    size = {enc: sum(f.stat().st_size for f in ds.path.rglob("*") if f.is_file())
            for enc, ds in stores.items()}
    n_exact = sum(int((x >= np.float32(TAU)).sum()) for f in frames
                  for x in (f.probs, f.centres))
    assert 0 < size["logit16x"] - size["logit16"] <= 4.5 * n_exact, (size, n_exact)
    assert size["float32"] / size["logit16x"] >= 2.3, size
