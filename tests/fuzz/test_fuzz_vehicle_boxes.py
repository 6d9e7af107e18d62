"""Property tests of the simulator's box geometry: rasterising and the blurred box."""

from __future__ import annotations

import math

import numpy as np
import shapely
from hypothesis import given, settings
from hypothesis import strategies as st

from perception import BEVGrid
from perception.scenes.render import box_patches
from perception.scenes.vehicles import rasterise_boxes

GRID = BEVGrid(np.zeros((1, 40, 40)), 0.5, (19.5, 19.5))

coord = st.floats(-12.0, 12.0, allow_nan=False)
side = st.floats(0.1, 7.0, allow_nan=False)
angle = st.floats(-math.pi, math.pi, allow_nan=False)


@settings(max_examples=60, deadline=None)
@given(x=coord, y=coord, heading=angle, length=side, width=side)
def test_rasterised_box_is_the_cells_shapely_says_it_meets(x, y, heading, length, width):
    ours = np.zeros(GRID.shape, dtype=bool)
    rasterise_boxes(ours, GRID, [[x, y]], [heading], [length], [width])
    c, s = math.cos(heading), math.sin(heading)
    box = shapely.Polygon([(x + c * a - s * b, y + s * a + c * b)
                           for a, b in ((length / 2, width / 2), (-length / 2, width / 2),
                                        (-length / 2, -width / 2), (length / 2, -width / 2))])
    xs, ys = GRID.row_x(), GRID.col_y()
    rr, cc = np.meshgrid(np.arange(40), np.arange(40), indexing="ij")
    cells = shapely.box(xs[rr] - 0.25, ys[cc] - 0.25, xs[rr] + 0.25, ys[cc] + 0.25)
    area = shapely.area(shapely.intersection(cells, box))
    # Cells touching the box only along an edge or at a corner (area 0) are not occupied;
    # slivers below 1e-9 m² are where floating point may go either way.
    sure = (area > 1e-9) | (area == 0)
    np.testing.assert_array_equal(ours[sure], area[sure] > 0)


@settings(max_examples=40, deadline=None)
@given(r=st.floats(8.0, 12.0), c=st.floats(8.0, 12.0), heading=angle,
       length=st.floats(1.0, 10.0), width=st.floats(1.0, 4.0), blur=st.floats(0.75, 2.0))
def test_blurred_box_is_a_probability_with_the_box_area(r, c, heading, length, width, blur):
    _, idx, cover = next(box_patches([[r, c]], [heading], [length], [width], [blur],
                                     (200, 200)))
    assert np.all((cover >= 0) & (cover <= 1))
    # Its sum over the cells is the box's area in cells (the mass the presence counts):
    # sampling a smooth density at the cell centres sums to its integral, up to an aliasing
    # error ~exp(-2 pi^2 blur^2), below 2e-5 from 0.75 cells on (the default blur, 0.35 m
    # with the cell's own width added at 0.5 m, is 0.76 cells).
    assert abs(cover.sum() - length * width) < 1e-3 * length * width + 1e-6
