"""The tube's corridor set: the same regions and answers as a RegionSet validated one by one."""

import numpy as np
import pytest
import shapely
from shapely.geometry import LineString, Polygon, box

from calperun_plan.swept import swept_prefixes
from calperun_plan.trajectories import Footprint, constant_turn_poses
from calperun_plan.tube import corridor_set
from perception.regions import RegionSet
from perception.sampling import PoissonUndetected


def test_corridor_set_matches_region_set():
    poses = constant_turn_poses(8.0, 0.05, 12, 0.5)
    regions = swept_prefixes(poses, Footprint(4.5, 1.9))
    got, want = corridor_set(regions), RegionSet(regions)
    assert all(a.equals_exact(b, 0.0) for a, b in zip(got.geometries, want.geometries))
    np.testing.assert_array_equal(got.flat_edges, want.flat_edges)
    np.testing.assert_array_equal(got.flat_region, want.flat_region)
    np.testing.assert_array_equal(got.bounds, want.bounds)
    und = PoissonUndetected(box(-10, -5, 120, 5), 2e-3)
    expected = -np.expm1(-2e-3 * shapely.area(shapely.intersection(
        shapely.buffer(np.array(regions, dtype=object), und.radius, quad_segs=32), und.support)))
    np.testing.assert_allclose(und.many(got), expected, rtol=0, atol=1e-15)


@pytest.mark.parametrize("bad, words", [
    (Polygon([(0, 0), (1, 1), (1, 0), (0, 1)]), "invalid"),
    (Polygon(), "empty"),
    (LineString([(0, 0), (1, 1)]), "Polygon"),
    (box(0, 0, 2e9, 1), "beyond"),
])
def test_corridor_set_rejects_bad_corridors(bad, words):
    with pytest.raises(ValueError, match=rf"corridor 1 .*{words}"):
        corridor_set([box(0, 0, 1, 1), bad])
