"""The world sampler reproduces the generative model the ROQ assumes."""

import numpy as np
import pytest
import shapely
from shapely.geometry import Point, Polygon, box

from perception import BoxExtent, Detection, Extent, Perception
from perception.sampling import PoissonUndetected, SampledObjects, sample_detected


def test_poisson_undetected_probability_matches_its_samples():
    model = PoissonUndetected(box(0, -6, 30, 6), intensity=0.004, radius=0.3)
    region = Point(12, 1).buffer(3)
    n = 200_000
    pts, world = model.sample(n, np.random.default_rng(0))
    assert np.all(shapely.contains_xy(model.support, pts[:, 0], pts[:, 1]))
    hit = np.zeros(n, bool)
    hit[world[shapely.distance(region, shapely.points(pts)) <= 0.3]] = True
    p = model(region)
    assert abs(hit.mean() - p) <= 4 * np.sqrt(p * (1 - p) / n)
    # Expected count per world is intensity x area.
    assert len(pts) / n == pytest.approx(0.004 * 360, rel=0.02)


def test_tracks_are_coupled_and_marginals_are_right():
    cov0, cov1 = np.diag([0.2, 0.1]), np.diag([0.5, 0.3])
    dets = [[Detection([5, 0], cov0, 0.7, track_id=3), Detection([9, 2], cov0, 0.4)],
            [Detection([6, 0], cov1, 0.5, t=1, track_id=3,
                       extent=Extent((0.2, 0.6), (0.5, 0.5)))]]
    perc = Perception.from_detections(dets)
    s0, s1 = sample_detected(perc, 100_000, np.random.default_rng(1))
    assert s0.present[:, 0].mean() == pytest.approx(0.7, abs=0.005)
    assert s0.present[:, 1].mean() == pytest.approx(0.4, abs=0.005)
    assert s1.present[:, 0].mean() == pytest.approx(0.5, abs=0.005)
    # Coupling: present at t=1 (p=0.5) implies present at t=0 (p=0.7).
    assert np.all(s0.present[s1.present[:, 0], 0])
    np.testing.assert_allclose(np.cov(s1.centres[:, 0].T), cov1, atol=0.01)
    z0 = (s0.centres[:, 0] - [5, 0]) / np.sqrt(np.diag(cov0))
    z1 = (s1.centres[:, 0] - [6, 0]) / np.sqrt(np.diag(cov1))
    np.testing.assert_allclose(z0, z1, atol=1e-6)  # one standard normal moves the track
    assert set(np.unique(s1.radii[:, 0])) == {0.2, 0.6}
    assert np.all(s0.radii == 0.25)


def test_bad_arguments():
    perc = Perception.from_detections([[]])
    with pytest.raises(ValueError, match="n_worlds"):
        sample_detected(perc, 0, np.random.default_rng(0))
    with pytest.raises(TypeError, match="rng"):
        sample_detected(perc, 10, 0)
    with pytest.raises(TypeError, match="n_worlds"):
        sample_detected(perc, 2.5, np.random.default_rng(0))
    for bad in (None, [1, 2, 3]):
        with pytest.raises(TypeError, match="perception must be a Perception"):
            sample_detected(bad, 10, np.random.default_rng(0))
    with pytest.raises(ValueError, match="intensity"):
        PoissonUndetected(box(0, 0, 1, 1), intensity=-1)


def old_sample_detected(perception, n_worlds, rng):
    """The sampler as it was before boxes: the reference that disc scenes draw the same."""
    shared = {}

    def draws(track_id):
        if track_id is None:
            return rng.random(n_worlds), rng.standard_normal((n_worlds, 2))
        if track_id not in shared:
            shared[track_id] = (rng.random(n_worlds), rng.standard_normal((n_worlds, 2)))
        return shared[track_id]

    out = []
    for t in range(perception.n_timesteps):
        dets = perception.objects(t)
        present = np.zeros((n_worlds, len(dets)), dtype=bool)
        centres = np.zeros((n_worlds, len(dets), 2))
        radii = np.full((n_worlds, len(dets)), perception.footprint_radius)
        for i, d in enumerate(dets):
            u, z = draws(d.track_id)
            present[:, i] = u < d.presence_probability
            centres[:, i] = d.mean + z @ np.linalg.cholesky(d.cov).T
            if d.extent is not None:
                radii[:, i] = rng.choice(d.extent.radii, size=n_worlds, p=d.extent.weights)
        out.append((present, centres, radii))
    return out


def test_disc_scenes_draw_what_they_drew_before_boxes():
    cov = np.diag([0.3, 0.2])
    dets = [[Detection([5, 0], cov, 0.7, t=t, track_id=3), Detection([9, 2], cov, 0.4, t=t),
             Detection([3, -1], cov, 0.9, t=t, extent=Extent((0.2, 0.6), (0.3, 0.7)))]
            for t in range(3)]
    perc = Perception.from_detections(dets)
    new = sample_detected(perc, 500, np.random.default_rng(9))
    old = old_sample_detected(perc, 500, np.random.default_rng(9))
    for s, (present, centres, radii) in zip(new, old):
        np.testing.assert_array_equal(s.present, present)
        np.testing.assert_array_equal(s.centres, centres)
        np.testing.assert_array_equal(s.radii, radii)
        assert s.headings is None and not s.is_box.any()


def box_corners_by_hand(length, width, heading, centre):
    c, s = np.cos(heading), np.sin(heading)
    half = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]]) * [length / 2, width / 2]
    return half @ np.array([[c, s], [-s, c]]) + centre


def test_boxes_are_sampled_as_boxes_with_their_heading():
    car0 = BoxExtent(4.5, 1.9, heading=0.3, heading_sd=0.2)
    car1 = BoxExtent(4.5, 1.9, heading=0.5, heading_sd=0.1)
    fixed = BoxExtent(3.0, 1.5, heading=-1.0)
    cov = np.diag([0.4, 0.2])
    dets = [[Detection([6, 1], cov, 0.8, track_id=1, extent=car0),
             Detection([2, -3], cov, 0.6, extent=fixed), Detection([0, 3], cov, 0.9)],
            [Detection([7, 1], cov, 0.7, t=1, track_id=1, extent=car1)]]
    perc = Perception.from_detections(dets)
    n = 100_000
    s0, s1 = sample_detected(perc, n, np.random.default_rng(2))
    np.testing.assert_array_equal(s0.is_box, [True, True, False])
    assert s0.headings[:, 0].mean() == pytest.approx(0.3, abs=0.005)
    assert s0.headings[:, 0].std() == pytest.approx(0.2, rel=0.02)
    assert np.all(s0.headings[:, 1] == -1.0) and np.all(np.isnan(s0.headings[:, 2]))
    # One heading deviation per track, as one z moves its centre.
    np.testing.assert_allclose((s0.headings[:, 0] - 0.3) / 0.2, (s1.headings[:, 0] - 0.5) / 0.1,
                               atol=1e-9)
    assert s0.radii[0, 0] == pytest.approx(car0.circumscribed_radius)
    assert np.all(s0.radii[:, 2] == perc.footprint_radius)
    # meets/hits against building every world's footprint by hand.
    region = box(3.0, -1.0, 5.0, 0.2)
    m = 4000
    want = np.zeros((m, 3), dtype=bool)
    for w in range(m):
        for i in range(3):
            if not s0.present[w, i]:
                continue
            if s0.is_box[i]:
                poly = Polygon(box_corners_by_hand(s0.lengths[i], s0.widths[i],
                                                   s0.headings[w, i], s0.centres[w, i]))
                want[w, i] = poly.intersects(region)
            else:
                want[w, i] = region.distance(Point(s0.centres[w, i])) <= s0.radii[w, i]
    head = SampledObjects(s0.present[:m], s0.centres[:m], s0.radii[:m], s0.headings[:m],
                          s0.lengths, s0.widths)
    np.testing.assert_array_equal(head.meets(region), want)
    np.testing.assert_array_equal(head.hits(region), want.any(axis=1))
    assert want[:, 0].any() and want[:, 1].any() and not want[:, 0].all()


def test_poisson_areas_are_the_closed_form_and_cached_by_value():
    import pickle

    from perception.regions import RegionSet

    r, lam = 0.5, 1e-3
    und = PoissonUndetected(box(-50, -50, 50, 50), lam, radius=r)
    # Rectangles inside the support: grown by r, the area is wh + 2r(w + h) + pi r^2 (the
    # 32-segment inscribed buffer is within 1e-4 relative of it).
    sizes = [(4.0, 2.0), (10.0, 3.0), (1.0, 1.0)]
    regions = RegionSet([box(0, 0, w, h) for w, h in sizes])
    exact = np.array([w * h + 2 * r * (w + h) + np.pi * r * r for w, h in sizes])
    np.testing.assert_allclose(und.areas(regions), exact, rtol=1e-4)
    np.testing.assert_allclose(und.many(regions), 1 - np.exp(-lam * und.areas(regions)),
                               rtol=1e-12)
    # Fresh polygons with the same coordinates hit the cache and give the same numbers; a
    # region half outside the support is cut by it.
    first = und.many(regions)
    again = und.many(RegionSet([box(0, 0, w, h) for w, h in sizes]))
    np.testing.assert_array_equal(first, again)
    assert len(und._areas) == 3
    edge = und.areas(RegionSet([box(48, 0, 52, 2)]))[0]
    # x in [47.5, 50], y in [-0.5, 2.5], less the two rounded corners at x = 47.5.
    np.testing.assert_allclose(edge, 2.5 * (2 + 2 * r) - 2 * (1 - np.pi / 4) * r * r,
                               rtol=1e-4)
    # Reassigning the radius starts afresh (no stale areas).
    und.radius = 0.0
    np.testing.assert_allclose(und.areas(regions), [w * h for w, h in sizes], rtol=1e-12)
    # Bounded, and picklable without its cache.
    und.CACHE_SIZE = 2
    und.areas(RegionSet([box(0, 0, 2, 2), box(0, 0, 3, 3)]))
    assert list(und._areas) == [box(0, 0, 2, 2), box(0, 0, 3, 3)]
    copy = pickle.loads(pickle.dumps(und))
    assert (copy.intensity, copy.radius, len(copy._areas)) == (lam, 0.0, 0)
    np.testing.assert_array_equal(copy.areas(regions), und.areas(regions))
