"""Property test: the box rasteriser and the on-grid test agree with shapely on random boxes."""

from __future__ import annotations

import numpy as np
import shapely
from hypothesis import given, settings
from hypothesis import strategies as st

from perception.nuscenes import Boxes, boxes_on_grid, rasterise_boxes
from tests.perception import test_nuscenes_tiny as tiny

# a small grid keeps shapely fast: 40 x 30 cells of 0.5 m, ego at the centre
SHAPE = (40, 30)
ORIGIN = ((SHAPE[0] - 1) / 2, (SHAPE[1] - 1) / 2)

box = st.tuples(
    st.floats(-14.0, 14.0), st.floats(-11.0, 11.0),        # centre: some boxes cross the edge
    st.floats(-np.pi, np.pi),                                # heading
    st.floats(0.2, 8.0), st.floats(0.2, 3.0),                # length, width
)


def _cells(rule):
    """All cells of the small grid tested against one polygon with shapely."""
    ii, jj = np.meshgrid(np.arange(SHAPE[0]), np.arange(SHAPE[1]), indexing="ij")
    cx, cy = (ORIGIN[0] - ii) * 0.5, (ORIGIN[1] - jj) * 0.5
    if rule == "overlap":
        return shapely.box(cx - 0.25, cy - 0.25, cx + 0.25, cy + 0.25)
    return shapely.points(cx, cy)


@settings(max_examples=40, deadline=None)
@given(st.lists(box, min_size=1, max_size=4), st.sampled_from(["overlap", "centre"]))
def test_rasterise_matches_shapely(boxes, rule):
    arr = np.array(boxes)
    b = Boxes(arr[:, :2], arr[:, 2], arr[:, 3], arr[:, 4])
    got = rasterise_boxes(b, SHAPE, 0.5, ORIGIN, rule=rule)
    cells = _cells(rule)
    expected = np.zeros(SHAPE, dtype=bool)
    for x, y, h, length, width in boxes:
        poly = tiny.footprint(x, y, h, length, width)
        # cells touching the box (or centres on its edge) could go either way in floating
        # point: such rare draws are not judged
        near = shapely.distance(poly.boundary, cells) < 1e-9
        if rule == "overlap":
            area = shapely.area(shapely.intersection(poly, cells))
            if (near & (area < 1e-9)).any():
                return
            expected |= area > 0
        else:
            if near.any():
                return
            expected |= shapely.covers(poly, cells)
    np.testing.assert_array_equal(got, expected)


@settings(max_examples=40, deadline=None)
@given(st.lists(box, min_size=1, max_size=6))
def test_on_grid_matches_shapely(boxes):
    arr = np.array(boxes)
    b = Boxes(arr[:, :2], arr[:, 2], arr[:, 3], arr[:, 4])
    x0, x1 = (ORIGIN[0] - SHAPE[0] + 0.5) * 0.5, (ORIGIN[0] + 0.5) * 0.5
    y0, y1 = (ORIGIN[1] - SHAPE[1] + 0.5) * 0.5, (ORIGIN[1] + 0.5) * 0.5
    extent = shapely.box(x0, y0, x1, y1)
    polys = [tiny.footprint(*p) for p in boxes]
    areas = np.array([shapely.area(shapely.intersection(p, extent)) for p in polys])
    near = np.array([shapely.distance(p, extent.boundary) < 1e-9 for p in polys])
    if (near & (areas < 1e-9)).any():
        return
    np.testing.assert_array_equal(boxes_on_grid(b, SHAPE, 0.5, ORIGIN), areas > 0)
    # and an object on the grid marks at least one cell
    occ = [rasterise_boxes(b.select(np.arange(len(b)) == i), SHAPE, 0.5, ORIGIN).any()
           for i in range(len(b))]
    np.testing.assert_array_equal(occ, areas > 0)
