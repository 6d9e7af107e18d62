"""Perception: the one object a planner sees."""

import numpy as np
import pytest
import shapely
from scipy.stats import norm
from shapely.geometry import Point, box

from perception import (
    BEVGrid,
    Detection,
    GridUndetected,
    Perception,
    RegionSet,
    detect_objects,
    perceive,
    region_occupancy,
    undetected_probability,
)
from perception.sampling import PoissonUndetected, sample_detected
from perception.scenes.render import render_gaussian_blobs


@pytest.fixture(scope="module")
def frames():
    rng = np.random.default_rng(11)
    out = []
    for t in range(3):  # the two objects walk forward 0.7 m per step
        p = render_gaussian_blobs([[8 + 0.7 * t, 1.0], [15.0, -4 + 0.7 * t]],
                                  [np.diag([0.4, 0.3]), np.diag([0.5, 0.45])], [4.0, 2.5])
        out.append(p + rng.uniform(0, 1e-3, p.shape))
    return np.stack(out)


def test_perceive_composes_the_core_functions(frames):
    perc = perceive(frames)
    grid = BEVGrid(frames)
    assert perc.n_timesteps == 3
    regions = [box(0, -2, 20, 2), Point(15, -3).buffer(3)]
    for t in range(3):
        dets = detect_objects(grid, t)
        got = perc.objects(t)
        assert len(got) == len(dets) == 2
        np.testing.assert_allclose([d.mean for d in got], [d.mean for d in dets])
        p_uo = undetected_probability(grid, dets, regions, t=t)
        np.testing.assert_allclose(perc.undetected(regions, t), p_uo, rtol=1e-12)
        np.testing.assert_allclose(perc.occupancy(regions, t),
                                   region_occupancy(regions, dets, p_uo), rtol=1e-12)
        assert isinstance(perc.occupancy(regions[0], t), float)


def test_query_terms_match_monte_carlo_of_the_generative_model(frames):
    # Independent of the ROQ formula: sample worlds from the perception's own model
    # (perception.sampling), count those where a detected footprint meets each region, and
    # combine with p_uo as an independent event drawn per world.
    perc = perceive(frames)
    regions = RegionSet([box(0, -2, 20, 2), box(0, -8, 30, 8), box(14, -6, 16, 0)])
    q = perc.query(regions, t=1)
    assert q.overlap.shape == (2, 3) and q.presence.shape == (2,)
    n = 40_000
    rng = np.random.default_rng(4)
    s = sample_detected(perc, n, rng)[1]
    hit = np.zeros((n, len(regions)), dtype=bool)
    for k in range(s.centres.shape[1]):
        pts = shapely.points(s.centres[:, k])
        dist = shapely.distance(regions._geometry_array[None, :], pts[:, None])
        hit |= s.present[:, k, None] & (dist <= s.radii[:, k, None])
    undetected = rng.random((n, len(regions))) < q.undetected
    mc_detected, mc_occupied = hit.mean(0), (hit | undetected).mean(0)
    tol = 4 * np.sqrt(np.maximum(mc_occupied * (1 - mc_occupied), 1e-4) / n)
    # The dilated region circumscribes the exact disc sweep: it may exceed it by 0.5% of the
    # radius near corners, a bias far below this tolerance for these boxes.
    np.testing.assert_allclose(q.detected, mc_detected, atol=tol.max())
    np.testing.assert_allclose(q.occupancy, mc_occupied, atol=tol.max())
    assert np.all((q.occupancy >= 0) & (q.occupancy <= 1))


def test_single_fresh_polygon_queries_equal_the_batched_path(frames):
    # The cached single-region path against the batched RegionSet path and a direct
    # evaluation on a RegionSet built without the cache.
    from perception import prepared
    from perception.regions import as_region

    perc = perceive(frames)
    polys = [box(0, -2, 20, 2), Point(15, -3).buffer(3), box(7, 0, 9, 3).union(box(8, 0, 20, 1))]
    for t in range(3):
        batched = perc.occupancy(RegionSet(polys), t)
        one_by_one = [perc.occupancy(shapely.from_wkb(shapely.to_wkb(g)), t) for g in polys]
        np.testing.assert_allclose(one_by_one, batched, rtol=0, atol=1e-12)
        direct = RegionSet.from_prepared([prepared.PreparedRegion(as_region(g)) for g in polys])
        dets = perc.objects(t)
        p_uo = undetected_probability(perc.grid, dets, direct, t=t)
        np.testing.assert_allclose(batched, region_occupancy(direct, dets, p_uo), atol=1e-12)


def test_singular_detection_roq_is_the_exact_line_mass():
    # A detection whose location is certain across a line (rank-1 covariance).
    v = np.array([1.0, 1.0]) / np.sqrt(2)
    d = Detection([0.0, 0.0], [[1e6, 1e6], [1e6, 1e6]], 0.8)
    perc = Perception.from_detections([[d]], footprint_radius=0.0)
    region = box(0, 0, 1000, 1000)
    expected = 0.8 * (norm.cdf(1000 * np.sqrt(2) / np.sqrt(2e6)) - 0.5)
    assert perc.occupancy(region) == pytest.approx(expected, abs=1e-6)
    # With a footprint, against the line through our own dilated polygon.
    perc = Perception.from_detections([[d]], footprint_radius=0.25)
    grown = RegionSet(region).dilated(0.25).geometries[0]
    line = shapely.LineString([-40e3 * v, 40e3 * v]).intersection(grown)
    s = np.asarray(line.coords) @ v / np.sqrt(2e6)
    assert perc.occupancy(region) == pytest.approx(
        0.8 * (norm.cdf(s.max()) - norm.cdf(s.min())), abs=1e-6)


def test_from_detections_with_an_undetected_model():
    dets = [[Detection([10, 0], np.diag([0.3, 0.2]), 0.6, track_id=1)],
            [Detection([10, 1], np.diag([0.4, 0.3]), 0.6, t=1, track_id=1)]]
    und = PoissonUndetected(box(0, -10, 40, 10), intensity=0.001)
    perc = Perception.from_detections(dets, und, dt=0.25)
    region = box(5, -1, 15, 1)
    assert perc.dt == 0.25
    assert perc.undetected(region, 1) == pytest.approx(und(region))
    expected = region_occupancy(region, dets[1], und(region))
    assert perc.occupancy(region, 1) == pytest.approx(expected, rel=1e-12)
    # Without an undetected model, p_uo is zero.
    assert Perception.from_detections(dets).undetected(region) == 0.0


def test_plain_callable_undetected_model_is_validated():
    dets = [[Detection([10, 0], np.eye(2), 0.5)]]
    perc = Perception.from_detections(dets, lambda region, t: 0.2)
    assert perc.undetected([box(0, 0, 1, 1), box(2, 2, 3, 3)]).tolist() == [0.2, 0.2]
    bad = Perception.from_detections(dets, lambda region, t: 1.5)
    with pytest.raises(ValueError, match="undetected returned values outside"):
        bad.undetected(box(0, 0, 1, 1))


def test_all_zero_grid():
    perc = perceive(np.zeros((200, 200)))
    assert perc.objects(0) == []
    assert perc.undetected(box(0, -5, 20, 5)) == 0.0
    assert perc.occupancy(box(0, -5, 20, 5)) == 0.0


def test_bad_inputs():
    d = Detection([1, 1], np.eye(2), 0.5)
    with pytest.raises(ValueError, match="detections_per_timestep must be a list"):
        Perception.from_detections(d)
    with pytest.raises(ValueError, match="must be a list of Detection"):
        Perception.from_detections([d])
    with pytest.raises(ValueError, match=r"has t=0, expected 1"):
        Perception.from_detections([[d], [d]])
    with pytest.raises(ValueError, match="at least one timestep"):
        Perception.from_detections([])
    with pytest.raises(ValueError, match="undetected must be a callable"):
        Perception.from_detections([[d]], undetected=0.3)
    with pytest.raises(ValueError, match="dt"):
        Perception.from_detections([[d]], dt=0)
    perc = Perception.from_detections([[d]])
    with pytest.raises(ValueError, match="t must be in"):
        perc.objects(1)
    with pytest.raises(ValueError, match="t must be in"):
        perc.occupancy(box(0, 0, 1, 1), t=3)
    with pytest.raises(ValueError, match="probs"):
        perceive(np.full((10, 10), 2.0))


def test_wrong_types_and_timesteps_name_the_argument(frames):
    perc = perceive(frames)
    for bad in (None, [1, 2, 3], 3.5, "box"):
        with pytest.raises(TypeError, match="region"):
            perc.occupancy(bad)
        with pytest.raises(TypeError, match="region"):
            perc.undetected(bad)
    with pytest.raises(TypeError, match=r"region\[1\]"):
        perc.occupancy([box(0, 0, 1, 1), None])
    und = perc._undetected
    with pytest.raises(ValueError, match="t must be in"):
        und(box(0, 0, 1, 1), t=3)
    with pytest.raises(ValueError, match="detections_per_timestep must hold one list"):
        GridUndetected(BEVGrid(frames), [[]])
    with pytest.raises(TypeError, match="grid must be a BEVGrid"):
        GridUndetected(None, [[]])
    with pytest.raises(TypeError, match="t must be an integer"):
        perc.occupancy(box(0, 0, 1, 1), t=None)


def test_loop_over_fresh_polygons_across_perceptions_equals_the_batched_path(frames):
    # The second Perception computes the first one's singly-queried regions in one batch:
    # the answers must be those of the batched path, and of a region outside that batch.
    polys = [box(0, -2, 20, 2), box(5, -6, 25, 6), Point(15, -3).buffer(3)]
    first, second = perceive(frames), perceive(frames[::-1].copy())
    [first.occupancy(g) for g in polys]
    for t in range(3):
        loop = [second.occupancy(shapely.from_wkb(shapely.to_wkb(g)), t) for g in polys]
        np.testing.assert_allclose(loop, second.occupancy(RegionSet(polys), t), atol=1e-12)
    other = box(1, 1, 4, 9)
    assert second.occupancy(other) == pytest.approx(second.occupancy([other])[0], abs=1e-12)


def test_a_calibrated_copy_shares_prefix_sums_only_with_the_same_masks():
    from perception.interface import GridUndetected
    from perception.regions import RegionSet, cell_masks

    probs = render_gaussian_blobs(np.array([[10.0, 0.0], [-5.0, 8.0]]),
                                  np.array([np.eye(2) * 0.3, np.eye(2) * 0.2]), [5.0, 3.0])
    grid = BEVGrid(probs)
    per = perceive(grid)
    dets = [per.objects(0)]
    assert len(dets[0]) == 2
    regions = RegionSet([box(-5, -5, 5, 5), box(0, -20, 15, 0), box(-40, -40, 40, 40)])
    a = GridUndetected(grid, dets, 5.0)
    b = GridUndetected(grid, [list(dets[0])], 5.0)  # same mask objects, as obj-cal has
    assert b._prefix is a._prefix
    # The independent value: the masked probabilities summed over each region's cells.
    free = np.array(probs, dtype=float)
    for d in dets[0]:
        free[d.mask] = 0.0
    expected = (cell_masks(grid, regions) * free).sum(axis=(1, 2)) / 5.0
    np.testing.assert_allclose(b.raw(regions), expected, rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(a.raw(regions), b.raw(regions))
    # Other masks (one detection fewer) or another S_exp: no sharing, their own numbers.
    c = GridUndetected(grid, [dets[0][:1]], 5.0)
    d = GridUndetected(grid, dets, 2.5)
    assert c._prefix is not a._prefix and d._prefix is not a._prefix
    free = np.array(probs, dtype=float)
    free[dets[0][0].mask] = 0.0
    np.testing.assert_allclose(c.raw(regions), (cell_masks(grid, regions) * free).sum(
        axis=(1, 2)) / 5.0, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(d.raw(regions), 2 * a.raw(regions), rtol=1e-12)


def test_one_by_one_queries_are_kept_and_equal_the_direct_formula(frames):
    # Asked again, a region's ROQ is the kept number; every kind of undetected model (a grid's
    # mass, a plain callable asked region by region, a merge of classes) gives, through the
    # cohort of the previous Perception, the ROQ of region_occupancy on the same terms.
    polys = [box(0, -2, 20, 2), box(5, -6, 25, 6), Point(15, -3).buffer(3)]
    dets = [[Detection([10, 0], np.diag([0.3, 0.2]), 0.6)],
            [Detection([12, 1], np.diag([0.4, 0.3]), 0.7, t=1)]]

    def callable_uo(region, t):
        return min(region.area / 500.0, 1.0)

    for make in (lambda: perceive(frames),
                 lambda: Perception.from_detections(dets, callable_uo),
                 lambda: Perception.merge([perceive(frames[:2]),
                                           Perception.from_detections(dets, callable_uo)])):
        first = make()
        [first.occupancy(g) for g in polys]
        second = make()
        for t in range(2):
            loop = [second.occupancy(shapely.from_wkb(shapely.to_wkb(g)), t) for g in polys]
            p_uo = second.undetected(polys, t)
            direct = region_occupancy(polys, second.objects(t), p_uo,
                                      footprint_radius=second.footprint_radius)
            np.testing.assert_allclose(loop, direct, rtol=0, atol=1e-12)
            assert [second.occupancy(g, np.int64(t)) for g in polys] == loop
