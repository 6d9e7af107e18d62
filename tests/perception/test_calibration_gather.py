"""The serial fit reduces its cells a chunk of frames at a time, and fits what it fitted on
one histogram of every cell.

The reference is the same serial loop with the chunk larger than the validation set (every
cell kept as one key until the end, as earlier releases did), and, independently of the
histogram code, the number of cells of the frames. A chunk of 2 splits 5 frames
unevenly, so the last partial chunk is covered.
"""

import json
import warnings

import numpy as np
import pytest

import perception.calibration.gather as gather
from perception.calibration import PerceptionCalibrator, region_tiles
from perception.io import open_dataset
from perception.scenes import SimulatorSettings, simulate_dataset

SMALL = {"sequence_length": 4, "grid_shape": (100, 100), "origin": (49.5, 49.5)}
TILES = region_tiles((-25.0, 25.0, -25.0, 25.0), 5.0, 5.0)
VALIDATION = np.arange(1, 6)
DEFAULT_CHUNK = gather.SERIAL_CHUNK


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    path = tmp_path_factory.mktemp("calibration_gather") / "ds.zarr"
    simulate_dataset(path, 7, source="synthetic", seed=5, settings=SimulatorSettings(**SMALL))
    return open_dataset(path)


def _fitted_json(store, chunk, monkeypatch) -> str:
    monkeypatch.setattr(gather, "SERIAL_CHUNK", chunk)
    cal = PerceptionCalibrator(TILES, progress=False)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # pooled fallbacks on so little data
        cal.fit(store, VALIDATION)
    assert cal.pixel_.n_val_ == sum(store[int(i)].probs.size for i in VALIDATION)
    return json.dumps(cal.to_dict(), sort_keys=True)


def test_chunked_serial_fit_equals_one_histogram_of_every_cell(store, monkeypatch):
    whole = _fitted_json(store, 10**9, monkeypatch)
    for chunk in (2, DEFAULT_CHUNK):
        assert _fitted_json(store, chunk, monkeypatch) == whole, chunk
