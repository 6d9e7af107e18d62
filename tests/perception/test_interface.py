"""Perception: the one object a planner sees."""

import numpy as np
import pytest
from shapely.geometry import Point, box

from perception import (
    BEVGrid,
    Detection,
    Perception,
    RegionSet,
    detect_objects,
    perceive,
    region_occupancy,
    undetected_probability,
)
from perception.sampling import PoissonUndetected
from perception.scenes.render import render_gaussian_blobs


@pytest.fixture(scope="module")
def frames():
    rng = np.random.default_rng(11)
    out = []
    for t in range(3):  # the two objects walk forward 0.7 m per step
        p = render_gaussian_blobs([[8 + 0.7 * t, 1.0], [15.0, -4 + 0.7 * t]],
                                  [np.diag([0.4, 0.3]), np.diag([0.5, 0.45])], [4.0, 2.5])
        out.append(p + rng.uniform(0, 1e-3, p.shape))
    return np.stack(out)


def test_perceive_composes_the_core_functions(frames):
    perc = perceive(frames)
    grid = BEVGrid(frames)
    assert perc.n_timesteps == 3
    regions = [box(0, -2, 20, 2), Point(15, -3).buffer(3)]
    for t in range(3):
        dets = detect_objects(grid, t)
        got = perc.objects(t)
        assert len(got) == len(dets) == 2
        np.testing.assert_allclose([d.mean for d in got], [d.mean for d in dets])
        p_uo = undetected_probability(grid, dets, regions, t=t)
        np.testing.assert_allclose(perc.undetected(regions, t), p_uo, rtol=1e-12)
        np.testing.assert_allclose(perc.occupancy(regions, t),
                                   region_occupancy(regions, dets, p_uo), rtol=1e-12)
        assert isinstance(perc.occupancy(regions[0], t), float)


def test_query_terms_are_consistent(frames):
    perc = perceive(frames)
    regions = RegionSet([box(0, -2, 20, 2), box(0, -8, 30, 8)])
    q = perc.query(regions, t=1)
    assert q.overlap.shape == (2, 2) and q.presence.shape == (2,)
    expected = 1 - (1 - q.undetected) * (1 - q.detected)
    np.testing.assert_allclose(q.occupancy, expected, rtol=1e-12)
    assert np.all((q.occupancy >= 0) & (q.occupancy <= 1))


def test_from_detections_with_an_undetected_model():
    dets = [[Detection([10, 0], np.diag([0.3, 0.2]), 0.6, track_id=1)],
            [Detection([10, 1], np.diag([0.4, 0.3]), 0.6, t=1, track_id=1)]]
    und = PoissonUndetected(box(0, -10, 40, 10), intensity=0.001)
    perc = Perception.from_detections(dets, und, dt=0.25)
    region = box(5, -1, 15, 1)
    assert perc.dt == 0.25
    assert perc.undetected(region, 1) == pytest.approx(und(region))
    expected = region_occupancy(region, dets[1], und(region))
    assert perc.occupancy(region, 1) == pytest.approx(expected, rel=1e-12)
    # Without an undetected model, p_uo is zero.
    assert Perception.from_detections(dets).undetected(region) == 0.0


def test_plain_callable_undetected_model_is_validated():
    dets = [[Detection([10, 0], np.eye(2), 0.5)]]
    perc = Perception.from_detections(dets, lambda region, t: 0.2)
    assert perc.undetected([box(0, 0, 1, 1), box(2, 2, 3, 3)]).tolist() == [0.2, 0.2]
    bad = Perception.from_detections(dets, lambda region, t: 1.5)
    with pytest.raises(ValueError, match="undetected returned values outside"):
        bad.undetected(box(0, 0, 1, 1))


def test_all_zero_grid():
    perc = perceive(np.zeros((200, 200)))
    assert perc.objects(0) == []
    assert perc.undetected(box(0, -5, 20, 5)) == 0.0
    assert perc.occupancy(box(0, -5, 20, 5)) == 0.0


def test_bad_inputs():
    d = Detection([1, 1], np.eye(2), 0.5)
    with pytest.raises(ValueError, match="detections_per_timestep must be a list"):
        Perception.from_detections(d)
    with pytest.raises(ValueError, match="must be a list of Detection"):
        Perception.from_detections([d])
    with pytest.raises(ValueError, match=r"has t=0, expected 1"):
        Perception.from_detections([[d], [d]])
    with pytest.raises(ValueError, match="at least one timestep"):
        Perception.from_detections([])
    with pytest.raises(ValueError, match="undetected must be a callable"):
        Perception.from_detections([[d]], undetected=0.3)
    with pytest.raises(ValueError, match="dt"):
        Perception.from_detections([[d]], dt=0)
    perc = Perception.from_detections([[d]])
    with pytest.raises(ValueError, match="t must be in"):
        perc.objects(1)
    with pytest.raises(ValueError, match="t must be in"):
        perc.occupancy(box(0, 0, 1, 1), t=3)
    with pytest.raises(ValueError, match="probs"):
        perceive(np.full((10, 10), 2.0))
