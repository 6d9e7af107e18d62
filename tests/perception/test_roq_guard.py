"""The covariate-shift guard of the final ROQ map: its weight against the closed form of a
one-dimensional Mahalanobis distance, the scene covariates against brute force, the guarded
roq-cal Perception (the composed ROQ where the scene is unfamiliar) and exact save/load."""

import json

import numpy as np
import pytest

from perception import BEVGrid, Detection
from perception.calibration import ROQPerception
from perception.calibration.roq import frame_covariates, identity_map
from perception.calibration.roq_guard import CovariateGuard, frame_rows
from perception.calibration.roq_perception import ROQCalibration
from perception.validation import NotFittedError


def test_weight_matches_the_one_dimensional_closed_form():
    rng = np.random.default_rng(0)
    x = rng.normal(3.0, 2.0, size=500)
    guard = CovariateGuard(inner=0.8, outer=2.5).fit([x[:, None]])
    # In one dimension the Mahalanobis distance is |x - mean| / sd (ridge: var * (1 + 1e-3)).
    sd = np.sqrt(np.var(x, ddof=1) * (1 + 1e-3))
    d_train = np.abs(x - x.mean()) / sd
    d_in = np.quantile(d_train, 0.8)
    assert guard.d_in_[0] == pytest.approx(d_in, rel=1e-9)
    query = np.array([3.0, x.mean() + 0.5 * d_in * sd, x.mean() + 1.75 * d_in * sd,
                      x.mean() - 2.5 * d_in * sd, 40.0])
    w = guard.weight(query[:, None], 0)
    # Full weight inside d_in, half way between d_in and 2.5 d_in, none beyond.
    np.testing.assert_allclose(w, [1.0, 1.0, 0.5, 0.0, 0.0], atol=1e-9)
    # The share of training frames at full weight is the inner quantile.
    assert np.mean(guard.weight(x[:, None], 0) == 1.0) == pytest.approx(0.8, abs=0.005)


def test_distance_is_the_mahalanobis_distance_of_correlated_covariates():
    rng = np.random.default_rng(1)
    cov = np.array([[1.0, 0.8], [0.8, 1.0]])
    x = rng.multivariate_normal([0.0, 0.0], cov, size=4000)
    guard = CovariateGuard().fit([x, x + 1.0])
    # Along the correlation a point is near; across it, far (same Euclidean length).
    along, across = np.array([[1.0, 1.0]]), np.array([[1.0, -1.0]])
    s = np.cov(x, rowvar=False)
    s = s + np.eye(2) * 1e-3 * np.trace(s) / 2
    for p in (along, across):
        z = p[0] - x.mean(axis=0)
        expect = np.sqrt(z @ np.linalg.solve(s, z))
        assert guard.distance(p, 0)[0] == pytest.approx(expect, rel=1e-9)
        assert guard.distance(p + 1.0, 1)[0] == pytest.approx(expect, rel=1e-2)
    assert guard.distance(across, 0)[0] > 2.5 * guard.distance(along, 0)[0]


def test_blend_never_reorders_and_keeps_probabilities():
    guard = CovariateGuard()
    q = np.linspace(0.0, 1.0, 101)
    mapped = q ** 3
    for w in (0.0, 0.3, 1.0):
        out = guard.blend(q, mapped, w)
        assert np.all(np.diff(out) >= 0) and out.min() >= 0 and out.max() <= 1
        np.testing.assert_allclose(out, w * mapped + (1 - w) * q)
    with pytest.raises(ValueError, match="weight"):
        guard.blend(q, mapped, 1.5)


def test_bad_arguments_name_themselves():
    with pytest.raises(ValueError, match="inner"):
        CovariateGuard(inner=1.5)
    with pytest.raises(ValueError, match="outer"):
        CovariateGuard(outer=1.0)
    with pytest.raises(TypeError, match="outer"):
        CovariateGuard(outer="2")
    with pytest.raises(NotFittedError):
        CovariateGuard().weight(np.zeros((1, 2)), 0)
    with pytest.raises(ValueError, match=r"covariates_per_t\[1\]"):
        CovariateGuard().fit([np.zeros((5, 2)), np.zeros((5, 3))])
    guard = CovariateGuard().fit([np.random.default_rng(2).normal(size=(20, 2))])
    with pytest.raises(ValueError, match="covariates"):
        guard.weight(np.zeros((1, 3)), 0)
    with pytest.raises(ValueError, match="t"):
        guard.weight(np.zeros((1, 2)), 1)
    with pytest.raises(TypeError, match="t"):
        guard.weight(np.zeros((1, 2)), 0.0)
    with pytest.raises(TypeError, match="guard"):
        ROQCalibration(guard="yes")


def test_save_load_exact():
    rng = np.random.default_rng(3)
    guard = CovariateGuard(0.85, 3.0).fit([rng.normal(size=(30, 4)) for _ in range(3)])
    again = CovariateGuard.from_dict(json.loads(json.dumps(guard.to_dict())))
    q = rng.normal(size=(50, 4)) * 3
    for t in range(3):
        np.testing.assert_array_equal(again.weight(q, t), guard.weight(q, t))
    bad = guard.to_dict()
    bad["d_in"][1] = -1.0
    with pytest.raises(ValueError, match=r"\['d_in'\]\[1\]"):
        CovariateGuard.from_dict(bad)
    bad = guard.to_dict()
    bad["precision"][2] = bad["precision"][2][:3]
    with pytest.raises(ValueError, match=r"\['precision'\]\[2\]"):
        CovariateGuard.from_dict(bad)


def test_frame_covariates_against_brute_force():
    grid = BEVGrid(np.zeros((20, 20)), resolution=1.0, origin=(9.5, 9.5))
    m1 = np.zeros((20, 20), dtype=bool)
    m1[2:5, 2:6] = True
    m2 = np.zeros((20, 20), dtype=bool)
    m2[4:7, 5:8] = True
    dets = [Detection(mean=[3.0, 4.0], cov=np.eye(2), presence=0.6, mask=m1),
            Detection(mean=[-6.0, 8.0], cov=np.eye(2), presence=1.4, mask=m2)]
    got = frame_covariates(grid, dets)
    union = (m1 | m2).sum() / 400
    np.testing.assert_allclose(got, [np.log(3), (0.6 + 1.0) / 2, 10.0 / 10, union])
    np.testing.assert_array_equal(frame_covariates(grid, []), np.zeros(4))
    # Without a grid, the masks' own shape.
    np.testing.assert_allclose(frame_covariates(None, dets), got)
    np.testing.assert_array_equal(frame_rows(np.array([[1.0], [1.0], [2.0], [2.0]]),
                                             np.array([7, 7, 3, 3])), [[1.0], [2.0]])


def test_guarded_perception_leaves_unfamiliar_scenes_unmapped():
    from perception.calibration import ROQMap

    # A map far from the identity, one family "all".
    m = ROQMap()
    beta = identity_map()
    beta.a_, beta.b_, beta.c_ = 2.0, 1.0, -1.0
    m.maps_ = {"all": [beta]}
    m.log_area_ = {"all": [0.0]}
    m.shapes_ = {"all": [np.array([[0.0, np.nan]])]}
    m.source_ = {"all": ["own"]}
    m.n_timesteps_ = 1
    det = Detection(mean=[3.0, 0.0], cov=np.eye(2) * 0.2, presence=0.7)
    region = [(0.0, -1.0), (6.0, -1.0), (6.0, 1.0), (0.0, 1.0)]
    from shapely.geometry import Polygon

    scene = frame_covariates(None, [det])
    rng = np.random.default_rng(4)
    near = CovariateGuard().fit([scene + rng.normal(scale=0.01, size=(50, 4))])
    far = CovariateGuard().fit([scene + 5.0 + rng.normal(scale=0.01, size=(50, 4))])
    plain = ROQPerception([[det]], roq_map=m, footprint_radius=0.3)
    composed = plain.query(Polygon(region), 0, "all").composed[0]
    mapped = beta.predict(np.array([composed]))[0]
    assert abs(mapped - composed) > 0.05
    assert plain.occupancy(Polygon(region), 0, "all") == pytest.approx(mapped, abs=1e-12)
    for guard, expect in ((near, mapped), (far, composed)):
        per = ROQPerception([[det]], roq_map=m, footprint_radius=0.3, guard=guard)
        assert per.occupancy(Polygon(region), 0, "all") == pytest.approx(expect, abs=1e-12)


def _samples(rng, n_frames=30, per=20):
    from perception.calibration import RegionSamples

    n = n_frames * per
    frame = np.repeat(np.arange(n_frames), per)
    scene = rng.normal(size=(n_frames, 4))[frame]
    q_det = rng.uniform(size=n) ** 2
    raw = rng.uniform(size=n) * 0.2
    entry = {"raw_uo": raw, "covariates": np.column_stack([rng.normal(3, 1, n),
                                                             rng.uniform(0, 5, n),
                                                             rng.uniform(0, 1, n)]),
             "frame_covariates": scene, "detected_uncal": q_det, "detected_objcal": q_det,
             "uo_objcal": raw, "occupied": rng.uniform(size=n) < q_det ** 1.5,
             "undetected": rng.uniform(size=n) < raw, "log_area": np.full(n, 2.0),
             "log_shape": np.full(n, 3.0), "group": frame // 3, "frame": frame}
    return RegionSamples({("a", 0): entry}, n_frames, 1)


def test_roq_calibration_fits_the_guard_on_validation_frames_and_old_files_load():
    rng = np.random.default_rng(5)
    samples = _samples(rng)
    cal = ROQCalibration(min_class_samples=5, guard=True).fit(samples)
    scene = frame_rows(samples.get("a", 0, "frame_covariates"), samples.get("a", 0, "frame"))
    ref = CovariateGuard().fit([scene])
    np.testing.assert_allclose(cal.guard_.centre_[0], ref.centre_[0])
    assert cal.guard_.d_in_[0] == ref.d_in_[0]
    # Guarded values: w * map + (1 - w) * composed, row by row.
    composed = cal.composed(samples, "a", 0)
    w = ref.weight(samples.get("a", 0, "frame_covariates"), 0)
    mapped = cal.map_.predict(composed, 0, "a")
    np.testing.assert_allclose(cal.predict(samples, "a", 0), w * mapped + (1 - w) * composed)
    state = json.loads(json.dumps(cal.to_dict()))
    again = ROQCalibration.from_dict(state)
    np.testing.assert_array_equal(again.predict(samples, "a", 0), cal.predict(samples, "a", 0))
    # A file written before the guard: the map at full weight.
    del state["guard"]
    old = ROQCalibration.from_dict(state)
    assert old.guard_ is None and old.guard is False
    np.testing.assert_array_equal(old.predict(samples, "a", 0), mapped)
    unguarded = ROQCalibration(min_class_samples=5).fit(samples)
    assert unguarded.guard_ is None
    np.testing.assert_array_equal(unguarded.predict(samples, "a", 0), mapped)
    bad = cal.to_dict()
    bad["guard"]["d_in"] = [1.0, 1.0]
    with pytest.raises(ValueError, match=r"\['guard'\]"):
        ROQCalibration.from_dict(bad)
