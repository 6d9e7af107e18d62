"""``calperun ingest nuscenes`` end to end on the tiny release: ingest -> evaluate -> validate."""

from __future__ import annotations

import json

import numpy as np
import pytest

from calperun_plan.cli import main
from perception.io import open_dataset, split_by_sequence
from tests.perception import test_nuscenes_tiny as tiny

VERSION = "v1.0-tiny"
N_FRAMES = 2 * (tiny.N_KEYFRAMES - 4)


@pytest.fixture(scope="module")
def release(tmp_path_factory):
    root = tmp_path_factory.mktemp("nusc-cli")
    tiny.write_release(root, VERSION)
    kinds = ("probs", "logits", "pt") if _has_torch() else ("probs", "logits")
    tiny.write_predictions(root / "preds", kinds=kinds)
    return root


def _has_torch() -> bool:
    try:
        import torch  # noqa: F401
    except ImportError:
        return False
    return True


def ingest(root, out, *extra):
    return main(["ingest", "nuscenes", "--dataroot", str(root), "--version", VERSION,
                 "--predictions", str(root / "preds"), "--out", str(out), "--no-progress",
                 *extra])


@pytest.fixture(scope="module")
def store(release, tmp_path_factory):
    out = tmp_path_factory.mktemp("cli-store") / "nusc.zarr"
    assert ingest(release, out) == 0
    return out


def test_ingest_prints_the_summary(release, tmp_path, capsys):
    out = tmp_path / "s.zarr"
    assert ingest(release, out, "--classes", "pedestrian", "--future", "4") == 0
    text = capsys.readouterr().out
    assert f"scenes: 2, keyframes: {2 * tiny.N_KEYFRAMES}, frames made: {N_FRAMES}" in text
    assert "keyframes skipped: 8\n  8 fewer future keyframes in the scene than --future" in text
    # 3 pedestrians x 5 timesteps x 16 frames; the hidden one's 5 x 16 annotations dropped
    assert "240 rows, 6 instances; 80 annotations dropped by the visibility filter" in text
    assert len(open_dataset(out)) == N_FRAMES
    assert ingest(release, out) == 2                       # exists: needs --overwrite
    assert "--overwrite" in capsys.readouterr().err
    assert ingest(release, out, "--overwrite") == 0


# two scenes are too few for per-timestep maps: the pooled-maps warning is expected here
@pytest.mark.filterwarnings("ignore:too little validation data")
def test_evaluate_and_validate_read_the_store(store, tmp_path, capsys):
    ds = open_dataset(store)
    assert main(["evaluate", "--data", str(store), "--out", str(tmp_path / "eval"),
                 "--no-progress"]) == 0
    metrics = json.loads((tmp_path / "eval" / "metrics.json").read_text())
    assert (tmp_path / "eval" / "report.md").is_file()
    assert metrics["split"]["validation_frames"] == metrics["split"]["test_frames"] == 8
    # the test scene's ground-truth cells at t = 0, counted with shapely footprints
    _, test = split_by_sequence(ds, (0.2, 0.8), seed=0)
    scene = ds.sequences[test[0]]
    expected = sum(tiny.shapely_raster(tiny.class_polygons(scene, k, 0)).sum()
                   for k in range(tiny.N_KEYFRAMES - 4))
    assert metrics["pixels"]["0"]["occupied"] == expected
    assert main(["validate", "--dataset", str(store), "--out", str(tmp_path / "val")]) == 0
    report = json.loads((tmp_path / "val" / "validation.json").read_text())
    assert report["settings"]["n_frames"] == 8               # one of the two scenes
    assert {row["predictor"] for row in report["table"]} >= {"uncal ROQ union", "obj-cal ROQ union"}
    rates = [row["collision_rate"] for row in report["table"]]
    assert all(0 <= r <= 1 for r in rates) and len(set(rates)) == 1   # same logged labels
    assert "validation.json" in capsys.readouterr().out


def _one_line_error(capsys):
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and err.startswith("calperun ingest: error:")
    return err


def test_clear_errors(release, tmp_path, capsys):
    assert main(["ingest", "nuscenes", "--dataroot", str(release), "--version", "v9",
                 "--predictions", str(release / "preds"), "--out", str(tmp_path / "a")]) == 2
    assert "version folder" in _one_line_error(capsys)

    bad = tmp_path / "root"
    (bad / VERSION).mkdir(parents=True)
    for f in (release / VERSION).iterdir():
        if f.name != "sample_annotation.json":
            (bad / VERSION / f.name).write_bytes(f.read_bytes())
    assert main(["ingest", "nuscenes", "--dataroot", str(bad), "--version", VERSION,
                 "--predictions", str(release / "preds"), "--out", str(tmp_path / "a")]) == 2
    assert "table 'sample_annotation' is missing" in _one_line_error(capsys)

    preds = tmp_path / "preds"
    preds.mkdir()
    for f in (release / "preds").iterdir():
        (preds / f.name).write_bytes(f.read_bytes())
    token = tiny.sample_token("scene-turn", 5)
    for f in preds.glob(f"{token}.*"):
        f.unlink()
    args = ["ingest", "nuscenes", "--dataroot", str(release), "--version", VERSION,
            "--predictions", str(preds), "--out", str(tmp_path / "a"), "--no-progress"]
    assert main(args) == 2
    err = _one_line_error(capsys)
    assert f"no prediction file for sample '{token}'" in err and "--skip-missing" in err
    assert main([*args, "--skip-missing"]) == 0
    assert "1 no prediction file" in capsys.readouterr().out
    assert len(open_dataset(tmp_path / "a")) == N_FRAMES - 1

    np.savez(preds / f"{token}.npz", segmentation=np.zeros((5, 200, 100), dtype=np.float32))
    assert main([*args, "--overwrite"]) == 2
    err = _one_line_error(capsys)
    assert f"sample '{token}'" in err
    assert "expected logits (5, 2, 200, 200) or probabilities (5, 200, 200)" in err


def test_argument_errors(release, tmp_path, capsys):
    with pytest.raises(SystemExit):
        ingest(release, tmp_path / "b", "--future", "-1")
    assert "non-negative integer" in capsys.readouterr().err
    assert ingest(release, tmp_path / "b", "--classes", "pedestrian", "vehicle") == 2
    assert "exactly one class" in _one_line_error(capsys)
    assert main(["ingest"]) == 2                              # no source: names the sources
    assert "ingest nuscenes" in _one_line_error(capsys)
