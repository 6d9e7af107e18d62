"""Calibration per object class: class settings, box-extent maps, the multi-class calibrator.

Mixed-traffic frames are rendered here in memory (pedestrians as Gaussian blobs, vehicles as
blurred oriented boxes, with location and heading noise, false positives and missed objects),
so the tests know the truth the calibration should recover.
"""

import copy
import dataclasses
import json
import math
import warnings

import numpy as np
import pytest
from scipy import ndimage
from shapely.geometry import box

from perception import PEDESTRIAN, VEHICLE, BoxExtent, Perception
from perception.calibration import (
    BoxExtentCalibrator,
    MultiClassCalibrator,
    PerceptionCalibrator,
    region_tiles,
)
from perception.calibration.extent import BoxSamples, heading_scale, wrap_heading
from perception.detect import MAX_HEADING_SD
from perception.io import Frame, MultiClassFrame

RES = 0.5
SHAPE = (64, 64)
ORIGIN = (31.5, 31.5)
EXTENT = (-16.0, 16.0, -16.0, 16.0)
BLUR = 0.4  # metres: the vehicle blobs' blur, not removed by the detector (a size bias)
TILES = region_tiles(EXTENT, 8.0, 8.0)
N_T = 2


def _cell_xy():
    rows, cols = np.arange(SHAPE[0]), np.arange(SHAPE[1])
    x = (ORIGIN[0] - rows) * RES  # x falls with the row index, y with the column
    y = (ORIGIN[1] - cols) * RES
    return np.meshgrid(x, y, indexing="ij")


XX, YY = _cell_xy()


def _box_cover(x, y, heading, length, width, sub=4):
    """Fraction of each cell inside the box (supersampled)."""
    offs = ((np.arange(sub) + 0.5) / sub - 0.5) * RES
    cover = np.zeros(SHAPE)
    c, s = math.cos(heading), math.sin(heading)
    for dx in offs:
        for dy in offs:
            u = (XX + dx - x) * c + (YY + dy - y) * s
            v = -(XX + dx - x) * s + (YY + dy - y) * c
            cover += (np.abs(u) <= length / 2) & (np.abs(v) <= width / 2)
    return cover / sub**2


def _places(rng, n, min_gap=6.5, margin=4.0):
    out = []
    while len(out) < n:
        p = rng.uniform(EXTENT[0] + margin, EXTENT[1] - margin, size=2)
        if all(np.hypot(*(p - q)) >= min_gap for q in out):
            out.append(p)
    return out


def _layer(rng, name, i):
    """One class layer of a frame: 3 true objects, 1 missed (faint), 1 false positive."""
    places = _places(rng, 5)
    probs = np.zeros((N_T, *SHAPE))
    occ = np.zeros((N_T, *SHAPE), dtype=bool)
    gt, boxes = [[] for _ in range(N_T)], [[] for _ in range(N_T)]
    specs = []
    for k, p in enumerate(places):
        kind = "true" if k < 3 else ("missed" if k == 3 else "false")
        amp = {"true": rng.uniform(0.5, 1.0), "missed": 0.03, "false": rng.uniform(0.3, 0.8)}
        specs.append((kind, p, rng.uniform(-math.pi, math.pi), rng.uniform(3.8, 5.2),
                      rng.uniform(1.6, 2.1), amp[kind]))
    for t in range(N_T):
        sd = 0.25 * (1 + t)
        for kind, p, heading, length, width, amp in specs:
            true = p + np.array([0.5 * t, 0.0])
            shown = true + rng.normal(0, sd, 2)
            if name == "vehicle":
                shown_heading = heading + rng.normal(0, 0.08 * (1 + t))
                blob = _box_cover(*shown, shown_heading, length, width)
                blob = ndimage.gaussian_filter(blob, BLUR / RES, mode="constant")
            else:
                blob = np.exp(-((XX - shown[0]) ** 2 + (YY - shown[1]) ** 2) / (2 * 0.5**2))
                blob *= 5.0 / blob.sum()  # S_exp cells of mass when fully present
            probs[t] = np.maximum(probs[t], np.clip(amp * blob, 0, 1))
            if kind == "false":
                continue
            if name == "vehicle":
                occ[t] |= _box_cover(*true, heading, length, width, sub=1) > 0
                boxes[t].append((heading, length, width))
            else:
                occ[t] |= (XX - true[0]) ** 2 + (YY - true[1]) ** 2 <= 0.5**2
            gt[t].append(true)
    probs = np.clip(probs + rng.uniform(0, 2e-3, probs.shape), 0, 1)
    return Frame(probs, occ, [np.array(g) for g in gt], sequence=f"drive{i // 3}",
                 ego_speed=5.0, resolution=RES, origin=ORIGIN, object_class=name,
                 gt_boxes=[np.array(b) for b in boxes] if name == "vehicle" else None)


def mixed_frames(n, seed=0):
    rng = np.random.default_rng(seed)
    return [MultiClassFrame([_layer(rng, "pedestrian", i), _layer(rng, "vehicle", i)])
            for i in range(n)]


class MixedDataset:
    """The store's multi-class contract in memory: classes, for_class, len, getitem;
    records which frames were read."""

    def __init__(self, frames):
        self.frames, self.read = list(frames), set()
        self.classes = self.frames[0].classes

    def __len__(self):
        return len(self.frames)

    def __getitem__(self, i):
        self.read.add(int(i))
        return self.frames[i]

    def for_class(self, name):
        parent = self

        class View:
            def __len__(self):
                return len(parent)

            def __getitem__(self, i):
                return parent[i].for_class(name)

        return View()


N_FRAMES = 30
VAL = np.arange(0, 20)
TEST = np.arange(20, N_FRAMES)


@pytest.fixture(scope="module")
def frames():
    return mixed_frames(N_FRAMES)


def _fit(cal, dataset, frames=VAL):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # pooled fallbacks of a small validation set
        return cal.fit(dataset, frames)


@pytest.fixture(scope="module")
def multi(frames):
    return _fit(MultiClassCalibrator(["pedestrian", "vehicle"], undetected_regions=TILES,
                                     progress=False), frames)


# ------------------------------------------------------------------------------ settings
def test_the_class_supplies_the_settings_and_explicit_values_win():
    ped, veh = PerceptionCalibrator(), PerceptionCalibrator(object_class="vehicle")
    assert ped.object_class is PEDESTRIAN and veh.object_class is VEHICLE
    assert (ped.expected_size, veh.expected_size) == (5.0, 34.0)
    assert veh.centre_threshold == VEHICLE.centre_threshold
    assert veh.detect_settings()["object_class"] is VEHICLE
    own = PerceptionCalibrator(object_class=VEHICLE, expected_size=20.0, centre_threshold=0.3)
    assert (own.expected_size, own.centre_threshold) == (20.0, 0.3)
    # Default undetected regions: the paper's box for pedestrians, the class's tiles else.
    assert len(ped.undetected_region_set()) == 1
    big = (-50.0, 50.0, -30.0, 30.0)
    assert len(veh.undetected_region_set(big)) == len(region_tiles(big)) == 4 * 5
    assert len(PerceptionCalibrator(undetected_regions="tiles").undetected_region_set(
        big)) == 20
    with pytest.raises(ValueError, match="undetected_regions 'tiles'"):
        veh.undetected_region_set(EXTENT)  # no 20 x 10 m tile fits a 32 m grid


def test_unknown_classes_and_names_are_refused_by_name():
    with pytest.raises(ValueError, match="object_class 'cyclist'"):
        PerceptionCalibrator(object_class="cyclist")
    with pytest.raises(TypeError, match="object_class"):
        PerceptionCalibrator(object_class=3)
    with pytest.raises(ValueError, match="undetected_regions"):
        PerceptionCalibrator(undetected_regions="everywhere").fit([], [0])
    with pytest.raises(ValueError, match=r"calibrators\[1\] 'cyclist'"):
        MultiClassCalibrator(["pedestrian", "cyclist"])
    with pytest.raises(ValueError, match="once"):
        MultiClassCalibrator(["vehicle", VEHICLE])
    with pytest.raises(ValueError, match="at least one"):
        MultiClassCalibrator([])
    with pytest.raises(TypeError, match="calibrators"):
        MultiClassCalibrator("vehicle")


# --------------------------------------------------------------------- fitting per class
def test_each_class_is_fitted_on_its_own_layer_of_the_validation_frames_only(frames, multi):
    ds = MixedDataset(frames)
    again = _fit(MultiClassCalibrator(["pedestrian", "vehicle"], undetected_regions=TILES,
                                      progress=False), ds)
    assert ds.read == set(VAL.tolist())
    assert again.to_dict() == multi.to_dict()  # a Dataset and a list of frames fit alike
    # Changing a held-out frame changes nothing; changing a validation frame does.
    edited = list(frames)
    edited[25] = mixed_frames(1, seed=99)[0]
    assert _fit(MultiClassCalibrator(["pedestrian", "vehicle"], undetected_regions=TILES,
                                     progress=False), edited).to_dict() == multi.to_dict()
    edited[5] = mixed_frames(1, seed=99)[0]
    changed = _fit(MultiClassCalibrator(["pedestrian", "vehicle"], undetected_regions=TILES,
                                        progress=False), edited)
    for name in multi.classes:
        assert (changed.for_class(name).presence_[0].to_dict()
                != multi.for_class(name).presence_[0].to_dict())
    # Each class's fit equals a single-class calibrator fitted on that layer alone.
    veh = _fit(PerceptionCalibrator(TILES, object_class="vehicle", progress=False),
               [f.for_class("vehicle") for f in frames])
    assert veh.to_dict() == multi.for_class("vehicle").to_dict()
    assert multi.for_class("pedestrian").expected_size == 5.0
    assert multi.for_class("vehicle").expected_size == 34.0


def test_calibrated_detections_keep_their_class_and_calibrated_box(frames, multi):
    veh = multi.for_class("vehicle")
    layer = frames[22].for_class("vehicle")
    raw, cal = veh.perceive(layer, "uncal"), veh.perceive(layer, "obj-cal")
    assert cal.object_class == "vehicle" and cal.classes == ("vehicle",)
    for t in range(N_T):
        r_dets, c_dets = raw.objects(t), cal.objects(t)
        assert len(r_dets) == len(c_dets) > 0
        want = veh.extent_.calibrate([d.extent for d in r_dets], t)
        (al, bl), (aw, bw) = veh.extent_.length_[t], veh.extent_.width_[t]
        for r, c, w in zip(r_dets, c_dets, want):
            assert c.object_class == "vehicle" and isinstance(c.extent, BoxExtent)
            assert c.extent == w and c.extent.heading == r.extent.heading
            assert c.extent.length == pytest.approx(math.exp(al) * r.extent.length ** bl)
            assert c.extent.width == pytest.approx(math.exp(aw) * r.extent.width ** bw)
            assert c.extent.heading_sd == pytest.approx(
                min(veh.extent_.heading_scale_[t] * r.extent.heading_sd, MAX_HEADING_SD))
    ped = multi.for_class("pedestrian").perceive(frames[22].for_class("pedestrian"))
    assert all(d.extent is None and d.object_class == "pedestrian" for d in ped.objects(0))


def test_box_extent_calibration_removes_the_blur_bias_on_held_out_frames(frames, multi):
    """The detector is not told the 0.4 m blur, so raw sides are too long by about
    sqrt(L² + 12·0.4²) - L (0.2 m on a 4.5 m car); calibrated, the mean error is near 0."""
    from perception.calibration.extent import box_samples

    veh = multi.for_class("vehicle")
    raw_err, cal_err = [], []
    for i in TEST:
        layer = frames[i].for_class("vehicle")
        grid = layer.grid()
        raw = veh.perceive(layer, "uncal")
        for t in range(N_T):
            s = box_samples(grid, raw.objects(t), layer.gt_occupancy[t], layer.gt_objects[t],
                            layer.gt_boxes[t])
            (al, bl) = veh.extent_.length_[t]
            raw_err.extend(s.length - s.true_length)
            cal_err.extend(np.exp(al) * s.length ** bl - s.true_length)
    raw_err, cal_err = np.array(raw_err), np.array(cal_err)
    assert raw_err.size >= 40
    assert raw_err.mean() > 0.1  # the bias is there
    se = cal_err.std() / math.sqrt(cal_err.size)
    assert abs(cal_err.mean()) < max(4 * se, 0.05)
    assert np.mean(np.abs(cal_err)) < np.mean(np.abs(raw_err))


def test_size_map_recovers_a_known_bias_within_monte_carlo_error():
    """log L_est = log L + log 0.85 + N(0, 0.05²), L ~ U(3.5, 5.5): the population regression
    of log L on log L_est has slope var(log L) / (var(log L) + 0.05²)."""
    rng = np.random.default_rng(1)
    n = 4000
    true = rng.uniform(3.5, 5.5, n)
    est = true * 0.85 * np.exp(rng.normal(0, 0.05, n))
    heading = rng.uniform(-1.5, 1.5, n)
    sd_raw = rng.uniform(0.05, 0.3, n)
    error = rng.normal(0, 1.7 * sd_raw)  # the raw spread is 1.7 times too small
    samples = BoxSamples(est, est * 0.4, heading, sd_raw, true, true * 0.4,
                         wrap_heading(heading + error))
    cal = BoxExtentCalibrator().fit([samples])
    a, b = cal.length_[0]
    # Population values by a large independent sample of the same model.
    big = rng.uniform(3.5, 5.5, 2_000_000)
    lx, ly = np.log(big * 0.85) + rng.normal(0, 0.05, big.size), np.log(big)
    b_pop = np.cov(lx, ly)[0, 1] / lx.var()
    a_pop = ly.mean() - b_pop * lx.mean()
    resid = np.log(true) - (a + b * np.log(est))
    se_b = resid.std() / (np.log(est).std() * math.sqrt(n))
    assert b == pytest.approx(b_pop, abs=4 * se_b)
    # At the mean estimate the map's error is resid sd / sqrt(n).
    x0 = np.log(est).mean()
    assert a + b * x0 == pytest.approx(a_pop + b_pop * x0, abs=4 * resid.std() / math.sqrt(n))
    # Heading spread: ML scale of a wrapped normal, SE about k / sqrt(2 n).
    k = cal.heading_scale_[0]
    assert k == pytest.approx(1.7, abs=4 * 1.7 / math.sqrt(2 * n))
    # Ignoring the wrap (errors mod π) would underestimate a wide spread: check it is used.
    wide = rng.normal(0, 1.2, n)
    assert heading_scale(wrap_heading(wide), np.full(n, 0.6)) == pytest.approx(
        2.0, abs=4 * 2.0 / math.sqrt(2 * n) + 0.05)
    # The naive sd of the wrapped errors cannot exceed the uniform's pi / sqrt(12) = 0.907.
    assert np.std(wrap_heading(wide)) < math.pi / math.sqrt(12) < 1.2


def test_box_extent_map_falls_back_to_the_pooled_map_and_refuses_too_little():
    rng = np.random.default_rng(2)

    def samples(n):
        est = rng.uniform(4, 5, n)
        return BoxSamples(est, est / 2, np.zeros(n), np.full(n, 0.1), est * 0.9, est * 0.45,
                          rng.normal(0, 0.1, n))

    many, few = samples(200), samples(5)
    cal = BoxExtentCalibrator(min_samples=20).fit([many, few])
    assert cal.pooled_ == [False, True] and cal.n_samples_ == [200, 5]
    pooled = BoxExtentCalibrator().fit([BoxSamples.concatenate([many, few])])
    assert cal.length_[1] == pooled.length_[0]
    with pytest.raises(ValueError, match="box detection"):
        BoxExtentCalibrator().fit([samples(1)])
    with pytest.raises(ValueError, match="samples"):
        BoxExtentCalibrator().fit([])


def test_vehicle_frames_without_ground_truth_boxes_leave_extents_as_detected(frames):
    plain = [Frame(f.probs, f.gt_occupancy, f.gt_objects, f.sequence, f.ego_speed,
                   resolution=RES, origin=ORIGIN, object_class="vehicle")
             for f in (fr.for_class("vehicle") for fr in frames[:12])]
    with pytest.warns(UserWarning, match="gt_boxes"):
        cal = PerceptionCalibrator(TILES, object_class="vehicle", progress=False).fit(plain)
    assert cal.extent_ is None and cal.fit_summary_["box_extent"]["fitted"] is False
    raw, objcal = cal.perceive(plain[0], "uncal"), cal.perceive(plain[0])
    assert [d.extent for d in objcal.objects(0)] == [d.extent for d in raw.objects(0)]


# --------------------------------------------------------------------- vectorised obj-cal
@pytest.mark.parametrize("name", ["pedestrian", "vehicle"])
def test_one_pass_per_timestep_equals_the_per_detection_path(frames, multi, name):
    cal = multi.for_class(name)
    n = 0
    for i in TEST:
        raw = cal.perceive(frames[i].for_class(name), "uncal")
        fast = cal.calibrate_perception(raw)
        for t in range(N_T):
            for d, f in zip(raw.objects(t), fast.objects(t), strict=True):
                s = cal.calibrate_detection(d)
                np.testing.assert_allclose(f.mean, s.mean, rtol=1e-12, atol=1e-12)
                np.testing.assert_allclose(f.cov, s.cov, rtol=1e-12, atol=1e-14)
                assert f.presence == pytest.approx(s.presence, rel=1e-12, abs=1e-15)
                assert f.extent == s.extent and f.object_class == s.object_class
                assert f.mask is d.mask and f.track_id == d.track_id
                n += 1
    assert n > 30
    # Track ids (from a tracker) survive both paths.
    raw = cal.perceive(frames[TEST[0]].for_class(name), "uncal")
    tracked = [[dataclasses.replace(d, track_id=100 * t + k) for k, d in enumerate(raw.objects(t))]
               for t in range(N_T)]
    raw = Perception(tracked, raw._undetected, grid=raw.grid, object_class=name)
    fast = cal.calibrate_perception(raw)
    for t in range(N_T):
        assert [d.track_id for d in fast.objects(t)] == [d.track_id for d in tracked[t]]
        assert [cal.calibrate_detection(d).track_id for d in tracked[t]] == [
            d.track_id for d in tracked[t]]


# -------------------------------------------------------------------------- merged perceive
def test_merged_occupancy_is_the_product_of_the_classes(frames, multi):
    frame = frames[24]
    regions = [box(0, -4, 12, 4), box(-14, -14, 14, 14), box(-3, 5, 3, 9)]
    for method in ("uncal", "obj-cal"):
        merged = multi.perceive(frame, method)
        parts = [multi.for_class(c).perceive(frame.for_class(c), method) for c in multi.classes]
        assert merged.classes == ("pedestrian", "vehicle")
        for t in range(N_T):
            assert len(merged.objects(t)) == sum(len(p.objects(t)) for p in parts)
            assert {d.object_class for d in merged.objects(t, "vehicle")} <= {"vehicle"}
            for region in regions:
                want = 1.0 - np.prod([1.0 - p.occupancy(region, t) for p in parts])
                assert merged.occupancy(region, t) == pytest.approx(want, abs=1e-12)
                assert 0.0 <= merged.occupancy(region, t) <= 1.0
    with pytest.raises(ValueError, match="vehicle"):
        multi.perceive(frame.for_class("pedestrian"))
    with pytest.raises(ValueError, match="method"):
        multi.perceive(frame, "cal")


# ---------------------------------------------------------------------------- save / load
def test_multi_class_save_load_is_exact(tmp_path, frames, multi):
    path = multi.save(tmp_path / "classes.json")
    back = MultiClassCalibrator.load(path)
    assert back.classes == multi.classes and back.to_dict() == multi.to_dict()
    a, b = multi.perceive(frames[27]), back.perceive(frames[27])
    region = box(-10, -10, 10, 10)
    for t in range(N_T):
        assert a.occupancy(region, t) == b.occupancy(region, t)
        for da, db in zip(a.objects(t), b.objects(t), strict=True):
            np.testing.assert_array_equal(da.mean, db.mean)
            assert da.extent == db.extent and da.presence == db.presence
    with pytest.raises(ValueError, match="MultiClassCalibrator.load"):
        PerceptionCalibrator.load(path)


def test_a_single_class_file_loads_as_a_one_class_calibrator(tmp_path, frames, multi):
    veh = multi.for_class("vehicle")
    path = veh.save(tmp_path / "vehicle.json")
    back = MultiClassCalibrator.load(path)
    assert back.classes == ("vehicle",)
    assert back.for_class("vehicle").to_dict() == veh.to_dict()
    assert json.loads(path.read_text())["settings"]["object_class"] == "vehicle"
    one = back.perceive(frames[21].for_class("vehicle"))  # a Frame of its class will do
    assert one.classes == ("vehicle",)
    with pytest.raises(ValueError, match="name 'pedestrian'"):
        back.for_class("pedestrian")


def test_files_written_before_classes_load_as_pedestrians(multi):
    state = copy.deepcopy(multi.for_class("pedestrian").to_dict())
    state["format_version"] = 2
    del state["settings"]["object_class"], state["box_extent"]
    old = PerceptionCalibrator.from_dict(state)
    assert old.object_class is PEDESTRIAN and old.extent_ is None
    assert old.to_dict()["presence"] == state["presence"]


def test_bad_class_content_is_refused_by_field(multi):
    veh = multi.for_class("vehicle").to_dict()
    for edit, field in ((lambda s: s["settings"].__setitem__("object_class", "cyclist"),
                         "object_class"),
                        (lambda s: s["box_extent"]["maps"][0].__setitem__("heading_scale", -1),
                         "heading_scale"),
                        (lambda s: s["box_extent"]["maps"][1]["length"].__setitem__(0, "x"),
                         "length"),
                        (lambda s: s["box_extent"]["maps"].pop(), "maps"),
                        (lambda s: s.pop("box_extent"), "box_extent")):
        state = copy.deepcopy(veh)
        edit(state)
        with pytest.raises(ValueError, match=field):
            PerceptionCalibrator.from_dict(state)
    state = multi.to_dict()
    state["classes"] = ["vehicle", "pedestrian"]
    with pytest.raises(ValueError, match="calibrates class"):
        MultiClassCalibrator.from_dict(state)
    state = multi.to_dict()
    state["format_version"] = 2
    with pytest.raises(ValueError, match="format_version"):
        MultiClassCalibrator.from_dict(state)


def test_fit_needs_every_class_and_some_frames(frames):
    cal = MultiClassCalibrator(["pedestrian", "vehicle"], progress=False)
    peds = [f.for_class("pedestrian") for f in frames[:4]]
    with pytest.raises(ValueError, match="class 'pedestrian', not 'vehicle'"):
        cal.fit(peds)
    only_peds = MixedDataset([MultiClassFrame([f]) for f in peds])
    with pytest.raises(ValueError, match="no class 'vehicle'"):
        cal.fit(only_peds)
    with pytest.raises(ValueError, match="frames"):
        cal.fit(frames, [])
    veh = PerceptionCalibrator(object_class="vehicle", progress=False)
    with pytest.raises(ValueError, match=r"dataset\[0\] is a frame of class 'pedestrian'"):
        veh.fit(peds)
    with pytest.raises(ValueError, match=r"dataset\[1\] holds several classes"):
        veh.fit(frames, [1])


def test_a_calibrator_refuses_frames_of_another_class(frames, multi):
    with pytest.raises(ValueError, match="frame_or_grid is a frame of class 'vehicle'"):
        multi.for_class("pedestrian").perceive(frames[20].for_class("vehicle"))
    with pytest.raises(ValueError, match="frame_or_grid holds several classes"):
        multi.for_class("pedestrian").perceive(frames[20])


def test_per_class_evaluation_counts_each_class_on_the_test_frames(frames, multi):
    from perception.calibration.classes import class_table
    from perception.calibration.labels import label_timestep

    metrics = multi.evaluate(frames, TEST, tiles=False, max_pixel_frames=None, progress=False)
    assert set(metrics) == {"pedestrian", "vehicle"}
    for name, m in metrics.items():
        cal = multi.for_class(name)
        assert m["n_test_frames"] == TEST.size
        # Detections and true positives counted independently, frame by frame.
        n_det = n_tp = 0
        for i in TEST:
            layer = frames[i].for_class(name)
            raw = cal.perceive(layer, "uncal")
            lab = label_timestep(layer.grid(), 0, raw.objects(0), layer.gt_occupancy[0],
                                 layer.gt_objects[0])
            n_det, n_tp = n_det + len(raw.objects(0)), n_tp + int(lab.present.sum())
        for method in ("uncal", "obj-cal"):
            assert m["presence"][method]["0"]["n"] == n_det
            assert m["presence"][method]["0"]["positives"] == n_tp
            assert 0.0 <= m["presence"][method]["0"]["ece_width"] <= 1.0
        assert m["location"]["obj-cal"]["0"]["distance"]["n"] == n_tp
    header, rows = class_table(metrics)
    assert len(rows) == 2 * len(metrics["vehicle"]["timesteps"])
    row = rows[[r[0] for r in rows].index("vehicle")]
    assert row[2] == pytest.approx(metrics["vehicle"]["presence"]["uncal"]["0"]["ece_width"])
    assert header[0] == "class" and len(header) == len(row)


def test_calibrated_heading_spread_covers_held_out_errors(frames, multi):
    """90% intervals of the calibrated heading (mod π) hold about 90% of held-out errors
    (binomial SE over the matched test detections; small spreads, so the wrap is negligible)."""
    from perception.calibration.extent import box_samples

    veh = multi.for_class("vehicle")
    inside = []
    for i in TEST:
        layer = frames[i].for_class("vehicle")
        raw = veh.perceive(layer, "uncal")
        for t in range(N_T):
            s = box_samples(layer.grid(), raw.objects(t), layer.gt_occupancy[t],
                            layer.gt_objects[t], layer.gt_boxes[t])
            sd = np.minimum(veh.extent_.heading_scale_[t] * s.heading_sd, MAX_HEADING_SD)
            inside.extend(np.abs(wrap_heading(s.true_heading - s.heading)) <= 1.645 * sd)
    n = len(inside)
    assert n >= 40
    assert np.mean(inside) == pytest.approx(0.9, abs=4 * math.sqrt(0.9 * 0.1 / n))
