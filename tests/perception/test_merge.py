"""Perception.merge: several classes' Perceptions combined as independent."""

import math
import sys
from pathlib import Path

import numpy as np
import pytest
from shapely.geometry import Polygon, box

from perception import PEDESTRIAN, VEHICLE, BEVGrid, Detection, Perception, perceive
from perception.scenes.render import render_gaussian_blobs

sys.path.insert(0, str(Path(__file__).parent))
from test_vehicle_detect import render_boxes  # noqa: E402

ORIGIN = (39.5, 39.5)


def class_perceptions(n_timesteps=2):
    """A pedestrian and a vehicle Perception of the same 40 m x 40 m scene."""
    ped = []
    for t in range(n_timesteps):
        means = [[2.0 + t, 3.0], [-6.0, -5.0 + t], [8.0, -9.0]]
        ped.append(render_gaussian_blobs(means, [np.eye(2) * 0.2] * 3, [5.0, 4.0, 3.0],
                                         shape=(80, 80), origin=ORIGIN))
    veh = [render_boxes([(5.0 + t, -3.0, 0.4, 4.5, 1.9), (-8.0, 7.0, -1.1, 4.8, 2.0)]).probs[0]
           for t in range(n_timesteps)]
    p = perceive(BEVGrid(np.stack(ped), origin=ORIGIN), object_class=PEDESTRIAN)
    v = perceive(BEVGrid(np.stack(veh), origin=ORIGIN), object_class=VEHICLE, box_blur=0.4)
    return p, v


REGIONS = [box(0, -5, 20, 5), box(-12, 4, -4, 10), box(-20, -20, 20, 20),
           Polygon([(4, -4), (9, -4), (9, 1), (7, 1), (7, -2), (4, -2)]), box(30, 30, 31, 31)]


@pytest.mark.parametrize("t", [0, 1])
def test_merged_occupancy_is_the_product_formula(t):
    ped, veh = class_perceptions()
    merged = Perception.merge([ped, veh])
    occ_p, occ_v = ped.occupancy(REGIONS, t), veh.occupancy(REGIONS, t)
    expected = 1.0 - (1.0 - occ_p) * (1.0 - occ_v)
    assert np.allclose(merged.occupancy(REGIONS, t), expected, atol=1e-12, rtol=0)
    # Single-region queries (the planner's loop) give the same numbers.
    for r, e in zip(REGIONS, expected):
        assert merged.occupancy(r, t) == pytest.approx(e, abs=1e-12)
    und = 1.0 - (1.0 - ped.undetected(REGIONS, t)) * (1.0 - veh.undetected(REGIONS, t))
    assert np.allclose(merged.undetected(REGIONS, t), und, atol=1e-12, rtol=0)
    assert 0.0 < expected[0] < 1.0 and expected[-1] == 0.0


def test_merged_objects_and_class_filters():
    ped, veh = class_perceptions()
    merged = Perception.merge([ped, veh])
    assert merged.classes == ("pedestrian", "vehicle") and merged.parts == (ped, veh)
    assert len(merged.objects(0)) == len(ped.objects(0)) + len(veh.objects(0)) == 5
    assert merged.objects(0, object_class="vehicle") == veh.objects(0)
    assert merged.objects(1, object_class=PEDESTRIAN) == ped.objects(1)
    region = REGIONS[0]
    assert merged.undetected(region, 0, object_class="vehicle") == veh.undetected(region, 0)
    assert ped.undetected(region, 0, object_class="pedestrian") == ped.undetected(region, 0)


def test_merge_keeps_each_parts_footprint_radius():
    a = Detection([0.0, 1.0], np.eye(2) * 0.05, 0.9)
    b = Detection([0.0, -1.0], np.eye(2) * 0.05, 0.7, object_class="vehicle")
    pa = Perception.from_detections([[a]], footprint_radius=0.25, object_class=PEDESTRIAN)
    pb = Perception.from_detections([[b]], footprint_radius=1.0, object_class=VEHICLE)
    merged = Perception.merge([pa, pb])
    region = box(-1, -0.3, 1, 0.3)
    expected = 1 - (1 - pa.occupancy(region)) * (1 - pb.occupancy(region))
    assert merged.occupancy(region) == pytest.approx(expected, abs=1e-12)
    assert pb.occupancy(region) > 0.5 > pa.occupancy(region)


def test_merge_errors_are_named():
    ped, veh = class_perceptions()
    with pytest.raises(ValueError, match="perceptions"):
        Perception.merge([])
    with pytest.raises(TypeError, match=r"perceptions\[1\]"):
        Perception.merge([ped, "vehicle"])
    with pytest.raises(TypeError, match="perceptions"):
        Perception.merge(ped)
    short, _ = class_perceptions(n_timesteps=1)
    with pytest.raises(ValueError, match="timesteps"):
        Perception.merge([short, veh])
    other_dt = Perception.from_detections([[], []], dt=0.1)
    with pytest.raises(ValueError, match="dt"):
        Perception.merge([ped, other_dt])
    merged = Perception.merge([ped, veh])
    with pytest.raises(ValueError, match="object_class 'bicycle'"):
        merged.objects(0, object_class="bicycle")
    with pytest.raises(ValueError, match="object_class 'vehicle'"):
        ped.undetected(REGIONS[0], 0, object_class="vehicle")
    with pytest.raises(ValueError, match="object_class"):
        Perception.merge([ped]).undetected(REGIONS[0], object_class=VEHICLE)


def test_merged_probabilities_stay_in_unit_interval():
    ped, veh = class_perceptions()
    merged = Perception.merge([ped, veh, ped])
    p = merged.occupancy(REGIONS, 0)
    assert np.all((p >= 0) & (p <= 1)) and not math.isnan(p.sum())
