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


def test_poisson_areas_shared_between_fields_of_one_support():
    """A field built anew over the same support (a new one per frame) reads the areas an
    earlier field computed: the same numbers as computing them, for any intensity; a field
    over another support or radius does not read them."""
    from perception import sampling

    sampling._SHARED_AREAS.clear()
    r = 0.5
    sizes = [(4.0, 2.0), (10.0, 3.0)]
    regions = RegionSet([box(0, 0, w, h) for w, h in sizes])
    # Inside the support the grown rectangle's area is wh + 2r(w + h) + pi r^2 (the inscribed
    # 32-segment buffer is within 1e-4 relative of it).
    exact = np.array([w * h + 2 * r * (w + h) + np.pi * r * r for w, h in sizes])
    first = PoissonUndetected(box(-50, -50, 50, 50), 1e-3, radius=r).areas(regions)
    np.testing.assert_allclose(first, exact, rtol=1e-4)
    assert len(sampling._SHARED_AREAS) == 2
    again = PoissonUndetected(box(-50, -50, 50, 50), 5e-2, radius=r)
    np.testing.assert_array_equal(again.areas(regions), first)
    assert len(again._areas) == 2  # kept in its own cache too
    # Another radius, another support: their own areas (cut by the support here).
    np.testing.assert_allclose(PoissonUndetected(box(-50, -50, 50, 50), 1e-3, radius=0.0)
                               .areas(regions), [w * h for w, h in sizes], rtol=1e-12)
    np.testing.assert_allclose(PoissonUndetected(box(-50, -50, 2, 50), 1e-3, radius=r)
                               .areas(regions), [2.5 * (2 + 2 * r) - 2 * (1 - np.pi / 4) * r * r,
                                                 2.5 * (3 + 2 * r) - 2 * (1 - np.pi / 4) * r * r],
                               rtol=1e-4)
    assert len(sampling._SHARED_AREAS) == 6
