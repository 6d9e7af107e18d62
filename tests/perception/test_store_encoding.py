"""Store encodings: logit16 precision and size, float32 exactness, version-1 stores, tensors."""

from __future__ import annotations

import json

import numpy as np
import pytest
import zarr

from perception.io import Frame, StoreError, open_dataset, write_dataset, write_model_outputs
from perception.store.encoding import decode, encode, relative_error_bound
from tests.perception.test_io import (
    assert_same_frame,
    assert_within_documented_error,
    make_frame,
)

T, H, W = 3, 12, 16


def _all_probabilities() -> np.ndarray:
    """float32 probabilities over the whole range: tiny, small, near 1/2, near 1, exact ends."""
    small = np.logspace(-44, np.log10(0.5), 20001)
    near_one = 1 - np.logspace(-7, np.log10(0.5), 5001)
    p = np.concatenate([small, near_one, [0.0, 0.5, 1.0]]).astype(np.float32)
    return p[(p >= 0) & (p <= 1)]


def test_logit16_keeps_the_documented_relative_error_over_the_whole_range():
    p = _all_probabilities()
    q = decode(encode(p, "logit16"), "logit16")
    assert q.dtype == np.float32
    assert_within_documented_error(q, p)
    p64, q64 = p.astype(np.float64), q.astype(np.float64)
    # The docstring's table, checked against the float64 originals.
    for lo, hi, pct in [(0.018, 0.982, 0.1), (3.4e-4, 1 - 3.4e-4, 0.2), (1.2e-7, 0.5, 0.4),
                        (1.3e-14, 0.5, 0.8)]:
        m = (p64 >= lo) & (p64 <= hi)
        assert (np.abs(q64 - p64)[m] / p64[m]).max() <= pct / 100, (lo, hi)
    # Nothing flushed to zero (plain float16 of p would lose everything below 6e-8).
    assert np.all(q[p > 0] > 0) and np.all(q[p < 1] < 1)
    for exact in (0.0, 0.5, 1.0):
        assert q[p == exact][0] == exact
    # The bound is not loose: the worst case comes within 5 % of it.
    inner = (p64 > 0) & (p64 < 1)
    ratio = np.abs(q64 - p64)[inner] / (relative_error_bound(p64[inner]) * p64[inner])
    assert 0.95 < ratio.max() <= 1


def test_plain_float16_would_not_meet_the_bound():
    """Why logits: float16 of p itself loses small probabilities (the test can fail)."""
    p = np.array([1e-6, 1e-8], dtype=np.float32)
    q = p.astype(np.float16).astype(np.float32)
    assert np.abs(q[0] - p[0]) / p[0] > 0.01 and q[1] == 0
    r = decode(encode(p, "logit16"), "logit16")
    assert np.all(np.abs(r - p) / p < 0.004)


def test_float32_store_is_version_1_and_reads_back_exactly(tmp_path):
    rng = np.random.default_rng(20)
    frames = [make_frame(rng, f"s{i % 2}") for i in range(4)]
    path = write_dataset(tmp_path / "v1.zarr", frames, encoding="float32")
    attrs = json.loads((path / "zarr.json").read_text())["attributes"]
    # The layout of earlier releases: version 1, no encoding attribute, float32 with lz4.
    assert attrs["format_version"] == 1 and "encoding" not in attrs
    root = zarr.open_group(path, mode="r")
    assert root["probs"].dtype == np.float32 and root["centres"].dtype == np.float32
    assert "lz4" in json.dumps(json.loads((path / "probs" / "zarr.json").read_text()))
    ds = open_dataset(path)
    assert ds.encoding == "float32"
    for a, b in zip(ds, frames):
        assert_same_frame(a, b, exact=True)


def test_a_logit16_store_is_version_2_within_the_documented_error(tmp_path):
    rng = np.random.default_rng(21)
    frames = [make_frame(rng, f"s{i % 2}") for i in range(4)]
    frames[0].probs[0, 0, :4] = [0.0, 1.0, 0.5, 1e-30]  # exact ends and a tiny value
    path = write_dataset(tmp_path / "v2.zarr", frames, encoding="logit16")
    ds = open_dataset(path)
    assert ds.encoding == "logit16"
    assert ds.metadata["format_version"] == 2 and ds.metadata["encoding"] == "logit16"
    root = zarr.open_group(path, mode="r")
    assert root["probs"].dtype == np.float16
    for a, b in zip(ds, frames):
        assert_same_frame(a, b)
        np.testing.assert_array_equal(a.probs, decode(encode(b.probs, "logit16"), "logit16"))
    np.testing.assert_array_equal(ds[0].probs[0, 0, :3], [0.0, 1.0, 0.5])
    assert ds[0].probs[0, 0, 3] > 0


def test_default_store_is_version_4_logit16x_exact_above_its_threshold(tmp_path):
    from perception.store.encoding import EXACT_THRESHOLD

    rng = np.random.default_rng(26)
    frames = [make_frame(rng, f"s{i % 2}") for i in range(3)]
    path = write_dataset(tmp_path / "v4.zarr", frames)
    ds = open_dataset(path)
    assert ds.encoding == "logit16x" and ds.metadata["format_version"] == 4
    assert ds.exact_threshold == EXACT_THRESHOLD
    for a, b in zip(ds, frames):
        high = b.probs >= np.float32(EXACT_THRESHOLD)
        assert high.any() and (~high).any()
        np.testing.assert_array_equal(a.probs[high], b.probs[high])  # bit for bit
        low = ~high & (b.probs > 0)
        err = np.abs(a.probs[low].astype(np.float64) / b.probs[low] - 1)
        assert np.all(err <= relative_error_bound(b.probs[low]))


def test_a_version_1_store_with_an_encoding_key_in_its_metadata_still_reads(tmp_path):
    """Version 1 left 'encoding' to user metadata: it must not change how the store reads."""
    rng = np.random.default_rng(22)
    frames = [make_frame(rng, "a"), make_frame(rng, "b")]
    path = write_dataset(tmp_path / "v1.zarr", frames, encoding="float32")
    zarr.open_group(path, mode="r+").attrs["encoding"] = "my model's own"
    ds = open_dataset(path)
    assert ds.encoding == "float32" and ds.metadata["encoding"] == "my model's own"
    assert_same_frame(ds[1], frames[1], exact=True)


def test_a_version_1_store_converts_to_the_compact_encoding(tmp_path):
    rng = np.random.default_rng(23)
    frames = [make_frame(rng, f"s{i}") for i in range(3)]
    old = open_dataset(write_dataset(tmp_path / "old.zarr", frames, encoding="float32"))
    new = open_dataset(write_dataset(tmp_path / "new.zarr", old))
    assert (old.encoding, new.encoding) == ("float32", "logit16x")  # the default
    for a, b in zip(new, frames):
        assert_same_frame(a, b)


def _set_attr(path, key, value=None, remove=False):
    meta = json.loads((path / "zarr.json").read_text())
    if remove:
        meta["attributes"].pop(key)
    else:
        meta["attributes"][key] = value
    (path / "zarr.json").write_text(json.dumps(meta))


@pytest.mark.parametrize("edit, field, message", [
    (lambda p: _set_attr(p, "format_version", 5), "format_version", "upgrade"),
    (lambda p: _set_attr(p, "format_version", 0), "format_version", "versions 1, 2, 3 and 4"),
    (lambda p: _set_attr(p, "encoding", remove=True), "encoding", "'encoding' is missing"),
    (lambda p: _set_attr(p, "encoding", "float32"), "encoding", "must be 'logit16'"),
    (lambda p: _set_attr(p, "encoding", 16), "encoding", "must be 'logit16'"),
])
def test_unknown_versions_and_encodings_are_clear_errors(tmp_path, edit, field, message):
    rng = np.random.default_rng(24)
    path = write_dataset(tmp_path / "d.zarr", [make_frame(rng, "a"), make_frame(rng, "b")],
                         encoding="logit16")
    edit(path)
    with pytest.raises(StoreError, match=message) as info:
        open_dataset(path)
    assert info.value.field == field and str(path) in str(info.value)


def test_a_version_2_store_relabelled_version_1_is_an_error_naming_the_array(tmp_path):
    rng = np.random.default_rng(25)
    path = write_dataset(tmp_path / "d.zarr", [make_frame(rng, "a"), make_frame(rng, "b")],
                         encoding="logit16")
    _set_attr(path, "format_version", 1)  # would read float16 logits as float32 probabilities
    with pytest.raises(StoreError, match="dtype float16, expected float32") as info:
        open_dataset(path)
    assert info.value.array == "probs"


@pytest.mark.parametrize("value, exc", [(None, TypeError), (32, TypeError),
                                        ("float16", ValueError), ("LOGIT16", ValueError)])
def test_a_wrong_encoding_argument_is_refused_naming_it(tmp_path, value, exc):
    rng = np.random.default_rng(26)
    with pytest.raises(exc, match="encoding"):
        write_dataset(tmp_path / "d.zarr", [make_frame(rng, "a")], encoding=value)
    probs = np.zeros((1, 1, 4, 4), dtype=np.float32)
    with pytest.raises(exc, match="encoding"):
        write_model_outputs(tmp_path / "m.zarr", probs, probs > 0, [[np.zeros((0, 2))]], ["a"],
                            [1.0], origin=(1.5, 1.5), encoding=value)
    assert not (tmp_path / "d.zarr").exists() and not (tmp_path / "m.zarr").exists()


def test_encoding_is_reserved_in_user_metadata(tmp_path):
    rng = np.random.default_rng(27)
    with pytest.raises(ValueError, match="reserved keys.*encoding"):
        write_dataset(tmp_path / "d.zarr", [make_frame(rng, "a")], {"encoding": "x"})


def test_default_store_is_at_least_2_5_times_smaller_on_model_like_frames(tmp_path):
    """Noisy background of 1e-6..1e-3 with objects, as a segmentation network outputs."""
    from perception.scenes import simulate_frames

    frames = list(simulate_frames(2, "synthetic", seed=1))
    sizes = {}
    for enc in ("float32", "logit16"):
        path = write_dataset(tmp_path / f"{enc}.zarr", frames, encoding=enc)
        sizes[enc] = sum(f.stat().st_size for f in path.rglob("*") if f.is_file())
    assert sizes["float32"] / sizes["logit16"] >= 2.5, sizes


# ---- torch tensors --------------------------------------------------------------------------
@pytest.mark.parametrize("dtype_name", ["float32", "float64", "float16", "bfloat16"])
def test_frame_accepts_torch_tensors_with_grad_of_any_float_dtype(dtype_name):
    torch = pytest.importorskip("torch")
    dtype = getattr(torch, dtype_name)
    rng = np.random.default_rng(30)
    base = rng.random((T, H, W))
    probs = torch.tensor(base, dtype=dtype, requires_grad=True)
    centres = torch.tensor(base[::-1].copy(), dtype=dtype)
    # The values the tensor holds, widened independently of the library.
    want = probs.detach().to(torch.float64).numpy().astype(np.float32)
    f = Frame(probs=probs * 1.0, gt_occupancy=torch.tensor(base < 0.1),
              gt_objects=[np.zeros((0, 2))] * T, sequence="s", ego_speed=1.0,
              centres=centres, origin=(5.5, 7.5))
    assert isinstance(f.probs, np.ndarray) and f.probs.dtype == np.float32
    np.testing.assert_array_equal(f.probs, want)
    np.testing.assert_array_equal(
        f.centres, centres.to(torch.float64).numpy().astype(np.float32))
    np.testing.assert_array_equal(f.gt_occupancy, base < 0.1)


def test_frame_names_a_tensor_that_is_not_probabilities():
    torch = pytest.importorskip("torch")
    bad = torch.full((T, H, W), 1.5)
    with pytest.raises(ValueError, match="probs"):
        Frame(probs=bad, gt_occupancy=np.zeros((T, H, W), bool),
              gt_objects=[np.zeros((0, 2))] * T, sequence="s", ego_speed=1.0)
    with pytest.raises(TypeError, match="centres"):
        Frame(probs=np.zeros((T, H, W)), gt_occupancy=np.zeros((T, H, W), bool),
              gt_objects=[np.zeros((0, 2))] * T, sequence="s", ego_speed=1.0,
              centres=torch.zeros((T, H, W), dtype=torch.complex64))


@pytest.mark.parametrize("dtype_name", ["float32", "bfloat16"])
def test_write_model_outputs_accepts_torch_tensors(tmp_path, dtype_name):
    torch = pytest.importorskip("torch")
    dtype = getattr(torch, dtype_name)
    rng = np.random.default_rng(31)
    n = 3
    base = rng.random((n, T, H, W)) ** 3
    probs = torch.tensor(base, dtype=dtype, requires_grad=True)
    occ = torch.tensor(base > 0.5)
    want = probs.detach().to(torch.float64).numpy().astype(np.float32)
    objects = [[np.zeros((0, 2))] * T for _ in range(n)]
    for enc in ("float32", "logit16"):
        path = write_model_outputs(tmp_path / f"{enc}.zarr", probs * 1.0, occ, objects,
                                   ["a", "a", "b"], torch.tensor([1.0, 2.0, 3.0]),
                                   centres=probs.flip(0), origin=(5.5, 7.5), encoding=enc)
        ds = open_dataset(path)
        for i in range(n):
            check = np.testing.assert_array_equal if enc == "float32" \
                else assert_within_documented_error
            check(ds[i].probs, want[i])
            check(ds[i].centres, want[n - 1 - i])
            np.testing.assert_array_equal(ds[i].gt_occupancy, base[i] > 0.5)
        np.testing.assert_array_equal(ds.ego_speeds, [1.0, 2.0, 3.0])
