"""The calibrator fit on a Dask cluster gives exactly the serial fit.

The serial fit is the reference (itself checked against the frames: the cells it counted and
the radius it learned). A fit whose statistics are gathered on local clusters of one and two
worker processes must write the same JSON, byte for byte, for chunk sizes 1, 7 and "all"; the
roq-cal samples and a multi-class calibrator (vehicle boxes included) likewise; a frame that
fails stops the fit naming the frame. Clusters are bound to 127.0.0.1 and shut down by the
fixtures; one two-worker cluster serves the module.
"""

import json
import shutil
import warnings

import numpy as np
import pytest

from perception.calibration import MultiClassCalibrator, PerceptionCalibrator, region_tiles
from perception.calibration.families import default_families
from perception.calibration.pixel import PixelCounts
from perception.calibration.roq_samples import collect_region_samples
from perception.io import open_dataset
from perception.parallel import FrameTaskError, dask_client
from perception.scenes import SimulatorSettings, simulate_dataset
from perception.scenes.settings import VehicleSettings

distributed = pytest.importorskip("distributed")

N_FRAMES = 14
SMALL = {"sequence_length": 4, "grid_shape": (100, 100), "origin": (49.5, 49.5)}
TILES = region_tiles((-25.0, 25.0, -25.0, 25.0), 5.0, 5.0)
VALIDATION = np.arange(1, 12)  # not starting at 0: positions, not a prefix of the store


def _fit(cal, *args, **kwargs):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # pooled fallbacks on so little data
        return cal.fit(*args, **kwargs)


def _json(cal) -> str:
    return json.dumps(cal.to_dict(), sort_keys=True)


def _calibrator(**settings):
    return PerceptionCalibrator(TILES, progress=False, **settings)


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    path = tmp_path_factory.mktemp("calibration_dask") / "ds.zarr"
    simulate_dataset(path, N_FRAMES, source="synthetic", seed=5,
                     settings=SimulatorSettings(**SMALL))
    return open_dataset(path)


@pytest.fixture(scope="module")
def mixed(tmp_path_factory):
    path = tmp_path_factory.mktemp("calibration_dask_mixed") / "mixed.zarr"
    simulate_dataset(path, 8, source="synthetic", seed=3,
                     settings=SimulatorSettings(vehicles=VehicleSettings(), **SMALL))
    return open_dataset(path)


@pytest.fixture(scope="module")
def serial(store):
    return _fit(_calibrator(roq=True), store, VALIDATION)


@pytest.fixture(scope="module")
def client():
    with dask_client(workers=2) as c:
        c.wait_for_workers(2, timeout=60)
        yield c


def test_the_serial_reference_counts_the_validation_frames(store, serial):
    # Independent of the fit's code: every cell of every validation frame was counted once,
    # and the learned footprint is the mean ground-truth radius of those frames.
    frames = [store[int(i)] for i in VALIDATION]
    assert serial.pixel_.n_val_ == sum(f.probs.size for f in frames)
    assert serial.fit_summary_["n_frames"] == VALIDATION.size
    radii = np.concatenate([np.ravel(r) for f in frames for r in f.gt_radii])
    assert serial.footprint_radius_ == pytest.approx(radii.mean(), rel=1e-12)
    assert serial.roq_ is not None


@pytest.mark.parametrize("chunk_size", [1, 7, "all"])
def test_two_workers_fit_exactly_the_serial_maps(store, serial, client, chunk_size):
    size = VALIDATION.size if chunk_size == "all" else chunk_size
    got = _fit(_calibrator(roq=True), store, VALIDATION, client=client, chunk_size=size)
    assert _json(got) == _json(serial)


def test_one_worker_and_the_default_chunks_fit_the_serial_maps(store, serial):
    with dask_client(workers=1) as one:
        one.wait_for_workers(1, timeout=60)
        got = _fit(_calibrator(roq=True), store, VALIDATION, client=one)
    assert _json(got) == _json(serial)


def test_a_view_with_repeated_frames_fits_like_the_store(store, client):
    frames = np.array([9, 3, 4, 3, 11, 6])  # out of order, frame 3 counted twice
    want = _fit(_calibrator(), store, frames)
    got = _fit(_calibrator(), store[2:], frames - 2, client=client, chunk_size=4)
    assert _json(got) == _json(want)
    assert want.pixel_.n_val_ == frames.size * store[0].probs.size


def test_region_samples_gathered_on_the_cluster_are_the_serial_ones(store, serial, client):
    families = default_families(store[0].grid().extent, serial.n_timesteps_)
    frames = np.array([12, 0, 5, 13])  # drives numbered in order of appearance
    want = collect_region_samples(serial, store, frames, families, pwcal=True)
    got = collect_region_samples(serial, store, frames, families, pwcal=True, client=client,
                                 chunk_size=3)
    assert (got.n_frames, got.n_timesteps) == (want.n_frames, want.n_timesteps)
    assert list(got.keys()) == list(want.keys())
    for key in want.keys():
        assert list(got.entries[key]) == list(want.entries[key])
        for name, values in want.entries[key].items():
            assert got.entries[key][name].dtype == values.dtype, (key, name)
            np.testing.assert_array_equal(got.entries[key][name], values, err_msg=str(key))
    assert sorted(set(want.get("tiles", 0, "frame"))) == sorted(frames)


def test_several_classes_with_boxes_fit_exactly_the_serial_maps(mixed, client):
    def calibrator():
        return MultiClassCalibrator(["pedestrian", "vehicle"], undetected_regions=TILES,
                                    progress=False)

    want = _fit(calibrator(), mixed)
    got = _fit(calibrator(), mixed, client=client, chunk_size=3)
    assert want.for_class("vehicle").extent_ is not None  # box extents are fitted
    assert json.dumps(got.to_dict(), sort_keys=True) == json.dumps(want.to_dict(),
                                                                   sort_keys=True)


def test_validate_command_fits_on_the_scheduler_what_it_fits_serially(store, client, tmp_path,
                                                                      capsys):
    from calperun_plan import cli

    common = ["validate", "--dataset", str(store.path), "--methods", "obj-cal", "--budgets",
              "0.1", "--no-progress"]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # pooled fallbacks on so little data
        assert cli.main([*common, "--out", str(tmp_path / "serial")]) == 0
        assert cli.main([*common, "--out", str(tmp_path / "cluster"), "--scheduler",
                         client.scheduler.address]) == 0
    capsys.readouterr()
    for name in ("calibration.json", "validation.json"):
        serial = (tmp_path / "serial" / name).read_bytes()
        assert (tmp_path / "cluster" / name).read_bytes() == serial, name
    fitted = PerceptionCalibrator.load(tmp_path / "cluster" / "calibration.json")
    assert fitted.fit_summary_["n_frames"] > 0


def test_a_failing_frame_is_named(store, client, tmp_path):
    path = tmp_path / "damaged.zarr"
    shutil.copytree(store.path, path)
    bad = 6
    chunk = path / "probs" / "c" / str(bad) / "0" / "0" / "0"
    data = bytearray(chunk.read_bytes())
    data[len(data) // 2] ^= 0xFF  # fails its checksum when the frame is read
    chunk.write_bytes(bytes(data))
    damaged = open_dataset(path)
    with pytest.raises(FrameTaskError, match=f"frame {bad}: StoreError") as info:
        _fit(_calibrator(), damaged, VALIDATION, client=client, chunk_size=2)
    assert info.value.frame == bad


def test_a_client_needs_a_store_and_a_positive_chunk_size(store, client):
    frames = [store[0], store[1], store[2]]
    with pytest.raises(TypeError, match="dataset must be a Dataset"):
        _fit(_calibrator(), frames, client=client)
    with pytest.raises(ValueError, match="chunk_size"):
        _fit(_calibrator(), store, [0, 1], client=client, chunk_size=0)


def test_merged_pixel_counts_equal_counts_of_all_cells():
    rng = np.random.default_rng(1)
    p = rng.random(500).astype(np.float32).round(2)  # ties across parts
    y = rng.random(500) < p
    merged = PixelCounts()
    for part in np.array_split(np.arange(500), 4)[::-1]:  # any order of parts
        c = PixelCounts()
        c.add(p[part], y[part])
        merged.merge(c.compact())
    merged.merge(PixelCounts())  # an empty one adds nothing
    values, inverse = np.unique(p.astype(np.float64), return_inverse=True)
    np.testing.assert_array_equal(merged.values, values)
    np.testing.assert_array_equal(merged.counts, np.bincount(inverse))
    np.testing.assert_array_equal(merged.positives, np.bincount(inverse, weights=y))
    with pytest.raises(TypeError, match="other must be a PixelCounts"):
        merged.merge(np.ones(3))
