"""Planning on "roq-cal": the select planner and the log validation see the mapped ROQ through
``Perception.query`` (no planner change), and the other methods' results do not move."""

import itertools
import warnings

import numpy as np
import pytest

from calperun_plan.conformal_sweep import DEFAULT_METHODS, method_perceive
from calperun_plan.risk import candidate_risks, corridor_risk, risk_of
from calperun_plan.select import paper_candidates, select_trajectory
from calperun_plan.validate import METHODS, evaluate_logs, planning_calibrator
from perception.calibration import METHODS as CALIBRATION_METHODS
from perception.calibration import PAPER_METHODS, ROQMap
from perception.calibration.beta import BetaCalibrator
from perception.calibration.roq_perception import split_mapped
from perception.scenes import SimulatorSettings, simulate_frames


def beta_map(a, b, c):
    cal = BetaCalibrator()
    cal.a_, cal.b_, cal.c_, cal.n_samples_ = a, b, c, 1
    return cal


def one_family_map(beta, n_timesteps):
    """A ROQMap sending every region through ``beta`` (a map far from the identity)."""
    m = ROQMap()
    m.maps_ = {"all": [beta] * n_timesteps}
    m.log_area_ = {"all": [0.0] * n_timesteps}
    m.shapes_ = {"all": [np.array([[0.0, 3.0]])] * n_timesteps}
    m.source_ = {"all": ["own"] * n_timesteps}
    m.n_timesteps_ = n_timesteps
    return m


# ------------------------------------------------------------------------------ the split
VALUES = np.array([0.0, 1e-300, 1e-9, 0.02, 0.3, 0.5, 0.9, 1 - 1e-12, 1.0])


def test_split_combines_into_the_mapped_roq_everywhere():
    u, d, m = (np.array(v) for v in zip(*itertools.product(VALUES, VALUES, VALUES)))
    su, sd = split_mapped(u, d, m)
    assert np.all((su >= 0) & (su <= 1) & (sd >= 0) & (sd <= 1))
    np.testing.assert_allclose(1 - (1 - su) * (1 - sd), m, rtol=0, atol=1e-12)


def test_split_keeps_each_terms_share_of_the_hazard():
    rng = np.random.default_rng(0)
    u, d, m = rng.uniform(0.01, 0.9, (3, 200))
    su, sd = split_mapped(u, d, m)
    np.testing.assert_allclose(np.log1p(-su) / np.log1p(-sd), np.log1p(-u) / np.log1p(-d),
                               rtol=1e-9)
    # The identity map leaves the terms as they are.
    iu, idt = split_mapped(u, d, 1 - (1 - u) * (1 - d))
    np.testing.assert_allclose(iu, u, rtol=1e-12)
    np.testing.assert_allclose(idt, d, rtol=1e-12)
    # Nothing composed: the mapped ROQ goes to the undetected term; a term equal to 1 carries it.
    assert split_mapped([0.0], [0.0], [0.2]) == (pytest.approx([0.2]), pytest.approx([0.0]))
    assert split_mapped([1.0], [0.3], [0.6]) == (pytest.approx([0.6]), pytest.approx([0.0]))
    assert split_mapped([0.3], [0.4], [1.0]) == (pytest.approx([1.0]), pytest.approx([1.0]))


# ------------------------------------------------------------------- a fitted calibrator
SMALL = SimulatorSettings(sequence_length=10, grid_shape=(100, 100), origin=(49.5, 49.5))


@pytest.fixture(scope="module")
def frames():
    return list(simulate_frames(30, source="synthetic", seed=5, settings=SMALL))


@pytest.fixture(scope="module")
def calibrator(frames):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # few positives: pooled fallbacks
        cal = planning_calibrator(paper_candidates(), frames[0].grid().extent, progress=False,
                                  roq=True)
        cal.fit(frames, np.arange(20))
    # A final map far from the identity (odds times e), so that planning on it differs.
    cal.roq_.map_ = one_family_map(beta_map(1.0, 1.0, 1.0), cal.n_timesteps_)
    return cal


def test_method_names_have_one_source():
    assert METHODS == CALIBRATION_METHODS == ("uncal", "pw-cal", "obj-cal", "roq-cal")
    assert DEFAULT_METHODS == PAPER_METHODS == ("uncal", "pw-cal", "obj-cal")


@pytest.mark.parametrize("bound", ["union", "boole"])
def test_select_planner_plans_on_the_mapped_roq(frames, calibrator, bound):
    cs = paper_candidates()
    beta = calibrator.roq_.map_.maps_["all"][0]
    for frame in frames[20:23]:
        roq = calibrator.perceive(frame, "roq-cal")
        obj = calibrator.perceive(frame, "obj-cal")
        table = candidate_risks(roq, cs, bound)
        if bound == "union":
            composed = obj.query(cs.union, 0).detected
            composed = 1 - (1 - composed) * (1 - roq.undetected(cs.union, 0))
            expect = beta.predict(composed)
            np.testing.assert_allclose(table.total, roq.occupancy(cs.union, 0), atol=1e-12)
        else:
            per_step = np.column_stack([roq.occupancy(r, k)
                                        for k, r in enumerate(cs.steps, start=1)])
            np.testing.assert_allclose(table.per_step, per_step, atol=1e-12)
            expect = np.minimum(per_step.sum(axis=1), 1.0)
        np.testing.assert_allclose(table.total, expect, atol=1e-12)
        assert np.all(table.detected <= table.total + 1e-12)
        # The map multiplies every ROQ's odds by e: the risks are not the unmapped ones.
        q = roq.query(cs.union, 0)
        if bound == "union":
            assert np.all(table.total > q.composed)
            odds = table.total / (1 - table.total) / (q.composed / (1 - q.composed))
            np.testing.assert_allclose(odds, np.e, rtol=1e-9)
        plan = select_trajectory(roq, cs, 0.05, bound=bound)
        i = cs.trajectories.index(plan.trajectory)
        assert plan.risk.total == pytest.approx(table.total[i], abs=1e-12)
        assert plan.risk.per_step.sum() == pytest.approx(table.total[i], abs=1e-12)
        assert risk_of(roq, cs, i, bound).total == pytest.approx(table.total[i], abs=1e-12)
        one = corridor_risk(roq, cs.trajectories[i], bound=bound)
        assert one.total == pytest.approx(table.total[i], abs=1e-9)


def test_log_validation_with_roq_cal_leaves_the_other_methods_alone(frames, calibrator):
    test = np.arange(20, 26)
    paper = evaluate_logs(frames, test, calibrator, progress=False, cost_maps=False)
    both = evaluate_logs(frames, test, calibrator, methods=METHODS, progress=False,
                         cost_maps=False)
    preds, ev = paper.evaluation.predictions, both.evaluation.predictions
    for name in preds:
        np.testing.assert_array_equal(ev[name], preds[name])
    for name in paper.sweep.collided:
        np.testing.assert_array_equal(both.sweep.claimed[name], paper.sweep.claimed[name])
    cs = paper_candidates()
    for row, i in enumerate(test):
        roq = calibrator.perceive(frames[i], "roq-cal")
        np.testing.assert_allclose(ev["roq-cal ROQ union"][row], roq.occupancy(cs.union, 0),
                                   atol=1e-12)
    assert "roq-cal ROQ" in both.sweep.collided


def test_roq_cal_without_maps_is_a_clear_error(frames, calibrator):
    from perception.calibration import PerceptionCalibrator

    state = calibrator.to_dict()
    state["roq"] = None
    plain = PerceptionCalibrator.from_dict(state)
    with pytest.raises(ValueError, match="methods: 'roq-cal' needs .*fit_roq"):
        evaluate_logs(frames, [20], plain, methods=("uncal", "roq-cal"), progress=False)
    with pytest.raises(ValueError, match="roq-cal.*fit_roq"):
        method_perceive("roq-cal", plain)
    with pytest.raises(ValueError, match="methods"):
        evaluate_logs(frames, [20], calibrator, methods=("roq",), progress=False)
    roq = method_perceive("roq-cal", calibrator)(frames[21])
    cs = paper_candidates()
    np.testing.assert_array_equal(roq.occupancy(cs.union, 0),
                                  calibrator.perceive(frames[21], "roq-cal")
                                  .occupancy(cs.union, 0))


def test_split_of_a_subnormal_composed_roq():
    # A composed ROQ of 2.5e-308 mapped to 0.99: the whole hazard is the detected term's.
    u, d = split_mapped([0.0], [2.495635780263675e-308], [0.9921875])
    assert (u[0], d[0]) == (0.0, pytest.approx(0.9921875, abs=1e-15))
