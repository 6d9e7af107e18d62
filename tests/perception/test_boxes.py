"""Oriented-box footprints: exact Minkowski sums, heading quadrature, overlap vs Monte Carlo."""

import math

import numpy as np
import pytest
import shapely
import shapely.affinity
from shapely.geometry import Point, Polygon, box

from perception import BoxExtent, Detection, Extent, overlap_probability
from perception.boxes import (
    DROPPED_WEIGHT,
    box_dilation,
    box_dilations,
    covered_runs,
    heading_nodes,
    query_nodes,
)
from perception.prepared import oriented_edges

RNG_SEED = 20261215


def mc_overlap(mean, cov, extent, region, n=40000, seed=RNG_SEED):
    """Monte Carlo: sample centres and headings, build the boxes, intersect with shapely.

    Returns the hit rate and its standard error.
    """
    rng = np.random.default_rng(seed)
    centres = rng.multivariate_normal(mean, cov, n)
    theta = extent.heading + extent.heading_sd * rng.standard_normal(n)
    half = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]]) * [extent.length / 2, extent.width / 2]
    c, s = np.cos(theta), np.sin(theta)
    # corner = R(theta) @ half: x = c hx - s hy, y = s hx + c hy.
    x = c[:, None] * half[None, :, 0] - s[:, None] * half[None, :, 1] + centres[:, :1]
    y = s[:, None] * half[None, :, 0] + c[:, None] * half[None, :, 1] + centres[:, 1:]
    hit = shapely.intersects(shapely.polygons(np.stack([x, y], axis=-1)), region)
    p = hit.mean()
    return p, math.sqrt(max(p * (1 - p), 1.0 / n) / n)


CAR = dict(length=4.5, width=1.9)
CONCAVE = Polygon([(0, 0), (6, 0), (6, 6), (4, 6), (4, 2), (0, 2)])  # an L
REGIONS = {
    # a 0.3 m strip beside the car's long side
    "thin": (box(-10.0, 1.2, 10.0, 1.5), [0.0, 0.0], [[0.2, 0.05], [0.05, 0.1]]),
    # an L whose inner corner the car's nose reaches around
    "concave": (CONCAVE, [2.0, 3.6], [[0.3, 0.0], [0.0, 0.2]]),
    # a small square well beyond the centre's spread, reached only by the car's end
    "far": (box(3.2, -0.5, 3.8, 0.5), [0.0, 0.3], [[0.15, 0.0], [0.0, 0.15]]),
}


@pytest.mark.parametrize("name", sorted(REGIONS))
@pytest.mark.parametrize("heading, heading_sd", [(0.3, 0.0), (0.3, 0.1), (-0.2, 0.4)])
def test_box_overlap_matches_monte_carlo(name, heading, heading_sd):
    region, mean, cov = REGIONS[name]
    extent = BoxExtent(**CAR, heading=heading, heading_sd=heading_sd)
    det = Detection(mean, cov, 1.0, extent=extent)
    p = overlap_probability(det, region)
    q, se = mc_overlap(np.array(mean), np.array(cov), extent, region)
    assert 0.01 < q < 0.99, "a case should not be trivially 0 or 1"
    assert abs(p - q) < 4 * se, (name, p, q, se)


def test_box_beats_discs_beside_and_ahead_of_a_car():
    """Beside the long side the circumscribed disc over-states the overlap; ahead of the nose
    the inscribed disc under-states it; the box agrees with Monte Carlo in both."""
    extent = BoxExtent(**CAR, heading=0.0)
    mean, cov = np.zeros(2), np.diag([0.1, 0.02])
    side = box(-10.0, 1.2, 10.0, 1.6)  # the car's side is at y = 0.95
    ahead = box(2.1, -3.0, 2.5, 3.0)  # its nose is at x = 2.25
    for region, disc in ((side, extent.circumscribed_radius), (ahead, extent.inscribed_radius)):
        q, se = mc_overlap(mean, cov, extent, region)
        p_box = overlap_probability(Detection(mean, cov, 1.0, extent=extent), region)
        p_disc = overlap_probability(Detection(mean, cov, 1.0, extent=Extent.disc(disc)), region)
        assert abs(p_box - q) < 4 * se
        if region is side:
            assert q < 0.1 and p_disc > 0.99  # circumscribed: a car beside is "always" there
        else:
            assert q > 0.6 and p_disc < 0.01  # inscribed: a car's nose is "never" there


def test_minkowski_sum_is_exact_for_concave_regions_with_holes():
    """x lies in R ⊕ B exactly when the box centred at x meets R (checked point by point)."""
    outer = Polygon([(0, 0), (10, 0), (10, 8), (6, 8), (6, 3), (0, 3)],
                    holes=[[(7, 1), (9, 1), (9, 2), (7, 2)]])
    extent = BoxExtent(2.0, 0.6, 0.7)
    grown = box_dilation(outer, extent.length, extent.width, extent.heading)
    rng = np.random.default_rng(1)
    pts = rng.uniform([-3, -3], [13, 11], size=(3000, 2))
    boxes = shapely.polygons(extent.corners()[None] + pts[:, None, :])
    meets = shapely.intersects(boxes, outer)
    inside = shapely.covers(grown, shapely.points(pts))
    # Points within 1e-9 m of the boundary may go either way.
    near = shapely.distance(grown.boundary, shapely.points(pts)) < 1e-9
    assert np.array_equal(meets[~near], inside[~near])
    # The 2 x 1 hole is no larger than the box's reach: it is filled.
    assert grown.covers(Point(8, 1.5))


def test_axis_aligned_box_sum_is_the_grown_rectangle():
    grown = box_dilation(box(0, 0, 3, 1), 2.0, 1.0, 0.0)
    assert grown.symmetric_difference(box(-1, -0.5, 4, 1.5)).area < 1e-9


def test_overlap_is_pi_periodic_in_heading_and_exact_at_fixed_heading():
    region, mean, cov = REGIONS["concave"]
    a = overlap_probability(Detection(mean, cov, 1.0, extent=BoxExtent(**CAR, heading=0.4)),
                            region)
    b = overlap_probability(Detection(mean, cov, 1.0,
                                      extent=BoxExtent(**CAR, heading=0.4 + math.pi)), region)
    assert abs(a - b) < 1e-9


def _fixed_heading(mean, cov, region, theta):
    return overlap_probability(Detection(mean, cov, 1.0, extent=BoxExtent(**CAR, heading=theta)),
                               region)


@pytest.mark.parametrize("heading_sd", [0.05, 0.15, 0.3])
def test_heading_quadrature_within_stated_bound(heading_sd):
    """Quadrature against a 400-node midpoint rule over one period with the wrapped normal."""
    region, mean, cov = REGIONS["thin"]
    p = overlap_probability(
        Detection(mean, cov, 1.0, extent=BoxExtent(**CAR, heading=0.3, heading_sd=heading_sd)),
        region)
    n = 400
    offsets = (np.arange(n) + 0.5) * np.pi / n - np.pi / 2
    z = (offsets[:, None] + np.pi * np.arange(-5, 6)) / heading_sd
    w = np.exp(-0.5 * z * z).sum(axis=1)
    w /= w.sum()
    ref = sum(wi * _fixed_heading(mean, cov, region, 0.3 + o) for o, wi in zip(offsets, w)
              if wi > 1e-12)
    assert abs(p - ref) < 1e-3


def test_gauss_hermite_nodes_reproduce_normal_moments():
    angles, weights = heading_nodes(0.5, 0.1)
    assert weights.sum() == pytest.approx(1.0)
    assert weights @ angles == pytest.approx(0.5)
    assert weights @ (angles - 0.5) ** 2 == pytest.approx(0.01)
    assert weights @ (angles - 0.5) ** 4 == pytest.approx(3e-4)
    angles, weights = heading_nodes(0.5, 0.0)
    assert angles.tolist() == [0.5] and weights.tolist() == [1.0]


def test_periodic_rule_reproduces_wrapped_normal_moment():
    """E cos(2(θ - μ)) = exp(-2 sd²) for θ ~ N(μ, sd²), a π-periodic integrand."""
    for sd in (0.4, 1.0):
        angles, weights = heading_nodes(0.2, sd)
        assert weights @ np.cos(2 * (angles - 0.2)) == pytest.approx(math.exp(-2 * sd**2),
                                                                      abs=1e-9)


def test_region_occupancy_uses_the_box():
    """The ROQ of a Perception with box detections is the formula over box overlaps."""
    from perception import Perception

    region, mean, cov = REGIONS["far"]
    d1 = Detection(mean, cov, 0.8, extent=BoxExtent(**CAR, heading=0.1, heading_sd=0.05))
    d2 = Detection([0.5, -1.0], np.eye(2) * 0.2, 0.6)
    per = Perception.from_detections([[d1, d2]], footprint_radius=0.3)
    o1, o2 = overlap_probability(d1, region), overlap_probability(d2, region, 0.3)
    expected = 1 - (1 - 0.8 * o1) * (1 - 0.6 * o2)
    assert per.occupancy(region) == pytest.approx(expected, abs=1e-12)
    assert per.occupancy([region, box(50, 50, 51, 51)])[0] == pytest.approx(expected, abs=1e-12)


@pytest.mark.parametrize("kwargs, field", [
    (dict(length=0.0, width=1.0, heading=0.0), "length"),
    (dict(length=-1.0, width=1.0, heading=0.0), "length"),
    (dict(length=4.0, width=0.0, heading=0.0), "width"),
    (dict(length=4.0, width=math.inf, heading=0.0), "width"),
    (dict(length=4.0, width=1.0, heading=math.nan), "heading"),
    (dict(length=4.0, width=1.0, heading=0.0, heading_sd=-0.1), "heading_sd"),
    (dict(length=4.0, width=1.0, heading=0.0, heading_sd=math.nan), "heading_sd"),
])
def test_bad_boxes_raise_value_error_naming_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field):
        BoxExtent(**kwargs)


def test_bad_box_types_raise_type_error_naming_the_field():
    with pytest.raises(TypeError, match="length"):
        BoxExtent("4.5", 1.9, 0.0)
    with pytest.raises(ValueError, match="extent"):
        Detection([0, 0], np.eye(2), 1.0, extent=(4.5, 1.9))


def test_box_offers_its_circumscribed_disc_to_disc_only_code():
    extent = BoxExtent(4.0, 3.0, 1.0)
    assert extent.radii == (2.5,) and extent.weights == (1.0,)
    assert extent.inscribed_radius == 1.5


# ---------------------------------------------------------------------------------------------
# The vectorised quadrature (box_dilations, covered_runs, query_nodes) against the per-node path
HOLED = Polygon([(0, 0), (10, 0), (10, 8), (6, 8), (6, 3), (0, 3)],
                holes=[[(7, 1), (9, 1), (9, 2), (7, 2)]])
ARC = Polygon([(0, 0), (4, 0.5), (8, 2), (11, 4.5), (13, 8), (11, 8.6), (9.2, 5.8),
               (6.8, 3.9), (3.6, 2.6), (0, 2)])  # a corridor-like turn: convex and concave sides


@pytest.mark.parametrize("region", [CONCAVE, HOLED, ARC, box(0, 0, 3, 1)])
def test_runs_cover_every_edge_once_and_lie_in_the_region(region):
    runs = covered_runs(region)
    edges = {tuple(np.round(np.r_[r[i], r[i + 1]], 12)) for r in runs for i in range(len(r) - 1)}
    want = {tuple(np.round(e, 12)) for e in oriented_edges(region)}
    assert edges == want and sum(len(r) - 1 for r in runs) == len(want)
    for r in runs:
        assert region.covers(shapely.convex_hull(shapely.multipoints(r)))
    if region is ARC:
        assert len(runs) < len(want)  # the convex side is one piece


@pytest.mark.parametrize("region", [CONCAVE, HOLED, ARC])
def test_vectorised_sums_equal_the_edge_by_edge_sum(region):
    headings = np.linspace(-1.4, 1.9, 9)
    grown = box_dilations(region, 2.6, 0.9, headings)
    for g, theta in zip(grown, headings):
        ref = box_dilation(region, 2.6, 0.9, theta)
        assert g.symmetric_difference(ref).area < 1e-9
        assert abs(g.area - ref.area) < 1e-9


def per_node(mean, cov, extent, region):
    """The overlap node by node over the full quadrature of heading_nodes."""
    angles, weights = heading_nodes(extent.heading, extent.heading_sd)
    return sum(w * _fixed_heading(mean, cov, region, a) for a, w in zip(angles, weights))


@pytest.mark.parametrize("heading_sd", [0.0, 0.08, 0.16])
def test_box_group_overlap_equals_the_per_node_quadrature(heading_sd):
    # Each region partly reached: beside the arc, the holed L's end, a strip above.
    regions = [ARC, shapely.affinity.translate(HOLED, 12.3, 0), box(-10.0, 3.6, 10.0, 3.9)]
    mean, cov = np.array([9.5, 0.5]), np.array([[0.6, 0.1], [0.1, 0.3]])
    extent = BoxExtent(**CAR, heading=0.7, heading_sd=heading_sd)
    from perception import RegionSet
    from perception.boxes import BoxGroup

    got = BoxGroup(mean[None], cov[None], [extent]).overlap(RegionSet(regions))[0]
    want = np.array([per_node(mean, cov, extent, r) for r in regions])
    assert np.all((want > 1e-3) & (want < 0.999))
    # Fixed headings: the same sum; uncertain ones: the dropped weights (at most 1e-6) apart.
    tol = 1e-9 if heading_sd == 0.0 else 2 * DROPPED_WEIGHT
    np.testing.assert_allclose(got, want, rtol=0, atol=tol)


def test_query_nodes_drop_at_most_their_weight():
    for sd in (0.05, 0.1, 0.16, 0.3):
        angles, weights = heading_nodes(0.2, sd)
        a, w = query_nodes(angles, weights)
        assert w.sum() == pytest.approx(1.0, abs=1e-12) and np.all(np.isin(a, angles))
        assert 1.0 - weights[np.isin(angles, a)].sum() <= DROPPED_WEIGHT
    assert len(query_nodes(*heading_nodes(0.0, 0.16))[0]) == 32  # of 64
