"""Vehicles and mixed traffic in the BEV simulator: lanes, motion, boxes, detection, misses."""

from __future__ import annotations

import math

import numpy as np
import pytest
import shapely

from perception import VEHICLE, BEVGrid, perceive
from perception.io import Frame, MultiClassFrame
from perception.scenes import SimulatorSettings, simulate_frames
from perception.scenes.render import box_patches, render_boxes
from perception.scenes.settings import VehicleSettings
from perception.scenes.vehicles import (
    KINDS,
    build_vehicle_world,
    detection_probability,
    rasterise_boxes,
)

# Short drives on the synthetic source (no data files).
SHORT = dict(sequence_length=10)
# For the statistical tests: a 60 x 60 m grid (fast to perceive) and many sparse lanes
# (many isolated cars per frame).
SMALL = dict(sequence_length=10, grid_shape=(120, 120), origin=(59.5, 59.5))
SPARSE = dict(parked_sides=0, moving_spacing=(20.0, 50.0), oncoming_lanes=4,
              same_direction_lanes=4)


def axis_error_deg(a, b):
    """Angle between two axes (mod π), degrees."""
    d = np.abs(np.asarray(a) - np.asarray(b)) % math.pi
    return np.degrees(np.minimum(d, math.pi - d))


def mixed(**vehicle_changes):
    return SimulatorSettings(vehicles=VehicleSettings(**vehicle_changes), **SHORT)


def isolated(layer, t=0, radius=8.0, max_dist=30.0):
    """Indices of gt vehicles at timestep t within ``max_dist`` of the ego, no other vehicle
    centre within ``radius``, box well inside the grid."""
    xy = layer.gt_objects[t]
    if len(xy) == 0:
        return np.zeros(0, dtype=int)
    gap = np.hypot(*(xy[:, None, :] - xy[None, :, :]).transpose(2, 0, 1))
    np.fill_diagonal(gap, np.inf)
    x_min, x_max, y_min, y_max = layer.grid().extent
    inside = ((xy[:, 0] > x_min + 4) & (xy[:, 0] < x_max - 4) & (xy[:, 1] > y_min + 4)
              & (xy[:, 1] < y_max - 4))
    near = np.hypot(xy[:, 0], xy[:, 1]) < max_dist
    return np.flatnonzero((gap.min(axis=1) > radius) & inside & near)


def vehicle_detections(layer, **kwargs):
    grid = BEVGrid(layer.probs[:1], layer.resolution, layer.origin)
    return perceive(grid, layer.centres[:1], object_class=VEHICLE, **kwargs).objects(0)


# ---- frames and determinism --------------------------------------------------------------------
def test_mixed_frames_hold_a_pedestrian_and_a_vehicle_layer_sharing_the_ego():
    st = mixed()
    frames = list(simulate_frames(12, "synthetic", 3, st))
    without = list(simulate_frames(12, "synthetic", 3, st.replace(vehicles=None)))
    n_cars = 0
    for f, ped in zip(frames, without):
        assert isinstance(f, MultiClassFrame) and f.classes == ("pedestrian", "vehicle")
        p, v = f.for_class("pedestrian"), f.for_class("vehicle")
        assert isinstance(ped, Frame)
        # The pedestrian layer is exactly the frame the settings without vehicles give.
        for name in ("probs", "centres", "gt_occupancy", "ego_poses"):
            np.testing.assert_array_equal(getattr(p, name), getattr(ped, name))
        for t in range(p.n_timesteps):
            np.testing.assert_array_equal(p.gt_objects[t], ped.gt_objects[t])
            np.testing.assert_array_equal(p.gt_ids[t], ped.gt_ids[t])
        np.testing.assert_array_equal(v.ego_poses, p.ego_poses)
        assert (v.sequence, v.ego_speed, v.dt) == (p.sequence, p.ego_speed, p.dt)
        assert v.object_class == "vehicle" and v.gt_boxes is not None
        for t in range(v.n_timesteps):
            boxes = v.gt_boxes[t]
            assert boxes.shape == (len(v.gt_objects[t]), 3) == (len(v.gt_ids[t]), 3)
            assert np.all((boxes[:, 1] >= 4.2) & (boxes[:, 1] <= 4.8))
            assert np.all((boxes[:, 2] >= 1.8) & (boxes[:, 2] <= 2.0))
            assert len(np.unique(v.gt_ids[t])) == len(v.gt_ids[t])
        n_cars += len(v.gt_objects[0])
        assert np.all((v.probs >= 0) & (v.probs <= 1)) and v.probs.max() > 0.5
    assert n_cars > 5 * len(frames)
    again = list(simulate_frames(12, "synthetic", 3, st))
    for a, b in zip(frames, again):
        np.testing.assert_array_equal(a.for_class("vehicle").probs, b.for_class("vehicle").probs)


def test_vehicle_ids_stable_within_a_sequence_and_boxes_keep_their_size():
    frames = list(simulate_frames(6, "synthetic", 1, mixed()))
    sizes = {}
    for f in frames:
        v = f.for_class("vehicle")
        for t in range(v.n_timesteps):
            for i, box in zip(v.gt_ids[t], v.gt_boxes[t]):
                sizes.setdefault(int(i), set()).add((box[1], box[2]))
    assert sizes and all(len(s) == 1 for s in sizes.values())


# ---- lanes and motion --------------------------------------------------------------------------
@pytest.mark.parametrize("curvature", [0.0, 0.01, -0.008])
def test_lane_vehicles_move_at_their_lane_speed_along_their_heading(curvature):
    vs = VehicleSettings()
    world = build_vehicle_world(np.random.default_rng(4), 60, 9.0, curvature, 0.5, 90.0, vs)
    step = np.diff(world.xy, axis=0)  # (S - 1, V, 2)
    ok = ~np.isnan(step[..., 0])
    speed = np.hypot(step[..., 0], step[..., 1]) / 0.5
    kinds = {name: np.flatnonzero(world.kind == k) for k, name in enumerate(KINDS)}
    assert all(len(v) for v in kinds.values()), {k: len(v) for k, v in kinds.items()}
    for j in range(len(world.speed)):
        s = speed[ok[:, j], j]
        if len(s) == 0:
            continue
        # A chord of an arc of radius >= 100 m over 7.5 m is shorter by under 1e-3 relative.
        np.testing.assert_allclose(s, world.speed[j], rtol=1e-3, atol=1e-9)
        if world.speed[j] > 0:  # moving along the box's long axis, forwards
            d = step[ok[:, j], j]
            mid = np.angle(np.exp(1j * world.heading[:-1][ok[:, j], j])
                           + np.exp(1j * world.heading[1:][ok[:, j], j]))
            travel = np.arctan2(d[:, 1], d[:, 0])
            assert np.all(np.abs(np.angle(np.exp(1j * (travel - mid)))) < 1e-6)
    assert np.all(world.speed[kinds["parked"]] == 0)
    for name in ("same-direction", "oncoming"):
        v = world.speed[kinds[name]]
        assert np.all((v >= 5) & (v <= 15)) and np.ptp(v) == 0  # one speed per lane
    assert np.all((world.speed[kinds["crossing"]] >= 5) & (world.speed[kinds["crossing"]] <= 12))


def test_lanes_lie_where_the_layout_says_on_a_straight_road():
    vs = VehicleSettings(same_direction_lanes=2, oncoming_lanes=1, parked_sides=2)
    world = build_vehicle_world(np.random.default_rng(2), 40, 10.0, 0.0, 0.5, 90.0, vs)
    seen = ~np.all(np.isnan(world.xy[..., 1]), axis=0)
    y = np.nanmedian(world.xy[:, seen, 1], axis=0)
    kind = world.kind[seen]
    tol = 4 * vs.lane_jitter
    for k, name in enumerate(KINDS[:3]):
        lanes = np.unique(np.round(y[kind == k] / 0.5) * 0.5)
        assert len(lanes)
        expected = {"same-direction": [-7.0, -3.5], "oncoming": [3.5],
                    "parked": [-(2.5 * 3.5) - 1.2, 1.5 * 3.5 + 1.2]}[name]
        for lane in lanes:
            assert min(abs(lane - e) for e in expected) <= tol, (name, lanes)
    # Heading along the road: forwards to the right of the ego, backwards to its left.
    h = world.heading[5]
    assert np.all(np.abs(h[world.kind == 0]) < 1e-9)
    assert np.all(np.abs(np.abs(h[world.kind == 1]) - math.pi) < 1e-9)
    assert np.all(np.abs(np.abs(h[world.kind == 3]) - math.pi / 2) < 1e-9)


def test_frames_show_cars_moving_at_lane_speeds_and_parked_ones_standing():
    st = mixed()
    speeds = []
    for f in simulate_frames(20, "synthetic", 0, st):
        v = f.for_class("vehicle")
        for t in range(v.n_timesteps - 1):
            a = dict(zip(v.gt_ids[t].tolist(), v.gt_objects[t]))
            for i, xy in zip(v.gt_ids[t + 1].tolist(), v.gt_objects[t + 1]):
                if i in a:
                    speeds.append(np.hypot(*(xy - a[i])) / st.dt)
    speeds = np.array(speeds)
    assert np.mean(speeds < 1e-9) > 0.2  # parked cars
    moving = speeds[speeds > 1e-9]
    assert len(moving) > 50 and moving.min() > 5 * 0.999 and moving.max() < 15 * 1.001


# ---- ground-truth occupancy ----------------------------------------------------------------------
def shapely_raster(grid, centres, boxes):
    """Cells (bool (H, W)) whose square meets a box with positive area, by shapely."""
    h, w = grid.shape
    res = grid.resolution
    xs, ys = grid.row_x(), grid.col_y()
    out = np.zeros((h, w), dtype=bool)
    for (x, y), (heading, length, width) in zip(centres, boxes):
        c, s = math.cos(heading), math.sin(heading)
        corners = [(x + c * a - s * b, y + s * a + c * b)
                   for a, b in ((length / 2, width / 2), (-length / 2, width / 2),
                                (-length / 2, -width / 2), (length / 2, -width / 2))]
        box = shapely.Polygon(corners)
        rows = np.flatnonzero(np.abs(xs - x) < 0.5 * math.hypot(length, width) + res)
        cols = np.flatnonzero(np.abs(ys - y) < 0.5 * math.hypot(length, width) + res)
        rr, cc = np.meshgrid(rows, cols, indexing="ij")
        cells = shapely.box(xs[rr] - res / 2, ys[cc] - res / 2, xs[rr] + res / 2,
                            ys[cc] + res / 2)
        hit = shapely.area(shapely.intersection(cells, box)) > 1e-12
        out[rr[hit], cc[hit]] = True
    return out


def test_box_rasterisation_equals_shapely_for_random_boxes():
    rng = np.random.default_rng(0)
    grid = BEVGrid(np.zeros((1, 60, 60)), 0.5, (29.5, 29.5))
    n = 40
    centres = rng.uniform(-16, 16, (n, 2))
    boxes = np.column_stack([rng.uniform(-np.pi, np.pi, n), rng.uniform(0.3, 6.0, n),
                             rng.uniform(0.2, 2.5, n)])
    ours = np.zeros(grid.shape, dtype=bool)
    rasterise_boxes(ours, grid, centres, *boxes.T)
    np.testing.assert_array_equal(ours, shapely_raster(grid, centres, boxes))
    # axis-aligned boxes on cell edges: touching is not overlapping
    edge = np.zeros(grid.shape, dtype=bool)
    rasterise_boxes(edge, grid, [[0.0, 0.0]], [0.0], [1.0], [1.0])
    assert edge.sum() == 4


def test_simulated_vehicle_occupancy_is_the_cells_under_the_boxes():
    f = next(iter(simulate_frames(1, "synthetic", 5, mixed())))
    v = f.for_class("vehicle")
    grid = v.grid()
    for t in (0, v.n_timesteps - 1):
        assert len(v.gt_objects[t]) > 3
        np.testing.assert_array_equal(v.gt_occupancy[t],
                                      shapely_raster(grid, v.gt_objects[t], v.gt_boxes[t]))


# ---- rendered boxes ----------------------------------------------------------------------------
def test_blurred_box_matches_monte_carlo_and_keeps_its_area():
    """The blurred box at a cell is the chance that the cell centre moved by the blur
    Gaussian lands in the box: Monte Carlo within 4 standard errors."""
    rng = np.random.default_rng(1)
    length, width, heading, blur = 4.5, 1.9, 0.7, 0.6  # cells
    centre = np.array([10.3, 9.6])
    sel, idx, cover = next(box_patches(centre[None], [heading], [length], [width], [blur],
                                       (21, 21)))
    half = (cover.shape[1] - 1) // 2
    n = 200_000
    for row, col in [(10, 10), (11, 11), (8, 10), (10, 8), (13, 12), (7, 13)]:
        offset = np.array([row, col]) - centre
        q = offset + blur * rng.standard_normal((n, 2))
        u = q[:, 0] * math.cos(heading) + q[:, 1] * math.sin(heading)
        v = -q[:, 0] * math.sin(heading) + q[:, 1] * math.cos(heading)
        mc = np.mean((np.abs(u) <= length / 2) & (np.abs(v) <= width / 2))
        se = math.sqrt(max(mc * (1 - mc), 1 / n) / n)
        value = cover[0, row - 10 + half, col - 10 + half]
        assert idx[0, row - 10 + half, col - 10 + half] == row * 21 + col
        assert abs(value - mc) < 4 * se, (row, col, value, mc)
    # The blurred box holds the box's area (in cells), so S_exp counts it right.
    assert cover.sum() == pytest.approx(length * width, rel=1e-3)


def test_render_boxes_bad_input_is_named():
    with pytest.raises(ValueError, match="lengths"):
        render_boxes([[0, 0]], [0.0], [0.0], [1.9], [0.5], 0.3)
    with pytest.raises(ValueError, match="peaks"):
        render_boxes([[0, 0]], [0.0], [4.5], [1.9], [1.0], 0.3)
    with pytest.raises(ValueError, match="headings"):
        render_boxes([[0, 0]], [np.nan], [4.5], [1.9], [0.5], 0.3)
    with pytest.raises(ValueError, match="same length"):
        render_boxes([[0, 0]], [0.0, 1.0], [4.5], [1.9], [0.5], 0.3)


# ---- detection of rendered cars ------------------------------------------------------------------
def test_isolated_rendered_vehicles_are_detected_with_their_box():
    """Without location, heading and size errors, perceive(VEHICLE) recovers each isolated car:
    centre within 0.5 m, axis within 10° (mod π), length within 1 m, width within 0.6 m."""
    vs = dict(along_error_sd=0.0, along_error_growth=0.0, across_error_sd=0.0,
              across_error_growth=0.0, heading_error_sd=0.0, heading_error_growth=0.0,
              size_error_sd=0.0, blur_growth=0.0, detect_probability=1.0, detect_range=1e3,
              occlusion_factor=0.0, false_positive_rate=0.0)
    st = mixed(**vs)
    checked, errors = 0, []
    for f in simulate_frames(20, "synthetic", 7, st):
        v = f.for_class("vehicle")
        dets = vehicle_detections(v, box_blur=st.vehicles.blur_sd)
        means = np.array([d.mean for d in dets]).reshape(-1, 2)
        for j in isolated(v):
            gt, (heading, length, width) = v.gt_objects[0][j], v.gt_boxes[0][j]
            dist = np.hypot(*(means - gt).T)
            assert np.sum(dist < 3.0) == 1, (gt, means[dist < 3.0])
            d = dets[int(np.argmin(dist))]
            errors.append((dist.min(), axis_error_deg(d.extent.heading, heading),
                           d.extent.length - length, d.extent.width - width))
            checked += 1
    errors = np.array(errors)
    assert checked >= 40
    assert errors[:, 0].max() < 0.5 and errors[:, 1].max() < 10
    assert np.abs(errors[:, 2]).max() < 1.0 and np.abs(errors[:, 3]).max() < 0.6


def test_location_error_is_larger_along_the_heading_than_across():
    """Detected minus true centre, split along / across the true heading and divided by the
    configured standard deviation at the car's distance: unit spread on both axes (within 4
    standard errors of a sample standard deviation, ~1/sqrt(2n), plus 0.05 for the detector's
    own centre error), and along well above across."""
    vs = VehicleSettings(outlier_probability=0.0, detect_probability=1.0, detect_range=1e3,
                         occlusion_factor=0.0, false_positive_rate=0.0, **SPARSE)
    st = SimulatorSettings(vehicles=vs, **SMALL)
    za, zc, raw_a, raw_c = [], [], [], []
    for f in simulate_frames(60, "synthetic", 11, st):
        v = f.for_class("vehicle")
        dets = vehicle_detections(v, box_blur=vs.blur_sd)
        means = np.array([d.mean for d in dets]).reshape(-1, 2)
        for j in isolated(v, max_dist=26.0):
            gt, heading = v.gt_objects[0][j], v.gt_boxes[0][j, 0]
            dist = np.hypot(*(means - gt).T)
            assert dist.min() < 3.0  # every car is detected here
            e = means[int(np.argmin(dist))] - gt
            a = e[0] * math.cos(heading) + e[1] * math.sin(heading)
            c = -e[0] * math.sin(heading) + e[1] * math.cos(heading)
            d = math.hypot(*gt)
            za.append(a / (vs.along_error_sd + vs.along_error_growth * d))
            zc.append(c / (vs.across_error_sd + vs.across_error_growth * d))
            raw_a.append(a)
            raw_c.append(c)
    n = len(za)
    assert n >= 150
    tol = 4 / math.sqrt(2 * n) + 0.05
    assert abs(np.std(za) - 1) < tol, (n, np.std(za))
    assert abs(np.std(zc) - 1) < tol, (n, np.std(zc))
    assert np.std(raw_a) > 2.5 * np.std(raw_c)


def test_far_vehicles_are_missed_at_the_configured_rate():
    """Share of far (16-28 m here: detect_range 22 m on a small grid) isolated cars with a
    detection of presence > 0.3 within 3 m: the mean configured p_det(d) within 4 binomial
    standard errors (detections independent between frames: persistence 0)."""
    vs = VehicleSettings(detection_persistence=0.0, occlusion_factor=0.0,
                         false_positive_rate=0.0, outlier_probability=0.0, detect_range=22.0,
                         detect_falloff=3.0, **SPARSE)
    st = SimulatorSettings(vehicles=vs, **SMALL)
    found, p = [], []
    for f in simulate_frames(120, "synthetic", 2, st):
        v = f.for_class("vehicle")
        dets = [d for d in vehicle_detections(v) if d.presence > 0.3]
        means = np.array([d.mean for d in dets]).reshape(-1, 2)
        xy = v.gt_objects[0]
        for j in isolated(v, max_dist=28.0):
            d = math.hypot(*xy[j])
            if d < 16.0:
                continue
            found.append(len(means) > 0 and np.hypot(*(means - xy[j]).T).min() < 3.0)
            p.append(float(detection_probability(d, vs)))
    found, p = np.array(found, dtype=float), np.array(p)
    assert len(found) >= 150
    se = math.sqrt(np.sum(p * (1 - p))) / len(p)
    assert abs(found.mean() - p.mean()) < 4 * se, (found.mean(), p.mean(), se)
    assert 0.3 < p.mean() < 0.7  # a real fall-off, far from "always seen"


# ---- settings and presets ----------------------------------------------------------------------
def test_vehicle_settings_round_trip_and_reject_bad_values():
    st = SimulatorSettings(vehicles=VehicleSettings(parked_sides=2, moving_speed=(6.0, 9.0)))
    back = SimulatorSettings.from_dict(st.to_dict())
    assert back == st and back.vehicles.moving_speed == (6.0, 9.0)
    assert "vehicles" not in SimulatorSettings().to_dict()  # pedestrian-only dict unchanged
    assert SimulatorSettings(vehicles=VehicleSettings().to_dict()).vehicles == VehicleSettings()
    for change, error, name in [
        (dict(parked_sides=3), ValueError, "parked_sides"),
        (dict(oncoming_lanes=1.5), TypeError, "oncoming_lanes"),
        (dict(lane_width=0.0), ValueError, "lane_width"),
        (dict(moving_speed=(9.0, 5.0)), ValueError, "moving_speed"),
        (dict(confidence_near=1.0), ValueError, "confidence_near"),
        (dict(detection_persistence=1.5), ValueError, "detection_persistence"),
        (dict(parked_spacing=(3.0, 9.0)), ValueError, "parked_spacing"),
        (dict(crossing_vehicles=0), ValueError, "crossing_vehicles"),
    ]:
        with pytest.raises(error, match=name):
            VehicleSettings(**change)
    with pytest.raises(TypeError, match="vehicles"):
        SimulatorSettings(vehicles="cars")
    with pytest.raises(ValueError, match="unknown"):
        SimulatorSettings(vehicles={"warp": 1})


def box_polygons(centres, boxes):
    out = []
    for (x, y), (heading, length, width) in zip(centres, boxes):
        c, s = math.cos(heading), math.sin(heading)
        out.append(shapely.Polygon([(x + c * a - s * b, y + s * a + c * b)
                                    for a, b in ((length / 2, width / 2),
                                                 (-length / 2, width / 2),
                                                 (-length / 2, -width / 2),
                                                 (length / 2, -width / 2))]))
    return np.array(out)


def test_mixed_traffic_preset_puts_cars_where_the_planner_drives():
    from calperun_plan.trajectories import Footprint, paper_trajectories

    st = SimulatorSettings.preset("mixed-traffic", sequence_length=4)
    assert st.vehicles is not None and st.vehicles.parked_sides == 2
    trajectories = paper_trajectories(include_braking=False)
    corridors = [tr.step_corridors(Footprint()) for tr in trajectories]
    frames = list(simulate_frames(40, "eth-ucy", 5, st))
    near, parked_right = [], []
    hit = np.zeros((len(frames), len(trajectories)), bool)
    for i, f in enumerate(frames):
        v = f.for_class("vehicle")
        xy = v.gt_objects[0]
        ahead = (xy[:, 0] > -3) & (xy[:, 0] < 25)
        near.append(np.sum(ahead & (np.abs(xy[:, 1]) < 4)))
        parked_right.append(np.sum(ahead & (np.abs(xy[:, 1] + 2.95) < 0.6)))
        for t in range(1, 5):
            cars = box_polygons(v.gt_objects[t], v.gt_boxes[t])
            for k, steps in enumerate(corridors):
                hit[i, k] |= bool(shapely.intersects(steps[t - 1], cars).any())
    # Ten drives (seed 5): 2-3 parked cars right of the path and oncoming cars within 4 m
    # of it ahead in every frame; about 3 in 4 of the paper's candidates run into a car
    # (measured 0.75 over 80 frames), yet the straight one never does on a straight road
    # (the ego's lane is free; on a curved road it leaves the lane) and nearly every frame
    # leaves a free candidate.
    assert np.mean(near) > 1.5 and np.mean(parked_right) > 1.0, (near, parked_right)
    assert hit.mean() > 0.5 and (~hit).any(axis=1).mean() > 0.9
    straight_road = np.array([abs(f.ego_poses[-1, 2]) < 1e-9 for f in frames])
    assert straight_road.any() and not hit[straight_road, len(trajectories) // 2].any()


store_has_classes = pytest.mark.skipif(
    not hasattr(__import__("perception.io", fromlist=["Dataset"]).Dataset, "for_class"),
    reason="the store does not hold several classes yet")


@store_has_classes
def test_simulate_dataset_writes_mixed_frames(tmp_path):
    from perception.io import open_dataset
    from perception.scenes import simulate_dataset

    st = SimulatorSettings(sequence_length=3, n_future=2, vehicles=VehicleSettings())
    path = simulate_dataset(tmp_path / "mixed.zarr", 4, "synthetic", 1, st, encoding="float32")
    ds = open_dataset(path)
    assert ds.classes == ("pedestrian", "vehicle")
    assert SimulatorSettings.from_dict(ds.metadata["simulator"]) == st
    for got, want in zip(ds.for_class("vehicle"), simulate_frames(4, "synthetic", 1, st)):
        want = want.for_class("vehicle")
        np.testing.assert_array_equal(got.probs, want.probs)
        np.testing.assert_array_equal(got.gt_occupancy, want.gt_occupancy)
        for t in range(want.n_timesteps):
            np.testing.assert_allclose(got.gt_boxes[t], want.gt_boxes[t])


@store_has_classes
def test_cli_simulate_with_vehicles(tmp_path, capsys):
    from calperun_plan.cli import main as cli_main
    from perception.io import open_dataset

    out = tmp_path / "cli.zarr"
    assert cli_main(["simulate", "--source", "synthetic", "--frames", "3", "--vehicles",
                     "--out", str(out), "--no-progress"]) == 0
    assert "wrote 3 frames" in capsys.readouterr().out
    ds = open_dataset(out)
    assert ds.classes == ("pedestrian", "vehicle")
    assert SimulatorSettings.from_dict(ds.metadata["simulator"]).vehicles == VehicleSettings()
