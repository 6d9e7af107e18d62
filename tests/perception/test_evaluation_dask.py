"""perception.evaluation on a Dask cluster gives exactly the serial numbers.

The serial run is the reference: the statistics, ``metrics.json`` and ``calibration.json`` of a
run on a local cluster of two worker processes must equal it bit for bit, for any chunk size,
and a failing frame must stop the run naming the frame, with no file written. Clusters are
bound to 127.0.0.1 and shut down by the fixtures.
"""

import json
import sys
import warnings

import numpy as np
import pytest

from perception.calibration import PerceptionCalibrator, region_tiles
from perception.evaluation import collect_statistics, evaluate, summarise
from perception.io import open_dataset, split_by_sequence
from perception.parallel import FrameTaskError, dask_client
from perception.scenes import SimulatorSettings, simulate_dataset

distributed = pytest.importorskip("distributed")
cloudpickle = pytest.importorskip("cloudpickle")

# The failing calibrator below lives in this test module, which workers cannot import.
cloudpickle.register_pickle_by_value(sys.modules[__name__])

N_FRAMES = 14
SMALL = SimulatorSettings(sequence_length=4, grid_shape=(100, 100), origin=(49.5, 49.5))
TILES = region_tiles((-25.0, 25.0, -25.0, 25.0), 5.0, 5.0)
SPLIT = {"validation_fraction": 0.3, "seed": 1}


class FailsOnOneFrame(PerceptionCalibrator):
    """Raises when asked to calibrate the grid of the frame whose t = 0 probabilities sum to
    ``bad_sum`` (a fingerprint of one frame; the calibrator is never told frame indices)."""

    bad_sum = None

    def calibrate_probs(self, probs):
        if self.bad_sum is not None and float(np.asarray(probs)[0].sum()) == self.bad_sum:
            raise ArithmeticError("bad frame")
        return super().calibrate_probs(probs)


def _calibrator(cls=PerceptionCalibrator):
    return cls(TILES, progress=False)


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    path = tmp_path_factory.mktemp("evaluation_dask") / "ds.zarr"
    simulate_dataset(path, N_FRAMES, source="synthetic", seed=5, settings=SMALL)
    return open_dataset(path)


@pytest.fixture(scope="module")
def split(store):
    val, test = split_by_sequence(store.sequences, (SPLIT["validation_fraction"],
                                                    1 - SPLIT["validation_fraction"]),
                                  seed=SPLIT["seed"])
    return val, test


@pytest.fixture(scope="module")
def fitted(store, split):
    cal = _calibrator()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # pooled fallbacks on so little data
        cal.fit(store, split[0])
    return cal


@pytest.fixture(scope="module")
def serial(store, split, fitted):
    # max_pixel_frames=4: only some frames enter the pixel histogram, a choice by position
    # that the distributed run must reproduce.
    return collect_statistics(store, split[1], fitted, max_pixel_frames=4, progress=False)


@pytest.fixture(scope="module")
def client():
    with dask_client(workers=2) as c:
        c.wait_for_workers(2, timeout=60)
        yield c


def _assert_same_statistics(a, b):
    assert a.timesteps == b.timesteps
    assert (a.n_frames, a.pixel_frames) == (b.n_frames, b.pixel_frames)
    for t in a.timesteps:
        for attr in ("values", "counts", "positives"):
            np.testing.assert_array_equal(getattr(a.pixels[t], attr), getattr(b.pixels[t], attr))
    for name in ("presence", "location", "undetected"):
        sa, sb = getattr(a, name), getattr(b, name)
        assert list(sa) == list(sb), name
        for key in sa:
            va = sa[key] if isinstance(sa[key], tuple) else (sa[key],)
            vb = sb[key] if isinstance(sb[key], tuple) else (sb[key],)
            assert len(va) == len(vb)
            for x, y in zip(va, vb):
                assert x.dtype == y.dtype, key
                np.testing.assert_array_equal(x, y, err_msg=str(key))


def test_serial_statistics_are_the_frames_own(store, split, fitted, serial):
    # An independent check that the reference itself is right: the pixel histogram holds the
    # t = 0 cells of exactly the evenly spaced test frames (every ceil(n / 4)-th).
    test = split[1]
    every = int(np.ceil(test.size / 4))
    chosen = test[::every]
    assert serial.pixel_frames == chosen.size and serial.n_frames == test.size
    cells = np.concatenate([store[int(i)].probs[0].ravel() for i in chosen])
    assert serial.pixels[0].counts.sum() == cells.size
    np.testing.assert_array_equal(serial.pixels[0].values, np.unique(cells.astype(np.float64)))


@pytest.mark.parametrize("chunk_size", [1, 7, "all"])
def test_local_cluster_equals_serial_for_any_chunk_size(store, split, fitted, serial, client,
                                                        chunk_size):
    size = len(split[1]) if chunk_size == "all" else chunk_size
    got = collect_statistics(store, split[1], fitted, max_pixel_frames=4, progress=False,
                             client=client, chunk_size=size)
    _assert_same_statistics(got, serial)
    assert summarise(got, fitted) == summarise(serial, fitted)


def test_a_view_and_repeated_frames_index_like_the_store(store, split, fitted, client):
    frames = np.r_[split[1][:3], split[1][:2]]  # a frame listed twice counts twice
    want = collect_statistics(store, frames, fitted, max_pixel_frames=2, progress=False)
    view = store[int(frames.min()):]
    got = collect_statistics(view, frames - frames.min(), fitted, max_pixel_frames=2,
                             progress=False, client=client, chunk_size=2)
    _assert_same_statistics(got, want)


def test_evaluate_writes_identical_files(store, client, tmp_path):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        a = evaluate(store, tmp_path / "serial", calibrator=_calibrator(), **SPLIT,
                     max_pixel_frames=4, progress=False)
        b = evaluate(store, tmp_path / "dask", calibrator=_calibrator(), **SPLIT,
                     max_pixel_frames=4, progress=False, client=client, chunk_size=3)
    for key in ("metrics", "calibration", "report"):
        assert a.files[key].read_bytes() == b.files[key].read_bytes(), key
    assert set(a.files) == set(b.files)
    metrics = json.loads(b.files["metrics"].read_text())
    # Results only: nothing about the run's machines or timing.
    text = json.dumps(metrics).lower()
    for word in ("seconds", "elapsed", "worker", "host", "duration"):
        assert word not in text, word


def test_a_failing_frame_is_named_and_nothing_is_written(store, split, client, tmp_path):
    bad = int(split[1][2])
    sums = [float(store[i].probs[0].sum()) for i in range(N_FRAMES)]
    assert sums.count(sums[bad]) == 1  # the fingerprint singles out one frame
    cal = _calibrator(FailsOnOneFrame)
    cal.bad_sum = sums[bad]
    out = tmp_path / "out"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(FrameTaskError, match=f"frame {bad}: ArithmeticError: bad frame"
                           ) as info:
            evaluate(store, out, calibrator=cal, **SPLIT, progress=False, client=client,
                     chunk_size=2)
    assert info.value.frame == bad
    assert list(out.iterdir()) == []  # no partial output, not even the calibration


def test_a_client_needs_a_store_on_disk(store, fitted, client):
    frames = [store[0], store[1]]
    with pytest.raises(TypeError, match="dataset must be a Dataset"):
        collect_statistics(frames, None, fitted, progress=False, client=client)
    with pytest.raises(ValueError, match="chunk_size must be a positive integer"):
        collect_statistics(store, [0, 1], fitted, progress=False, client=client, chunk_size=0)


def test_merged_histograms_equal_one_histogram_of_all_cells():
    from perception.metrics import BinaryHistogram

    rng = np.random.default_rng(0)
    p = rng.random(600).astype(np.float32).round(2)  # ties
    y = rng.random(600) < p
    whole, merged = BinaryHistogram(), BinaryHistogram()
    whole.add(p, y)
    for part in np.array_split(np.arange(600), 5)[::-1]:  # any order of parts
        h = BinaryHistogram()
        h.add(p[part], y[part])
        merged.merge(h)
    values, inverse = np.unique(p.astype(np.float64), return_inverse=True)
    np.testing.assert_array_equal(merged.values, values)
    np.testing.assert_array_equal(merged.counts, np.bincount(inverse))
    np.testing.assert_array_equal(merged.positives, np.bincount(inverse, weights=y))
    np.testing.assert_array_equal(merged.counts, whole.counts)
    with pytest.raises(TypeError, match="other must be a BinaryHistogram"):
        merged.merge([0.5])
