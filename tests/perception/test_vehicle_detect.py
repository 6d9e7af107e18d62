"""Vehicle detection: heading and size of oriented boxes from rendered, blurred blobs."""

import math

import numpy as np
import pytest
from scipy import ndimage

from perception import VEHICLE, BEVGrid, BoxExtent, perceive
from perception.detect import box_from_blob

RES = 0.5
SHAPE = (80, 80)
ORIGIN = (39.5, 39.5)
BLUR = 0.4  # metres


def render_boxes(cars, shape=SHAPE, resolution=RES, origin=ORIGIN, blur=BLUR, sub=8):
    """Cars (x, y, heading, length, width) as cell coverage (supersampled), Gaussian-blurred."""
    grid = BEVGrid(np.zeros((1, *shape)), resolution, origin)
    # Supersampled cell points: x falls with the row index, y with the column.
    offs = (np.arange(sub) + 0.5) / sub - 0.5
    xs = (grid.row_x()[:, None] - offs[None, :] * resolution).ravel()
    ys = (grid.col_y()[:, None] - offs[None, :] * resolution).ravel()
    xx, yy = np.meshgrid(xs, ys, indexing="ij")
    cover = np.zeros_like(xx)
    for x, y, heading, length, width in cars:
        c, s = math.cos(heading), math.sin(heading)
        u = (xx - x) * c + (yy - y) * s
        v = -(xx - x) * s + (yy - y) * c
        cover = np.maximum(cover, (np.abs(u) <= length / 2) & (np.abs(v) <= width / 2))
    cells = cover.reshape(shape[0], sub, shape[1], sub).mean(axis=(1, 3))
    probs = np.clip(ndimage.gaussian_filter(cells, blur / resolution, mode="constant"), 0, 1)
    return BEVGrid(probs[None], resolution, origin)


def axis_error(a, b):
    """Angle between two axes (mod π), in degrees."""
    d = (a - b) % math.pi
    return math.degrees(min(d, math.pi - d))


@pytest.mark.parametrize("heading_deg", [0, 20, 45, 70, 90, 120, 160, -35])
def test_isolated_vehicle_heading_and_size(heading_deg):
    heading = math.radians(heading_deg)
    probs = render_boxes([(1.3, -0.7, heading, 4.5, 1.9)])
    per = perceive(probs, object_class=VEHICLE, box_blur=BLUR)
    (det,) = per.objects(0)
    box = det.extent
    assert isinstance(box, BoxExtent) and det.object_class == "vehicle"
    assert -math.pi / 2 < box.heading <= math.pi / 2
    assert axis_error(box.heading, heading) < 10
    assert abs(box.length - 4.5) < 1.0 and abs(box.width - 1.9) < 0.6
    assert np.allclose(det.mean, [1.3, -0.7], atol=0.25)
    # S_exp = 34 cells: a fully present 4.5 x 1.9 m car scores about 1.
    assert det.presence == pytest.approx(1.0, abs=0.1)
    assert 0 < box.heading_sd < math.radians(15)


def test_several_vehicles_of_different_sizes():
    cars = [(-10.0, -8.0, 0.3, 4.5, 1.9), (8.0, 6.0, -1.2, 5.5, 2.2), (9.0, -9.0, 1.0, 3.8, 1.7)]
    per = perceive(render_boxes(cars), object_class="vehicle", box_blur=BLUR)
    dets = per.objects(0)
    assert len(dets) == 3
    for x, y, heading, length, width in cars:
        d = min(dets, key=lambda d: np.hypot(*(d.mean - [x, y])))
        assert np.hypot(*(d.mean - [x, y])) < 0.3
        assert axis_error(d.extent.heading, heading) < 10
        assert abs(d.extent.length - length) < 1.0 and abs(d.extent.width - width) < 0.6


def test_pedestrian_class_attaches_no_box():
    per = perceive(render_boxes([(0.0, 0.0, 0.5, 4.5, 1.9)]))
    (det,) = per.objects(0)
    assert det.extent is None and det.object_class == "pedestrian"
    assert det.presence == pytest.approx(34 / 5, rel=0.1)  # S_exp 5: one car is ~7 people


def test_box_from_blob_inverts_the_uniform_box_moments():
    """Exact moments of a blurred, binned uniform box give back its sides."""
    length, width, heading, blur = 4.5, 1.9, 0.6, 0.3
    c, s = math.cos(heading), math.sin(heading)
    rot = np.array([[c, -s], [s, c]])
    lam = np.array([length**2, width**2]) / 12 + blur**2 + RES**2 / 12
    cov = rot @ np.diag(lam) @ rot.T
    box = box_from_blob(cov, 34.0, RES, blur)
    assert box.length == pytest.approx(length) and box.width == pytest.approx(width)
    assert box.heading == pytest.approx(heading)
    # A round blob: the heading is unknown.
    assert box_from_blob(np.eye(2), 34.0, RES).heading_sd == 2.0


def test_heading_reported_in_half_open_interval():
    for heading in (math.pi / 2, -math.pi / 2, 3.0, -3.0):
        c, s = math.cos(heading), math.sin(heading)
        rot = np.array([[c, -s], [s, c]])
        box = box_from_blob(rot @ np.diag([2.0, 0.3]) @ rot.T, 30.0, RES)
        assert -math.pi / 2 < box.heading <= math.pi / 2
        assert axis_error(box.heading, heading) < 1e-6


def test_bad_box_blur_is_named():
    with pytest.raises(ValueError, match="box_blur"):
        perceive(render_boxes([(0.0, 0.0, 0.5, 4.5, 1.9)]), object_class=VEHICLE, box_blur=-1)


def test_centre_smoothing_keeps_one_component_per_flat_topped_car():
    """Without smoothing, rounding in a car's plateau of near-1 cells splits it in two."""
    from perception import ObjectClass

    grid = render_boxes([(1.3, -0.7, 0.3, 4.5, 1.9)])
    unsmoothed = ObjectClass("boxy", expected_size=34.0, footprint="box")
    assert len(perceive(grid, object_class=unsmoothed).objects(0)) > 1
    assert len(perceive(grid, object_class=VEHICLE).objects(0)) == 1
