"""ETH/UCY track loading: gap splitting, resampling, the real files and the packaged sample."""

from __future__ import annotations

import gzip
from pathlib import Path

import numpy as np
import pytest

from perception.scenes import eth_ucy
from perception.scenes.eth_ucy import (
    Track,
    dense_scene,
    load_scene,
    read_rows,
    resample,
    scene_names,
    tracks_from_rows,
)

SHARED = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "eth_ucy"
PACKAGED = Path(__file__).resolve().parents[2] / "perception" / "data"
needs_shared = pytest.mark.skipif(not SHARED.is_dir(), reason="shared ETH/UCY data absent")


def rows_of(ped, frames, x0=0.0, vx=1.0, y0=0.0, vy=0.0):
    frames = np.asarray(frames, dtype=float)
    t = frames * 0.04
    return np.column_stack([frames, np.full_like(frames, ped), x0 + vx * t, y0 + vy * t])


# ---- parsing and splitting ---------------------------------------------------------------------
def test_tracks_split_at_gaps_only():
    rows = np.vstack([
        rows_of(1, [100, 110, 120, 130, 200, 210, 220]),  # gap between 130 and 200
        rows_of(2, [100, 110, 120], vx=0.0, vy=-1.5),
    ])
    rng = np.random.default_rng(0)
    tracks = tracks_from_rows(rows[rng.permutation(len(rows))])  # order must not matter
    assert [(t.ped_id, len(t)) for t in tracks] == [(1, 4), (1, 3), (2, 3)]
    np.testing.assert_allclose(tracks[0].times, [4.0, 4.4, 4.8, 5.2])
    np.testing.assert_allclose(tracks[1].times, [8.0, 8.4, 8.8])
    np.testing.assert_allclose(tracks[2].xy[:, 1], [-6.0, -6.6, -7.2])


def test_duplicate_frame_ids_are_rejected():
    rows = rows_of(1, [100, 110, 110])
    with pytest.raises(ValueError, match="duplicate"):
        tracks_from_rows(rows)


def test_read_rows_plain_and_gzip_and_errors(tmp_path):
    rows = rows_of(3, [0, 10, 20])
    text = "".join(f"{int(f)}\t{int(p)}\t{x}\t{y}\n" for f, p, x, y in rows)
    (tmp_path / "a.txt").write_text(text)
    with gzip.open(tmp_path / "b.txt.gz", "wt") as fh:
        fh.write(text)
    np.testing.assert_allclose(read_rows(tmp_path / "a.txt"), rows)
    np.testing.assert_allclose(read_rows(tmp_path / "b.txt.gz"), rows)
    (tmp_path / "bad.txt").write_text("1\t2\t3\n")
    with pytest.raises(ValueError, match="4 columns"):
        read_rows(tmp_path / "bad.txt")
    (tmp_path / "nan.txt").write_text("1\t2\tnan\t3\n")
    with pytest.raises(ValueError, match="NaN"):
        read_rows(tmp_path / "nan.txt")
    (tmp_path / "words.txt").write_text("a b c d\n")
    with pytest.raises(ValueError, match="frame_id"):
        read_rows(tmp_path / "words.txt")
    with pytest.raises(ValueError, match="not a file"):
        read_rows(tmp_path / "absent.txt")


# ---- resampling ----------------------------------------------------------------------------------
def test_resample_straight_walk_matches_the_line():
    # x = 2 + 1.3 t, y = -1 + 0.4 t sampled every 0.4 s from t = 3.6 to 9.2 s
    frames = np.arange(90, 231, 10)
    (track,) = tracks_from_rows(rows_of(5, frames, x0=2.0, vx=1.3, y0=-1.0, vy=0.4))
    out = resample(track, 0.5)
    np.testing.assert_allclose(out.times, np.arange(8, 19) * 0.5)  # 4.0 .. 9.0 s
    np.testing.assert_allclose(out.xy[:, 0], 2.0 + 1.3 * out.times, atol=1e-12)
    np.testing.assert_allclose(out.xy[:, 1], -1.0 + 0.4 * out.times, atol=1e-12)


def test_resample_interpolates_linearly_between_neighbours():
    rng = np.random.default_rng(1)
    times = np.arange(20) * 0.4 + 0.8
    xy = np.cumsum(rng.normal(size=(20, 2)), axis=0)
    out = resample(Track(1, times, xy), 0.3)
    for t, p in zip(out.times, out.xy):
        k = min(int((t - times[0]) // 0.4), len(times) - 2)  # bracketing rows
        w = (t - times[k]) / 0.4
        np.testing.assert_allclose(p, (1 - w) * xy[k] + w * xy[k + 1], atol=1e-9)


def test_resample_never_crosses_a_gap():
    rows = rows_of(1, [0, 10, 20, 100, 110], vx=1.0)  # 0..0.8 s, then 4.0..4.4 s
    pieces = [resample(t, 0.5) for t in tracks_from_rows(rows)]
    assert [p.times.tolist() for p in pieces] == [[0.0, 0.5], [4.0]]
    scene = dense_scene("s", pieces, 0.5)
    # rows for 1.0 .. 3.5 s exist in the dense array and are absent for this pedestrian
    assert scene.start == 0 and scene.n_steps == 9
    present = ~np.isnan(scene.xy[:, :, 0]).all(axis=1)
    assert present.tolist() == [True, True] + [False] * 6 + [True]


def test_resample_short_track_without_a_grid_instant():
    assert resample(Track(1, np.array([0.1, 0.4]), np.zeros((2, 2))), 0.5) is None


def test_resample_at_the_file_period_returns_the_rows():
    rows = rows_of(2, np.arange(0, 200, 10), vx=0.7, vy=0.2) + [0, 0, 0.013, -0.02]
    (track,) = tracks_from_rows(rows)
    out = resample(track, 0.4)
    np.testing.assert_allclose(out.xy, rows[:, 2:], atol=1e-9)


# ---- the real data -------------------------------------------------------------------------------
@needs_shared
def test_real_scenes_load_and_walk_at_human_speeds():
    names = scene_names(SHARED)
    assert set(names) == {"biwi_eth", "biwi_hotel", "crowds_zara01", "crowds_zara02",
                          "students001", "uni_examples"}
    pooled = []
    for name in names:
        scene = load_scene(name, 0.5, SHARED)
        step = np.diff(scene.xy, axis=0)
        speed = np.hypot(step[..., 0], step[..., 1]) / 0.5
        speed = speed[~np.isnan(speed)]
        # metres per second, not pixels (biwi_eth is the fastest, about 2.4 m/s median)
        assert 0.3 < np.median(speed) < 3.0, name
        assert scene.counts().max() >= 3
        pooled.append(speed)
    assert 0.8 < np.median(np.concatenate(pooled)) < 1.8


@needs_shared
def test_real_scene_resampled_at_file_period_reproduces_file_rows():
    rows = read_rows(SHARED / "biwi_hotel.txt")
    scene = load_scene("biwi_hotel", 0.4, SHARED)
    # every original row must appear at its time index: frame id f -> time index f / 10
    k = np.rint(rows[:, 0] / 10).astype(int) - scene.start
    col = {pid: j for j, pid in enumerate(scene.ped_ids)}
    np.testing.assert_allclose(scene.xy[k, [col[int(p)] for p in rows[:, 1]]], rows[:, 2:],
                               atol=1e-9)
    assert np.count_nonzero(~np.isnan(scene.xy[..., 0])) == len(rows)


@needs_shared
def test_default_data_dir_prefers_the_full_data():
    assert eth_ucy.default_data_dir() == SHARED


def test_default_data_dir_falls_back_to_the_packaged_sample(monkeypatch, tmp_path):
    monkeypatch.setattr(eth_ucy, "_SHARED", tmp_path / "absent")
    assert eth_ucy.default_data_dir() == PACKAGED
    assert len(scene_names()) == 6


# ---- the packaged sample -------------------------------------------------------------------------
def test_packaged_sample_is_small_attributed_and_loads():
    files = sorted(PACKAGED.glob("eth_ucy_*.txt.gz"))
    assert len(files) == 6
    assert sum(f.stat().st_size for f in files) < 400_000
    license_text = (PACKAGED / "ETH_UCY_LICENSE.txt").read_text()
    assert "MIT License" in license_text
    readme = (PACKAGED / "ETH_UCY_README.md").read_text()
    assert "Pellegrini" in readme and "Lerner" in readme
    for name in scene_names(PACKAGED):
        scene = load_scene(name, 0.5, PACKAGED)
        assert scene.n_steps > 100 and len(scene.ped_ids) > 10


@needs_shared
def test_packaged_sample_is_the_full_data_rounded():
    for name in scene_names(SHARED):
        full = read_rows(SHARED / f"{name}.txt")
        sample = read_rows(PACKAGED / f"eth_ucy_{name}.txt.gz")
        if name == "students001":
            t = full[:, 0] * 0.04
            full = full[t <= t.min() + 60.0]
        assert len(sample) == len(full), name
        np.testing.assert_array_equal(sample[:, :2], full[:, :2])
        assert np.abs(sample[:, 2:] - full[:, 2:]).max() <= 0.005 + 1e-9, name


def test_unknown_scene_and_bad_dir():
    with pytest.raises(ValueError, match="name"):
        load_scene("no_such_scene", 0.5, PACKAGED)
    with pytest.raises(ValueError, match="data_dir"):
        scene_names("/nonexistent/dir/for/tracks")
    with pytest.raises(ValueError, match="dt"):
        load_scene("biwi_eth", 0.0, PACKAGED)
