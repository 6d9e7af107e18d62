"""The BEV perception simulator: ground truth geometry, determinism, and the failure modes.

The failure-mode checks run the real downstream pipeline (peaks, weighted GMM, 99% masks,
presence = mass / 5) on a few hundred simulated frames and check the *direction* of the method
paper's findings with small helpers written here (a 10-bin ECE, probability integral transform
values), against the ground truth the frames carry.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import shapely
from scipy import stats

from calperun_plan.cli import main as cli_main
from calperun_plan.trajectories import Footprint, paper_trajectories
from perception.detect import detect_objects
from perception.io import open_dataset
from perception.scenes import SimulatorSettings, simulate_dataset, simulate_frames
from perception.scenes.eth_ucy import packaged_data_dir
from perception.scenes.render import render_gaussian_blobs, render_gaussian_intensity
from perception.scenes.synthetic import random_walker_scene
from perception.store.encoding import decode, encode

N_FRAMES = 320  # 8 sequences of 40 frames


def ece10(p, y) -> float:
    """Expected calibration error with 10 equal-width bins."""
    p, y = np.asarray(p, float), np.asarray(y, float)
    b = np.minimum((p * 10).astype(int), 9)
    return sum(abs(p[b == k].mean() - y[b == k].mean()) * np.sum(b == k)
               for k in range(10) if np.any(b == k)) / len(p)


def assert_frames_equal(a, b):
    np.testing.assert_array_equal(a.probs, b.probs)
    np.testing.assert_array_equal(a.centres, b.centres)
    np.testing.assert_array_equal(a.gt_occupancy, b.gt_occupancy)
    np.testing.assert_array_equal(a.ego_poses, b.ego_poses)
    for t in range(a.n_timesteps):
        np.testing.assert_array_equal(a.gt_objects[t], b.gt_objects[t])
        np.testing.assert_array_equal(a.gt_ids[t], b.gt_ids[t])
        np.testing.assert_array_equal(a.gt_radii[t], b.gt_radii[t])
    assert (a.sequence, a.ego_speed) == (b.sequence, b.ego_speed)


@pytest.fixture(scope="module")
def frames():
    return list(simulate_frames(N_FRAMES, source="eth-ucy", seed=0))


@pytest.fixture(scope="module")
def detections(frames):
    """Uncalibrated detections (with the centre heatmap) at t = 0 and t = 4 of every frame."""
    return {t: [detect_objects(f.grid(), t, f.centres) for f in frames] for t in (0, 4)}


# ---- determinism and arguments ---------------------------------------------------------------
def test_same_seed_same_frames_and_other_seeds_differ():
    a = list(simulate_frames(6, source="synthetic", seed=4))
    b = list(simulate_frames(6, source="synthetic", seed=4))
    for fa, fb in zip(a, b):
        assert_frames_equal(fa, fb)
    c = next(simulate_frames(1, source="synthetic", seed=5))
    assert not np.array_equal(a[0].probs, c.probs)
    e1 = list(simulate_frames(3, source="eth-ucy", seed=2))
    e2 = list(simulate_frames(3, source="eth-ucy", seed=2))
    for fa, fb in zip(e1, e2):
        assert_frames_equal(fa, fb)


def test_a_sequence_does_not_depend_on_how_many_frames_follow():
    st = SimulatorSettings(sequence_length=4)
    short = list(simulate_frames(6, "synthetic", 1, st))
    longer = list(simulate_frames(9, "synthetic", 1, st))
    for fa, fb in zip(short, longer):
        assert_frames_equal(fa, fb)
    assert [f.sequence for f in longer] == ["synthetic-s1-0000"] * 4 + [
        "synthetic-s1-0001"] * 4 + ["synthetic-s1-0002"]


def _digest(frames) -> str:
    """SHA-256 (16 hex digits) of every array and scalar of some frames."""
    import hashlib

    h = hashlib.sha256()
    for f in frames:
        for a in (f.probs, f.centres, f.gt_occupancy, f.ego_poses):
            h.update(np.ascontiguousarray(a).tobytes())
        for t in range(f.n_timesteps):
            for a in (f.gt_objects[t], f.gt_ids[t], f.gt_radii[t]):
                h.update(np.ascontiguousarray(a).tobytes())
        h.update(f"{f.sequence}{f.ego_speed!r}".encode())
    return h.hexdigest()[:16]


def test_pedestrian_only_frames_are_unchanged_since_vehicles_were_added():
    """Digests of frames simulated before the vehicle source existed (same seeds): settings
    without vehicles give bit-identical frames."""
    # The packaged track sample, not the default folder: a source checkout may have the full
    # data set beside it, which gives other (equally valid) frames.
    data = packaged_data_dir()
    assert _digest(simulate_frames(3, "eth-ucy", 7, data_dir=data)) == "ea34bcb4b37cb920"
    assert _digest(simulate_frames(3, "synthetic", 2, SimulatorSettings(sequence_length=2))
                   ) == "a261cc5a65d8f745"
    assert _digest(simulate_frames(2, "eth-ucy", 3, SimulatorSettings.preset(
        "crossing-traffic"), data_dir=data)) == "3271f052c9470270"


@pytest.mark.parametrize("kwargs, name", [
    (dict(n_frames=0), "n_frames"),
    (dict(n_frames=2.5), "n_frames"),
    (dict(seed=-1), "seed"),
    (dict(source="nuscenes"), "source"),
    (dict(settings={"dt": 0.5}), "settings"),
    (dict(settings=SimulatorSettings(scene_weights={"no_such_scene": 1.0})), "scene_weights"),
])
def test_bad_arguments(kwargs, name):
    args = dict(n_frames=2, source="eth-ucy", seed=0)
    args.update(kwargs)
    with pytest.raises((ValueError, TypeError), match=name):
        simulate_frames(**args)  # raised by the call itself, before any frame


def test_synthetic_source_needs_no_data_files(tmp_path):
    (f,) = simulate_frames(1, source="synthetic", seed=0, data_dir=tmp_path / "absent")
    assert f.n_timesteps == 5 and len(f.gt_objects[0]) > 0


# ---- settings --------------------------------------------------------------------------------
def test_settings_round_trip_through_json():
    st = SimulatorSettings(n_future=2, ego_speed_range=(4.0, 6.0), centre_heatmap=False,
                           scene_weights={"biwi_eth": 2.0})
    data = json.loads(json.dumps(st.to_dict()))
    assert SimulatorSettings.from_dict(data) == st
    assert SimulatorSettings.from_dict(SimulatorSettings().to_dict()) == SimulatorSettings()
    assert st.n_timesteps == 3


@pytest.mark.parametrize("change, name", [
    (dict(dt=0.0), "dt"),
    (dict(dt=float("nan")), "dt"),
    (dict(resolution=-0.5), "resolution"),
    (dict(detect_probability=1.5), "detect_probability"),
    (dict(ego_speed_range=(12.0, 3.0)), "ego_speed_range"),
    (dict(ego_speed_range=(3.0,)), "ego_speed_range"),
    (dict(missed_peak=(0.0, 0.05)), "missed_peak"),
    (dict(background_range=(1e-6, 1.0)), "background_range"),
    (dict(n_future=-1), "n_future"),
    (dict(sequence_length=0), "sequence_length"),
    (dict(grid_shape=(200,)), "grid_shape"),
    (dict(centre_heatmap=1), "centre_heatmap"),
    (dict(halo_fraction=1.0), "halo_fraction"),
    (dict(confidence_decay=0.0), "confidence_decay"),
    (dict(scene_weights={"biwi_eth": -1.0}), "scene_weights"),
    (dict(false_positive_rate="3"), "false_positive_rate"),
])
def test_settings_reject_bad_values_naming_the_field(change, name):
    with pytest.raises((ValueError, TypeError), match=name):
        SimulatorSettings(**change)


def test_settings_from_dict_rejects_unknown_keys():
    with pytest.raises(ValueError, match="unknown"):
        SimulatorSettings.from_dict({"warp_speed": 9})


# ---- ground truth ------------------------------------------------------------------------------
def test_frames_have_the_paper_geometry(frames):
    f = frames[0]
    assert f.probs.shape == (5, 200, 200) and f.probs.dtype == np.float32
    assert f.centres.shape == (5, 200, 200)
    assert (f.resolution, f.origin, f.dt) == (0.5, (99.5, 99.5), 0.5)


def test_occupancy_is_exactly_the_cells_the_discs_overlap(frames):
    # Reference: shapely distance from each disc centre to each nearby cell square.
    for f in frames[::40]:
        g = f.grid()
        rx, cy = g.row_x(), g.col_y()
        for t in (0, 4):
            ref = np.zeros(f.shape, bool)
            for (x, y), r in zip(f.gt_objects[t], f.gt_radii[t]):
                point = shapely.Point(x, y)
                rows = np.flatnonzero(np.abs(rx - x) < r + 0.5)
                cols = np.flatnonzero(np.abs(cy - y) < r + 0.5)
                for i in rows:
                    for j in cols:
                        cell = shapely.box(rx[i] - 0.25, cy[j] - 0.25, rx[i] + 0.25, cy[j] + 0.25)
                        if cell.distance(point) < r:
                            ref[i, j] = True
            np.testing.assert_array_equal(f.gt_occupancy[t], ref)


def test_median_pedestrian_covers_about_five_cells(frames):
    g = frames[0].grid()
    counts = []
    for f in frames[::10]:
        for c, r in zip(f.gt_objects[0], f.gt_radii[0]):
            rc = g.to_cell(c[None])[0]
            ii, jj = np.mgrid[0:200, 0:200]
            dr = np.maximum(np.abs(ii - rc[0]) - 0.5, 0.0)
            dc = np.maximum(np.abs(jj - rc[1]) - 0.5, 0.0)
            counts.append(int(np.sum(dr ** 2 + dc ** 2 < (r / 0.5) ** 2)))
            assert 0.29 <= r <= 0.37
    assert 4 <= np.median(counts) <= 6
    assert 4.5 < np.mean(counts) < 5.5


def test_ids_are_stable_and_future_positions_are_in_the_first_ego_frame(frames):
    matched = 0
    for a, b in zip(frames, frames[1:]):
        if a.sequence != b.sequence:
            continue
        for t in range(5):
            assert len(np.unique(a.gt_ids[t])) == len(a.gt_ids[t])
        # frame b is one step later: its t = 0 is frame a's t = 1, seen from a's pose at t = 1
        x, y, yaw = a.ego_poses[1]
        rot = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
        in_a = b.gt_objects[0] @ rot.T + [x, y]
        pos_a = dict(zip(a.gt_ids[1].tolist(), a.gt_objects[1]))
        for pid, p in zip(b.gt_ids[0].tolist(), in_a):
            if pid in pos_a:
                np.testing.assert_allclose(p, pos_a[pid], atol=1e-9)
                matched += 1
    assert matched > 1000


def test_ego_drives_at_a_constant_speed_on_a_gentle_curve(frames):
    for f in frames[::7]:
        assert 3.0 <= f.ego_speed <= 12.0
        np.testing.assert_array_equal(f.ego_poses[0], [0.0, 0.0, 0.0])
        steps = np.diff(f.ego_poses, axis=0)
        chord = np.hypot(steps[:, 0], steps[:, 1])
        # a chord of an arc of 6 m at curvature <= 0.01 is within 1e-4 of the arc length
        np.testing.assert_allclose(chord, f.ego_speed * 0.5, rtol=1e-4)
        curvature = steps[:, 2] / (f.ego_speed * 0.5)
        assert np.all(np.abs(curvature) <= 0.01 + 1e-12)
        np.testing.assert_allclose(curvature, curvature[0], atol=1e-12)


def test_pedestrians_appear_from_near_to_the_grid_edge_and_walk(frames):
    dist = np.concatenate([np.hypot(*f.gt_objects[0].T) for f in frames])
    assert dist.min() < 5.0 and np.percentile(dist, 95) > 35.0
    per_frame = [len(f.gt_objects[0]) for f in frames]
    assert 5 < np.mean(per_frame) < 80
    speeds = []
    for f in frames[::5]:
        now = dict(zip(f.gt_ids[0].tolist(), f.gt_objects[0]))
        for pid, p in zip(f.gt_ids[1].tolist(), f.gt_objects[1]):
            if pid in now:
                speeds.append(np.hypot(*(p - now[pid])) / 0.5)
    assert 0.6 < np.median(speeds) < 2.0  # walking, in metres per second


def test_planning_candidates_can_collide_but_the_straight_path_mostly_is_free(frames):
    trajectories = paper_trajectories(include_braking=False)
    corridors = [t.step_corridors(Footprint()) for t in trajectories]
    hit = np.zeros((len(frames), len(trajectories)), bool)
    for i, f in enumerate(frames):
        for t in range(1, 5):
            p, r = f.gt_objects[t], f.gt_radii[t]
            near = (p[:, 0] > -5) & (p[:, 0] < 30) & (np.abs(p[:, 1]) < 15)
            if not near.any():
                continue
            discs = shapely.buffer(shapely.points(p[near]), r[near])
            for k, steps in enumerate(corridors):
                hit[i, k] |= bool(shapely.intersects(steps[t - 1], discs).any())
    straight = len(trajectories) // 2
    assert 0.05 < hit.any(axis=1).mean() < 0.6
    assert 0.005 < hit.mean() < 0.25
    assert hit[:, straight].mean() < 0.3


# ---- the simulated model output ---------------------------------------------------------------
def test_probabilities_and_background(frames):
    for f in frames[::20]:
        assert f.probs.min() >= np.float32(1e-6) * (1 - 1e-6)
        assert f.probs.max() < 1.0
        assert 1e-6 <= np.median(f.probs) <= 1e-3
        assert np.mean(f.probs > 1e-3) < 0.15  # most of the grid is background
        assert 0.0 <= f.centres.min() and f.centres.max() < 1.0


def test_background_is_spatially_correlated(frames):
    near, far = [], []
    for f in frames[::20]:
        lp = np.log(f.probs[0].astype(float))
        quiet = f.probs[0] < 1e-3
        for lag, out in ((1, near), (40, far)):  # 0.5 m and 20 m
            a, b = lp[:, :-lag], lp[:, lag:]
            ok = quiet[:, :-lag] & quiet[:, lag:]
            out.append(np.corrcoef(a[ok], b[ok])[0, 1])
    assert np.mean(near) > 0.8
    assert np.mean(far) < 0.3


def test_presence_is_overconfident(frames, detections):
    p, y = [], []
    for f, dets in zip(frames, detections[0]):
        for d in dets:
            p.append(d.presence_probability)
            y.append(bool(f.gt_occupancy[0][d.mask].any()))
    p, y = np.array(p), np.array(y)
    assert len(p) > 2000
    assert np.all((p >= 0) & (p <= 1))
    assert ece10(p, y) >= 0.08
    assert p.mean() > y.mean() + 0.05  # overestimates presence
    # most predictions sit at very high presence, as in the paper's histograms
    assert np.mean(p >= 0.9) > 0.5


def test_pixel_probabilities_are_overestimated_in_the_upper_bins(frames):
    p = np.concatenate([f.probs[0].ravel() for f in frames])
    y = np.concatenate([f.gt_occupancy[0].ravel() for f in frames])
    for lo in (0.5, 0.6, 0.7, 0.8):
        s = (p >= lo) & (p < lo + 0.1)
        assert s.sum() > 100
        assert p[s].mean() > y[s].mean() + 0.03, lo


def _true_positive_errors(frames, dets_per_frame, t=0, dist_range=(0.0, np.inf)):
    """Radial/tangential error of the nearest GT centre, and its PIT under each 1-D marginal."""
    q_r, q_t, e_r, e_t = [], [], [], []
    for f, dets in zip(frames, dets_per_frame):
        gt = f.gt_objects[t]
        for d in dets:
            if not len(gt) or not f.gt_occupancy[t][d.mask].any():
                continue
            dist = np.hypot(*d.mean)
            if not dist_range[0] <= dist < dist_range[1]:
                continue
            gap = np.hypot(*(gt - d.mean).T)
            j = int(np.argmin(gap))
            if np.sum(gap < 3.0) != 1:  # ambiguous (a group): skip
                continue
            u = d.mean / dist
            v = np.array([-u[1], u[0]])
            dr = np.hypot(*gt[j]) - dist
            dt = float((gt[j] - d.mean) @ v)
            q_r.append(stats.norm.cdf(dr / math.sqrt(u @ d.cov @ u)))
            q_t.append(stats.norm.cdf(dt / math.sqrt(v @ d.cov @ v)))
            e_r.append(dr)
            e_t.append(dt)
    return map(np.array, (q_r, q_t, e_r, e_t))


def test_location_is_miscalibrated_on_the_distance_axis(frames, detections):
    q_r, q_t, e_r, e_t = _true_positive_errors(frames, detections[0])
    assert len(q_r) > 500
    ks = stats.kstest(q_r, "uniform")
    assert ks.pvalue < 1e-4
    tails = np.mean((q_r < 0.05) | (q_r > 0.95))
    assert tails > 0.15  # 0.10 if calibrated: the Gaussians are too narrow along the distance
    # errors are larger along the distance axis than across it
    assert np.median(np.abs(e_r)) > 1.3 * np.median(np.abs(e_t))
    # and grow with distance
    _, _, near, _ = _true_positive_errors(frames, detections[0], dist_range=(0, 15))
    _, _, far, _ = _true_positive_errors(frames, detections[0], dist_range=(30, 50))
    assert np.median(np.abs(far)) > 1.5 * np.median(np.abs(near))


def test_detection_falls_with_distance(frames, detections):
    # isolated pedestrians (none other within 5 m) with a detection centred near them
    near, far = [], []
    for f, dets in zip(frames, detections[0]):
        means = np.array([d.mean for d in dets]).reshape(-1, 2)
        gt = f.gt_objects[0]
        for k, g in enumerate(gt):
            others = np.delete(gt, k, axis=0)
            if len(others) and np.min(np.hypot(*(others - g).T)) < 5.0:
                continue
            dist = np.hypot(*g)
            hit = len(means) > 0 and np.min(np.hypot(*(means - g).T)) < max(1.5, 0.1 * dist)
            if dist < 15:
                near.append(hit)
            elif dist > 38:
                far.append(hit)
    assert len(near) > 30 and len(far) > 30
    assert np.mean(near) > np.mean(far) + 0.3


def test_missed_pedestrians_leave_undetected_probability(frames, detections):
    rng = np.random.default_rng(0)
    missed, empty = [], []
    for f, dets in zip(frames, detections[0]):
        covered = np.zeros(f.shape, bool)
        for d in dets:
            covered |= d.mask
        free = np.where(covered, 0.0, f.probs[0])
        cells, inside = f.grid().cell_index(f.gt_objects[0])
        for (r, c), ok in zip(cells, inside):
            box = (slice(max(r - 3, 0), r + 4), slice(max(c - 3, 0), c + 4))
            if ok and not covered[box].any():
                missed.append(free[box].sum() / 5.0)
        for r, c in rng.integers(6, 194, size=(10, 2)):
            box = (slice(r - 3, r + 4), slice(c - 3, c + 4))
            if not f.gt_occupancy[0][r - 6:r + 7, c - 6:c + 7].any() and not covered[box].any():
                empty.append(free[box].sum() / 5.0)
    assert len(missed) > 100
    assert np.mean(missed) > 5 * np.mean(empty)
    assert 1e-3 < np.median(missed) < 0.1


def test_future_timesteps_spread_and_drift(frames, detections):
    def spread(dets):
        return np.median([np.sqrt(np.linalg.det(d.cov)) for ds in dets for d in ds])

    assert spread(detections[4]) > 1.3 * spread(detections[0])
    _, _, r0, t0 = _true_positive_errors(frames, detections[0], t=0)
    _, _, r4, t4 = _true_positive_errors(frames, detections[4], t=4)
    assert np.median(np.hypot(r4, t4)) > 1.2 * np.median(np.hypot(r0, t0))


def test_segmentation_is_correlated_over_one_to_three_metres(frames):
    # compare the method paper's Figure on cell correlation against distance
    def corr(lag_m):
        lag = int(round(lag_m / 0.5))
        out = []
        for f in frames[::8]:
            p = f.probs[0].astype(float)
            a = np.concatenate([p[:, :-lag].ravel(), p[:-lag, :].ravel()])
            b = np.concatenate([p[:, lag:].ravel(), p[lag:, :].ravel()])
            out.append(np.corrcoef(a, b)[0, 1])
        return np.mean(out)

    c = [corr(m) for m in (0.5, 1.0, 2.0, 3.0, 6.0)]
    assert all(x > y for x, y in zip(c, c[1:]))  # decays with distance
    assert c[1] > 0.3 and c[2] > 0.05  # still correlated at 1-2 m: blur wider than a cell
    assert c[4] < 0.1  # and mostly gone beyond a few metres


def test_occlusion_counts_nearer_pedestrians_in_the_same_direction():
    from perception.scenes.simulator import _occluders

    pts = np.array([[5.0, 0.0], [10.0, 0.1], [10.0, 3.0], [20.0, 0.0], [-10.0, 0.0]])
    dist = np.hypot(*pts.T)
    # shadow half-width asin(0.4 / d): the first covers bearings within 4.6 degrees
    np.testing.assert_array_equal(_occluders(pts, dist, 0.4), [0, 1, 0, 2, 0])


# ---- rendering -------------------------------------------------------------------------------
def test_patch_rendering_matches_full_grid_rendering():
    rng = np.random.default_rng(0)
    k = 40
    means = rng.uniform(-49, 49, size=(k, 2))
    sds = rng.uniform(0.3, 2.5, size=(k, 2))
    theta = rng.uniform(0, np.pi, size=k)
    rot = np.stack([np.stack([np.cos(theta), -np.sin(theta)], -1),
                    np.stack([np.sin(theta), np.cos(theta)], -1)], -2)
    covs = rot @ (sds[:, :, None] ** 2 * np.eye(2)) @ rot.transpose(0, 2, 1)
    masses = rng.uniform(0.1, 2.0, size=k)
    full = render_gaussian_blobs(means, covs, masses)
    local = render_gaussian_intensity(means, covs, masses)
    # truncation at 4 sd drops under 0.04% of each blob's mass
    assert np.abs(full - local).sum() < 4e-4 * masses.sum()
    assert np.abs(full - local).max() < 1e-4


# ---- synthetic scenes --------------------------------------------------------------------------
def test_random_walkers_stay_in_their_tile_at_their_speed():
    rng = np.random.default_rng(3)
    scene = random_walker_scene(rng, 200, 0.5, size=15.0, speed_range=(1.0, 1.5))
    valid = ~np.isnan(scene.xy[..., 0])
    assert valid.any(axis=1).all() and scene.counts().mean() > 2
    pts = scene.xy[valid]
    assert pts.min() >= 0.0 and pts.max() <= 15.0
    step = np.hypot(*np.diff(scene.xy, axis=0).transpose(2, 0, 1)) / 0.5
    step = step[~np.isnan(step)]
    assert step.max() <= 1.5 + 1e-9 and np.median(step) >= 0.9


# ---- dataset and command line ------------------------------------------------------------------
def test_simulate_dataset_writes_frames_and_settings(tmp_path):
    st = SimulatorSettings(sequence_length=3, n_future=2)
    path = simulate_dataset(tmp_path / "sim.zarr", 5, source="synthetic", seed=3, settings=st,
                            encoding="float32")  # exact, to compare bit for bit
    ds = open_dataset(path)
    assert len(ds) == 5 and ds.n_timesteps == 3
    meta = ds.metadata
    assert meta["seed"] == 3 and meta["source"] == "synthetic"
    assert SimulatorSettings.from_dict(meta["simulator"]) == st
    for a, b in zip(ds, simulate_frames(5, "synthetic", 3, st)):
        assert_frames_equal(a, b)


def test_cli_simulate(tmp_path, capsys):
    out = tmp_path / "cli.zarr"
    argv = ["simulate", "--source", "synthetic", "--frames", "4", "--seed", "2", "--out",
            str(out), "--quiet"]
    assert cli_main(argv) == 0
    assert "wrote 4 frames" in capsys.readouterr().out
    ds = open_dataset(out)
    for a, b in zip(ds, simulate_frames(4, "synthetic", 2)):
        # The default store keeps float16 logits: compare with what that encoding reads back.
        b.probs, b.centres = (decode(encode(x, ds.encoding), ds.encoding)
                              for x in (b.probs, b.centres))
        assert_frames_equal(a, b)
    assert cli_main(argv) == 2  # exists already
    assert "already exists" in capsys.readouterr().err
    settings = tmp_path / "s.json"
    settings.write_text(json.dumps(SimulatorSettings(n_future=1).to_dict()))
    assert cli_main(argv[:-1] + ["--settings", str(settings), "--overwrite", "--quiet"]) == 0
    assert open_dataset(out).n_timesteps == 2
    settings.write_text(json.dumps({"warp": 1}))
    assert cli_main(argv + ["--settings", str(settings), "--overwrite"]) == 2
    assert "unknown" in capsys.readouterr().err


@pytest.mark.parametrize("option, value, message", [
    ("--frames", "0", "expected a positive integer, got 0"),
    ("--frames", "a", "expected a positive integer, got 'a'"),
    ("--seed", "-1", "expected a non-negative integer, got -1"),
    ("--seed", "1.5", "expected a non-negative integer, got '1.5'"),
])
def test_cli_simulate_rejects_bad_counts(tmp_path, capsys, option, value, message):
    with pytest.raises(SystemExit) as exc:
        cli_main(["simulate", option, value, "--out", str(tmp_path / "x.zarr")])
    assert exc.value.code == 2
    assert f"argument {option}: {message}" in capsys.readouterr().err
    assert not (tmp_path / "x.zarr").exists()


@pytest.mark.parametrize("render", [render_gaussian_blobs, render_gaussian_intensity])
@pytest.mark.parametrize("means, covs, masses, message", [
    ([[1.0, 2.0]], [np.eye(2)] * 2, [1.0], "same length"),
    ([[np.nan, 2.0]], [np.eye(2)], [1.0], "means contains NaN"),
    ([[1.0, 2.0]], [[[np.inf, 0.0], [0.0, 1.0]]], [1.0], "covs contains NaN"),
    ([[1.0, 2.0]], [np.eye(2)], ["a"], "masses must be a numeric array"),
])
def test_renderers_check_their_blobs_alike(render, means, covs, masses, message):
    with pytest.raises((ValueError, TypeError), match=message):
        render(means, covs, masses)


# ---------------------------------------------------------------------------------------------
# Presets
def test_presets_are_the_defaults_with_their_documented_changes():
    from perception.scenes.settings import PRESETS

    assert set(PRESETS) == {"default", "dense-crowd", "crossing-traffic", "mixed-traffic"}
    assert SimulatorSettings.preset("default") == SimulatorSettings()
    for name, changes in PRESETS.items():
        st = SimulatorSettings.preset(name)
        for key, value in changes.items():
            assert getattr(st, key) == value
        others = {f for f in SimulatorSettings().to_dict() if f not in changes}
        assert all(getattr(st, f) == getattr(SimulatorSettings(), f) for f in others)
        assert SimulatorSettings.from_dict(st.to_dict()) == st
    st = SimulatorSettings.preset("crossing-traffic", sequence_length=10)
    assert st.sequence_length == 10 and st.crossing_spacing == (20.0, 60.0)
    # Urban ego speeds: 5-10 m/s in a crowd, 30-50 km/h on a street.
    assert SimulatorSettings.preset("crossing-traffic").ego_speed_range == (8.0, 14.0)
    # The preset table itself is not shared with the settings made from it.
    SimulatorSettings.preset("dense-crowd").scene_weights["students001"] = 99.0
    assert PRESETS["dense-crowd"]["scene_weights"]["students001"] == 0.5


@pytest.mark.parametrize(("name", "kw", "error", "match"), [
    ("rush-hour", {}, ValueError, "name"),
    (None, {}, TypeError, "name"),
    ("dense-crowd", {"crossing_offset": -1.0}, ValueError, "crossing_offset"),
    ("dense-crowd", {"no_such_field": 1}, TypeError, "no_such_field"),
])
def test_preset_bad_input(name, kw, error, match):
    with pytest.raises(error, match=match):
        SimulatorSettings.preset(name, **kw)


def _near_counts(settings, n_frames=40):
    """Per frame at t = 0: pedestrians where the candidates drive (x in [-3, 25] m,
    |y| < 4 m) and on the road itself (|y| < 1.5 m)."""
    near, road = [], []
    for frame in simulate_frames(n_frames, seed=5, settings=settings):
        xy = np.asarray(frame.gt_objects[0]).reshape(-1, 2)
        ahead = (xy[:, 0] > -3) & (xy[:, 0] < 25)
        near.append(np.sum(ahead & (np.abs(xy[:, 1]) < 4)))
        road.append(np.sum(ahead & (np.abs(xy[:, 1]) < 1.5)))
    return np.mean(near), np.mean(road)


def test_presets_put_pedestrians_where_the_planner_drives():
    base, crowd, cross = (_near_counts(SimulatorSettings.preset(name, sequence_length=2))
                          for name in ("default", "dense-crowd", "crossing-traffic"))
    # Twenty short drives each. The presets' tiles are far denser near the path (crowd:
    # every 20-50 m at 5-12 m, not 30-80 m at 10-20 m; crossings every 20-60 m, not 150-400
    # m): the default puts about 0.1 pedestrians per frame near the candidates, the presets
    # several (seed 5: 0.1 / 3.5 / 6.8 near, 0.03 / 1.2 / 2.6 on the road over 60 frames).
    assert crowd[0] > base[0] + 1.0, (base, crowd)
    assert cross[0] > base[0] + 1.0 and cross[1] > base[1] + 0.5, (base, cross)
