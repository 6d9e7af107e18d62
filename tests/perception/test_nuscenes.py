"""perception.nuscenes on a tiny nuScenes-format release that the tests write themselves.

Expected values come from the closed-form world of ``test_nuscenes_tiny`` (ego arcs, standing and
walking pedestrians) and from shapely footprints tested cell by cell, never from the package.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from perception.grid import BEVGrid
from perception.io import open_dataset
from perception.nuscenes import (
    Boxes,
    NuScenesTables,
    convert_layout,
    ingest_nuscenes,
    keyframe_ground_truth,
    load_prediction,
    nuscenes_ground_truth,
    quaternion_yaw,
    rasterise_boxes,
    to_fiery_layout,
)
from tests.perception import test_nuscenes_tiny as tiny
from tests.perception.test_io import assert_within_documented_error

VERSION = "v1.0-tiny"
N_FUTURE = 4


@pytest.fixture(scope="module")
def release(tmp_path_factory):
    root = tmp_path_factory.mktemp("nusc")
    tiny.write_release(root, VERSION)
    pytest.importorskip("torch")
    truth = tiny.write_predictions(root / "preds", N_FUTURE)
    return root, root / "preds", truth


@pytest.fixture(scope="module")
def tables(release):
    return NuScenesTables(release[0], VERSION)


@pytest.fixture(scope="module")
def store(release, tmp_path_factory):
    root, preds, _ = release
    out = tmp_path_factory.mktemp("stores") / "ped.zarr"
    summary = ingest_nuscenes(root, VERSION, preds, out)
    return summary, open_dataset(out)


def frame_gt(tables, scene, k, **kw):
    rec = next(s for s in tables.tables["scene"] if s["name"] == scene)
    return keyframe_ground_truth(tables, rec, tables.scene_samples(rec), k, N_FUTURE, **kw)


def frame_index(ds, scene, k):
    return ds.metadata["sample_tokens"].index(tiny.sample_token(scene, k))


# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("yaw", [-3.0, -1.2, 0.0, 0.4, 2.9])
def test_quaternion_yaw_is_scalar_first_and_ignores_pitch_roll(yaw):
    assert quaternion_yaw(tiny.quat_wxyz(yaw)) == pytest.approx(yaw, abs=1e-12)
    # z-y-x Euler yaw survives pitch and roll (the rotated x axis keeps its heading)
    assert quaternion_yaw(tiny.quat_wxyz(yaw, 0.05, -0.03)) == pytest.approx(yaw, abs=1e-12)
    # read as x y z w the same four numbers would give another angle
    w, x, y, z = tiny.quat_wxyz(yaw)
    assert quaternion_yaw([w, x, y, z]) != pytest.approx(quaternion_yaw([x, y, z, w]), abs=1e-3)
    # vectorised and scale-free
    many = quaternion_yaw(3.0 * np.array([tiny.quat_wxyz(yaw), tiny.quat_wxyz(yaw / 2, 0.1)]))
    np.testing.assert_allclose(many, [yaw, yaw / 2], atol=1e-12)


def test_quaternion_yaw_bad_shape():
    with pytest.raises(ValueError, match="q must have shape"):
        quaternion_yaw([1.0, 0.0, 0.0])


def test_tables_pick_the_lidar_keyframe_and_order_samples(tables):
    scene = tables.tables["scene"][0]
    samples = tables.scene_samples(scene)
    assert [s["token"] for s in samples] == [tiny.sample_token("scene-turn", k)
                                            for k in range(tiny.N_KEYFRAMES)]
    sd = tables.ego_sample_data(samples[3])
    assert sd["calibrated_sensor_token"] == "cs-lidar"
    assert tables.ego_pose(sd)["translation"][:2] == pytest.approx(
        tiny._ego_turn(3 * tiny.DT)[:2])


@pytest.mark.parametrize("scene", list(tiny.SCENES))
@pytest.mark.parametrize("k", [0, 3, 7])
def test_future_ego_poses_in_the_present_frame(tables, scene, k):
    gt = frame_gt(tables, scene, k)
    expected = np.array([tiny.ego_truth(scene, k, t) for t in range(N_FUTURE + 1)])
    np.testing.assert_allclose(gt.ego_poses, expected, atol=1e-9)
    np.testing.assert_allclose(gt.times, np.arange(N_FUTURE + 1) * 0.5)
    # speed: the chord of the arc over the neighbouring keyframes (1 s, or 0.5 s at k = 0)
    spec = tiny.SCENES[scene]
    span = 0.5 if k == 0 else 1.0
    w = spec["yaw_rate"]
    chord = spec["speed"] * span if w == 0 else 2 * spec["speed"] / w * math.sin(w * span / 2)
    assert gt.ego_speed == pytest.approx(chord / span, rel=1e-9)


@pytest.mark.parametrize("scene", list(tiny.SCENES))
def test_standing_pedestrian_stays_put_while_the_ego_drives(tables, scene):
    for k in (0, 5):
        gt = frame_gt(tables, scene, k)
        token = tiny.instance_token(scene, "ped-stand")
        where = []
        for t in range(N_FUTURE + 1):
            i = gt.boxes[t].tokens.index(token)
            where.append(gt.boxes[t].centres[i])
        # one present frame: the same place at every timestep
        np.testing.assert_allclose(np.array(where) - where[0], 0.0, atol=1e-9)
        x, y, h = tiny.object_truth(scene, "ped-stand", k, 0)
        np.testing.assert_allclose(where[0], [x, y], atol=1e-9)
    # across present frames it moves by the ego's motion: from keyframe 0 to 5
    e = tiny.ego_truth(scene, 0, 5)
    p0 = frame_gt(tables, scene, 0).boxes[0]
    p5 = frame_gt(tables, scene, 5).boxes[0]
    a = p0.centres[p0.tokens.index(tiny.instance_token(scene, "ped-stand"))]
    b = p5.centres[p5.tokens.index(tiny.instance_token(scene, "ped-stand"))]
    c, s = math.cos(e[2]), math.sin(e[2])
    d = a - np.array(e[:2])
    np.testing.assert_allclose(b, [c * d[0] + s * d[1], -s * d[0] + c * d[1]], atol=1e-9)
    if scene == "scene-turn":
        assert np.linalg.norm(b - a) > 10.0  # it really moved


@pytest.mark.parametrize("name", ["ped-walk", "car"])
def test_moving_objects_heading_and_size_order(tables, name):
    gt = frame_gt(tables, "scene-turn", 2)
    width, length, _ = tiny.SCENES["scene-turn"]["objects"][name][2]
    for t in range(N_FUTURE + 1):
        boxes = gt.boxes[t]
        i = boxes.tokens.index(tiny.instance_token("scene-turn", name))
        x, y, h = tiny.object_truth("scene-turn", name, 2, t)
        np.testing.assert_allclose(boxes.centres[i], [x, y], atol=1e-9)
        assert math.cos(boxes.headings[i] - h) == pytest.approx(1.0, abs=1e-12)
        assert (boxes.lengths[i], boxes.widths[i]) == (length, width)


def test_classes_and_visibility_filter(tables):
    gt = frame_gt(tables, "scene-turn", 0)
    names = {tok.split("-", 3)[-1] for tok in gt.boxes[0].tokens}
    assert names == {"ped-stand", "ped-walk", "ped-missed", "car"}   # no barrier nor hidden
    assert gt.dropped_visibility == {"pedestrian": N_FUTURE + 1}
    kept = frame_gt(tables, "scene-turn", 0, drop_visibility=())
    assert tiny.instance_token("scene-turn", "ped-hidden") in kept.boxes[0].tokens
    assert kept.dropped_visibility == {}
    # tokens given as integers mean the same tokens (never a filter that silently drops nothing)
    as_int = frame_gt(tables, "scene-turn", 0, drop_visibility=(1, 2))
    assert as_int.dropped_visibility == {"pedestrian": 2 * (N_FUTURE + 1)}   # hidden, missed
    cls = dict(zip(gt.boxes[0].tokens, gt.boxes[0].classes))
    assert cls[tiny.instance_token("scene-turn", "car")] == "vehicle"
    assert cls[tiny.instance_token("scene-turn", "ped-walk")] == "pedestrian"


# ------------------------------------------------------------------------------------------------
def test_rasterise_by_hand_width_and_length():
    # a 4.5 x 1.9 m car at (10.1, 5.1): along x it spans 7.85..12.35, across y 4.15..6.05
    car = Boxes([[10.1, 5.1]], [0.0], [4.5], [1.9])
    occ = rasterise_boxes(car, (200, 200), rule="centre")
    # cell centres x = (99.5 - i) / 2: x 8.25..12.25 -> rows 75..83; y 4.25..5.75 -> cols 88..91
    expected = np.zeros((200, 200), dtype=bool)
    expected[75:84, 88:92] = True
    np.testing.assert_array_equal(occ, expected)
    # overlap adds the cells the edges cut: x cells [7.5, 8.0] (row 84) and y [6.0, 6.5] (col 87)
    expected[75:85, 87:92] = True
    np.testing.assert_array_equal(rasterise_boxes(car, (200, 200)), expected)
    # turned by 90 degrees the length runs along y: x 9.15..11.05, y 2.85..7.35
    turned = Boxes([[10.1, 5.1]], [math.pi / 2], [4.5], [1.9])
    expected = np.zeros((200, 200), dtype=bool)
    expected[78:82, 85:94] = True    # x 9.25..10.75 (rows 78..81), y 3.25..7.25 (cols 85..93)
    np.testing.assert_array_equal(rasterise_boxes(turned, (200, 200), rule="centre"), expected)


@pytest.mark.parametrize("rule", ["overlap", "centre"])
def test_rasterise_every_cell_against_shapely(rule):
    rng = np.random.default_rng(3)
    n = 12
    centres = rng.uniform(-48, 48, size=(n, 2))
    centres[0] = [49.8, -49.9]                      # clipped by the grid's edge
    headings = rng.uniform(-np.pi, np.pi, n)
    lengths, widths = rng.uniform(0.4, 6.0, n), rng.uniform(0.3, 2.5, n)
    got = rasterise_boxes(Boxes(centres, headings, lengths, widths), (200, 200), rule=rule)
    polys = [tiny.footprint(*c, h, ln, w) for c, h, ln, w in zip(centres, headings, lengths,
                                                                 widths)]
    np.testing.assert_array_equal(got, tiny.shapely_raster(polys, rule=rule))
    assert got.sum() > 50


@pytest.mark.parametrize("scene", list(tiny.SCENES))
def test_ground_truth_occupancy_in_the_store(store, scene):
    _, ds = store
    for k in (0, 4, 7):
        frame = ds[frame_index(ds, scene, k)]
        for t in range(N_FUTURE + 1):
            expected = tiny.shapely_raster(tiny.class_polygons(scene, k, t))
            np.testing.assert_array_equal(frame.gt_occupancy[t], expected)
            assert expected.sum() >= 12   # three pedestrians, a few cells each


def test_vehicle_store_and_centre_rule(release, tmp_path):
    root, preds, _ = release
    ingest_nuscenes(root, VERSION, preds, tmp_path / "car.zarr", classes=("vehicle",),
                    raster="centre", radius="circumscribed")
    ds = open_dataset(tmp_path / "car.zarr")
    frame = ds[frame_index(ds, "scene-turn", 3)]
    for t in range(N_FUTURE + 1):
        expected = tiny.shapely_raster(tiny.class_polygons("scene-turn", 3, t, "vehicle"),
                                       rule="centre")
        np.testing.assert_array_equal(frame.gt_occupancy[t], expected)
        assert frame.gt_radii[t] == pytest.approx([math.hypot(4.5, 1.9) / 2])
        x, y, _ = tiny.object_truth("scene-turn", "car", 3, t)
        np.testing.assert_allclose(frame.gt_objects[t], [[x, y]], atol=1e-9)
    assert ds.metadata["class"] == "vehicle"


# ------------------------------------------------------------------------------------------------
def test_store_frames_poses_ids_and_summary(store):
    summary, ds = store
    assert len(ds) == summary.frames == 2 * (tiny.N_KEYFRAMES - N_FUTURE)
    assert summary.scenes == 2 and summary.keyframes == 2 * tiny.N_KEYFRAMES
    assert summary.skipped == {"fewer future keyframes in the scene than --future": 2 * N_FUTURE}
    assert summary.dropped_visibility == 2 * (tiny.N_KEYFRAMES - N_FUTURE) * (N_FUTURE + 1)
    assert summary.keyframe_gaps == pytest.approx((0.5, 0.5, 0.5))
    assert sorted(set(ds.sequences)) == sorted(tiny.SCENES)
    assert ds.n_timesteps == N_FUTURE + 1
    tokens = ds.metadata["instance_tokens"]
    assert len(tokens) == summary.instances == 6     # three pedestrians per scene
    for scene in tiny.SCENES:
        for k in (1, 6):
            frame = ds[frame_index(ds, scene, k)]
            np.testing.assert_allclose(
                frame.ego_poses, [tiny.ego_truth(scene, k, t) for t in range(N_FUTURE + 1)],
                atol=1e-9)
            for t in range(N_FUTURE + 1):
                by_token = {tokens[i]: c for i, c in zip(frame.gt_ids[t], frame.gt_objects[t])}
                names = ("ped-stand", "ped-walk", "ped-missed")
                assert set(by_token) == {tiny.instance_token(scene, n) for n in names}
                for name in names:
                    x, y, _ = tiny.object_truth(scene, name, k, t)
                    np.testing.assert_allclose(by_token[tiny.instance_token(scene, name)],
                                               [x, y], atol=1e-9)
                # equal-area disc of a 0.9 x 0.6 m box
                np.testing.assert_allclose(frame.gt_radii[t], math.sqrt(0.54 / math.pi))


def test_fiery_layout_round_trip_through_the_store(release, store):
    """Files in FIERY layout, rasterised in FIERY's coordinates, land on the ground truth."""
    _, _, truth = release
    _, ds = store
    for scene in tiny.SCENES:
        for k in (0, 5):
            token = tiny.sample_token(scene, k)
            frame = ds[frame_index(ds, scene, k)]
            # within the store's documented precision (float16 logits by default)
            assert_within_documented_error(
                frame.probs, np.asarray(convert_layout(truth[token]), dtype=np.float32))
            # the detected pedestrians' cells (p > 0.5, less the false blob) and the missed one's
            # faint cells are exactly the ground truth: the FIERY layout met the store's
            hot = frame.probs > 0.5
            faint = (frame.probs > 0.04) & (frame.probs < 0.06)
            for t in range(N_FUTURE + 1):
                assert hot[t].sum() > 8 and faint[t].sum() >= 4
                np.testing.assert_array_equal(frame.gt_occupancy[t],
                                              (hot[t] & ~fp_blob_mask()) | faint[t])


def fp_blob_mask():
    """The false-positive blob of the prediction files, in this library's layout."""
    m = np.zeros((200, 200), dtype=bool)
    m[120:122, 60:62] = True
    return convert_layout(m)


def test_convert_layout_maps_fiery_cells_to_metres():
    rng = np.random.default_rng(0)
    a = rng.random((3, 200, 200))
    np.testing.assert_array_equal(to_fiery_layout(convert_layout(a)), a)
    np.testing.assert_array_equal(convert_layout(a, "calperun"), a)
    for i, j in [(0, 0), (150, 20), (199, 120), (99, 100)]:
        hot = np.zeros((200, 200))
        hot[i, j] = 1.0
        grid = BEVGrid(convert_layout(hot))
        cell = np.argwhere(grid.probs[0] == 1.0)[0]
        # FIERY: [i, j] is centred at x = (i - 99.5) * 0.5, y = (j - 99.5) * 0.5
        np.testing.assert_allclose(grid.to_metric(cell), [(i - 99.5) * 0.5, (j - 99.5) * 0.5])
    with pytest.raises(ValueError, match="layout"):
        convert_layout(a, "nuscenes")


# ------------------------------------------------------------------------------------------------
def test_logits_and_probabilities_and_pt(tmp_path):
    torch = pytest.importorskip("torch")
    rng = np.random.default_rng(1)
    logits = rng.normal(0, 3, size=(5, 2, 200, 200))
    np.savez(tmp_path / "a.npz", segmentation=logits)
    probs, centres = load_prediction(tmp_path / "a.npz", 5, layout="calperun")
    soft = np.exp(logits[:, 1]) / (np.exp(logits[:, 0]) + np.exp(logits[:, 1]))
    np.testing.assert_allclose(probs, soft, rtol=1e-6, atol=1e-7)
    assert centres is None
    p = rng.random((5, 200, 200))
    c = rng.random((5, 1, 200, 200))
    np.savez(tmp_path / "b.npz", segmentation=p, instance_center=c)
    probs, centres = load_prediction(tmp_path / "b.npz", 5)
    np.testing.assert_allclose(probs, p[:, ::-1, ::-1], rtol=1e-6)
    np.testing.assert_allclose(centres, c[:, 0, ::-1, ::-1], rtol=1e-6)
    torch.save({"segmentation": torch.from_numpy(logits).float(),
                "instance_center": torch.from_numpy(c).half()}, tmp_path / "c.pt")
    probs_pt, centres_pt = load_prediction(tmp_path / "c.pt", 5)
    np.testing.assert_allclose(probs_pt, soft[:, ::-1, ::-1], atol=1e-5)
    np.testing.assert_allclose(centres_pt, c[:, 0, ::-1, ::-1], atol=1e-3)


@pytest.mark.parametrize("arrays, match", [
    ({"segmentation": np.full((5, 200, 200), 1.2)}, r"outside \[0, 1\]"),
    ({"segmentation": np.zeros((5, 3, 200, 200))}, r"expected logits \(5, 2, 200, 200\)"),
    ({"segmentation": np.zeros((4, 200, 200))}, r"probabilities \(5, 200, 200\)"),
    ({"logits": np.zeros((5, 200, 200))}, "no 'segmentation'"),
    ({"segmentation": np.zeros((5, 200, 200)), "instance_center": np.zeros((5, 2, 200, 200))},
     r"instance_center has shape"),
    ({"segmentation": np.full((5, 200, 200), np.nan)}, "NaN"),
])
def test_malformed_prediction_files(tmp_path, arrays, match):
    np.savez(tmp_path / "bad.npz", **arrays)
    with pytest.raises(ValueError, match=match):
        load_prediction(tmp_path / "bad.npz", 5)


def test_malformed_file_in_ingest_names_the_token(release, tmp_path):
    root, preds, _ = release
    bad = tmp_path / "preds"
    bad.mkdir()
    for f in preds.iterdir():
        (bad / f.name).write_bytes(f.read_bytes())
    token = tiny.sample_token("scene-straight", 2)
    for f in bad.glob(f"{token}.*"):
        f.unlink()
    np.savez(bad / f"{token}.npz", segmentation=np.zeros((3, 2, 200, 200)))
    with pytest.raises(ValueError, match=f"sample '{token}'.*expected logits"):
        ingest_nuscenes(root, VERSION, bad, tmp_path / "x.zarr")
    assert not (tmp_path / "x.zarr").exists()
    (bad / f"{token}.npz").write_bytes(b"not a zip")
    with pytest.raises(ValueError, match=f"{token}.*could not read"):
        ingest_nuscenes(root, VERSION, bad, tmp_path / "x.zarr")
    (bad / f"{token}.npz").unlink()
    with pytest.raises(ValueError, match=f"no prediction file for sample '{token}'"):
        ingest_nuscenes(root, VERSION, bad, tmp_path / "x.zarr")
    summary = ingest_nuscenes(root, VERSION, bad, tmp_path / "x.zarr", missing="skip")
    assert summary.skipped["no prediction file"] == 1
    assert summary.frames == 2 * (tiny.N_KEYFRAMES - N_FUTURE) - 1


def test_missing_tables_and_folders(release, tmp_path):
    root, preds, _ = release
    with pytest.raises(ValueError, match="version folder"):
        NuScenesTables(root, "v1.0-nothere")
    copy = tmp_path / VERSION
    copy.mkdir()
    for f in (root / VERSION).iterdir():
        if f.name != "ego_pose.json":
            (copy / f.name).write_bytes(f.read_bytes())
    with pytest.raises(ValueError, match="table 'ego_pose' is missing"):
        NuScenesTables(tmp_path, VERSION)
    (copy / "ego_pose.json").write_text("{not json")
    with pytest.raises(ValueError, match="table 'ego_pose'.*JSON"):
        NuScenesTables(tmp_path, VERSION)
    (copy / "ego_pose.json").write_text(json.dumps({"token": "x"}))
    with pytest.raises(ValueError, match="table 'ego_pose'.*list of records"):
        NuScenesTables(tmp_path, VERSION)
    for f in ("log.json", "map.json", "attribute.json"):   # optional tables
        (copy / f).unlink()
    (copy / "ego_pose.json").write_bytes((root / VERSION / "ego_pose.json").read_bytes())
    assert len(NuScenesTables(tmp_path, VERSION).tables["scene"]) == 2
    with pytest.raises(ValueError, match="predictions folder"):
        ingest_nuscenes(root, VERSION, tmp_path / "none", tmp_path / "y.zarr")


@pytest.mark.parametrize("kwargs, exc, match", [
    ({"classes": ("pedestrian", "vehicle")}, ValueError, "classes"),
    ({"classes": ("bicycle",)}, ValueError, "classes"),
    ({"classes": "pedestrian"}, TypeError, "classes"),
    ({"n_future": -1}, ValueError, "n_future"),
    ({"n_future": 2.5}, TypeError, "n_future"),
    ({"layout": "xy"}, ValueError, "layout"),
    ({"raster": "fill"}, ValueError, "raster"),
    ({"radius": "big"}, ValueError, "radius"),
    ({"missing": "ignore"}, ValueError, "missing"),
    ({"scenes": ["scene-x"]}, ValueError, "scene-x"),
    ({"drop_visibility": (5,)}, ValueError, "drop_visibility"),
    ({"drop_visibility": "1"}, TypeError, "drop_visibility"),
])
def test_bad_arguments(release, tmp_path, kwargs, exc, match):
    root, preds, _ = release
    with pytest.raises(exc, match=match):
        ingest_nuscenes(root, VERSION, preds, tmp_path / "z.zarr", **kwargs)


def test_wrong_number_of_future_steps_names_the_shapes(release, tmp_path):
    root, preds, _ = release
    with pytest.raises(ValueError, match=r"expected logits \(4, 2, 200, 200\) or probabilities "
                                         r"\(4, 200, 200\)"):
        ingest_nuscenes(root, VERSION, preds, tmp_path / "f.zarr", n_future=3, missing="skip")


def test_ground_truth_iterator_counts_skips(tables):
    from collections import Counter

    skipped = Counter()
    items = list(nuscenes_ground_truth(tables, 6, skipped=skipped, scenes=["scene-straight"]))
    assert len(items) == tiny.N_KEYFRAMES - 6
    assert all(gt.scene == "scene-straight" and n == tiny.N_KEYFRAMES for gt, n in items)
    assert sum(skipped.values()) == 6


def test_centre_heatmaps_all_or_none(release, tmp_path):
    root, _, truth = release
    order = [tiny.sample_token(scene, k) for scene in tiny.SCENES
             for k in range(tiny.N_KEYFRAMES - N_FUTURE)]        # the order frames are made in
    for first_has in (True, False):
        mixed = tmp_path / f"mixed-{first_has}"
        mixed.mkdir()
        for i, token in enumerate(order):
            seg = truth[token].astype(np.float32)
            extra = {"instance_center": seg[:, None]} if (i == 0) == first_has else {}
            np.savez(mixed / f"{token}.npz", segmentation=seg, **extra)
        with pytest.raises(ValueError, match=f"sample '{order[1]}'.*'instance_center' unlike"):
            ingest_nuscenes(root, VERSION, mixed, tmp_path / f"m-{first_has}.zarr")
        assert not (tmp_path / f"m-{first_has}.zarr").exists()
        ingest_nuscenes(root, VERSION, mixed, tmp_path / f"m-{first_has}.zarr", centres=False)
        ds = open_dataset(tmp_path / f"m-{first_has}.zarr")
        assert len(ds) == len(order) and ds[0].centres is None


def test_store_keeps_instance_center_in_our_layout(release, store):
    _, _, truth = release
    _, ds = store
    token = tiny.sample_token("scene-turn", 3)
    frame = ds[frame_index(ds, "scene-turn", 3)]
    assert_within_documented_error(
        frame.centres, np.asarray(truth[token][:, ::-1, ::-1], dtype=np.float32))
