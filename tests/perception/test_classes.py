"""Object classes: the known classes, their settings, and clear errors for unknown ones."""

import dataclasses

import numpy as np
import pytest

from perception import PEDESTRIAN, VEHICLE, BEVGrid, Detection, ObjectClass, perceive
from perception.classes import object_class
from perception.scenes.render import render_gaussian_blobs


def test_pedestrian_keeps_todays_defaults():
    assert PEDESTRIAN.name == "pedestrian"
    assert PEDESTRIAN.expected_size == 5.0 and PEDESTRIAN.centre_threshold == 0.1
    assert PEDESTRIAN.footprint == "disc" and PEDESTRIAN.centre_smoothing == 0.0


def test_vehicle_expected_size_is_a_car_in_half_metre_cells():
    assert VEHICLE.expected_size == round(4.5 * 1.9 / 0.5**2)  # 34.2 cells
    assert VEHICLE.footprint == "box"


def test_classes_are_frozen_and_resolved_by_name():
    with pytest.raises(dataclasses.FrozenInstanceError):
        VEHICLE.expected_size = 1.0
    assert object_class("vehicle") is VEHICLE and object_class(PEDESTRIAN) is PEDESTRIAN


def test_unknown_class_names_raise_naming_the_argument():
    with pytest.raises(ValueError, match="object_class 'bicycle'.*known"):
        object_class("bicycle")
    with pytest.raises(TypeError, match="object_class"):
        object_class(3)
    grid = BEVGrid(np.zeros((1, 20, 20)), origin=(9.5, 9.5))
    with pytest.raises(ValueError, match="object_class 'truck'"):
        perceive(grid, object_class="truck")


@pytest.mark.parametrize("kwargs, field", [
    (dict(name="", expected_size=5.0), "name"),
    (dict(name="x", expected_size=0.0), "expected_size"),
    (dict(name="x", expected_size=5.0, centre_threshold=-1.0), "centre_threshold"),
    (dict(name="x", expected_size=5.0, footprint="ellipse"), "footprint"),
    (dict(name="x", expected_size=5.0, centre_smoothing=-0.5), "centre_smoothing"),
    (dict(name="x", expected_size=5.0, region_family=""), "region_family"),
])
def test_bad_class_settings_are_named(kwargs, field):
    with pytest.raises(ValueError, match=field):
        ObjectClass(**kwargs)


def test_perceive_default_is_the_pedestrian_class():
    probs = render_gaussian_blobs([[1.0, 2.0], [-4.0, 3.0]], [np.eye(2) * 0.2] * 2, [5.0, 5.0],
                                  shape=(40, 40), origin=(19.5, 19.5))
    grid = BEVGrid(probs[None], origin=(19.5, 19.5))
    a, b = perceive(grid), perceive(grid, object_class="pedestrian")
    assert a.object_class == "pedestrian" and a.classes == ("pedestrian",)
    for da, db in zip(a.objects(0), b.objects(0), strict=True):
        assert np.array_equal(da.mean, db.mean) and da.presence == db.presence
        assert da.object_class == "pedestrian" and da.extent is None
    # The class supplies S_exp: the same blobs read as vehicles have presence 5/34.
    v = perceive(grid, object_class=VEHICLE)
    assert v.objects(0)[0].object_class == "vehicle"
    assert a.objects(0)[0].presence == pytest.approx(
        perceive(grid, expected_size=5.0).objects(0)[0].presence)
    explicit = perceive(grid, object_class=VEHICLE, expected_size=5.0)
    assert explicit.objects(0)[0].presence == pytest.approx(
        34.0 / 5.0 * v.objects(0)[0].presence)


def test_detection_class_name_is_checked():
    assert Detection([0, 0], np.eye(2), 1.0).object_class == "pedestrian"
    with pytest.raises(ValueError, match="object_class"):
        Detection([0, 0], np.eye(2), 1.0, object_class="")
