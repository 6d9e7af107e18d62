"""Detection: peak finding, weighted EM against scikit-learn, recovery of known objects."""

import numpy as np
import pytest
from sklearn.mixture import GaussianMixture

from perception import BEVGrid, detect_objects, find_centres, fit_weighted_gmm
from perception.detect import detect_timesteps, mahalanobis_threshold, stratified_samples
from perception.scenes.render import render_gaussian_blobs


def blob_grid(means, sds, masses, rho=None, seed=None, background=0.0, specks=0):
    """Gaussian blobs on a uniform background, plus isolated faint false-positive specks."""
    means = np.asarray(means, float)
    sds = np.asarray(sds, float)
    rho = np.zeros(len(means)) if rho is None else np.asarray(rho, float)
    covs = np.array([[[a * a, r * a * b], [r * a * b, b * b]] for (a, b), r in zip(sds, rho)])
    probs = render_gaussian_blobs(means, covs, masses)
    rng = np.random.default_rng(seed)
    if background:
        probs = probs + rng.uniform(0, background, probs.shape)
    if specks:
        idx = rng.integers(0, 200, (specks, 2))
        probs[idx[:, 0], idx[:, 1]] = rng.uniform(0.005, 0.08, specks)
    return probs, covs


# ------------------------------------------------------------------------------- centres
def test_find_centres_keeps_local_maxima_above_threshold():
    h = np.zeros((8, 8))
    h[2, 2] = 0.5
    h[2, 3] = 0.4  # neighbour of a higher cell: suppressed
    h[6, 6] = 0.2
    h[0, 7] = 0.3  # on the border
    h[5, 1] = 0.05  # below threshold
    np.testing.assert_array_equal(find_centres(h, 0.1), [[0, 7], [2, 2], [6, 6]])


def test_plateaus_merge_into_one_centre_unless_disabled():
    h = np.zeros((6, 6))
    h[2:4, 2:4] = 1.0  # a saturated 2x2 plateau
    np.testing.assert_allclose(find_centres(h, 0.1), [[2.5, 2.5]])
    assert len(find_centres(h, 0.1, merge_plateaus=False)) == 4


def _pairwise_plateau_centres(h, threshold):
    """Reference plateau rule: union-find over every pair of peaks within one cell (O(n²))."""
    peaks = find_centres(h, threshold, merge_plateaus=False)
    parent = list(range(len(peaks)))

    def root(i):
        while parent[i] != i:
            i = parent[i]
        return i

    for i in range(len(peaks)):
        for j in range(i + 1, len(peaks)):
            if np.abs(peaks[i] - peaks[j]).max() <= 1:
                parent[root(j)] = root(i)
    groups = {}
    for i in range(len(peaks)):
        groups.setdefault(root(i), []).append(peaks[i])
    return np.array([np.mean(g, axis=0) for g in groups.values()]).reshape(-1, 2)


@pytest.mark.parametrize("seed", range(6))
def test_plateau_merging_matches_the_pairwise_rule(seed):
    # Few distinct levels give many ties: plateaus of every shape, touching the border too.
    rng = np.random.default_rng(seed)
    h = rng.integers(0, 4, (40, 30)) / 3.0
    got = find_centres(h, 0.1)
    want = _pairwise_plateau_centres(h, 0.1)
    np.testing.assert_array_equal(got, want)  # same centroids, same order


def test_saturated_grid_is_one_centre_in_linear_memory():
    # Every one of the 10^6 cells is a peak; pairwise merging would need ~8 TB.
    np.testing.assert_array_equal(find_centres(np.ones((1000, 1000))), [[499.5, 499.5]])
    h = np.zeros((50, 60))
    h[5:8, 10:14] = 1.0  # 3x4 plateau
    h[30, 40:43] = 0.7  # 1x3 plateau
    h[45, 2] = 0.4  # single peak
    np.testing.assert_allclose(find_centres(h), [[6.0, 11.5], [30.0, 41.0], [45.0, 2.0]])


@pytest.mark.parametrize("value, n_t", [(1.0, 1), (0.5, 3)])
def test_flat_grid_is_one_object_with_the_closed_form_fit(value, n_t):
    from shapely.geometry import box

    from perception import perceive

    per = perceive(np.full((n_t, 200, 200), value))
    for t in range(n_t):
        (d,) = per.objects(t)
        # Plateau rule: one centre at the centroid of the grid, the ego origin.
        np.testing.assert_allclose(d.mean, [0.0, 0.0], atol=1e-9)
        # One component on uniform samples over 200 cells per axis: the discrete uniform
        # variance (n² - 1) / 12 plus reg_covar, in cells, times resolution².
        var = ((200**2 - 1) / 12 + 1e-6) * 0.25
        np.testing.assert_allclose(d.cov, np.diag([var, var]), rtol=1e-9, atol=1e-9)
        # The 99% mask reaches the far corner (Mahalanobis² 5.94 < 9.21): every cell is in it,
        # so presence = mass / S_exp and nothing is left undetected.
        assert d.mask.all()
        assert d.presence == pytest.approx(value * 200 * 200 / 5.0, rel=1e-12)
        assert per.undetected(box(-50, -50, 50, 50), t) == 0.0


# ------------------------------------------------------------------------------- EM vs sklearn
GRIDS = [
    # (means, sds, masses, rho); peaks stay below probability 1
    ([[10.0, 2.0], [-15.0, 8.0]], [[0.6, 0.55], [0.8, 0.6]], [4.0, 4.5], [0.0, 0.3]),
    ([[5.0, 0.3], [7.6, 0.9], [20.0, -12.0]], [[0.6, 0.65], [0.7, 0.6], [1.0, 0.6]],
     [4.5, 3.5, 4.0], [0.2, -0.4, 0.0]),
    ([[30.1, 30.2], [31.9, 29.7], [-40.3, 3.3], [0.6, -22.2]],
     [[0.6, 0.6], [0.55, 0.7], [0.9, 0.5], [0.55, 0.55]], [4.5, 4.0, 2.5, 4.5],
     [0.0, 0.1, 0.5, 0.0]),
]


@pytest.mark.parametrize("case", range(len(GRIDS)))
def test_weighted_em_matches_sklearn_on_duplicated_samples(case):
    # With means_init alone, scikit-learn still takes the initial weights and covariances from
    # its own k-means (k-means++ seeds); on blob grids that k-means finds the blobs, as ours
    # (seeded at the peaks) does, and the fits must agree. Background stays below 0.005, the
    # cut of round(100 p), so only the blobs are sampled.
    probs, _ = blob_grid(*GRIDS[case], seed=case, background=0.004)
    cells, counts = stratified_samples(probs, 100)
    peaks = find_centres(probs, 0.1)
    duplicated = np.repeat(cells, counts.astype(int), axis=0)
    assert len(duplicated) == counts.sum()

    ours = fit_weighted_gmm(cells, counts, peaks)
    ref = GaussianMixture(len(peaks), means_init=peaks, random_state=0).fit(duplicated)
    order = [int(np.argmin(np.linalg.norm(ref.means_ - m, axis=1))) for m in ours.means]
    np.testing.assert_allclose(ours.means, ref.means_[order], atol=0.05)
    assert abs(ours.score(cells, counts) - ref.score(duplicated)) < 1e-3


@pytest.mark.filterwarnings("ignore::sklearn.exceptions.ConvergenceWarning")  # max_iter=1, 3
def test_weighted_em_reproduces_sklearn_iterates_from_identical_initialisation():
    # Hand both the same full initialisation (sklearn then skips its k-means): every EM
    # iterate must agree to rounding, whatever the number of iterations, here with isolated
    # false-positive specks that k-means++ seeding would otherwise latch onto.
    probs, _ = blob_grid(*GRIDS[1], seed=7, background=0.004, specks=25)
    cells, counts = stratified_samples(probs, 100)
    peaks = find_centres(probs, 0.1)
    k = len(peaks)
    labels = np.argmin(((cells[:, None] - peaks[None]) ** 2).sum(-1), axis=1)
    resp = np.eye(k)[labels]
    w = counts[:, None] * resp
    nk = w.sum(0)
    mu = (w.T @ cells) / nk[:, None]
    covs = np.stack([((w[:, j, None] * (cells - mu[j])).T @ (cells - mu[j])) / nk[j]
                     + 1e-6 * np.eye(2) for j in range(k)])
    duplicated = np.repeat(cells, counts.astype(int), axis=0)
    for max_iter in (1, 3, 50):
        ours = fit_weighted_gmm(cells, counts, peaks, resp_init=resp, max_iter=max_iter, tol=0)
        ref = GaussianMixture(k, weights_init=nk / nk.sum(), means_init=peaks,
                              precisions_init=np.linalg.inv(covs), max_iter=max_iter,
                              tol=0).fit(duplicated)
        np.testing.assert_allclose(ours.means, ref.means_, atol=1e-8)
        np.testing.assert_allclose(ours.covariances, ref.covariances_, atol=1e-8)
        np.testing.assert_allclose(ours.weights, ref.weights_, atol=1e-10)


# ------------------------------------------------------------------------------- recovery
@pytest.mark.parametrize(
    "means, sds, masses, rho",
    [
        # separated
        ([[12.0, -3.0], [-20.0, 15.0], [35.0, 30.0]], [[0.6, 0.55], [0.8, 0.6], [0.55, 0.55]],
         [4.5, 4.0, 3.0], [0.0, 0.3, 0.0]),
        # touching: the sampled supports (p > 0.005, radius ~1.7 m) meet
        ([[8.0, 1.0], [8.0, 4.2]], [[0.6, 0.55], [0.55, 0.55]], [4.5, 4.0], [0.0, -0.2]),
        ([[20.0, -5.0], [22.9, -4.0]], [[0.6, 0.55], [0.55, 0.6]], [4.5, 3.0], [0.3, 0.0]),
    ],
)
def test_detection_recovers_known_objects(means, sds, masses, rho):
    probs, covs = blob_grid(means, sds, masses, rho)
    grid = BEVGrid(probs)
    dets = detect_objects(grid)
    assert len(dets) == len(means)
    for mean, cov, mass in zip(np.asarray(means), covs, masses):
        d = min(dets, key=lambda d: np.linalg.norm(d.mean - mean))
        assert np.linalg.norm(d.mean - mean) < 0.25
        assert np.linalg.norm(d.cov - cov) / np.linalg.norm(cov) < 0.20
        # Mass actually rendered for this blob alone.
        alone = render_gaussian_blobs([mean], [cov], [mass]).sum()
        assert abs(d.presence - alone / 5.0) < 0.05


def test_masks_and_presence_follow_their_definitions():
    probs, _ = blob_grid(*GRIDS[2], seed=3, background=0.004, specks=25)
    grid = BEVGrid(probs)
    dets = detect_objects(grid, mask_mass=0.99)
    rows, cols = np.meshgrid(np.arange(200), np.arange(200), indexing="ij")
    centres = grid.to_metric(np.stack([rows, cols], -1).astype(float))
    k2 = -2 * np.log(0.01)
    assert abs(mahalanobis_threshold(0.99) - k2) < 1e-12
    for d in dets:
        diff = centres - d.mean
        maha = np.einsum("...i,ij,...j->...", diff, np.linalg.inv(d.cov), diff)
        np.testing.assert_array_equal(d.mask, maha <= k2)
        assert d.presence == pytest.approx(probs[maha <= k2].sum() / 5.0, rel=1e-12)


def test_centre_heatmap_sets_the_components():
    probs, _ = blob_grid([[10.0, 0.0], [11.5, 0.0]], [[0.6, 0.5], [0.6, 0.5]], [5.0, 5.0])
    grid = BEVGrid(probs)
    heat = np.zeros_like(probs)
    heat[tuple(np.round(grid.to_cell([10.0, 0.0])).astype(int))] = 0.9
    dets = detect_objects(grid, centres=heat)
    assert len(dets) == 1
    with pytest.raises(ValueError, match="centres must match probs"):
        detect_objects(grid, centres=np.zeros((10, 10)))


def test_all_zero_grid_has_no_detections():
    assert detect_objects(BEVGrid(np.zeros((200, 200)))) == []


def test_bad_arguments():
    grid = BEVGrid(np.zeros((2, 50, 50)))
    with pytest.raises(ValueError, match="t must be in"):
        detect_objects(grid, t=2)
    with pytest.raises(ValueError, match="grid must be a BEVGrid"):
        detect_objects(np.zeros((50, 50)))
    with pytest.raises(ValueError, match="mask_mass"):
        detect_objects(grid, mask_mass=1.0)
    with pytest.raises(ValueError, match="expected_size"):
        detect_objects(grid, expected_size=-1)


def test_connected_support_leaves_faint_blobs_without_centre_to_undetected_mass():
    # A clear pedestrian and, 12 m away, a faint trace (peak 0.04 < 0.1: no centre of its own).
    probs, covs = blob_grid([[10.0, 0.0], [10.0, 12.0]], [[0.6, 0.55], [0.9, 0.9]], [4.5, 0.8])
    grid = BEVGrid(probs)
    (paper,) = detect_objects(grid, support="all")
    (ours,) = detect_objects(grid, support="connected")
    # The paper's sampling drags the component towards the trace and inflates it ...
    assert np.sqrt(paper.cov[1, 1]) > 3.0
    # ... connected support recovers the pedestrian as if the trace were absent.
    (alone,) = detect_objects(BEVGrid(blob_grid([[10.0, 0.0]], [[0.6, 0.55]], [4.5])[0]))
    np.testing.assert_allclose(ours.mean, alone.mean, atol=1e-6)
    np.testing.assert_allclose(ours.cov, alone.cov, atol=1e-6)
    # The trace stays outside the mask, so it counts as undetected mass.
    from shapely.geometry import Point

    from perception import undetected_probability

    trace = Point(10.0, 12.0).buffer(4.0)
    p_uo = undetected_probability(grid, [ours], trace, clip=False)
    assert p_uo == pytest.approx(0.8 / 5.0, rel=0.02)
    with pytest.raises(ValueError, match="support"):
        detect_objects(grid, support="nearby")


@pytest.mark.parametrize(
    "kwargs, error, name",
    [
        ({"reg_covar": -1e-6}, ValueError, "reg_covar"),
        ({"reg_covar": np.inf}, ValueError, "reg_covar"),
        ({"reg_covar": "small"}, TypeError, "reg_covar"),
        ({"tol": np.nan}, ValueError, "tol"),
        ({"tol": -1.0}, ValueError, "tol"),
        ({"tol": None}, TypeError, "tol"),
        ({"max_iter": 0}, ValueError, "max_iter"),
        ({"max_iter": -5}, ValueError, "max_iter"),
        ({"max_iter": 2.5}, TypeError, "max_iter"),
        ({"max_iter": True}, TypeError, "max_iter"),
    ],
)
def test_bad_em_settings_are_refused_by_name(kwargs, error, name):
    probs, _ = blob_grid([[10.0, 2.0]], [[0.6, 0.55]], [4.0])
    grid = BEVGrid(probs)
    with pytest.raises(error, match=name):
        detect_objects(grid, **kwargs)
    # Refused even when the grid holds nothing to fit.
    with pytest.raises(error, match=name):
        detect_objects(BEVGrid(np.zeros((20, 20))), **kwargs)
    cells, counts = stratified_samples(probs)
    with pytest.raises(error, match=name):
        fit_weighted_gmm(cells, counts, find_centres(probs), **kwargs)


def test_zero_reg_covar_on_a_single_cell_is_a_clear_error():
    # One sampled cell has zero empirical covariance: scikit-learn refuses it too.
    probs = np.zeros((20, 20))
    probs[10, 10] = 0.9
    with pytest.raises(ValueError, match="reg_covar"):
        detect_objects(BEVGrid(probs), reg_covar=0.0)
    (d,) = detect_objects(BEVGrid(probs))  # the default regularisation keeps it finite
    np.testing.assert_allclose(d.cov, np.eye(2) * 1e-6 * 0.25)


def test_fit_weighted_gmm_checks_its_arrays():
    X = np.array([[0.0, 0.0], [1.0, 1.0]])
    with pytest.raises(ValueError, match="X"):
        fit_weighted_gmm(X[:, :1], [1, 1], [[0.0, 0.0]])
    with pytest.raises(ValueError, match="sample_weight"):
        fit_weighted_gmm(X, [1, 1, 1], [[0.0, 0.0]])
    with pytest.raises(ValueError, match="sample_weight"):
        fit_weighted_gmm(X, [1, -1], [[0.0, 0.0]])
    with pytest.raises(ValueError, match="means_init"):
        fit_weighted_gmm(X, [1, 1], [[np.nan, 0.0]])


def test_blocked_em_equals_the_one_block_fit(monkeypatch):
    # Grids with thousands of peaks (noise) are fitted in row blocks to bound memory; the
    # blocks must give the fit of one block up to summation order.
    import perception.detect as detect

    probs, _ = blob_grid(GRIDS[2][0], GRIDS[2][1], GRIDS[2][2], GRIDS[2][3], seed=3,
                         specks=30)
    grid = BEVGrid(probs)
    whole = detect_objects(grid, support="all")
    assert len(whole) >= 4
    monkeypatch.setattr(detect, "_BLOCK", 40)
    cells, _ = stratified_samples(probs)
    assert len(detect._row_chunks(len(cells), len(whole))) > 10
    blocked = detect_objects(grid, support="all")
    for a, b in zip(whole, blocked, strict=True):
        np.testing.assert_allclose(b.mean, a.mean, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(b.cov, a.cov, rtol=1e-9, atol=1e-9)
        assert b.presence == pytest.approx(a.presence, rel=1e-9)


def test_huge_sample_counts_fit_like_large_ones():
    probs, _ = blob_grid([[10.0, 2.0]], [[0.6, 0.55]], [4.0])
    (ref,) = detect_objects(BEVGrid(probs), samples_per_unit=1e12)
    for m in (1e300, 1e308):
        (d,) = detect_objects(BEVGrid(probs), samples_per_unit=m)
        np.testing.assert_allclose(d.mean, ref.mean, rtol=1e-9)
        np.testing.assert_allclose(d.cov, ref.cov, rtol=1e-6, atol=1e-12)
        assert d.presence == ref.presence


def test_find_centres_checks_its_heatmap():
    for bad, error in ((np.zeros(5), ValueError), (np.zeros((2, 2, 2)), ValueError),
                       (np.full((3, 3), np.nan), ValueError),
                       (np.zeros((3, 3), dtype=complex), TypeError),
                       (np.zeros((3, 3), dtype=bool), TypeError)):
        with pytest.raises(error, match="heatmap"):
            find_centres(bad)
    with pytest.raises(ValueError, match="threshold"):
        find_centres(np.zeros((3, 3)), np.nan)
    h = np.zeros((5, 5), dtype=np.float32)
    h[2, 2] = 0.5
    np.testing.assert_array_equal(find_centres(h), [[2.0, 2.0]])


def _same_detections(a, b):
    assert len(a) == len(b)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x.mean, y.mean)
        np.testing.assert_array_equal(x.cov, y.cov)
        np.testing.assert_array_equal(x.mask, y.mask)
        assert (x.presence, x.t, x.object_class) == (y.presence, y.t, y.object_class)


@pytest.mark.parametrize("with_centres", [False, True])
def test_detect_timesteps_equals_detect_objects_per_timestep(with_centres):
    frames = [blob_grid([[10.0, 0.0], [-6.0, 8.0]], [[0.6, 0.5], [0.8, 0.7]], [5.0, 4.0],
                        seed=s, specks=20)[0] for s in range(3)]
    grid = BEVGrid(np.stack(frames))
    heat = None
    if with_centres:
        heat = np.zeros_like(grid.probs)
        for t in range(3):
            heat[t][tuple(np.round(grid.to_cell([10.0, 0.0])).astype(int))] = 0.9
    settings = {"centre_threshold": 0.05, "samples_per_unit": 50}
    got = detect_timesteps(grid, heat, **settings)
    assert len(got) == 3 and sum(map(len, got)) >= 3
    for t in range(3):
        _same_detections(got[t], detect_objects(grid, t, heat, **settings))
    _same_detections(detect_timesteps(grid, heat, [2], **settings)[0], got[2])


def test_detect_timesteps_checks_its_arguments_by_name():
    grid = BEVGrid(np.zeros((2, 50, 50)))
    with pytest.raises(ValueError, match="centres must match probs"):
        detect_timesteps(grid, np.zeros((3, 50, 50)))
    with pytest.raises(ValueError, match="centres"):
        detect_timesteps(grid, np.full((2, 50, 50), np.nan))
    with pytest.raises(ValueError, match="t must be in"):
        detect_timesteps(grid, None, [2])
    with pytest.raises(ValueError, match="mask_mass"):
        detect_timesteps(grid, mask_mass=0.0)
    with pytest.raises(TypeError, match="unexpected keyword"):
        detect_timesteps(grid, sample_per_unit=3)
