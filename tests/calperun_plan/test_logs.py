"""Validation on logged frames of several classes (calperun_plan.logs, evaluate_logs).

Independent references: collision labels from shapely polygons built here (the ego's and the
cars' boxes rotated with shapely.affinity, pedestrians as distances to points); the merged
Perception's risk from per-class Perceptions perceived here through each class's own
calibrator, composed as independent classes, 1 - prod_c (1 - p_c); the single-class results of
a plain PerceptionCalibrator.
"""

import numpy as np
import pytest
from shapely import affinity
from shapely.geometry import Point, box

from calperun_plan.demo import simulate_scene_mix
from calperun_plan.logs import (
    frame_labels,
    method_perceiver,
    perceive_methods,
)
from calperun_plan.risk import candidate_risks
from calperun_plan.select import paper_candidates
from calperun_plan.validate import cost_map_sums, evaluate_logs, planning_calibrator
from perception.calibration import MultiClassCalibrator
from perception.io import open_dataset
from perception.scenes.eth_ucy import packaged_data_dir

CS = paper_candidates()
VALIDATION = list(range(12))  # drives 0-3; drive 4 (frames 12-14, mixed traffic) is held out


@pytest.fixture(scope="module")
def mixed(tmp_path_factory):
    """Five drives of three frames, mixed traffic and (drives 1, 3) sidewalks by a road without
    cars, and a per-class calibrator fitted on the first four."""
    path = simulate_scene_mix(tmp_path_factory.mktemp("mixed") / "ds", 15,
                              ("mixed-traffic", "default"), seed=1, sequence_length=3,
                              data_dir=packaged_data_dir())
    ds = open_dataset(path)
    extent = ds[0].layers[0].grid().extent
    cal = MultiClassCalibrator([planning_calibrator(CS, extent, object_class=c, progress=False)
                                for c in ds.classes])
    cal.fit(ds, VALIDATION)
    return ds, cal


def rotated_box(x, y, heading, length, width):
    return affinity.translate(affinity.rotate(box(-length / 2, -width / 2, length / 2, width / 2),
                                              heading, origin=(0, 0), use_radians=True), x, y)


def shapely_labels(frame, cs=CS):
    """(M, N) labels by brute force: every ego box against every logged car box and
    pedestrian disc, one pair at a time; also the car-only labels."""
    ped, car = frame.for_class("pedestrian"), frame.for_class("vehicle")
    foot = cs.footprint
    m, n = len(cs), cs.n_steps
    out, cars_only = np.zeros((m, n), dtype=bool), np.zeros((m, n), dtype=bool)
    for i, traj in enumerate(cs.trajectories):
        for k in range(1, n + 1):
            ego = rotated_box(*traj.poses[k], foot.length, foot.width)
            hit_car = any(ego.intersects(rotated_box(cx, cy, h, ln, w))
                          for (cx, cy), (h, ln, w) in zip(car.gt_objects[k], car.gt_boxes[k]))
            hit_ped = any(ego.distance(Point(c)) <= r
                          for c, r in zip(ped.gt_objects[k], ped.gt_radii[k]))
            out[i, k - 1], cars_only[i, k - 1] = hit_car or hit_ped, hit_car
    return out, cars_only


def test_frame_labels_equal_a_shapely_computation_over_both_classes(mixed):
    ds, _ = mixed
    cars_matter = 0
    for i in (0, 7, 13):
        frame = ds[i]
        expected, cars_only = shapely_labels(frame)
        labels = frame_labels(CS, frame)
        assert labels.shape == (len(CS), CS.n_steps)
        assert np.array_equal(labels, expected), i
        # The car layer's boxes are part of it: pedestrian labels alone miss those steps.
        ped_only = frame_labels(CS, frame.for_class("pedestrian"))
        cars_matter += int((labels & ~ped_only).sum())
        assert np.array_equal(labels, ped_only | cars_only)
    assert cars_matter > 0


def per_class_objcal(cal, frame):
    """Each class's obj-cal Perception, perceived here with that class's own calibrator."""
    out = []
    for name in cal.classes:
        c = cal.for_class(name)
        out.append(c.calibrate_perception(c.perceive(frame.for_class(name), "uncal")))
    return out


def test_merged_risk_is_the_independent_classes_composition(mixed):
    """The validation's Table-1 predictions on a held-out frame: the union risk is
    1 - prod_c (1 - r_c) of the per-class union risks, the Boole risk sums that composition of
    the per-step risks; the cost map adds the classes' probability sums."""
    ds, cal = mixed
    i = 13
    frame = ds[i]
    report = evaluate_logs(ds, [i], cal, methods=("uncal", "obj-cal"), budgets=(0.1,),
                           bound="boole", progress=False)
    parts = per_class_objcal(cal, frame)
    union = [candidate_risks(p, CS, "union").total for p in parts]
    expected = 1 - np.prod([1 - r for r in union], axis=0)
    got = report.evaluation.predictions["obj-cal ROQ union"][0]
    np.testing.assert_allclose(got, expected, rtol=1e-9, atol=1e-12)
    # both classes contribute somewhere (else the composition is not tested)
    assert all(np.max(r) > 1e-3 for r in union)
    steps = [candidate_risks(p, CS, "boole").per_step for p in parts]
    per_step = 1 - np.prod([1 - s for s in steps], axis=0)
    np.testing.assert_allclose(report.evaluation.predictions["obj-cal ROQ boole"][0],
                               np.minimum(per_step.sum(axis=1), 1.0), rtol=1e-9, atol=1e-12)
    # labels: against every class
    np.testing.assert_array_equal(report.evaluation.labels[0],
                                  shapely_labels(frame)[0].any(axis=1))
    # the uncal cost map: each class's probabilities summed over the corridor, clipped
    sums = sum(cost_map_sums(frame.for_class(c).grid(), CS) for c in ds.classes)
    np.testing.assert_allclose(report.evaluation.predictions["uncal cost map"][0],
                               np.minimum(sums, 1.0))
    # the plans' claimed risk is that of the merged perception under the planning bound
    claimed = report.sweep.claimed["obj-cal ROQ"][0, 0]
    assert claimed in report.evaluation.predictions["obj-cal ROQ boole"][0]


def test_merged_perception_holds_both_classes_detections(mixed):
    ds, cal = mixed
    frame = ds[12]
    merged = perceive_methods(frame, ("obj-cal",), cal)["obj-cal"]
    parts = per_class_objcal(cal, frame)
    for t in range(frame.n_timesteps):
        for name, part in zip(cal.classes, parts):
            assert len(merged.objects(t, name)) == len(part.objects(t)), (t, name)
    assert len(merged.objects(0, "vehicle")) > 0 and len(merged.objects(0, "pedestrian")) > 0
    # the conformal rows perceive the same way
    again = method_perceiver("obj-cal", cal)(frame)
    region = CS.union.geometries[3]
    assert again.occupancy(region, 0) == pytest.approx(merged.occupancy(region, 0), abs=1e-12)


def test_single_class_results_are_unchanged(mixed):
    """On one class's view, a one-class MultiClassCalibrator gives exactly the plain
    calibrator's report (the validation reads single-class stores as before)."""
    ds, cal = mixed
    view = ds.for_class("pedestrian")
    plain = cal.for_class("pedestrian")
    kwargs = dict(budgets=(0.01, 0.2), bound="union", progress=False)
    a = evaluate_logs(view, [12, 14], plain, **kwargs)
    b = evaluate_logs(view, [12, 14], MultiClassCalibrator([plain]), **kwargs)
    assert a.to_dict() == b.to_dict()
    for name, p in a.evaluation.predictions.items():
        assert np.array_equal(p, b.evaluation.predictions[name]), name
    # and those labels are the pedestrian ones only
    np.testing.assert_array_equal(a.evaluation.labels[0],
                                  frame_labels(CS, view[12]).any(axis=1))


def test_bad_frames_and_calibrators_are_refused(mixed):
    ds, cal = mixed
    with pytest.raises(TypeError, match="frame"):
        perceive_methods(np.zeros((5, 200, 200)), ("uncal",), cal)
    # a single-class calibrator would leave the cars out of the risk
    with pytest.raises(ValueError, match="MultiClassCalibrator"):
        perceive_methods(ds[0], ("obj-cal",), cal.for_class("pedestrian"))
    with pytest.raises(ValueError, match="MultiClassCalibrator"):
        evaluate_logs(ds, [12], cal.for_class("pedestrian"), progress=False)
    # a class the frame lacks
    with pytest.raises(ValueError, match="vehicle"):
        perceive_methods(ds.for_class("pedestrian")[0], ("uncal",), cal)
    with pytest.raises(ValueError, match="roq-cal"):
        method_perceiver("roq-cal", cal)
    with pytest.raises(ValueError, match="roq-cal"):
        evaluate_logs(ds, [12], cal, methods=("roq-cal",), progress=False)
    with pytest.raises(ValueError, match="calibrator"):
        method_perceiver("obj-cal", None)


def test_a_multi_class_store_gets_and_loads_one_calibrator_per_class(mixed, tmp_path):
    from calperun_plan.commands._common import load_calibration
    from calperun_plan.logs import log_calibrator
    from perception.calibration import PerceptionCalibrator

    ds, cal = mixed
    fresh = log_calibrator(ds, CS, progress=False)
    assert isinstance(fresh, MultiClassCalibrator) and fresh.classes == ds.classes
    assert [c.object_class.name for c in fresh.calibrators] == list(ds.classes)
    assert isinstance(log_calibrator(ds.for_class("vehicle"), CS), PerceptionCalibrator)
    # what calperun validate saves, calperun validate --calibration reads back
    loaded = load_calibration(cal.save(tmp_path / "calibration.json"))
    assert isinstance(loaded, MultiClassCalibrator) and loaded.to_dict() == cal.to_dict()
    one = load_calibration(cal.for_class("pedestrian").save(tmp_path / "one.json"))
    assert isinstance(one, PerceptionCalibrator)
    with pytest.raises(ValueError, match="--calibration"):
        (tmp_path / "bad.json").write_text('{"format": "calperun-multiclass-calibration"}')
        load_calibration(tmp_path / "bad.json")
