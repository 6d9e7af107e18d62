"""The world sampler reproduces the generative model the ROQ assumes."""

import numpy as np
import pytest
import shapely
from shapely.geometry import Point, box

from perception import Detection, Extent, Perception
from perception.sampling import PoissonUndetected, sample_detected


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
