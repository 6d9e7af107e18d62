"""ROQ reliability of the evaluation: the numbers are the ROQ each method's Perception answers
for the planner's regions, against labels checked by brute force; the evaluation reports them."""

import json
import math
import warnings

import numpy as np
import pytest
import shapely

from perception.calibration import PerceptionCalibrator, default_families
from perception.evaluation import evaluate, report_tables
from perception.roq_reliability import (
    ROQ_METHODS,
    TARGET_POSITIVES,
    collect_roq_reliability,
    frames_needed,
    roq_tables,
    summarise_roq,
)
from perception.scenes import SimulatorSettings, simulate_frames

SMALL = SimulatorSettings(sequence_length=10, grid_shape=(100, 100), origin=(49.5, 49.5))
EXTENT = (-25.0, 25.0, -25.0, 25.0)


@pytest.fixture(scope="module")
def frames():
    return list(simulate_frames(30, source="synthetic", seed=11, settings=SMALL))


@pytest.fixture(scope="module")
def calibrator(frames):
    from perception.calibration import region_tiles

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # few positives: pooled fallbacks
        cal = PerceptionCalibrator(region_tiles(EXTENT), progress=False)
        cal.fit(frames, np.arange(20))
        return cal.fit_roq(frames, np.arange(20))


@pytest.fixture(scope="module")
def reliability(frames, calibrator):
    return collect_roq_reliability(frames, np.arange(20, 30), calibrator, methods=ROQ_METHODS)


def test_predictions_are_what_each_methods_perception_answers(frames, calibrator,
                                                              reliability):
    fams = {f.name: f for f in default_families(EXTENT, calibrator.n_timesteps_)}
    keys = set(reliability.labels)
    assert ("corridors", 0) in keys and ("corridors", 1) not in keys
    assert {("boxes", t) for t in range(5)} <= keys and {("steps", t) for t in range(5)} <= keys
    assert not any(f == "tiles" for f, _ in keys)
    for name, t in [("corridors", 0), ("boxes", 3), ("steps", 2)]:
        regions = fams[name].at(t)
        n = len(regions)
        for row, i in enumerate(range(20, 24)):  # the first four test frames
            rows = slice(row * n, (row + 1) * n)
            assert np.all(reliability.frames[(name, t)][rows] == i)
            for m in ROQ_METHODS:
                expect = calibrator.perceive(frames[i], m).occupancy(regions, t)
                np.testing.assert_allclose(reliability.predictions[(name, m, t)][rows], expect,
                                           rtol=0, atol=1e-12, err_msg=f"{name} {m} t={t}")
            # Label: some ground-truth disc meets the region (brute force with shapely).
            f = frames[i]
            discs = [shapely.Point(c).buffer(r, 64) for c, r in
                     zip(f.gt_objects[t], np.broadcast_to(f.gt_radii[t], len(f.gt_objects[t])))]
            brute = [any(g.distance(d) < 1e-9 for d in discs) for g in regions.geometries]
            # A 64-segment disc lies inside the true one: it may miss a graze of < 0.1 mm.
            assert np.sum(np.array(brute) != reliability.labels[(name, t)][rows]) <= 1


def test_summary_numbers_against_hand_computation(reliability):
    s = summarise_roq(reliability, n_bins=10)
    assert s["n_frames"] == 10 and s["methods"] == list(ROQ_METHODS)
    e = s["families"]["corridors"]["0"]
    y = reliability.labels[("corridors", 0)]
    assert e["regions"] == y.size == 260 and e["positives"] == int(y.sum())
    assert e["positive_frames"] == len(set(reliability.frames[("corridors", 0)][y]))
    assert e["frames_needed"] == (math.ceil(TARGET_POSITIVES * 10 / y.sum()) if y.sum() else None)
    p = reliability.predictions[("corridors", "obj-cal", 0)]
    # ECE with 10 equal-width bins, by hand: sum over bins of |mean p - mean y| weighted.
    b = np.minimum((p * 10).astype(int), 9)
    hand = sum(abs(p[b == k].mean() - y[b == k].mean()) * np.sum(b == k) / p.size
               for k in range(10) if np.any(b == k))
    assert e["obj-cal"]["ece_width"] == pytest.approx(hand, abs=1e-12)
    assert e["obj-cal"]["brier"] == pytest.approx(np.mean((p - y) ** 2), abs=1e-12)
    assert e["obj-cal"]["mean_predicted"] == pytest.approx(p.mean())
    assert frames_needed(37, 10) == 28 and frames_needed(0, 10) is None
    tables = roq_tables(json.loads(json.dumps(s)))
    (title, (headers, rows)), (_, (_, counts)) = tables.items()
    assert "10 test frames" in title and len(rows) == len(counts) * len(ROQ_METHODS)
    assert counts[0][:4] == ["boxes", "0", 260, s["families"]["boxes"]["0"]["positives"]]


def test_bad_methods_name_the_argument(frames, calibrator):
    with pytest.raises(ValueError, match="methods"):
        collect_roq_reliability(frames, [20], calibrator, methods=("obj-cal", "roq"))
    with pytest.raises(TypeError, match="methods"):
        collect_roq_reliability(frames, [20], calibrator, methods="obj-cal")
    state = calibrator.to_dict()
    state["roq"] = None
    plain = PerceptionCalibrator.from_dict(state)
    with pytest.raises(ValueError, match="methods: 'roq-cal' needs"):
        collect_roq_reliability(frames, [20], plain, methods=("uncal", "roq-cal"))
    with pytest.raises(ValueError, match="queries"):
        collect_roq_reliability(frames, [20], calibrator, queries=(("nothing", None),))


def test_evaluation_reports_the_roq_reliability(tmp_path, frames):
    from perception.calibration import region_tiles

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        cal = PerceptionCalibrator(region_tiles(EXTENT), progress=False, roq=True)
        result = evaluate(frames[:20], tmp_path, calibrator=cal, validation_fraction=0.5,
                          tiles=False, max_pixel_frames=2, progress=False,
                          roq_methods=("uncal", "obj-cal", "roq-cal"))
    roq = result.metrics["roq"]
    assert roq["n_frames"] == len(result.test_frames)
    assert set(roq["families"]) == {"corridors", "boxes", "steps"}
    saved = json.loads(result.files["metrics"].read_text())
    assert saved["roq"]["families"]["corridors"]["0"]["roq-cal"]["n"] == 26 * roq["n_frames"]
    text = result.files["report"].read_text()
    assert "ROQ reliability over corridor families" in text
    assert "![roq_corridors_t0](roq_corridors_t0.png)" in text
    assert result.files["roq_boxes_t4"].exists()
    assert any(t.startswith("ROQ reliability: positives") for t in report_tables(saved))
