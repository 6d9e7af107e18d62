"""Region integrals: cell sums against shapely point tests, Gaussian masses against references."""

import numpy as np
import pytest
import shapely
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.stats import multivariate_normal, norm
from shapely.geometry import MultiPolygon, Point, Polygon, box

from perception import BEVGrid, RegionSet
from perception.regions import as_region, cell_masks, cell_sums, gaussian_mass

GRID = BEVGrid(np.random.default_rng(0).random((200, 200)))
XX, YY = np.meshgrid(GRID.row_x(), GRID.col_y(), indexing="ij")


def star_polygon(rng, centre, r_min, r_max, n):
    """A random simple (star-shaped, generally concave) polygon."""
    angles = np.sort(rng.uniform(0, 2 * np.pi, n))
    radii = rng.uniform(r_min, r_max, n)
    return Polygon(np.c_[centre[0] + radii * np.cos(angles), centre[1] + radii * np.sin(angles)])


REGIONS = [
    box(0.1, -1.3, 20.2, 1.1),
    Point(3.3, -2.1).buffer(8.7).difference(Point(4.1, -1.0).buffer(2.9)),  # with a hole
    Polygon([(0.1, 0.1), (20.3, 1.1), (20.2, 2.3), (5.1, 0.7), (0.3, 8.2)]),  # concave
    MultiPolygon([box(0.1, 0.1, 3.3, 3.2), box(10.1, 10.2, 14.3, 12.1)]),
    box(-60.1, -5.2, 10.3, 3.1),  # partly outside the grid
    box(30.2, -80.3, 90.1, 80.2),  # mostly outside
    Polygon([(2.1, -0.03), (25.3, 0.41), (25.2, 0.52), (2.0, 0.13)]),  # thin sliver
]


def test_cell_masks_match_shapely_point_in_polygon():
    masks = cell_masks(GRID, RegionSet(REGIONS))
    for region, mask in zip(REGIONS, masks):
        np.testing.assert_array_equal(mask, shapely.contains_xy(region, XX, YY))


def test_cell_sums_match_masked_sums():
    values = GRID.probs[0]
    sums = cell_sums(GRID, values, RegionSet(REGIONS))
    expected = [values[shapely.contains_xy(r, XX, YY)].sum() for r in REGIONS]
    np.testing.assert_allclose(sums, expected, rtol=1e-10, atol=1e-9)


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**31), n=st.integers(3, 25))
def test_cell_masks_random_polygons(seed, n):
    rng = np.random.default_rng(seed)
    poly = star_polygon(rng, rng.uniform(-55, 55, 2), 0.2, rng.uniform(0.5, 30), n)
    if not poly.is_valid or poly.area == 0:
        return
    mask = cell_masks(GRID, RegionSet(poly))[0]
    np.testing.assert_array_equal(mask, shapely.contains_xy(poly, XX, YY))


# ----------------------------------------------------------------------------- Gaussian mass
def test_mass_of_boxes_under_axis_aligned_gaussians_has_closed_form():
    means = np.array([[1.0, 0.5], [10.0, -3.0], [0.0, 0.0]])
    sds = np.array([[0.63, 0.95], [2.0, 0.3], [0.05, 0.05]])
    covs = np.array([np.diag(s**2) for s in sds])
    boxes = [box(0, 0, 2, 1), box(-3, -3, 3, 3), box(5, 5, 6, 6), box(9.5, -3.1, 30, 0),
             box(-0.01, -0.2, 0.02, 0.3), box(-100, -100, 100, 100)]
    mass = gaussian_mass(means, covs, RegionSet(boxes))
    for k in range(len(means)):
        for m, b in enumerate(boxes):
            x0, y0, x1, y1 = b.bounds
            fx = norm.cdf(x1, means[k, 0], sds[k, 0]) - norm.cdf(x0, means[k, 0], sds[k, 0])
            fy = norm.cdf(y1, means[k, 1], sds[k, 1]) - norm.cdf(y0, means[k, 1], sds[k, 1])
            assert mass[k, m] == pytest.approx(fx * fy, abs=1e-9)


@pytest.mark.parametrize("rho", [-0.8, 0.3, 0.95])
def test_mass_of_quadrant_matches_bivariate_normal_cdf(rho):
    mean = np.array([2.0, -1.0])
    cov = np.array([[1.5, rho * np.sqrt(1.5 * 0.4)], [rho * np.sqrt(1.5 * 0.4), 0.4]])
    corner = np.array([2.7, -1.3])
    quadrant = box(-200, -200, *corner)
    got = gaussian_mass(mean[None], cov[None], RegionSet(quadrant))[0, 0]
    ref = multivariate_normal(mean, cov, abseps=1e-10, releps=1e-10).cdf(corner)
    assert got == pytest.approx(ref, abs=1e-7)


MC_N = 4_000_000


@pytest.mark.parametrize("region", REGIONS[1:4] + REGIONS[6:], ids=["hole", "concave", "multi",
                                                                    "sliver"])
def test_mass_matches_monte_carlo(region):
    # Tolerance: 4 standard errors of a 4e6-sample estimate (<= 1e-3 for any p).
    rng = np.random.default_rng(1)
    c = region.centroid
    mean = np.array([c.x + 0.7, c.y - 0.4])
    cov = np.array([[2.0, 0.9], [0.9, 1.1]])
    got = gaussian_mass(mean[None], cov[None], RegionSet(region))[0, 0]
    pts = rng.multivariate_normal(mean, cov, MC_N)
    p = shapely.contains_xy(region, pts[:, 0], pts[:, 1]).mean()
    assert abs(got - p) <= 4 * max(np.sqrt(p * (1 - p) / MC_N), 1 / MC_N)


def test_mean_on_an_edge_or_vertex_is_not_ambiguous():
    cov = np.diag([0.4, 0.9])
    on_edge = 0.5 * (norm.cdf(50, 2.0, 0.9**0.5) - norm.cdf(0.5, 2.0, 0.9**0.5))
    for mean, expected in [([1.0, 0.5], 0.25), ([1.0, 2.0], on_edge)]:
        got = gaussian_mass(np.array([mean]), cov[None], RegionSet(box(1.0, 0.5, 50, 50)))
        assert got[0, 0] == pytest.approx(expected, abs=1e-6)


@pytest.mark.parametrize("h", [0.0, 1e-10, 1e-4, 0.3, 2.0, 6.0])
@pytest.mark.parametrize("a", [-1e11, -40.0, -1.0, 0.2, 0.999, 1.001, 7.0, 1e6, 1e11])
def test_owens_t_against_quadrature(h, a):
    from scipy.integrate import quad

    from perception.regions import _owens_t

    # T(h, a) = 1/(2 pi) int_0^a exp(-h^2 (1 + x^2) / 2) / (1 + x^2) dx, integrated piecewise
    # over decades of x so that quadrature resolves the cut-off near x ~ 1/h.
    def f(x):
        return np.exp(-h * h * (1 + x * x) / 2) / (1 + x * x)

    edges = [0.0, 1.0] + [10.0**k for k in range(1, 12) if 10.0**k < abs(a)] + [abs(a)]
    edges = sorted(set(e for e in edges if e <= abs(a)))
    ref = sum(quad(f, lo, hi, epsabs=1e-16, epsrel=1e-13, limit=200)[0]
              for lo, hi in zip(edges[:-1], edges[1:])) / (2 * np.pi) * np.sign(a)
    assert _owens_t(np.array([h]), np.array([a]))[0] == pytest.approx(ref, abs=1e-12)


def test_degenerate_covariance_is_a_point_mass():
    got = gaussian_mass(np.array([[1.0, 1.0], [5.0, 5.0]]), np.zeros((2, 2, 2)),
                        RegionSet(box(0, 0, 2, 2)))
    np.testing.assert_allclose(got[:, 0], [1.0, 0.0], atol=1e-9)


@pytest.mark.parametrize(
    "region",
    [
        Polygon([(0, 0), (4, 0), (4, 3), (2, 1), (0, 3)]),  # concave
        Point(0, 0).buffer(3).difference(box(-1, -1, 1, 1)),  # square hole
        MultiPolygon([box(0, 0, 1, 1), box(1.3, 0, 2.3, 1)]),  # parts that merge when grown
        Polygon([(0, 0), (10, 0.2), (10, 0.25), (0, 0.05)]),  # thin sliver, sharp corners
    ],
    ids=["concave", "hole", "merging", "sliver"],
)
def test_dilation_contains_the_exact_minkowski_sum_and_is_tight(region):
    r = 0.25
    rs = RegionSet(region)
    grown = rs.dilated(r).geometries[0]
    exact = region.buffer(r, quad_segs=512)  # inscribed, within 1e-6 m of the exact sum
    assert grown.contains(exact.buffer(-1e-6))
    # Straight offsets are exact; only corners bulge, by at most r (1/cos(pi/32) - 1).
    bound = r * (1 / np.cos(np.pi / 32) - 1)
    assert shapely.hausdorff_distance(grown.boundary, exact.boundary, densify=0.01) < bound + 1e-6
    assert grown.area - exact.area < bound * exact.length
    assert rs.dilated(r) is rs.dilated(r)  # cached


def test_dilated_straight_edges_are_exact_for_overlap():
    # A box far from its corners: the Gaussian sees only a straight edge, so the dilated mass
    # equals the closed form of the box grown by r exactly.
    r, sd = 0.3, 0.2
    mass = gaussian_mass(np.array([[5.0, 1.0]]), np.array([np.eye(2) * sd**2]),
                         RegionSet(box(0, -10, 10, 0.8)).dilated(r))[0, 0]
    assert mass == pytest.approx(norm.cdf(0.8 + r, 1.0, sd), abs=1e-9)


@pytest.mark.parametrize(
    "region, match",
    [
        (Polygon(), "region is empty"),
        (Polygon([(0, 0), (1, 1), (1, 0), (0, 1)]), "region is invalid"),
        (Point(0, 0), "must be a Polygon"),
        (np.zeros((2, 2)), "shape"),
        ([[0, 0], [1, np.nan], [1, 1]], "NaN"),
    ],
)
def test_bad_regions_are_rejected(region, match):
    with pytest.raises(ValueError, match=match):
        as_region(region)


def test_bad_region_sets_and_radii():
    with pytest.raises(ValueError, match="regions must be a non-empty"):
        RegionSet([])
    with pytest.raises(ValueError, match=r"regions\[1\] is empty"):
        RegionSet([box(0, 0, 1, 1), Polygon()])
    with pytest.raises(ValueError, match="footprint_radius"):
        RegionSet(box(0, 0, 1, 1)).dilated(-0.1)


# ------------------------------------------------------------ singular and extreme covariances
def line_mass(mean, direction, sd, region):
    """Exact mass of the degenerate Gaussian mean + sd * u * direction (u ~ N(0, 1)) in
    ``region``: the normal probability of the intervals where that line lies in the region."""
    direction = np.asarray(direction, float) / np.linalg.norm(direction)
    u = 40.0
    line = shapely.LineString([mean - u * sd * direction, mean + u * sd * direction])
    pieces = line.intersection(region)
    parts = getattr(pieces, "geoms", [pieces])
    total = 0.0
    for part in parts:
        if part.is_empty or part.length == 0:
            continue
        xy = np.asarray(part.coords)
        s = (xy - mean) @ direction / sd
        total += norm.cdf(s.max()) - norm.cdf(s.min())
    return total


@pytest.mark.parametrize(
    "mean, var, angle, region",
    [
        ([0.0, 0.0], 1e6, np.pi / 4, box(0, 0, 1000, 1000)),  # the reported case
        ([500.0, 200.0], 1e6, np.pi / 4, REGIONS[1].buffer(100)),
        ([3.0, -1.0], 4.0, 0.3, REGIONS[2]),
        ([3.0, 0.2], 25.0, 0.0, REGIONS[6]),  # along a thin sliver
        ([1.0, 1.0], 9.0, 1.1, REGIONS[3]),  # two parts
        ([10.0, 2.0], 1e-4, 2.0, REGIONS[1]),
    ],
)
def test_singular_covariance_mass_is_the_exact_line_mass(mean, var, angle, region):
    v = np.array([np.cos(angle), np.sin(angle)])
    cov = var * np.outer(v, v)
    got = gaussian_mass(np.array([mean]), cov[None], RegionSet(region))[0, 0]
    exact = line_mass(np.array(mean), v, np.sqrt(var), region)
    assert got == pytest.approx(exact, abs=1e-6)
    # A hair-regularised covariance (an extra sd of 1e-7 of the largest one) agrees too.
    hair = gaussian_mass(np.array([mean]), (cov + 1e-14 * var * np.eye(2))[None],
                         RegionSet(region))[0, 0]
    assert got == pytest.approx(hair, abs=1e-6)


def test_singular_covariance_mass_matches_monte_carlo():
    # The reported case: [[1e6, 1e6], [1e6, 1e6]], variance 2e6 along the diagonal.
    mean, v, var = np.array([0.0, 0.0]), np.array([1.0, 1.0]) / np.sqrt(2), 2e6
    region = box(0, 0, 1000, 1000)
    got = gaussian_mass(mean[None], np.array([[[1e6, 1e6], [1e6, 1e6]]]), RegionSet(region))[0, 0]
    rng = np.random.default_rng(5)
    pts = mean + np.sqrt(var) * rng.standard_normal(200_000)[:, None] * v
    # Sampled points on the diagonal sit on the box's corner line: nudge them off it
    # perpendicular to the line, as the floor's micron thickness does (symmetrically).
    pts += 1e-9 * rng.standard_normal((len(pts), 1)) * np.array([v[1], -v[0]])
    mc = shapely.contains_xy(region, pts[:, 0], pts[:, 1]).mean()
    assert got == pytest.approx(mc, abs=4 * np.sqrt(mc * (1 - mc) / len(pts)))
    assert got == pytest.approx(norm.cdf(1000 * np.sqrt(2) / np.sqrt(2e6)) - 0.5, abs=1e-6)


def test_huge_and_tiny_covariances_are_right_or_refused():
    region = RegionSet(box(-5, -5, 5, 5))
    # sd 1e14 m: the box holds (10 / sd)^2 / (2 pi) of the mass, i.e. nothing measurable.
    got = gaussian_mass(np.zeros((1, 2)), np.array([1e28 * np.eye(2)]), region)[0, 0]
    assert 0.0 <= got < 1e-12
    got = gaussian_mass(np.array([[1e20, 0.0]]), np.array([1e28 * np.eye(2)]), region)[0, 0]
    assert 0.0 <= got < 1e-12
    # A huge covariance that still sees the region: product of normal CDFs.
    sd = 3e3
    got = gaussian_mass(np.array([[4e3, 0.0]]), np.array([sd**2 * np.eye(2)]),
                        RegionSet(box(0, -1e4, 1e4, 1e4)))[0, 0]
    assert got == pytest.approx((norm.cdf(2) - norm.cdf(-4 / 3)) * (2 * norm.cdf(1e4 / sd) - 1),
                                abs=1e-9)
    with pytest.raises(ValueError, match="covs has entries beyond"):
        gaussian_mass(np.zeros((1, 2)), np.array([1e31 * np.eye(2)]), region)
    # Exactly zero: a point mass, inside or outside.
    got = gaussian_mass(np.array([[1.0, 2.0], [9.0, 0.0]]), np.zeros((2, 2, 2)), region)[:, 0]
    np.testing.assert_allclose(got, [1.0, 0.0], atol=1e-12)


@pytest.mark.parametrize(
    "means, covs, exc, match",
    [
        (np.zeros((1, 2)), np.array([[[1.0, 0.5], [0.1, 1.0]]]), ValueError, "covs must be sym"),
        (np.zeros((1, 2)), np.array([[[1.0, 2.0], [2.0, 1.0]]]), ValueError, "covs must be pos"),
        (np.zeros((1, 2)), np.array([[[np.nan, 0], [0, 1.0]]]), ValueError, "covs contains NaN"),
        (np.zeros((1, 2)), np.zeros((1, 3, 3)), ValueError, "covs must have shape"),
        (np.zeros((2, 2)), np.zeros((1, 2, 2)), ValueError, "covs must hold one"),
        (np.zeros((1, 3)), np.zeros((1, 2, 2)), ValueError, "means must have shape"),
        (np.zeros((1, 2)), "cov", TypeError, "covs must be a numeric array"),
    ],
)
def test_gaussian_mass_refuses_bad_gaussians(means, covs, exc, match):
    with pytest.raises(exc, match=match):
        gaussian_mass(means, covs, RegionSet(box(0, 0, 1, 1)))


def test_gaussian_mass_wants_a_region_set():
    with pytest.raises(TypeError, match="regions must be a RegionSet"):
        gaussian_mass(np.zeros((1, 2)), np.eye(2)[None], box(0, 0, 1, 1))


def test_covariance_floor_invariant():
    from perception.gaussian import COV_FLOOR, regularise_covariance, regularise_covariances

    rng = np.random.default_rng(3)
    for _ in range(200):
        scale = 10.0 ** rng.uniform(-14, 29)
        angle = rng.uniform(0, np.pi)
        v = np.array([np.cos(angle), np.sin(angle)])
        ratio = rng.choice([0.0, 1e-20, 1e-13, 1e-11, 1e-3, 1.0])
        w = np.array([-v[1], v[0]])
        cov = scale * (np.outer(v, v) + ratio * np.outer(w, w))
        out = regularise_covariances(cov)
        lam = np.linalg.eigvalsh(out / np.abs(out).max()) * np.abs(out).max()
        floor = COV_FLOOR * max(1.0, lam[1])
        assert lam[0] >= 0.999 * floor  # up to the rounding of a 2x2 in float64
        assert np.array_equal(out, out.T)
        np.linalg.cholesky(out)
        if ratio >= 1e-11 and scale * ratio > 10 * COV_FLOOR:
            np.testing.assert_allclose(out, cov, rtol=1e-12, atol=0)  # untouched
        np.testing.assert_array_equal(regularise_covariance(cov), out)  # one rule
    regular = np.array([[0.3, 0.1], [0.1, 0.2]])
    assert regularise_covariance(regular) is regular


def test_preparation_cache_is_keyed_on_coordinates_and_bounded(monkeypatch):
    from perception import prepared
    from perception.regions import prepare_region

    a = box(0.5, 0.5, 3.5, 2.5)
    same = shapely.from_wkb(shapely.to_wkb(a))  # a new object, equal coordinates
    assert prepare_region(same) is prepare_region(a)
    moved = box(0.5, 0.5, 3.5, 2.5 + 1e-12)
    assert prepare_region(moved) is not prepare_region(a)
    assert prepare_region(moved).bounds[3] == 2.5 + 1e-12
    monkeypatch.setattr(prepared, "CACHE_SIZE", 3)
    for i in range(6):
        prepare_region(box(i, 0, i + 1, 1))
    assert len(prepared._CACHE) <= 3
    # Evicted or not, answers are the same.
    got = cell_sums(GRID, GRID.probs[0], RegionSet([box(0, 0, 1, 1), box(5, 0, 6, 1)]))
    inside = [shapely.contains_xy(box(x, 0, x + 1, 1), XX, YY) for x in (0, 5)]
    np.testing.assert_allclose(got, [GRID.probs[0][m].sum() for m in inside], rtol=1e-12)


def test_a_list_of_fresh_polygons_finds_each_ones_preparation():
    from perception import prepared
    from perception.occupancy import as_region_set
    from perception.regions import prepare_region

    ring = MultiPolygon([box(0, 0, 1, 1), box(2, 0, 3, 1)])
    holed = Polygon([(0, 0), (6, 0), (6, 6), (0, 6)], [[(2, 2), (4, 2), (4, 4), (2, 4)]])
    # Same coordinates, other structure (invalid as a region, but a key all the same).
    xy = shapely.get_coordinates(holed)
    flat = MultiPolygon([Polygon(xy[:5]), Polygon(xy[5:])])
    assert prepared._key(flat) == prepared._key(holed)
    geoms = [box(0.5, 0.5, 3.5, 2.5), ring, holed, flat, shapely.Polygon()]
    # The batched keys are the one-by-one keys (an empty geometry has no coordinates).
    assert prepared._keys(geoms) == [prepared._key(g) for g in geoms]
    known = [prepare_region(g) for g in geoms[:3]]
    fresh = [shapely.from_wkb(shapely.to_wkb(g)) for g in geoms[:4]]
    found = prepared.cached_many([*fresh, "not a geometry", np.zeros((3, 2))])
    # The colliding key finds the holed polygon's bucket, but equality keeps them apart.
    assert found[:3] == known and found[3:] == [None, None, None]
    fresh = fresh[:3]
    regions, single = as_region_set(fresh)
    assert not single and regions.prepared == tuple(known)


def test_as_regions_checks_as_as_region_does():
    # The vectorised checks accept what as_region accepts and, for each kind of bad region,
    # raise as_region's own error naming the region's position.
    from shapely.geometry import LineString
    from shapely.geometry import Polygon as P

    from perception.regions import MAX_COORDINATE, as_region, as_regions

    good = [box(0, 0, 1, 1), box(2, 0, 3, 2).union(box(5, 5, 6, 6))]
    out = as_regions(good, "corridor")
    assert list(out) == [as_region(g) for g in good]
    bad = [P([(0, 0), (1, 1), (1, 0), (0, 1)]),  # self-intersecting
           P(), LineString([(0, 0), (1, 1)]), box(0, 0, 2 * MAX_COORDINATE, 1),
           P([(0, 0), (1, 0), (2, 0)]), P([(0, 0), (np.nan, 0), (1, 1)])]
    for b in bad:
        with pytest.raises(ValueError) as expected:
            as_region(b, "corridor 1")
        with pytest.raises(ValueError) as got:
            as_regions([good[0], b], "corridor")
        assert str(got.value) == str(expected.value)
    with pytest.raises(TypeError, match="corridor 1"):
        as_regions([good[0], "not a polygon"], "corridor")


def test_a_list_found_whole_is_the_list_of_its_items_preparations():
    # A list whose items were all found is remembered whole; a list with the same coordinates
    # but one item of another structure must not be served from it.
    from perception import prepared
    from perception.regions import prepare_region

    holed = Polygon([(0, 0), (6, 0), (6, 6), (0, 6)], [[(2, 2), (4, 2), (4, 4), (2, 4)]])
    xy = shapely.get_coordinates(holed)
    flat = MultiPolygon([Polygon(xy[:5]), Polygon(xy[5:])])
    geoms = [box(10, 0, 11, 1), holed]
    known = [prepare_region(g) for g in geoms]
    first = prepared.cached_many([shapely.from_wkb(shapely.to_wkb(g)) for g in geoms])
    again = prepared.cached_many([shapely.from_wkb(shapely.to_wkb(g)) for g in geoms])
    assert first == known and again == known
    key = prepared._list_key(geoms)
    assert key in prepared._LISTS
    other = [shapely.from_wkb(shapely.to_wkb(geoms[0])), flat]
    assert prepared._list_key(other) == key  # same coordinates and counts: same key
    assert prepared.cached_many(other) == [known[0], None]
    # The list key is the same as the one the per-item keys come with.
    assert prepared._list_keys(geoms)[0] == key
    prepared.clear_cache()
    assert prepared.cached_many(geoms) == [None, None] and not prepared._LISTS
