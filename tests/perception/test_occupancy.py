"""Overlap, undetected probability and the ROQ: properties, Monte Carlo, validation."""

import numpy as np
import pytest
import shapely
from hypothesis import given, settings
from hypothesis import strategies as st
from shapely.geometry import Point, Polygon, box

from perception import (
    BEVGrid,
    Detection,
    Extent,
    Perception,
    RegionSet,
    detect_objects,
    overlap_probability,
    region_occupancy,
    undetected_probability,
)
from perception.occupancy import overlap_matrix
from perception.scenes.render import render_gaussian_blobs


def detection(x, y, sx=0.5, sy=0.4, rho=0.0, presence=0.8, **kw):
    c = rho * sx * sy
    return Detection(mean=[x, y], cov=[[sx * sx, c], [c, sy * sy]], presence=presence, **kw)


# ------------------------------------------------------------------------------- overlap
@pytest.mark.parametrize(
    "region",
    [
        box(4.0, -1.0, 14.0, 1.0),
        Polygon([(4, -3), (12, -3), (12, 3), (10, 3), (10, -1), (6, -1), (6, 3), (4, 3)]),  # U
        Polygon([(3.0, 0.95), (20.0, 1.0), (20.0, 1.08), (3.0, 1.03)]),  # 8 cm sliver
        box(45.0, -3.0, 60.0, 3.0),  # partly outside the 50 m grid
    ],
    ids=["box", "concave", "thin", "outside-grid"],
)
@pytest.mark.parametrize("radius", [0.0, 0.3])
def test_overlap_matches_monte_carlo_of_footprint_contact(region, radius):
    # The footprint disc meets the region iff the centre is within `radius` of it (an
    # independent test of the dilation). Tolerance: 4 standard errors of the estimate.
    n = 2_000_000 if radius == 0 else 1_000_000
    c = region.centroid
    d = detection(c.x + 0.6, c.y + 0.9, 1.1, 0.8, rho=0.4)
    got = overlap_probability(d, region, footprint_radius=radius)
    pts = np.random.default_rng(2).multivariate_normal(d.mean, d.cov, n)
    if radius == 0:
        hit = shapely.contains_xy(region, pts[:, 0], pts[:, 1])
    else:
        hit = shapely.distance(region, shapely.points(pts)) <= radius
    p = hit.mean()
    assert abs(got - p) <= 4 * max(np.sqrt(p * (1 - p) / n), 1 / n)


def test_extent_distribution_mixes_radii():
    region = box(5, -1, 10, 1)
    d = detection(4.2, 1.3)
    ext = Extent(radii=(0.1, 0.5), weights=(0.25, 0.75))
    mixed = overlap_probability(Detection(d.mean, d.cov, 0.8, extent=ext), region)
    parts = [overlap_probability(d, region, footprint_radius=r) for r in (0.1, 0.5)]
    assert mixed == pytest.approx(0.25 * parts[0] + 0.75 * parts[1], abs=1e-12)


# ------------------------------------------------------------------------------- ROQ
objects = st.lists(
    st.tuples(st.floats(-5, 25), st.floats(-8, 8), st.floats(0.05, 2.0), st.floats(0.05, 2.0),
              st.floats(-0.9, 0.9), st.floats(0.0, 1.6)),
    min_size=0, max_size=6,
)


def make_dets(objs):
    return [detection(x, y, sx, sy, rho, p) for x, y, sx, sy, rho, p in objs]


@settings(max_examples=60, deadline=None)
@given(objs=objects, p_uo=st.floats(0, 1), x0=st.floats(0, 15), length=st.floats(0.5, 15),
       grow=st.floats(0.0, 5.0), boost=st.floats(0.0, 0.5))
def test_roq_properties(objs, p_uo, x0, length, grow, boost):
    dets = make_dets(objs)
    small = box(x0, -1.0, x0 + length, 1.0)
    large = box(x0 - grow, -1.0 - grow, x0 + length + grow, 1.0 + grow)
    p_small = region_occupancy(small, dets, p_uo)
    p_large = region_occupancy(large, dets, p_uo)
    assert 0.0 <= p_small <= 1.0 and 0.0 <= p_large <= 1.0
    assert p_large >= p_small - 1e-9  # a larger region is never more likely free
    # More presence is never safer.
    boosted = [Detection(d.mean, d.cov, d.presence + boost) for d in dets]
    assert region_occupancy(small, boosted, p_uo) >= p_small - 1e-9
    # With no undetected mass the ROQ is the detected-only product, from per-object overlaps.
    expected = 1.0 - np.prod([1.0 - d.presence_probability
                              * overlap_probability(d, small, 0.25) for d in dets])
    assert region_occupancy(small, dets, 0.0) == pytest.approx(expected, abs=1e-12)
    assert region_occupancy(small, dets, p_uo) >= region_occupancy(small, dets, 0.0) - 1e-12


def test_roq_matches_monte_carlo_of_its_generative_model():
    # Independent simulation: each object exists with its (clipped) presence and sits at a
    # Gaussian draw with a 0.25 m disc; an undetected object occupies R with probability p_uo.
    rng = np.random.default_rng(5)
    dets = make_dets([(8, 0.5, 0.6, 0.5, 0.3, 0.7), (11, -1.5, 1.2, 0.4, -0.5, 1.3),
                      (14, 2.5, 0.4, 0.9, 0.0, 0.4), (30, 0, 1, 1, 0, 1.0)])
    region = Polygon([(2, -1.5), (20, -2.5), (20, 2.0), (2, 1.0)])
    p_uo, n = 0.07, 400_000
    claimed = region_occupancy(region, dets, p_uo, footprint_radius=0.25)
    occupied = rng.random(n) < p_uo
    for d in dets:
        present = rng.random(n) < min(d.presence, 1.0)
        centres = rng.multivariate_normal(d.mean, d.cov, n)
        occupied |= present & (shapely.distance(region, shapely.points(centres)) <= 0.25)
    rate = occupied.mean()
    se = np.sqrt(claimed * (1 - claimed) / n)
    assert abs(rate - claimed) <= 3 * se


# ------------------------------------------------------------------------------- p_uo
def test_undetected_probability_excludes_masks_and_divides_by_size():
    rng = np.random.default_rng(3)
    probs = render_gaussian_blobs([[10.0, 0.0], [10.0, 6.0]], [np.diag([0.4, 0.3])] * 2,
                                  [4.0, 3.0])
    probs += rng.uniform(0, 1e-3, probs.shape)
    grid = BEVGrid(probs)
    dets = detect_objects(grid)
    region = Polygon([(0, -3), (20, -3), (20, 8), (0, 2)])
    xx, yy = np.meshgrid(grid.row_x(), grid.col_y(), indexing="ij")
    inside = shapely.contains_xy(region, xx, yy)
    outside_masks = ~np.any([d.mask for d in dets], axis=0)
    expected = probs[inside & outside_masks].sum() / 5.0
    assert undetected_probability(grid, dets, region) == pytest.approx(expected, rel=1e-12)
    assert undetected_probability(grid, dets, region, expected_size=2.5) == pytest.approx(
        2 * expected, rel=1e-12)
    assert undetected_probability(grid, [], region) == pytest.approx(
        probs[inside].sum() / 5.0, rel=1e-12)


def test_undetected_probability_clip_and_timesteps():
    probs = np.zeros((2, 200, 200))
    probs[1, 60:80, 90:110] = 0.05  # 400 cells of mass 0.05 at t = 1 only: raw p_uo = 4
    grid = BEVGrid(probs)
    region = box(5, -10, 25, 10)
    assert undetected_probability(grid, [], region, t=0) == 0.0
    assert undetected_probability(grid, [], region, t=1) == 1.0
    assert undetected_probability(grid, [], region, t=1, clip=False) == pytest.approx(4.0)


def test_all_zero_grid_gives_zero_undetected_probability():
    grid = BEVGrid(np.zeros((200, 200)))
    assert undetected_probability(grid, detect_objects(grid), box(0, -5, 20, 5)) == 0.0


def test_several_regions_at_once():
    probs = np.random.default_rng(0).uniform(0, 1e-3, (200, 200))
    grid = BEVGrid(probs)
    regions = [box(0, -5, 20, 5), Point(3, 3).buffer(4)]
    many = undetected_probability(grid, [], regions)
    assert many.shape == (2,)
    assert many[1] == pytest.approx(undetected_probability(grid, [], regions[1]), rel=1e-12)


# ------------------------------------------------------------------------------- bad input
def test_bad_inputs_name_the_argument():
    d = detection(5, 0)
    region = box(0, -1, 10, 1)
    with pytest.raises(ValueError, match="footprint_radius"):
        overlap_probability(d, region, footprint_radius=-0.1)
    with pytest.raises(ValueError, match="region is empty"):
        overlap_probability(d, Polygon())
    with pytest.raises(ValueError, match="region is invalid"):
        region_occupancy(Polygon([(0, 0), (1, 1), (1, 0), (0, 1)]), [d], 0.1)
    with pytest.raises(ValueError, match="p_undetected"):
        region_occupancy(region, [d], 1.2)
    with pytest.raises(ValueError, match="p_undetected"):
        region_occupancy([region, region], [d], [0.1, 0.2, 0.3])
    with pytest.raises(TypeError, match=r"detections\[0\] must be a Detection"):
        region_occupancy(region, ["not a detection"], 0.1)
    with pytest.raises(TypeError, match="grid must be a BEVGrid"):
        undetected_probability(np.zeros((10, 10)), [], region)
    grid = BEVGrid(np.zeros((200, 200)))
    with pytest.raises(ValueError, match="t must be in"):
        undetected_probability(grid, [], region, t=1)
    with pytest.raises(ValueError, match="needs a mask"):
        undetected_probability(grid, [d], region)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(mean=[np.nan, 0]), "mean contains NaN"),
        (dict(mean=[0, 0, 0]), "mean must have shape"),
        (dict(cov=[[1, 0.5], [0.2, 1]]), "cov must be symmetric"),
        (dict(cov=[[1, 2], [2, 1]]), "positive semi-definite"),
        (dict(presence=-0.1), "presence must be >= 0"),
        (dict(presence=np.inf), "presence must be finite"),
        (dict(t=-1), "t must be a non-negative integer"),
        (dict(mask=np.zeros((3, 3))), "mask must be a 2-D bool array"),
    ],
)
def test_detection_validation(kwargs, match):
    base = dict(mean=[1.0, 2.0], cov=np.eye(2), presence=0.5)
    base.update(kwargs)
    with pytest.raises(ValueError, match=match):
        Detection(**base)


def test_extent_validation():
    with pytest.raises(ValueError, match="radii must be >= 0"):
        Extent(radii=(-0.1,))
    with pytest.raises(ValueError, match="weights must be >= 0 and sum to 1"):
        Extent(radii=(0.1, 0.2), weights=(0.5, 0.6))


def test_far_regions_skip_dilation_with_the_same_answer():
    # A single new region far from every object is answered without dilating it; the answer
    # must be the kernel's (zero overlap), and a near region must still be dilated.
    from perception import prepared
    from perception.regions import prepare_region

    perc = Perception.from_detections([[detection(5, 0), detection(-20, 3)]])
    far_region = box(40, 40, 45, 42)
    assert perc.query(far_region).overlap.tolist() == [[0.0], [0.0]]
    assert prepare_region(far_region)._dilated == {}  # never grown
    near_region = box(4, -1, 6, 1)
    direct = RegionSet.from_prepared([prepared.PreparedRegion(near_region)])
    np.testing.assert_allclose(perc.query(near_region).overlap,
                               overlap_matrix(perc.objects(), direct, 0.25), atol=1e-15)
    assert 0.25 in prepare_region(near_region)._dilated
