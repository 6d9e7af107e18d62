"""The calibration comparison: files written, numbers reproduced independently, CLI.

The default run uses a small simulated dataset; the full experiment with the issue's targets is
the ``slow`` test at the end.
"""

import json
import warnings

import numpy as np
import pytest
from sklearn.metrics import brier_score_loss

from perception import perceive
from perception.calibration import PerceptionCalibrator, default_region, region_tiles
from perception.calibration.labels import label_timestep
from perception.evaluation import collect_statistics, evaluate
from perception.io import open_dataset
from perception.metrics import ece, nll
from perception.regions import RegionSet
from perception.scenes import SimulatorSettings, simulate_dataset

SMALL = SimulatorSettings(sequence_length=10, grid_shape=(100, 100), origin=(49.5, 49.5))
EXTENT = (-25.0, 25.0, -25.0, 25.0)


@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("evaluation")
    path = simulate_dataset(root / "data", 80, source="synthetic", seed=5, settings=SMALL)
    ds = open_dataset(path)
    # 5 m tiles: enough missed objects in 16 validation frames of a 50 m grid
    cal = PerceptionCalibrator(region_tiles(EXTENT, 5.0, 5.0), progress=False)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # pooled fallbacks on so little data
        result = evaluate(ds, root / "out", calibrator=cal, validation_fraction=0.25, seed=1,
                          max_pixel_frames=None, progress=False)
    return ds, result


def test_writes_report_metrics_calibration_and_figures(small_run):
    _, result = small_run
    files = result.files
    for key in ("report", "metrics", "calibration", "presence_t0", "presence_t4",
                "location_t0", "pixels_t0_width", "pixels_t0_size"):
        assert files[key].exists() and files[key].stat().st_size > 0, key
    report = files["report"].read_text()
    for title in ("Pixel-wise calibration", "Object presence", "Object location",
                  "Undetected objects in the 10×20 m region ahead"):
        assert f"## {title}" in report
    assert "presence_t0.png" in report
    metrics = json.loads(files["metrics"].read_text())
    assert metrics["format"] == "calperun-evaluation" and metrics["format_version"] == 2
    back = PerceptionCalibrator.load(files["calibration"])
    assert back.to_dict() == result.calibrator.to_dict()
    assert not list(files["report"].parent.glob(".*.tmp"))  # atomic writes leave no temp


def test_split_keeps_sequences_apart(small_run):
    ds, result = small_run
    seqs = ds.sequences
    val = {seqs[i] for i in result.validation_frames}
    test = {seqs[i] for i in result.test_frames}
    assert val and test and not val & test
    assert result.calibrator.fit_summary_["n_frames"] == len(result.validation_frames)


def test_pixel_metrics_match_a_direct_computation_on_every_cell(small_run):
    ds, result = small_run
    probs = np.concatenate([ds[int(i)].probs[0].ravel() for i in result.test_frames])
    occ = np.concatenate([ds[int(i)].gt_occupancy[0].ravel() for i in result.test_frames])
    px = result.metrics["pixels"]["0"]
    assert px["n_cells"] == probs.size
    assert px["uncal"]["ece_width"] == pytest.approx(ece(probs, occ, 15), rel=1e-9)
    assert px["uncal"]["nll"] == pytest.approx(nll(probs, occ), rel=1e-9)
    cal = result.calibrator.pixel_.predict(probs)
    assert px["pw-cal"]["ece_width"] == pytest.approx(ece(cal, occ, 15), rel=1e-9)
    assert px["pw-cal"]["nll"] == pytest.approx(nll(cal, occ), rel=1e-9)
    # The Brier score of the cells themselves (scikit-learn's, on every cell).
    assert px["uncal"]["brier"] == pytest.approx(brier_score_loss(occ, probs.astype(float)),
                                                 rel=1e-9)
    assert px["pw-cal"]["brier"] == pytest.approx(brier_score_loss(occ, cal), rel=1e-9)
    assert px["uncal"]["mean_predicted"] == pytest.approx(probs.mean(dtype=float), rel=1e-9)
    # Equal-size bins keep tied cells together: the weighted rule on np.unique's histogram.
    values, inverse = np.unique(probs.astype(float), return_inverse=True)
    n = np.bincount(inverse).astype(float)
    freq = np.bincount(inverse, weights=occ) / n
    assert px["uncal"]["ece_size"] == pytest.approx(ece(values, freq, 15, "size", n), rel=1e-9)
    cal_v = result.calibrator.pixel_.predict(values)
    assert px["pw-cal"]["ece_size"] == pytest.approx(ece(cal_v, freq, 15, "size", n),
                                                     rel=1e-9)


def test_undetected_statistics_match_a_labelling_of_full_perceptions(small_run):
    """Regions labelled one family at a time on perceptions of every timestep (the
    computation the evaluation shortcuts: detecting only the evaluated timesteps, one labelling
    of both families)."""
    ds, result = small_run
    cal = result.calibrator
    box = RegionSet([default_region()])
    tiles = RegionSet(region_tiles(ds[0].grid().extent))
    for t in (0, 4):
        p_box, y_tiles, p_tiles_obj = [], [], []
        for i in result.test_frames:
            frame = ds[int(i)]
            per = perceive(frame.grid(), frame.centres)
            args = (frame.gt_occupancy[t], frame.gt_objects[t])
            u_box = label_timestep(frame.grid(), t, per.objects(t), *args, box)
            u_tiles = label_timestep(frame.grid(), t, per.objects(t), *args, tiles)
            p_box.append(np.minimum(u_box.undetected_raw, 1.0))
            y_tiles.append(u_tiles.undetected)
            p_tiles_obj.append(cal.calibrate_undetected(u_tiles.undetected_raw, t))
        p_box, y_tiles = np.concatenate(p_box), np.concatenate(y_tiles)
        p_tiles_obj = np.concatenate(p_tiles_obj)
        m = result.metrics["undetected"]
        assert m["box"]["uncal"][str(t)]["all"]["mean_predicted"] == pytest.approx(
            p_box.mean(), rel=1e-12)
        tiles_obj = m["tiles"]["obj-cal"][str(t)]["all"]
        assert tiles_obj["positives"] == int(y_tiles.sum())
        assert tiles_obj["ece_width"] == pytest.approx(ece(p_tiles_obj, y_tiles), rel=1e-12)


@pytest.mark.parametrize(("kwargs", "error", "name"), [
    ({"dataset": None}, TypeError, "dataset"), ({"dataset": [1, 2, 3]}, TypeError, "dataset"),
    ({"calibrator": [1, 2]}, TypeError, "calibrator"),
    ({"calibrator": None}, TypeError, "calibrator"),
    ({"frames": [0.5]}, TypeError, "frames"), ({"frames": [10_000]}, ValueError, "frames"),
    ({"frames": []}, ValueError, "frames"),
    ({"max_pixel_frames": 0}, ValueError, "max_pixel_frames"),
])
def test_collect_statistics_bad_input(small_run, kwargs, error, name):
    ds, result = small_run
    args = {"dataset": ds, "frames": result.test_frames[:1], "calibrator": result.calibrator,
            **kwargs}
    extra = {"max_pixel_frames": kwargs["max_pixel_frames"]} if "max_pixel_frames" in kwargs else {}
    with pytest.raises(error, match=name):
        collect_statistics(args["dataset"], args["frames"], args["calibrator"], progress=False,
                           **extra)


@pytest.mark.parametrize(("kwargs", "error", "name"), [
    ({"dataset": None}, TypeError, "dataset"), ({"dataset": [0, 1]}, TypeError, "dataset"),
    ({"calibrator": [1, 2]}, TypeError, "calibrator"),
    ({"calibrator": "calibration.json"}, TypeError, "calibrator"),
    ({"validation_fraction": 1.5}, ValueError, "validation_fraction"),
    ({"validation_fraction": "0.2"}, TypeError, "validation_fraction"),
])
def test_evaluate_bad_input(small_run, tmp_path, kwargs, error, name):
    ds, _ = small_run
    args = {"dataset": ds, **kwargs}
    dataset = args.pop("dataset")
    with pytest.raises(error, match=name):
        evaluate(dataset, tmp_path / "out", progress=False, **args)


def test_presence_metrics_match_an_independent_labelling(small_run):
    ds, result = small_run
    cal = result.calibrator
    for t in (0, 4):
        p_uncal, p_obj, y = [], [], []
        for i in result.test_frames:
            frame = ds[int(i)]
            for d in perceive(frame.grid(), frame.centres).objects(t):
                # label straight from the definition: the mask covers an occupied cell
                y.append(bool(np.any(d.mask & frame.gt_occupancy[t])))
                p_uncal.append(min(d.presence, 1.0))
                p_obj.append(float(cal.presence_[t].predict(np.array([min(d.presence, 1)]))[0]))
        m = result.metrics["presence"]
        assert m["uncal"][str(t)]["n"] == len(y)
        assert m["uncal"][str(t)]["ece_width"] == pytest.approx(ece(p_uncal, y), rel=1e-9)
        assert m["obj-cal"][str(t)]["ece_width"] == pytest.approx(ece(p_obj, y), rel=1e-9)


def test_all_reported_probabilities_are_probabilities(small_run):
    _, result = small_run
    m = result.metrics
    for method in ("uncal", "pw-cal", "obj-cal"):
        for t in ("0", "4"):
            r = m["presence"][method][t]
            assert 0 <= r["ece_width"] <= 1 and 0 <= r["mean_predicted"] <= 1
            for family in m["undetected"].values():
                for subset in family[method][t].values():
                    if subset["n"]:
                        assert 0 <= subset["ece_width"] <= 1
                        assert 0 <= subset["mean_predicted"] <= 1
    for variant, per_t in m["location"].items():
        for t, axes in per_t.items():
            for axis, r in axes.items():
                if r["n"]:
                    assert 0 <= r["area"] <= 0.5 and 0 <= r["max_gap"] <= 1, (variant, t, axis)


def test_cli_evaluate(small_run, tmp_path, capsys):
    from calperun_plan.cli import main

    ds, _ = small_run
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        code = main(["evaluate", "--data", str(ds.path), "--out", str(tmp_path / "out"),
                     "--validation-fraction", "0.3", "--undetected-fit", "all",
                     "--no-progress"])
    out = capsys.readouterr().out
    assert code == 0, out
    assert "Object presence" in out and "obj-cal" in out
    assert (tmp_path / "out" / "report.md").exists()
    saved = PerceptionCalibrator.load(tmp_path / "out" / "calibration.json")
    assert saved.undetected_fit == "all"
    assert len(saved.undetected_region_set()) == len(region_tiles(EXTENT))
    assert main(["evaluate", "--data", str(tmp_path / "missing"), "--out",
                 str(tmp_path / "x")]) == 2


@pytest.mark.slow
def test_paper_comparison_on_simulated_data(tmp_path):
    """The issue's targets on 2000 default simulated frames (ETH/UCY tracks), split by sequence.

    obj-cal presence ECE <= 0.03 at t = 0 and the last step; undetected ECE in the 10×20 m box
    below uncal (regions free of detection masks, as fitted); remapped location curves within
    0.03 of the diagonal on both axes.
    """
    path = simulate_dataset(tmp_path / "data", 2000, source="eth-ucy", seed=0)
    result = evaluate(open_dataset(path), tmp_path / "out", progress=False)
    m = result.metrics
    for t in ("0", "4"):
        assert m["presence"]["obj-cal"][t]["ece_width"] <= 0.03
        assert m["presence"]["uncal"][t]["ece_width"] >= 0.08  # the problem being solved
        for axis in ("distance", "direction"):
            assert m["location"]["obj-cal"][t][axis]["max_gap"] <= 0.03
            assert m["location"]["uncal"][t][axis]["max_gap"] > 0.03
    box = m["undetected"]["box"]
    assert box["obj-cal"]["0"]["free"]["ece_width"] < box["uncal"]["0"]["free"]["ece_width"]
    tiles = m["undetected"]["tiles"]
    assert tiles["obj-cal"]["0"]["free"]["ece_width"] < tiles["uncal"]["0"]["free"]["ece_width"]
