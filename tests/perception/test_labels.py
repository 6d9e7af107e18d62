"""label_timestep and touched_objects against the dense reference they replaced.

The reference below is the previous implementation, written on full H×W and M×H×W masks (every
occupied cell's owner on the grid, ``np.isin`` over the grid, region masks intersected whole).
The sparse implementation must give exactly the same labels on grids with and without
detections, objects and regions.
"""

import numpy as np
import pytest
from scipy.stats import norm
from shapely.geometry import box

from perception.calibration.labels import (
    axis_frame,
    axis_sds,
    label_timestep,
    touched_objects,
)
from perception.detect import detect_objects
from perception.grid import BEVGrid
from perception.occupancy import undetected_probability
from perception.regions import RegionSet, cell_masks


def _reference_owner(grid, occupied, centres):
    owner = np.full(occupied.shape, -1, dtype=np.int64)
    rows, cols = np.nonzero(occupied)
    if rows.size == 0 or len(centres) == 0:
        return owner
    xy = grid.to_metric(np.stack([rows, cols], axis=1).astype(float))
    d2 = ((xy[:, None, :] - centres[None, :, :]) ** 2).sum(axis=-1)
    owner[rows, cols] = np.argmin(d2, axis=1)
    return owner


def reference_labels(grid, t, detections, occupied, centres, regions, expected_size):
    centres = np.asarray(centres, dtype=float).reshape(-1, 2)
    owner = _reference_owner(grid, occupied, centres)
    k = len(detections)
    present = np.zeros(k, dtype=bool)
    z = np.full((k, 2), np.nan)
    touched = np.zeros(len(centres), dtype=bool)
    union = np.zeros(grid.shape, dtype=bool)
    for i, d in enumerate(detections):
        union |= d.mask
        hit = np.unique(owner[d.mask & occupied])
        hit = hit[hit >= 0]
        if hit.size == 0:
            continue
        present[i] = True
        touched[hit] = True
        g = centres[hit[np.argmin(((centres[hit] - d.mean) ** 2).sum(axis=1))]]
        u, v = axis_frame(d.mean)
        sd_r, sd_t = axis_sds(d)
        z[i] = ((g - d.mean) @ u / sd_r, (g - d.mean) @ v / sd_t)
    cells = cell_masks(grid, regions)
    missed = occupied & np.isin(owner, np.flatnonzero(~touched))
    return {"present": present, "z": z, "q": norm.cdf(z), "touched": touched,
            "undetected": np.any(cells & missed[None], axis=(1, 2)),
            "free": ~np.any(cells & union[None], axis=(1, 2)),
            "raw": undetected_probability(grid, detections, regions, t, expected_size,
                                          clip=False)}


def _case(seed):
    """A 60×60 grid of Gaussian blobs (some faint), ground truth near some of them."""
    rng = np.random.default_rng(seed)
    h = w = 60
    rr, cc = np.mgrid[:h, :w]
    probs = np.zeros((h, w))
    n_blobs = int(rng.integers(0, 6))
    for _ in range(n_blobs):
        r, c = rng.uniform(5, 55, 2)
        sd = rng.uniform(0.8, 2.0)
        probs += rng.uniform(0.2, 1.0) * np.exp(-((rr - r) ** 2 + (cc - c) ** 2) / (2 * sd**2))
    probs = np.clip(probs, 0, 1)
    grid = BEVGrid(probs[None], 0.5, (29.5, 29.5))
    n_obj = int(rng.integers(0, 7))
    centres = rng.uniform(-14, 14, (n_obj, 2))
    occupied = rng.random((h, w)) < 0.03 if n_obj else np.zeros((h, w), dtype=bool)
    if seed % 5 == 0:  # occupied cells without any ground-truth centre: nobody owns them
        occupied = rng.random((h, w)) < 0.02
        centres = np.empty((0, 2))
    detections = detect_objects(grid, 0)
    return grid, detections, occupied, centres


REGIONS = RegionSet([box(-15, -15, 15, 15), box(0, -5, 10, 5)]
                    + [box(x, y, x + 5, y + 5) for x in range(-15, 15, 5)
                       for y in range(-15, 15, 5)])


@pytest.mark.parametrize("seed", range(12))
def test_labels_equal_the_dense_reference(seed):
    grid, dets, occupied, centres = _case(seed)
    ref = reference_labels(grid, 0, dets, occupied, centres, REGIONS, 5.0)
    for cells in (None, cell_masks(grid, REGIONS)):
        lab = label_timestep(grid, 0, dets, occupied, centres, REGIONS, 5.0, cells)
        np.testing.assert_array_equal(lab.present, ref["present"])
        np.testing.assert_array_equal(np.stack([lab.z_distance, lab.z_direction], 1), ref["z"])
        np.testing.assert_array_equal(np.stack([lab.q_distance, lab.q_direction], 1), ref["q"])
        np.testing.assert_array_equal(lab.undetected, ref["undetected"])
        np.testing.assert_array_equal(lab.region_free, ref["free"])
        np.testing.assert_array_equal(lab.undetected_raw, ref["raw"])
    np.testing.assert_array_equal(touched_objects(grid, dets, occupied, centres),
                                  ref["touched"])


def test_the_cases_cover_hits_misses_and_free_regions():
    # Guards the test above against cases too easy to tell implementations apart.
    seen = {"tp": 0, "fp": 0, "missed": 0, "free": 0, "not free": 0}
    for seed in range(12):
        grid, dets, occupied, centres = _case(seed)
        ref = reference_labels(grid, 0, dets, occupied, centres, REGIONS, 5.0)
        seen["tp"] += int(ref["present"].sum())
        seen["fp"] += int((~ref["present"]).sum())
        seen["missed"] += int(ref["undetected"].sum())
        seen["free"] += int(ref["free"].sum())
        seen["not free"] += int((~ref["free"]).sum())
    assert all(v > 0 for v in seen.values()), seen


def test_bad_occupancy_shape_is_named():
    grid, dets, _, centres = _case(1)
    with pytest.raises(ValueError, match="gt_occupancy"):
        touched_objects(grid, dets, np.zeros((3, 3), dtype=bool), centres)
    with pytest.raises(ValueError, match="gt_occupancy"):
        label_timestep(grid, 0, dets, np.zeros((3, 3), dtype=bool), centres)
