"""Fuzzed one-by-one queries: a region asked alone, in any order, on a Perception whose
predecessor asked other regions (the batched cohort and the kept ROQs), answers what the
composition of the independent terms gives, and a list of fresh copies answers the same."""

import numpy as np
import shapely
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st
from shapely.geometry import box

from perception import BEVGrid, Detection, GridUndetected, Perception
from perception.occupancy import region_occupancy, undetected_probability

RNG = np.random.default_rng(3)
GRID = BEVGrid(RNG.random((40, 40)) * 0.3, resolution=0.5, origin=(19.5, 19.5))
SETTINGS = settings(max_examples=15, deadline=None, phases=[Phase.explicit, Phase.generate],
                    suppress_health_check=[HealthCheck.too_slow])

coord = st.floats(-9, 9, allow_nan=False, allow_infinity=False)
size = st.floats(0.2, 8, allow_nan=False, allow_infinity=False)
boxes = st.lists(st.tuples(coord, coord, size, size), min_size=1, max_size=6)


@st.composite
def detections(draw):
    n = draw(st.integers(0, 4))
    out = []
    for _ in range(n):
        x, y = draw(coord), draw(coord)
        sx, sy = draw(size), draw(size)
        rho = draw(st.floats(-0.9, 0.9))
        cov = [[0.1 * sx * sx, 0.1 * rho * sx * sy], [0.1 * rho * sx * sy, 0.1 * sy * sy]]
        mask = np.zeros(GRID.shape, dtype=bool)
        r0, c0 = draw(st.integers(0, 35)), draw(st.integers(0, 35))
        mask[r0:r0 + draw(st.integers(1, 5)), c0:c0 + draw(st.integers(1, 5))] = True
        out.append(Detection([x, y], cov, draw(st.floats(0, 1)), mask=mask))
    return out


def perception_of(dets):
    """A new Perception (new detection objects, so no prefix sums are shared) of ``dets``."""
    dets = [Detection(d.mean, d.cov, d.presence, mask=d.mask.copy()) for d in dets]
    return Perception([dets], GridUndetected(GRID, [dets], 5.0), grid=GRID)


@SETTINGS
@given(detections(), boxes, boxes, st.randoms(use_true_random=False))
def test_one_by_one_answers_the_composition_in_any_order(dets, before, after, rnd):
    first = [box(x, y, x + w, y + h) for x, y, w, h in before]
    regions = first + [box(x, y, x + w, y + h) for x, y, w, h in after]
    previous = perception_of(dets)
    for g in first:
        previous.occupancy(g)
    per = perception_of(dets)
    order = list(range(len(regions)))
    rnd.shuffle(order)
    got = {}
    for i in order:  # fresh copies, each asked twice: the kept answer is the same number
        g = shapely.from_wkb(shapely.to_wkb(regions[i]))
        got[i] = per.occupancy(g)
        assert per.occupancy(g) == got[i]
    loop = np.array([got[i] for i in range(len(regions))])
    objs = per.objects(0)
    p_uo = undetected_probability(GRID, objs, regions)
    direct = region_occupancy(regions, objs, p_uo, footprint_radius=per.footprint_radius)
    np.testing.assert_allclose(loop, direct, rtol=0, atol=1e-12)
    listed = per.occupancy([shapely.from_wkb(shapely.to_wkb(g)) for g in regions])
    np.testing.assert_allclose(listed, direct, rtol=0, atol=1e-12)
    assert np.all((loop >= 0) & (loop <= 1))
