"""Region-level calibration ("roq-cal"): families against the planner's corridors, labels and
covariates against brute force, the covariate beta fit against a peer library, the final ROQ
map against a synthetic world with a known mis-calibration, and an exact save/load round trip."""

import json
import warnings

import numpy as np
import pytest
import shapely
from shapely.geometry import Point, box
from sklearn.linear_model import LogisticRegression

from perception import BEVGrid, Detection, Perception
from perception.calibration import (
    METHODS,
    PerceptionCalibrator,
    RegionFamily,
    RegionUndetectedCalibrator,
    ROQMap,
    ROQPerception,
    corridor_family,
    default_families,
    region_covariates,
    region_tiles,
    step_boxes,
)
from perception.calibration.families import (
    check_families,
    footprint,
    shape_features,
    step_corridors,
)
from perception.calibration.labels import discs_meet, touched_objects
from perception.calibration.roq import identity_map
from perception.regions import RegionSet, cell_masks
from perception.sampling import sample_detected
from perception.scenes import SimulatorSettings, simulate_frames
from perception.validation import NotFittedError


# ---------------------------------------------------------------------------------- families
def test_corridors_match_the_planning_package():
    from calperun_plan.trajectories import Footprint, paper_trajectories

    ours = corridor_family()
    theirs = [t.corridor(Footprint()) for t in paper_trajectories()]
    assert len(ours) == len(theirs) == 26
    for a, b in zip(ours, theirs):
        # The planner's corridor is simplified and grown outward by 1-2 cm (its tolerance) along
        # the outline of a curved corridor; ours is the exact union of hulls inside it.
        assert shapely.symmetric_difference(a, b).area < 0.025 * b.length
        assert b.buffer(1e-6).covers(a)


def test_corridor_and_box_closed_forms():
    straight = corridor_family()[12]  # turn rate 0: a 24.5 x 2 m rectangle
    assert straight.area == pytest.approx(24.5 * 2.0, rel=1e-9)
    assert straight.bounds == pytest.approx((-2.25, -1.0, 22.25, 1.0))
    braking = corridor_family()[-1]  # stops after 100 / 12 m
    assert braking.area == pytest.approx((100 / 12 + 4.5) * 2.0, rel=1e-9)
    b = step_boxes(4)[12]
    assert b.bounds == pytest.approx((17.75, -1.0, 22.25, 1.0))
    fams = default_families(n_timesteps=6)
    assert [f.name for f in fams] == ["corridors", "boxes", "steps", "tiles"]
    boxes, steps = fams[1], fams[2]
    assert boxes.at(0).geometries[12].bounds == pytest.approx(step_boxes(1)[12].bounds)
    assert boxes.at(5).geometries[12].bounds == pytest.approx(step_boxes(4)[12].bounds)
    # Step k of the straight trajectory: the footprint swept from x = 5(k-1) to 5k.
    assert steps.at(0).geometries[12].bounds == pytest.approx((-2.25, -1.0, 7.25, 1.0))
    assert steps.at(4).geometries[12].bounds == pytest.approx((12.75, -1.0, 22.25, 1.0))
    assert steps.at(4).geometries[12].area == pytest.approx(9.5 * 2.0, rel=1e-9)
    # Braking stops 1/12 m into step 4 (from x = 8.25 at 1.5 s to 100/12 m): nearly a box.
    assert steps.at(4).geometries[-1].area == pytest.approx((4.5 + 100 / 12 - 8.25) * 2.0,
                                                            rel=1e-9)


def test_family_errors_name_the_argument():
    with pytest.raises(ValueError, match="name"):
        RegionFamily("", (box(0, 0, 1, 1),))
    with pytest.raises(ValueError, match="per_timestep"):
        RegionFamily("x", ())
    with pytest.raises(TypeError, match="families"):
        check_families("corridors")
    with pytest.raises(TypeError, match=r"families\[1\]"):
        check_families([RegionFamily.constant("a", box(0, 0, 1, 1)), "b"])
    with pytest.raises(ValueError, match="families"):
        check_families([RegionFamily.constant("a", box(0, 0, 1, 1))] * 2)
    with pytest.raises(TypeError, match="k"):
        step_boxes(1.5)
    with pytest.raises(ValueError, match="k"):
        step_boxes(5)


# ------------------------------------------------------------------------- labels, covariates
def test_discs_meet_matches_brute_force():
    rng = np.random.default_rng(0)
    regions = RegionSet(corridor_family()[:8] + [box(5, 5, 9, 8)])
    centres = rng.uniform(-5, 25, (60, 2))
    radii = rng.uniform(0.1, 1.5, 60)
    expect = np.array([any(g.distance(Point(c)) <= r for c, r in zip(centres, radii))
                       for g in regions.geometries])
    np.testing.assert_array_equal(discs_meet(regions, centres, radii), expect)
    assert not discs_meet(regions, np.zeros((0, 2)), 0.3).any()


def _mask(grid, rows, cols):
    m = np.zeros(grid.shape, dtype=bool)
    m[rows, cols] = True
    return m


def test_touched_objects_and_covariates_by_hand():
    grid = BEVGrid(np.zeros((1, 40, 40)), resolution=0.5, origin=(19.5, 19.5))
    occupied = np.zeros(grid.shape, dtype=bool)
    occupied[10, 10] = occupied[30, 30] = True
    centres = grid.to_metric(np.array([[10.0, 10.0], [30.0, 30.0]]))
    det = Detection(mean=centres[0], cov=np.eye(2), presence=1.0,
                    mask=_mask(grid, slice(8, 13), slice(8, 13)))
    np.testing.assert_array_equal(touched_objects(grid, [det], occupied, centres),
                                  [True, False])
    # A region holding exactly the mask's 25 cells and 75 free ones.
    region_cells = np.zeros(grid.shape, dtype=bool)
    region_cells[8:18, 8:18] = True
    xy = grid.to_metric(np.argwhere(region_cells).astype(float))
    lo, hi = xy.min(axis=0) - 0.25, xy.max(axis=0) + 0.25
    region = box(lo[0], lo[1], hi[0], hi[1])
    rs = RegionSet([region])
    np.testing.assert_array_equal(cell_masks(grid, rs)[0], region_cells)
    cov = region_covariates(grid, [det], rs)[0]
    assert cov[0] == pytest.approx(np.log(region.area))
    assert cov[1] == pytest.approx(np.hypot(*np.asarray(region.centroid.coords)[0]) / 10)
    assert cov[2] == pytest.approx(25 / 100)


# ------------------------------------------------------------------ region undetected model
def _covariate_data(rng, n, a, b, w, c):
    p = rng.uniform(0.01, 0.9, n)
    cov = np.column_stack([rng.normal(3, 1, n), rng.uniform(0, 5, n), rng.uniform(0, 1, n)])
    t = rng.integers(0, 3, n)
    z = c + a * np.log(p) - b * np.log1p(-p) + (cov - cov.mean(0)) / cov.std(0) @ w \
        + np.where(t == 2, 0.5, 0.0)
    y = rng.uniform(size=n) < 1 / (1 + np.exp(-z))
    return p, cov, t, y


def test_region_undetected_fit_matches_a_peer_library():
    rng = np.random.default_rng(1)
    p, cov, t, y = _covariate_data(rng, 20000, 1.2, 0.6, np.array([0.5, -0.3, 0.8]), -1.0)
    ours = RegionUndetectedCalibrator().fit(p, cov, t, y, n_timesteps=3)
    z = (cov - cov.mean(0)) / cov.std(0)
    X = np.column_stack([np.log(p), -np.log1p(-p), z, t == 1, t == 2])
    peer = LogisticRegression(C=1e10, tol=1e-10, max_iter=5000).fit(X, y)
    np.testing.assert_allclose([ours.a_, ours.b_, *ours.weights_],
                               peer.coef_[0], atol=2e-3)
    assert ours.c_ == pytest.approx(peer.intercept_[0], abs=2e-3)
    assert ours.a_ == pytest.approx(1.2, abs=0.15)  # and it recovers the truth


def test_region_undetected_stays_monotone_when_the_data_decrease():
    rng = np.random.default_rng(2)
    p, cov, t, y = _covariate_data(rng, 5000, -1.0, 0.0, np.zeros(3), 0.0)
    cal = RegionUndetectedCalibrator().fit(p, cov, t, y)
    assert cal.a_ >= 0 and cal.b_ >= 0
    grid_p = np.linspace(0, 1, 101)
    out = cal.predict(grid_p, np.tile(cov[0], (101, 1)), 1)
    assert np.all(np.diff(out) >= 0)


def test_region_undetected_bad_input_names_the_argument():
    rng = np.random.default_rng(3)
    p, cov, t, y = _covariate_data(rng, 200, 1.0, 0.0, np.zeros(3), 0.0)
    with pytest.raises(ValueError, match="covariates"):
        RegionUndetectedCalibrator().fit(p, cov[:, :2], t, y)
    with pytest.raises(ValueError, match="y"):
        RegionUndetectedCalibrator().fit(p, cov, t, np.zeros(200))
    with pytest.raises(ValueError, match="t must"):
        RegionUndetectedCalibrator().fit(p, cov, t.astype(float), y)
    with pytest.raises(NotFittedError):
        RegionUndetectedCalibrator().predict(p, cov, 0)
    cal = RegionUndetectedCalibrator().fit(p, cov, t, y)
    with pytest.raises(ValueError, match="t must"):
        cal.predict(p, cov, 7)


# ---------------------------------------------------------------- final ROQ map, synthetic
REGIONS = RegionSet([box(x, -1.0, x + 3.0, 1.0) for x in range(0, 30, 3)])


def _synthetic_frames(rng, n_frames, factor):
    """Stated ROQ, its true value (presences off by ``factor``) and a sampled label."""
    q, truth, y = [], [], []
    for _ in range(n_frames):
        k = int(rng.integers(1, 6))
        dets, true_dets = [], []
        for _ in range(k):
            mean = np.array([rng.uniform(-2, 32), rng.uniform(-3, 3)])
            cov = np.diag(rng.uniform(0.3, 1.5, 2) ** 2)
            p = rng.uniform(0.2, 1.0)
            dets.append(Detection(mean=mean, cov=cov, presence=p))
            true_dets.append(Detection(mean=mean, cov=cov, presence=factor * p))
        stated = Perception.from_detections([dets], footprint_radius=0.3)
        true = Perception.from_detections([true_dets], footprint_radius=0.3)
        q.append(stated.occupancy(REGIONS))
        truth.append(true.occupancy(REGIONS))
        world = sample_detected(true, 1, rng)[0]
        present = world.present[0]
        y.append(discs_meet(REGIONS, world.centres[0][present], world.radii[0][present]))
    return np.concatenate(q), np.concatenate(truth), np.concatenate(y)


def test_roq_map_corrects_a_known_miscalibration():
    rng = np.random.default_rng(4)
    q, _, y = _synthetic_frames(rng, 1500, factor=0.5)
    log_area = np.full(q.size, np.log(6.0))
    roq_map = ROQMap().fit({("boxes", 0): (q, y, log_area)}, n_timesteps=1)
    q_test, truth, _ = _synthetic_frames(np.random.default_rng(5), 600, factor=0.5)
    mapped = roq_map.predict(q_test, 0, "boxes")
    # Reliability against the exact probabilities, in 10 equal-count bins of the stated ROQ.
    bins = np.array_split(np.argsort(q_test, kind="stable"), 10)
    gap_mapped = [abs(mapped[b].mean() - truth[b].mean()) for b in bins]
    gap_stated = [abs(q_test[b].mean() - truth[b].mean()) for b in bins]
    # The fit sees 15000 regions, about 600 of them occupied, so the fitted map's value in
    # the top bins has a Monte Carlo standard error of about 0.01; 0.025 allows that and the
    # 3-parameter map's approximation of the truth. (The lower half of the bins holds regions
    # far from every object, where stated and true ROQ are both about 0.)
    assert max(gap_mapped) < 0.025
    assert np.mean(gap_mapped[5:]) < 0.012
    assert max(gap_stated) > 0.2  # the miscalibration is real and large


def test_roq_map_is_kept_only_when_it_beats_the_identity_across_drives():
    rng = np.random.default_rng(7)
    q = rng.uniform(size=4000) ** 2
    groups = np.repeat(np.arange(20), 200)
    calibrated = rng.uniform(size=4000) < q
    overconfident = rng.uniform(size=4000) < q ** 2
    la = np.zeros(4000)
    m = ROQMap().fit({("a", 0): (q, calibrated, la, groups),
                      ("b", 0): (q, overconfident, la, groups)}, n_timesteps=1)
    assert m.source_ == {"a": ["kept"], "b": ["own"]}
    np.testing.assert_allclose(m.predict(q, 0, "a"), q, atol=1e-12)
    # q ** 2 is the beta map a = 2, b = 1 (logit = 2 ln q - ln(1 - q) - ln(1 + q) ~ that).
    assert abs(m.predict(np.array([0.5]), 0, "b")[0] - 0.25) < 0.03


def test_roq_map_fallbacks_and_identity():
    rng = np.random.default_rng(6)
    q = rng.uniform(size=400)
    y = rng.uniform(size=400) < q
    few = np.zeros(5, dtype=bool)
    samples = {("a", 0): (q, y, np.zeros(400)), ("a", 1): (q[:5], few, np.zeros(5)),
               ("b", 0): (q[:5], few, np.full(5, 3.0))}
    m = ROQMap().fit(samples, n_timesteps=2)
    assert m.source_ == {"a": ["own", "family-pooled"], "b": ["pooled", "pooled"]}
    np.testing.assert_allclose(identity_map().predict(q), q, atol=1e-12)
    # Assignment by area: ln area 0.4 is nearest family "a" (0), 2.0 nearest "b" (3).
    rs = RegionSet([box(0, 0, 1, np.exp(0.4)), box(0, 0, 1, np.exp(2.0))])
    assert list(m.family_of(rs, 0)) == ["a", "b"]
    with pytest.raises(ValueError, match="family"):
        m.predict(q, 0, "c")
    with pytest.raises(ValueError, match="regions"):
        m.predict(q, 0)
    with pytest.raises(ValueError, match="q"):
        m.predict([1.5], 0, "a")
    round_trip = ROQMap.from_dict(json.loads(json.dumps(m.to_dict())))
    np.testing.assert_array_equal(round_trip.predict(q, 1, "a"), m.predict(q, 1, "a"))
    bad = m.to_dict()
    bad["families"]["a"]["maps"][0]["a"] = -1.0
    with pytest.raises(ValueError, match=r"\['a'\]\['maps'\]\[0\]"):
        ROQMap.from_dict(bad)


# ---------------------------------------------------------------- PerceptionCalibrator
SMALL = SimulatorSettings(sequence_length=10, grid_shape=(100, 100), origin=(49.5, 49.5))
TILES = [box(x, y, x + 5, y + 5) for x in range(-25, 25, 5) for y in range(-25, 25, 5)]


@pytest.fixture(scope="module")
def frames():
    return list(simulate_frames(40, source="synthetic", seed=3, settings=SMALL))


@pytest.fixture(scope="module")
def fitted(frames):
    fams = default_families((-25.0, 25.0, -25.0, 25.0), frames[0].n_timesteps)
    fams.append(RegionFamily.constant("small tiles", TILES))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # few positives: pooled fallbacks
        cal = PerceptionCalibrator(TILES, progress=False).fit(frames, np.arange(20))
        return cal.fit_roq(frames, np.arange(20), fams)


def test_methods_constant_and_unfitted_roq(frames, fitted):
    assert METHODS == ("uncal", "pw-cal", "obj-cal", "roq-cal")
    state = fitted.to_dict()
    state["roq"] = None
    plain = PerceptionCalibrator.from_dict(state)
    with pytest.raises(NotFittedError, match="fit_roq"):
        plain.perceive(frames[30], "roq-cal")
    with pytest.raises(ValueError, match="method"):
        fitted.perceive(frames[30], "roq")
    raw = fitted.perceive(frames[30], "uncal")
    with pytest.raises(NotFittedError, match="fit_roq"):
        plain.calibrate_perception(raw, "roq-cal")
    with pytest.raises(ValueError, match="method"):
        fitted.calibrate_perception(raw, "pw-cal")
    regions = RegionSet(corridor_family())
    np.testing.assert_array_equal(
        fitted.calibrate_perception(raw, "roq-cal").occupancy(regions),
        fitted.perceive(frames[30], "roq-cal").occupancy(regions))


def test_roq_perception_maps_only_the_occupancy(frames, fitted):
    frame = frames[30]
    obj = fitted.perceive(frame, "obj-cal")
    roq = fitted.perceive(frame, "roq-cal")
    assert isinstance(roq, ROQPerception)
    regions = RegionSet(corridor_family())
    for t in (0, 4):
        q = roq.query(regions, t)
        np.testing.assert_allclose(q.composed_detected, obj.query(regions, t).detected)
        np.testing.assert_allclose(q.composed_undetected, roq.undetected(regions, t))
        composed = 1 - (1 - q.composed_undetected) * (1 - q.composed_detected)
        np.testing.assert_allclose(q.composed, composed)
        # The split a planner reads combines into the mapped ROQ.
        np.testing.assert_allclose(1 - (1 - q.undetected) * (1 - q.detected), q.occupancy,
                                   rtol=0, atol=1e-12)
        # Each region goes through the map of the family nearest its area.
        family = fitted.roq_.map_.family_of(regions, t)
        assert (family == "corridors").sum() >= 20
        # ... at full weight: fit_roq's calibration has no covariate guard (off by default).
        assert fitted.roq_.guard_ is None and roq.map_weight(t) == 1.0
        expect = [fitted.roq_.map_.maps_[f][t].predict(np.array([c]))[0]
                  for f, c in zip(family, composed)]
        np.testing.assert_allclose(roq.occupancy(regions, t), expect)
        np.testing.assert_allclose(roq.occupancy(regions, t, family="corridors"),
                                   fitted.roq_.map_.maps_["corridors"][t].predict(composed))
        assert roq.occupancy(regions.geometries[3], t) == pytest.approx(expect[3])
        # Region-aware p_uo is the fitted model at the region's covariates.
        raw = np.minimum(obj._undetected.raw(regions, t), 1.0)
        cov = region_covariates(roq.grid, roq.objects(t), regions)
        np.testing.assert_allclose(roq.undetected(regions, t),
                                   fitted.roq_.predict_undetected(raw, cov, t))
        model = fitted.roq_.undetected_[t]
        own = fitted.roq_.undetected_source_[t] == "own"
        np.testing.assert_allclose(roq.undetected(regions, t),
                                   model.predict(raw, cov, 0 if own else t))


def test_save_load_exact_and_old_files(tmp_path, frames, fitted):
    path = fitted.save(tmp_path / "cal.json")
    loaded = PerceptionCalibrator.load(path)
    assert json.loads(json.dumps(loaded.to_dict())) == json.loads(path.read_text())
    regions = RegionSet(corridor_family())
    a, b = fitted.perceive(frames[35], "roq-cal"), loaded.perceive(frames[35], "roq-cal")
    for t in range(frames[0].n_timesteps):
        np.testing.assert_array_equal(a.occupancy(regions, t), b.occupancy(regions, t))
        np.testing.assert_array_equal(a.undetected(regions, t), b.undetected(regions, t))
    # A version-1 file (before the ROQ calibration) still loads, without roq-cal.
    old = fitted.to_dict()
    old["format_version"] = 1
    for key in ("roq", "roq_undetected"):
        del old["settings"][key]
    del old["roq"]
    v1 = PerceptionCalibrator.from_dict(old)
    assert v1.roq_ is None
    np.testing.assert_array_equal(v1.perceive(frames[35], "obj-cal").occupancy(regions),
                                  fitted.perceive(frames[35], "obj-cal").occupancy(regions))
    bad = fitted.to_dict()
    bad["roq"]["undetected"][1]["a"] = -0.5
    with pytest.raises(ValueError, match=r"state\['roq'\]\['undetected'\]\[1\]\['a'\]"):
        PerceptionCalibrator.from_dict(bad)


def test_paper_undetected_option(frames, fitted):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        cal = PerceptionCalibrator.from_dict(fitted.to_dict())
        cal.roq_undetected = "paper"
        cal.fit_roq(frames, np.arange(20))
    assert cal.roq_.undetected_ is None
    regions = RegionSet(corridor_family())
    np.testing.assert_allclose(cal.perceive(frames[30], "roq-cal").undetected(regions),
                               cal.perceive(frames[30], "obj-cal").undetected(regions))
    again = PerceptionCalibrator.from_dict(json.loads(json.dumps(cal.to_dict())))
    assert again.roq_.undetected == "paper"
    with pytest.raises(ValueError, match="roq_undetected"):
        PerceptionCalibrator(roq_undetected="tiles").fit(frames, np.arange(2))
    with pytest.raises(TypeError, match="roq"):
        PerceptionCalibrator(roq=1).fit(frames, np.arange(2))


def test_footprint_is_centred_on_the_pose():
    f = footprint((1.0, 2.0, np.pi / 2))
    assert f.bounds == pytest.approx((0.0, -0.25, 2.0, 4.25))


def test_shape_features_closed_forms_and_family_assignment():
    # A 4.5 x 2 m box: ln 9 and ln(13² / 9); a 10 x 20 m tile: ln 200 and ln(60² / 200).
    feats = shape_features(RegionSet([box(0, 0, 4.5, 2), box(0, 0, 10, 20)]))
    np.testing.assert_allclose(feats, [[np.log(9), np.log(169 / 9)], [np.log(200), np.log(18)]])
    # A map fitted on the default families sends the planner's own regions to their family:
    # swept corridors (braking's as short as a step corridor), step corridors (by area as
    # near the boxes as the corridors), boxes.
    from calperun_plan.select import paper_candidates

    rng = np.random.default_rng(0)
    fams = default_families(n_timesteps=5)
    samples = {}
    for f in fams:
        for t in range(5):
            rs = f.at(t)
            q = rng.uniform(size=len(rs))
            samples[(f.name, t)] = (q, rng.uniform(size=q.size) < q, shape_features(rs))
    m = ROQMap().fit(samples, n_timesteps=5, min_class_samples=1)
    cs = paper_candidates()
    assert set(m.family_of(cs.union, 0)) == {"corridors"}
    for k in (1, 2, 3, 4):
        assert set(m.family_of(cs.steps[k - 1], k)) == {"steps"}
    assert set(m.family_of(RegionSet(step_boxes(2)), 2)) == {"boxes"}
    assert set(m.family_of(RegionSet(region_tiles()), 0)) == {"tiles"}
    # A file written before shapes and step corridors: by area, the step corridors are boxes.
    state = m.to_dict()
    del state["families"]["steps"]
    for entry in state["families"].values():
        del entry["shapes"]
    old = ROQMap.from_dict(state)
    assert set(old.family_of(RegionSet(step_corridors(2)), 2)) == {"boxes"}
    again = ROQMap.from_dict(json.loads(json.dumps(m.to_dict())))
    np.testing.assert_array_equal(again.family_of(cs.steps[1], 2), m.family_of(cs.steps[1], 2))


def test_roq_map_chooses_a_pooled_map_where_a_timestep_has_too_little():
    # Timesteps 2-4 of family "f" share one mis-calibration (truth = q²); t = 4 alone has
    # 20 drives of 8 regions, t = 2 and 3 of 400 each: the pooled map wins in
    # cross-validation at t = 4, and is the fit that puts the truth within its error.
    rng = np.random.default_rng(3)
    samples = {}
    for t, per in ((2, 400), (3, 400), (4, 8)):
        q = rng.uniform(size=20 * per)
        y = rng.uniform(size=q.size) < q ** 2
        samples[("f", t)] = (q, y, np.zeros(q.size), np.repeat(np.arange(20), per))
    m = ROQMap().fit(samples, n_timesteps=5, min_class_samples=5)
    # (At t = 2 and 3 the pooled map may win too: the three timesteps share the truth.)
    assert m.source_["f"][4] == "late-pooled"
    grid = np.array([0.2, 0.5, 0.8])
    np.testing.assert_allclose(m.predict(grid, 4, "f"), grid ** 2, atol=0.03)
    # Timesteps 0-1 hold no sample: they take the family's map pooled over its timesteps.
    assert m.source_["f"][:2] == ["family-pooled", "family-pooled"]
