"""Fuzzing the per-class calibration: the vectorised obj-cal step against the per-detection
one on arbitrary detections, and hand-edited box-extent and multi-class files.

Every edit of a saved vehicle calibration's ``box_extent`` subtree, or of a multi-class
document's own fields, must either load to a working calibrator or be a ``ValueError`` naming
the field.
"""

import copy
import json
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from shapely.geometry import box

from perception import BoxExtent, Detection
from perception.calibration import (
    BetaCalibrator,
    BoxExtentCalibrator,
    MultiClassCalibrator,
    PerceptionCalibrator,
    PixelCalibrator,
    QuantileCalibrator,
)
from perception.calibration.apply import calibrate_detections
from perception.calibration.extent import BoxSamples

FUZZ = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
N_T = 2


def _fitted(name: str) -> PerceptionCalibrator:
    """A fitted calibrator of class ``name`` assembled from maps fitted on synthetic data."""
    rng = np.random.default_rng(0)
    cal = PerceptionCalibrator([box(0, -5, 20, 5)], object_class=name, progress=False)
    p = rng.uniform(size=400)
    cal.pixel_ = PixelCalibrator().fit(np.round(p, 2), rng.uniform(size=400) < p)
    cal.presence_ = [BetaCalibrator().fit(p, rng.uniform(size=400) < p**2) for _ in range(N_T)]
    cal.undetected_ = [BetaCalibrator().fit(p, rng.uniform(size=400) < p / 2)
                       for _ in range(N_T)]
    cal.location_ = [{a: QuantileCalibrator(max_knots=20).fit(rng.uniform(size=50) ** (1 + t))
                      for a in ("distance", "direction")} for t in range(N_T)]
    cal.n_timesteps_ = N_T
    cal.footprint_radius_ = 0.25
    cal.fit_summary_ = {"n_frames": 1, "pooled_fallbacks": []}
    cal.extent_ = None
    if name == "vehicle":
        est = rng.uniform(3.5, 5.5, 100)
        samples = [BoxSamples(est, est / 2.3, rng.uniform(-1, 1, 100), np.full(100, 0.05),
                              est * (0.9 + 0.05 * t), est / 2.5, rng.normal(0, 0.1, 100))
                   for t in range(N_T)]
        cal.extent_ = BoxExtentCalibrator().fit(samples)
    return cal


VEHICLE_CAL = _fitted("vehicle")
PEDESTRIAN_CAL = _fitted("pedestrian")

coordinate = st.floats(-60, 60, allow_nan=False)
detection = st.builds(
    lambda x, y, at_ego, sx, sy, rho, presence, t, boxed, heading, sd: Detection(
        mean=[0.0, 0.0] if at_ego else [x, y],
        cov=[[sx**2, rho * sx * sy], [rho * sx * sy, sy**2]], presence=presence, t=t,
        extent=BoxExtent(4.5, 1.9, heading, sd) if boxed else None,
        object_class="vehicle"),
    coordinate, coordinate, st.booleans(), st.floats(1e-4, 5), st.floats(1e-4, 5),
    st.floats(-0.999, 0.999), st.floats(0, 3), st.just(0), st.booleans(),
    st.floats(-1.5, 1.5), st.floats(0, 2.5))


@FUZZ
@given(st.lists(detection, min_size=1, max_size=8), st.integers(0, N_T - 1))
def test_the_vectorised_step_equals_the_per_detection_one(dets, t):
    dets = [Detection(d.mean, d.cov, d.presence, t=t, extent=d.extent,
                      object_class=d.object_class) for d in dets]
    cal = VEHICLE_CAL
    fast = calibrate_detections(dets, t, cal.presence_[t], cal.location_[t], cal.extent_)
    for d, f in zip(dets, fast, strict=True):
        s = cal.calibrate_detection(d)
        scale = max(1.0, float(np.abs(s.cov).max()))
        np.testing.assert_allclose(f.mean, s.mean, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(f.cov, s.cov, rtol=1e-12, atol=1e-12 * scale)
        assert f.presence == pytest.approx(s.presence, rel=1e-12, abs=1e-15)
        assert 0.0 <= f.presence <= 1.0
        assert f.extent == s.extent and f.object_class == "vehicle"
        np.linalg.cholesky(f.cov)


# ---------------------------------------------------------------------------- edited files
def _paths(node, prefix=()):
    items = node.items() if isinstance(node, dict) else enumerate(node)
    for key, value in items:
        path = (*prefix, key)
        yield path
        if isinstance(value, dict | list):
            yield from _paths(value, path)


VEHICLE_STATE = json.loads(json.dumps(VEHICLE_CAL.to_dict()))
MULTI_STATE = json.loads(json.dumps(
    MultiClassCalibrator([PEDESTRIAN_CAL, VEHICLE_CAL]).to_dict()))
BOX_PATHS = [p for p in _paths(VEHICLE_STATE) if p[0] == "box_extent"]
MULTI_PATHS = [p for p in _paths(MULTI_STATE) if p[0] != "calibrators" or len(p) <= 2]
EDITS = ("remove", "nan", "inf", "string", "shorter", "longer", "bool", "null")
GRID = np.zeros((N_T, 100, 100))
GRID[:, 40:48, 50:54] = 0.9


def _edit(state, path, edit) -> bool:
    parent = state
    for key in path[:-1]:
        parent = parent[key]
    key, value = path[-1], parent[path[-1]]
    if edit == "remove":
        if isinstance(parent, list):
            return False
        del parent[key]
    elif edit in ("shorter", "longer"):
        if not isinstance(value, list) or not value:
            return False
        parent[key] = value[:-1] if edit == "shorter" else [*value, value[-1]]
    else:
        parent[key] = {"nan": math.nan, "inf": math.inf, "string": "0.5", "bool": True,
                       "null": None}[edit]
    return True


def _named(path) -> str:
    return [k for k in path if isinstance(k, str)][-1]


@FUZZ
@given(st.sampled_from(BOX_PATHS), st.sampled_from(EDITS))
def test_every_edited_box_extent_field_loads_or_is_refused_by_name(path, edit):
    state = copy.deepcopy(VEHICLE_STATE)
    if not _edit(state, path, edit):
        return
    harmless = path == ("box_extent",) and edit == "null"  # no box maps: a valid state
    try:
        cal = PerceptionCalibrator.from_dict(state)
    except ValueError as exc:
        assert not harmless, f"{path} {edit}: refused a valid edit: {exc}"
        assert _named(path) in str(exc), (path, edit, str(exc))
        return
    # Accepted (e.g. the informational "pooled" flag flipped): what loads must work.
    per = cal.perceive(GRID)
    for t in range(N_T):
        assert 0.0 <= per.occupancy(box(-5, -5, 5, 5), t) <= 1.0
        for d in per.objects(t):
            assert d.extent is None or d.extent.length > 0


@pytest.mark.parametrize("path", MULTI_PATHS)
def test_edited_multi_class_documents_load_or_are_refused_by_name(path):
    for edit in EDITS:
        state = copy.deepcopy(MULTI_STATE)
        if not _edit(state, path, edit):
            continue
        try:
            cal = MultiClassCalibrator.from_dict(state)
        except ValueError as exc:
            assert _named(path) in str(exc) or "format" in str(exc), (path, edit, str(exc))
            continue
        # Only a shorter/longer list that is still consistent could load: check it works.
        assert set(cal.classes) <= {"pedestrian", "vehicle"}, (path, edit)
