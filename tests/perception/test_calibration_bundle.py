"""Labels and the PerceptionCalibrator bundle: closed-form labels, fitted-map plumbing,
validation-only fitting, and an exact save/load round trip."""

import json
import warnings

import numpy as np
import pytest
from scipy.stats import norm
from shapely.geometry import box

from perception import BEVGrid, Detection
from perception.calibration import PerceptionCalibrator
from perception.calibration.labels import axis_frame, axis_sds, label_timestep
from perception.regions import RegionSet, cell_mask
from perception.scenes import SimulatorSettings, simulate_frames


def _disc_mask(grid, centre, radius):
    xs, ys = grid.row_x(), grid.col_y()
    return (xs[:, None] - centre[0]) ** 2 + (ys[None, :] - centre[1]) ** 2 <= radius**2


def test_labels_against_closed_form():
    grid = BEVGrid(np.full((1, 200, 200), 1e-4))
    occ = np.zeros((200, 200), dtype=bool)
    gt = np.array([[11.0, 0.5], [30.0, -20.0], [5.0, 2.0]])
    for c in gt:
        occ |= _disc_mask(grid, c, 0.4)
    sd = np.array([0.8, 0.4])
    tp = Detection(mean=[10.0, 0.0], cov=np.diag(sd**2), presence=0.9,
                   mask=_disc_mask(grid, (10.0, 0.0), 2.0))
    fp = Detection(mean=[-20.0, 10.0], cov=np.eye(2) * 0.25, presence=1.4,
                   mask=_disc_mask(grid, (-20.0, 10.0), 1.0))
    # third GT (5, 2) sits in the region and is touched by no mask; the second is outside it
    region = box(0, -5, 20, 5)
    lab = label_timestep(grid, 0, [tp, fp], occ, gt, RegionSet([region]))
    np.testing.assert_array_equal(lab.present, [True, False])
    np.testing.assert_array_equal(lab.presence_raw, [0.9, 1.4])
    # mean on the x axis: radial = x, tangential = y
    assert lab.q_distance[0] == pytest.approx(norm.cdf(1.0 / 0.8))
    assert lab.q_direction[0] == pytest.approx(norm.cdf(0.5 / 0.4))
    assert np.isnan(lab.q_distance[1]) and np.isnan(lab.z_direction[1])
    assert lab.undetected.tolist() == [True]
    assert lab.region_free.tolist() == [False]  # the TP's mask lies in the region
    mask_free = ~(tp.mask | fp.mask)
    expected_raw = (grid.probs[0] * mask_free * cell_mask(grid, region)).sum() / 5.0
    assert lab.undetected_raw[0] == pytest.approx(expected_raw)

    # Without the third object the region holds only the detected one: label 0.
    occ2 = occ & ~_disc_mask(grid, gt[2], 0.4)
    lab2 = label_timestep(grid, 0, [tp, fp], occ2, gt[:2], RegionSet([region]))
    assert lab2.undetected.tolist() == [False]


def test_axis_decomposition_of_a_rotated_gaussian():
    theta = np.deg2rad(30)
    u_true = np.array([np.cos(theta), np.sin(theta)])
    v_true = np.array([-u_true[1], u_true[0]])
    basis = np.column_stack([u_true, v_true])
    cov = basis @ np.diag([1.5**2, 0.3**2]) @ basis.T
    d = Detection(mean=20 * u_true, cov=cov, presence=1.0)
    u, v = axis_frame(d.mean)
    np.testing.assert_allclose(u, u_true)
    np.testing.assert_allclose(v, v_true)
    assert axis_sds(d) == pytest.approx((1.5, 0.3))


SMALL = SimulatorSettings(sequence_length=10, grid_shape=(100, 100), origin=(49.5, 49.5))
# Missed objects are rare in one 10×20 m box; 5 m tiles over the whole small grid give the
# undetected map both classes in a few frames.
TILES = [box(x, y, x + 5, y + 5) for x in range(-25, 25, 5) for y in range(-25, 25, 5)]


@pytest.fixture(scope="module")
def frames():
    return list(simulate_frames(60, source="synthetic", seed=3, settings=SMALL))


@pytest.fixture(scope="module")
def fitted(frames):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # few undetected positives: pooled fallbacks
        return PerceptionCalibrator(TILES, progress=False).fit(frames, np.arange(30))


class _Recording:
    """A dataset that records which frames were read."""

    def __init__(self, frames):
        self.frames, self.read = frames, set()

    def __len__(self):
        return len(self.frames)

    def __getitem__(self, i):
        self.read.add(i)
        return self.frames[i]


def test_fit_reads_only_the_validation_frames(frames):
    ds = _Recording(frames)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        cal = PerceptionCalibrator(TILES, progress=False).fit(ds, list(range(20, 30)) + [5])
    assert ds.read == set(range(20, 30)) | {5}
    assert cal.fit_summary_["n_frames"] == 11
    assert cal.pixel_.n_val_ == 11 * frames[0].probs.size


def test_obj_cal_perception_applies_every_map(frames, fitted):
    frame = frames[45]
    raw = fitted.perceive(frame, "uncal")
    cal = fitted.perceive(frame, "obj-cal")
    assert cal.n_timesteps == raw.n_timesteps == frame.n_timesteps
    region = box(0, -5, 20, 5)
    for t in range(frame.n_timesteps):
        r_dets, c_dets = raw.objects(t), cal.objects(t)
        assert len(r_dets) == len(c_dets)
        loc = fitted.location_[t]
        for r, c in zip(r_dets, c_dets):
            np.testing.assert_array_equal(r.mask, c.mask)
            assert c.presence == pytest.approx(
                fitted.presence_[t].predict(np.array([min(r.presence, 1.0)]))[0])
            assert 0.0 <= c.presence <= 1.0
            u, v = axis_frame(r.mean)
            sd_r, sd_t = axis_sds(r)
            # axis variances scaled by the Gaussian summary, means shifted along each axis
            assert u @ c.cov @ u == pytest.approx((loc["distance"].scale_ * sd_r) ** 2)
            assert v @ c.cov @ v == pytest.approx((loc["direction"].scale_ * sd_t) ** 2)
            assert (c.mean - r.mean) @ u == pytest.approx(loc["distance"].shift_ * sd_r)
            assert (c.mean - r.mean) @ v == pytest.approx(loc["direction"].shift_ * sd_t)
            np.linalg.cholesky(c.cov)  # still a proper Gaussian for the ROQ
        raw_uo = raw.undetected(region, t)
        assert cal.undetected(region, t) == pytest.approx(
            float(fitted.undetected_[t].predict(np.array([min(raw_uo, 1.0)]))[0]))
        assert 0.0 <= cal.occupancy(region, t) <= 1.0


def test_pw_cal_detects_on_calibrated_probabilities(frames, fitted):
    frame = frames[50]
    pw = fitted.perceive(frame, "pw-cal")
    np.testing.assert_allclose(pw.grid.probs, fitted.pixel_.predict(frame.probs))
    assert pw.grid.probs.min() >= fitted.pixel_.floor_


def test_location_cdf_full_remap(frames, fitted):
    d = fitted.perceive(frames[40], "uncal").objects(0)[0]
    point = d.mean + np.array([0.4, -0.2])
    raw_q = fitted.location_cdf(d, point, calibrated=False)
    u, v = axis_frame(d.mean)
    sd_r, sd_t = axis_sds(d)
    np.testing.assert_allclose(raw_q, norm.cdf([(point - d.mean) @ u / sd_r,
                                                (point - d.mean) @ v / sd_t]))
    full = fitted.location_cdf(d, point)
    assert full[0] == pytest.approx(float(fitted.location_[0]["distance"].predict(raw_q[0])))


def test_save_load_round_trip_is_exact(tmp_path, frames, fitted):
    path = fitted.save(tmp_path / "cal" / "calibration.json")
    assert [p.name for p in path.parent.iterdir()] == ["calibration.json"]  # no temp left
    back = PerceptionCalibrator.load(path)
    assert back.to_dict() == fitted.to_dict()
    frame = frames[55]
    for method in ("uncal", "pw-cal", "obj-cal"):
        a, b = fitted.perceive(frame, method), back.perceive(frame, method)
        for t in range(frame.n_timesteps):
            for da, db in zip(a.objects(t), b.objects(t), strict=True):
                np.testing.assert_array_equal(da.mean, db.mean)
                np.testing.assert_array_equal(da.cov, db.cov)
                assert da.presence == db.presence
    region = box(0, -5, 20, 5)
    assert (fitted.perceive(frame).undetected(region, 2)
            == back.perceive(frame).undetected(region, 2))


def test_load_rejects_bad_files(tmp_path, fitted):
    state = fitted.to_dict()
    state["format_version"] = 99
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(state))
    with pytest.raises(ValueError, match="format_version"):
        PerceptionCalibrator.load(bad)
    bad.write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        PerceptionCalibrator.load(bad)
    with pytest.raises(ValueError, match="does not exist"):
        PerceptionCalibrator.load(tmp_path / "missing.json")
    state = fitted.to_dict()
    del state["presence"]
    with pytest.raises(ValueError, match="presence"):
        PerceptionCalibrator.from_dict(state)


def test_errors(frames, fitted):
    with pytest.raises(ValueError, match="not fitted"):
        PerceptionCalibrator().perceive(frames[0])
    with pytest.raises(ValueError, match="method"):
        fitted.perceive(frames[0], method="cal")
    with pytest.raises(ValueError, match="frames"):
        PerceptionCalibrator(progress=False).fit(frames, [100])
    with pytest.raises(ValueError, match="min_samples"):
        PerceptionCalibrator(min_samples=1).fit(frames, [0])


def test_raw_presence_and_undetected_values_are_checked_and_clipped_alike(fitted):
    for method, name in ((fitted.calibrate_presence, "presence"),
                         (fitted.calibrate_undetected, "raw")):
        for bad in (-0.1, np.nan, [0.2, np.inf]):
            with pytest.raises(ValueError, match=f"{name} must be finite and >= 0"):
                method(bad)
        got = method([0.0, 0.4, 1.0, 2.5], t=1)
        assert got.shape == (4,) and got[3] == got[2]
        assert np.all((got >= 0) & (got <= 1))
        with pytest.raises(ValueError, match=r"t must be in \[0, 4\]"):
            method(0.5, t=99)
        with pytest.raises(TypeError, match="t must be an integer"):
            method(0.5, t=0.5)
        with pytest.raises(TypeError, match="t must be an integer"):
            method(0.5, t=np.nan)
    with pytest.raises(TypeError, match="path must be"):
        PerceptionCalibrator.load(5)


def test_footprint_radius_is_learned_from_validation_ground_truth(frames, fitted):
    radii = np.concatenate([np.concatenate([np.ravel(r) for r in frames[i].gt_radii])
                            for i in range(30)])
    assert fitted.footprint_radius_ == pytest.approx(radii.mean(), rel=1e-12)
    for method in ("uncal", "pw-cal", "obj-cal"):
        assert fitted.perceive(frames[40], method).footprint_radius == fitted.footprint_radius_
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        fixed = PerceptionCalibrator(TILES, footprint_radius=0.2, progress=False).fit(
            frames, np.arange(10))
    assert fixed.footprint_radius_ == 0.2
    assert fixed.perceive(frames[40]).footprint_radius == 0.2


def test_non_finite_parameters_in_an_edited_file_are_refused_at_load(tmp_path, fitted):
    # Python's json writes and reads the non-standard NaN / Infinity literals: a hand edit
    # (or another writer) can put them anywhere.
    path = fitted.save(tmp_path / "cal.json")
    text = path.read_text()
    for field, key in (("shift", '"shift": '), ("scale", '"scale": '), ("c", '"c": ')):
        for literal in ("NaN", "Infinity", "-Infinity"):
            start = text.index(key) + len(key)
            end = start + len(text[start:].split(",")[0].split("\n")[0])
            path.write_text(text[:start] + literal + text[end:])
            with pytest.raises(ValueError, match=rf"\['{field}'\] must be "):
                PerceptionCalibrator.load(path)
    path.write_text(text)
    assert PerceptionCalibrator.load(path).to_dict() == fitted.to_dict()


def test_save_refuses_a_state_it_could_not_load(tmp_path, fitted):
    import copy

    broken = copy.deepcopy(fitted)
    broken.location_[0] = dict(broken.location_[0])
    broken.location_[0]["distance"] = copy.deepcopy(broken.location_[0]["distance"])
    broken.location_[0]["distance"].shift_ = float("nan")
    with pytest.raises(ValueError, match=r"state\['location'\]\[0\]\['distance'\]\['shift'\]"):
        broken.save(tmp_path / "cal.json")
    assert not (tmp_path / "cal.json").exists()


def test_save_and_load_name_the_path_for_folders_files_and_special_files(tmp_path, fitted):
    import os

    folder = tmp_path / "folder"
    folder.mkdir()
    regular = tmp_path / "regular.json"
    regular.write_text("{}")
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    null_link = tmp_path / "null.json"
    null_link.symlink_to(os.devnull)  # replacing the link would leave the device alone
    for target, why in ((folder, "is a folder"), (regular / "cal.json", "not a folder"),
                        (fifo, "special file"), (null_link, "special file")):
        with pytest.raises(ValueError, match=why) as info:
            fitted.save(target)
        assert str(target) in str(info.value)
        assert not isinstance(info.value, OSError)
    assert null_link.is_symlink() and fifo.is_fifo()
    assert sorted(p.name for p in folder.iterdir()) == []  # no temporary file left
    for target, why in ((folder, "not a regular file"), (fifo, "not a regular file"),
                        (os.devnull, "not a regular file"), (null_link, "not a regular file"),
                        (regular / "cal.json", "does not exist|cannot read")):
        with pytest.raises(ValueError, match=why) as info:
            PerceptionCalibrator.load(target)
        assert str(target) in str(info.value)
    binary = tmp_path / "binary.json"
    binary.write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(ValueError, match="not UTF-8"):
        PerceptionCalibrator.load(binary)


def test_unwritable_folder_is_a_value_error_naming_the_path(tmp_path, fitted, monkeypatch):
    import perception.calibration.files as files

    def refuse(*args, **kwargs):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(files, "write_json", refuse)
    target = tmp_path / "cal.json"
    with pytest.raises(ValueError, match="Permission denied") as info:
        fitted.save(target)
    assert str(target) in str(info.value) and isinstance(info.value.__cause__, OSError)


def test_perceive_takes_a_torch_tensor_grid(frames, fitted):
    torch = pytest.importorskip("torch")
    probs = np.asarray(frames[50].probs)
    tensor = torch.tensor(probs, requires_grad=True)
    for method in ("uncal", "pw-cal", "obj-cal"):
        a, b = fitted.perceive(probs, method), fitted.perceive(tensor, method)
        for t in range(a.n_timesteps):
            for da, db in zip(a.objects(t), b.objects(t), strict=True):
                np.testing.assert_array_equal(da.mean, db.mean)
                assert da.presence == db.presence
    np.testing.assert_array_equal(fitted.calibrate_probs(tensor), fitted.calibrate_probs(probs))
