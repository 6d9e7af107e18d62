"""Fuzzing the detector's grid steps against references built from scipy.ndimage.

Peak finding against a 3×3 maximum filter with edge ('nearest') borders, the connected
support against a labelling of the whole grid, the mask against Mahalanobis distances of every
cell, on random grids with many ties (small integer values) and random ellipses.
"""

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy import ndimage

import perception.detect as detect
from perception.detect import connected_to_centres, find_centres, gaussian_cell_mask

FUZZ = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@st.composite
def tied_grids(draw):
    """Small grids of a few integer levels (plateaus and border peaks are common)."""
    h = draw(st.integers(1, 12))
    w = draw(st.integers(1, 12))
    seed = draw(st.integers(0, 2**32 - 1))
    levels = draw(st.integers(1, 4))
    return np.random.default_rng(seed).integers(0, levels + 1, (h, w)).astype(float)


@FUZZ
@given(tied_grids(), st.sampled_from([0.5, 1.0, 2.0]))
def test_peaks_are_the_cells_equal_to_their_nearest_border_maximum_filter(h, threshold):
    expected = np.argwhere((h >= threshold)
                           & (h >= ndimage.maximum_filter(h, size=3, mode="nearest")))
    np.testing.assert_array_equal(find_centres(h, threshold, merge_plateaus=False),
                                  expected.astype(float))


@FUZZ
@given(tied_grids(), st.sampled_from([0.5, 1.0, 2.0]))
def test_plateau_merging_by_pairs_equals_merging_by_labels(h, threshold):
    # Few peaks are merged by testing their pairs, many by labelling their bounding box: the
    # same groups, in the same order.
    by_pairs = find_centres(h, threshold)
    saved = detect._FEW_PEAKS
    detect._FEW_PEAKS = 0
    try:
        by_labels = find_centres(h, threshold)
    finally:
        detect._FEW_PEAKS = saved
    np.testing.assert_array_equal(by_pairs, by_labels)


@FUZZ
@given(st.integers(0, 2**32 - 1), st.floats(0.2, 0.8), st.integers(1, 6))
def test_connected_support_equals_labelling_the_whole_grid(seed, density, n_centres):
    rng = np.random.default_rng(seed)
    shape = (int(rng.integers(2, 15)), int(rng.integers(2, 15)))
    sampled = rng.uniform(size=shape) < density
    if not sampled.any():
        sampled[0, 0] = True
    cells = np.argwhere(sampled).astype(float)
    # Fractional centres, some off the grid: the cells within one cell of them are seeds.
    centres = rng.uniform(-1.5, np.array(shape) + 0.5, (n_centres, 2))
    labels, _ = ndimage.label(sampled, structure=np.ones((3, 3), dtype=bool))
    seeds = set()
    for r, c in np.rint(centres).astype(int):
        for dr in (-1, 0, 1):
            for dc in (-1, 0, 1):
                if 0 <= r + dr < shape[0] and 0 <= c + dc < shape[1] and labels[r + dr, c + dc]:
                    seeds.add(labels[r + dr, c + dc])
    expected = np.array([labels[int(r), int(c)] in seeds for r, c in cells])
    np.testing.assert_array_equal(connected_to_centres(cells, shape, centres), expected)


@FUZZ
@given(st.floats(-5, 25), st.floats(-5, 25), st.floats(0.05, 20), st.floats(0.05, 20),
       st.floats(-0.95, 0.95), st.floats(0.5, 12))
def test_mask_is_every_cell_within_the_mahalanobis_radius(m0, m1, v0, v1, rho, threshold):
    shape = (20, 17)
    cov = np.array([[v0, rho * np.sqrt(v0 * v1)], [rho * np.sqrt(v0 * v1), v1]])
    d = np.stack(np.indices(shape), axis=-1).reshape(-1, 2) - [m0, m1]
    maha = np.einsum("ni,ij,nj->n", d, np.linalg.inv(cov), d).reshape(shape)
    got = gaussian_cell_mask(shape, np.array([m0, m1]), cov, threshold)
    # Cells on the contour to rounding may go either way; none elsewhere.
    certain = np.abs(maha - threshold) > 1e-9 * threshold
    np.testing.assert_array_equal(got[certain], (maha <= threshold)[certain])


@FUZZ
@given(st.integers(0, 2**32 - 1), st.integers(1, 8))
def test_stacked_ellipse_boxes_equal_one_at_a_time(seed, k):
    # The detector computes its K masks on stacked boxes; they must be the scalar function's,
    # cell for cell, including ellipses partly or wholly off the grid.
    rng = np.random.default_rng(seed)
    shape = (int(rng.integers(5, 30)), int(rng.integers(5, 30)))
    means = rng.uniform(-8, 38, (k, 2))
    sds = rng.uniform(0.2, 6, (k, 2))
    rho = rng.uniform(-0.9, 0.9, k)
    covs = np.stack([[[s0 * s0, r * s0 * s1], [r * s0 * s1, s1 * s1]]
                     for (s0, s1), r in zip(sds, rho)])
    stacked = detect._gaussian_cell_boxes(shape, means, covs, 9.21)
    for box, mean, cov in zip(stacked, means, covs, strict=True):
        ref = detect._gaussian_cell_box(shape, mean, cov, 9.21)
        assert (box is None) == (ref is None)
        if ref is not None:
            assert box[:4] == ref[:4]
            np.testing.assert_array_equal(box[4], ref[4])
