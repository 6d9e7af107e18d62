"""Fuzzed regions: every ROQ on any geometry is right (against independent computations) or a
TypeError/ValueError naming the region."""

import numpy as np
import pytest
import shapely
from hypothesis import HealthCheck, Phase, example, given, settings
from hypothesis import strategies as st
from shapely.geometry import GeometryCollection, LineString, MultiPolygon, Point, Polygon, box

from perception import BEVGrid, Detection, Perception, RegionSet, perceive
from perception.regions import as_region, cell_sums

RNG = np.random.default_rng(1)
GRID = BEVGrid(RNG.random((60, 60)) * 0.2, resolution=0.5, origin=(29.5, 29.5))
XX, YY = np.meshgrid(GRID.row_x(), GRID.col_y(), indexing="ij")
DETS = [Detection([3.0, 1.0], [[0.4, 0.1], [0.1, 0.3]], 0.7),
        Detection([-5.0, 4.0], [[2.0, 1.99], [1.99, 2.0]], 0.5),  # nearly singular
        Detection([6.0, -6.0], [[1.0, 1.0], [1.0, 1.0]], 0.9)]  # singular
PERC = Perception.from_detections([DETS], footprint_radius=0.25)
# No shrinking: each example costs milliseconds (new geometry is dilated), and a failure is
# reported with its generated input anyway.
PERCEIVED = perceive(GRID)
SETTINGS = settings(max_examples=20, deadline=None, phases=[Phase.explicit, Phase.generate],
                    suppress_health_check=[HealthCheck.too_slow])

coord = st.floats(-20, 20, allow_nan=False, allow_infinity=False)
far = st.floats(-1e6, 1e6, allow_nan=False, allow_infinity=False)


@st.composite
def geometries(draw):
    kind = draw(st.sampled_from(["polygon", "box", "hole", "multi", "far", "huge", "point",
                                 "line", "collection", "empty", "vertices", "beyond"]))
    if kind == "polygon":  # random vertex order: often self-intersecting
        return Polygon(draw(st.lists(st.tuples(coord, coord), min_size=3, max_size=8)))
    if kind == "box":
        x0, y0 = draw(coord), draw(coord)
        return box(x0, y0, x0 + draw(st.floats(0, 15)), y0 + draw(st.floats(0, 15)))
    if kind == "hole":
        x0, y0, r = draw(coord), draw(coord), draw(st.floats(1, 10))
        return Point(x0, y0).buffer(r).difference(Point(x0, y0).buffer(r * draw(
            st.floats(0.1, 0.9))))
    if kind == "multi":
        x0, y0 = draw(coord), draw(coord)
        return MultiPolygon([box(x0, y0, x0 + 2, y0 + 2), box(x0 + 3, y0, x0 + 5, y0 + 1)])
    if kind == "far":
        x0, y0 = draw(far), draw(far)
        return box(x0, y0, x0 + 10, y0 + 5)
    if kind == "huge":
        return box(-draw(st.floats(1e3, 1e8)), -1e4, draw(st.floats(1e3, 1e8)), 1e4)
    if kind == "point":
        return Point(draw(coord), draw(coord))
    if kind == "line":
        return LineString([(draw(coord), draw(coord)), (draw(coord), draw(coord))])
    if kind == "collection":
        return GeometryCollection([box(0, 0, 1, 1), Point(3, 3)])
    if kind == "empty":
        return Polygon()
    if kind == "vertices":
        return draw(st.lists(st.tuples(coord, coord), min_size=0, max_size=6))
    return box(0, 0, 2e9, 1)  # "beyond": coordinates past MAX_COORDINATE


def independent_p_uo(geom):
    """Cell sums by point-in-polygon, as (open, closed) region: the library counts a centre on
    the boundary on one side only (half-open scanlines, so that tiles partition the cells)."""
    strict = shapely.contains_xy(geom, XX, YY)
    closed = shapely.intersects_xy(geom, XX, YY)
    return (float(GRID.probs[0][strict].sum() / 5.0), float(GRID.probs[0][closed].sum() / 5.0))


def independent_overlap(geom, n=4000):
    """Monte Carlo of footprint contact from each detection's own Gaussian."""
    rng = np.random.default_rng(0)
    out = []
    for d in DETS:
        pts = rng.multivariate_normal(d.mean, d.cov, size=n)
        dist = shapely.distance(geom, shapely.points(pts))
        out.append(np.mean(dist <= 0.25))
    return np.array(out)


@SETTINGS
@given(geometries())
@example(box(1.25, 8.698, 11.175, 9.798))  # a side through a column of cell centres
def test_any_region_gets_a_right_answer_or_a_named_error(region):
    try:
        geom = as_region(region)
    except (TypeError, ValueError) as exc:
        assert "region" in str(exc)
        # (An empty list is an empty vertex array to as_region, an empty batch to a query.)
        with pytest.raises((TypeError, ValueError), match="region"):
            PERC.occupancy(region)
        return
    # p_uo against per-cell point-in-polygon sums.
    got = cell_sums(GRID, GRID.probs[0], RegionSet(geom))[0] / 5.0
    lo, hi = independent_p_uo(geom)
    if lo == hi:  # no cell centre on the boundary: one right answer
        assert got == pytest.approx(lo, abs=1e-9)
    else:
        assert lo - 1e-9 <= got <= hi + 1e-9
    # Overlap against Monte Carlo (4000 samples: 4 standard errors, plus the 0.5%-of-radius
    # corner bulge of the dilation, worth at most a few 1e-3 here).
    q = PERC.query(geom)
    mc = independent_overlap(geom)
    tol = 4 * np.sqrt(np.maximum(mc * (1 - mc), 1e-3) / 4000) + 5e-3
    np.testing.assert_array_less(np.abs(q.overlap[:, 0] - mc), tol)
    roq = PERC.occupancy(geom)
    assert 0.0 <= roq <= 1.0
    assert roq == pytest.approx(1 - np.prod(1 - q.presence * q.overlap[:, 0]), abs=1e-12)


@SETTINGS
@given(st.lists(geometries(), min_size=1, max_size=4))
def test_lists_of_regions_are_all_checked(regions):
    perc = PERCEIVED
    try:
        valid = [as_region(r, f"region[{i}]") for i, r in enumerate(regions)]
    except (TypeError, ValueError) as exc:
        with pytest.raises(type(exc), match=r"region\[\d\]"):
            perc.occupancy(regions)
        return
    many = perc.occupancy(regions)
    one = [perc.occupancy(g) for g in valid]
    np.testing.assert_allclose(many, one, rtol=0, atol=1e-12)
