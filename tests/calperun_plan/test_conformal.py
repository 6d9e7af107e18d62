"""Learn-then-Test risk budgets: p-values in closed form, family-wise error by simulation, and
synthetic worlds whose perception under-states risk by a known factor."""

import json
import math

import numpy as np
import pytest
import shapely
from hypothesis import given, settings
from hypothesis import strategies as st

from calperun_plan.conformal import (
    CalibrationOutcomes,
    RiskGuarantee,
    binomial_p_value,
    calibration_outcomes,
    candidates_digest,
    default_internal_budgets,
    fit_guarantee,
    fit_on_frames,
    hoeffding_bentkus_p_value,
    min_ok_plans,
    outcomes_from_labels,
)
from calperun_plan.risk import CorridorSet, candidate_risks
from calperun_plan.select import objective_costs, select_index, select_trajectory
from calperun_plan.trajectories import paper_trajectories
from calperun_plan.validate import clopper_pearson, collision_labels, simulate_collisions
from perception import Detection, Perception
from perception.sampling import PoissonUndetected

DELTA = 0.1


def clean_outcomes(n_frames, grid=(0.01, 0.05, 0.1, 0.2)):
    """Every plan ok, none colliding."""
    ok = np.ones((n_frames, len(grid)), dtype=bool)
    return CalibrationOutcomes(grid, ok, np.zeros_like(ok))


# ---------------------------------------------------------------------------------------------
# p-values and sample sizes against closed forms
@pytest.mark.parametrize(("k", "n", "b"), [(0, 10, 0.1), (3, 40, 0.05), (7, 50, 0.2),
                                           (0, 230, 0.01), (12, 12, 0.3)])
def test_binomial_p_value_is_the_lower_tail(k, n, b):
    exact = sum(math.comb(n, i) * b**i * (1 - b) ** (n - i) for i in range(k + 1))
    assert binomial_p_value(k, n, b) == pytest.approx(exact, rel=1e-10)
    assert binomial_p_value(0, 0, b) == 1.0


@pytest.mark.parametrize(("b", "d", "n"), [(0.01, 0.1, 230), (0.05, 0.1, 45), (0.1, 0.1, 22),
                                           (0.2, 0.05, 14), (0.001, 0.1, 2302)])
def test_min_ok_plans_is_the_smallest_certifying_count(b, d, n):
    assert min_ok_plans(b, d) == n
    assert (1 - b) ** n <= d < (1 - b) ** (n - 1)


def test_fixed_sequence_stops_at_the_first_failure():
    # Grid 0.02 .. 0.1 for budget 0.1; 100 ok plans at each. Collisions 2, 3, 20, 1, 2: the
    # third is no evidence (p ~ 1), so the looser points after it are never certified even
    # though their own counts would be.
    grid = np.array([0.02, 0.04, 0.06, 0.08, 0.1])
    ok = np.ones((100, 5), dtype=bool)
    collided = np.zeros_like(ok)
    for j, k in enumerate((2, 3, 20, 1, 2)):
        collided[:k, j] = True
    g = fit_guarantee(CalibrationOutcomes(grid, ok, collided), (0.1,), DELTA)
    assert g.internal[0] == 0.04
    assert (g.n_ok[0], g.collisions[0]) == (100, 3)
    assert g.p_values[0] == pytest.approx(binomial_p_value(3, 100, 0.1))
    # With the bump removed the loosest point is certified.
    collided[:, 2] = False
    collided[:1, 2] = True
    assert fit_guarantee(CalibrationOutcomes(grid, ok, collided), (0.1,), DELTA).internal[0] == 0.1


def test_family_wise_error_is_at_most_delta_without_monotonicity():
    # Known, non-monotone collision rates of ok plans per internal budget, two of them above
    # the budget 0.1 (true nulls). Draw calibration sets, fit, and count how often the
    # certified budget's true rate exceeds 0.1: at most delta (+3 SE over the draws). The
    # naive rule (loosest budget whose empirical rate is <= 0.1) fails far more often.
    grid = np.array([0.02, 0.04, 0.06, 0.08, 0.1])
    rate = np.array([0.03, 0.07, 0.105, 0.06, 0.11])
    ok_share = np.array([0.5, 0.6, 0.7, 0.8, 0.9])
    rng = np.random.default_rng(7)
    draws, n = 1000, 400
    wrong = naive_wrong = certified = 0
    for _ in range(draws):
        u, v = rng.random((n, 1)), rng.random((n, 1))
        ok = u < ok_share  # nested ok sets, as budgets grow
        collided = v < rate
        o = CalibrationOutcomes(grid, ok, collided)
        g = fit_guarantee(o, (0.1,), DELTA)
        if g.certified[0]:
            certified += 1
            wrong += rate[np.flatnonzero(grid == g.internal[0])[0]] > 0.1
        empirical = o.ok_rate()
        fine = np.flatnonzero(empirical <= 0.1)
        naive_wrong += fine.size > 0 and rate[fine[-1]] > 0.1
    se = math.sqrt(DELTA * (1 - DELTA) / draws)
    assert wrong / draws <= DELTA + 3 * se, wrong
    assert certified / draws > 0.9  # and it is not vacuous: 0.03 and 0.07 are certifiable
    assert naive_wrong / draws > 2 * DELTA, (wrong, naive_wrong)


def reference_fixed_sequence(grid, ok, collided, budget, delta, start):
    """Learn-then-Test written out plainly: exact binomial sums, a loop that stops at the first
    p-value above delta."""
    best = None
    for j, lam in enumerate(grid):
        if not start * budget * (1 - 1e-12) <= lam <= budget * (1 + 1e-12):
            continue
        n = int(ok[:, j].sum())
        k = int((ok[:, j] & collided[:, j]).sum())
        p = sum(math.comb(n, i) * budget**i * (1 - budget) ** (n - i) for i in range(k + 1))
        if p > delta:
            break
        best = lam
    return best


@settings(max_examples=60, deadline=None)
@given(st.integers(1, 120), st.lists(st.floats(0.0, 0.4), min_size=6, max_size=6),
       st.lists(st.floats(0.05, 1.0), min_size=6, max_size=6),
       st.sampled_from([0.06, 0.1, 0.2, 0.3]), st.sampled_from([0.05, 0.1, 0.3]),
       st.sampled_from([0.1, 0.5, 1.0]), st.integers(0, 2**16))
def test_fit_matches_a_plain_reference(n, rates, shares, budget, delta, start, seed):
    grid = np.array([0.01, 0.03, 0.06, 0.1, 0.2, 0.3])
    rng = np.random.default_rng(seed)
    ok = rng.random((n, 1)) < np.array(shares)
    collided = rng.random((n, 6)) < np.array(rates)
    g = fit_guarantee(CalibrationOutcomes(grid, ok, collided), (budget,), delta, start=start)
    want = reference_fixed_sequence(grid, ok, collided, budget, delta, start)
    if want is None:
        assert not g.certified[0] and g.internal_budget(budget)[0] is None
        assert g.frames_needed[0] >= min_ok_plans(budget, delta)
    else:
        assert g.internal[0] == want and g.internal_budget(budget)[0] == want
        assert want <= budget and g.p_values[0] <= delta
    back = RiskGuarantee.from_dict(json.loads(json.dumps(g.to_dict())))
    assert back.internal_budget(budget) == g.internal_budget(budget)


# ---------------------------------------------------------------------------------------------
# Drives (groups) as the exchangeable units
@pytest.mark.parametrize(("mean", "n", "b"), [(0.0, 22, 0.1), (0.05, 40, 0.1), (0.3, 30, 0.2),
                                              (0.02, 300, 0.05)])
def test_hoeffding_bentkus_p_value_by_hand(mean, n, b):
    a = min(mean, b)
    h = (a * math.log(a / b) if a > 0 else 0.0) + (1 - a) * math.log((1 - a) / (1 - b))
    kmax = math.ceil(round(n * mean, 9))
    bentkus = math.e * sum(math.comb(n, i) * b**i * (1 - b) ** (n - i) for i in range(kmax + 1))
    expected = min(1.0, math.exp(-n * h), bentkus)
    assert hoeffding_bentkus_p_value(mean, n, b) == pytest.approx(expected, rel=1e-9)


def test_copies_of_a_frame_are_no_extra_evidence_by_drive():
    # 30 drives whose 10 frames are identical copies: as frames, 300 trials certify budget
    # 0.05 (k = 0 of 300); as drives, 30 trials of a drive-level loss cannot, and the drive
    # fit equals the fit on one frame per drive.
    rng = np.random.default_rng(0)
    grid = np.array([0.01, 0.02, 0.05])
    ok1 = rng.random((30, 1)) < [0.9, 0.95, 1.0]
    one = CalibrationOutcomes(grid, ok1, np.zeros_like(ok1), groups=np.arange(30))
    ten = CalibrationOutcomes(grid, np.repeat(ok1, 10, axis=0),
                              np.zeros((300, 3), dtype=bool), groups=np.repeat(np.arange(30), 10))
    by_frame = fit_guarantee(ten, (0.05,), DELTA, by_group=False)
    by_drive = fit_guarantee(ten, (0.05,), DELTA)
    assert by_frame.certified[0] and not by_drive.certified[0]
    np.testing.assert_allclose(by_drive.p_values, fit_guarantee(one, (0.05,), DELTA).p_values)
    assert by_drive.metadata["unit"] == "group" and by_drive.metadata["n_units"] == 30
    assert by_drive.frames_needed[0] == min_ok_plans(0.05, DELTA)  # 45 clean drives
    assert "45 drives" in by_drive.internal_budget(0.05)[1]


def test_correlated_drives_break_the_frame_test_but_not_the_drive_test():
    # Within a drive every ok plan collides or none does (one shared pedestrian); drives
    # collide with known, non-monotone rates per internal budget. Counting frames as
    # independent certifies a budget whose true rate exceeds 0.1 far more often than delta;
    # the drive-level test does not.
    grid = np.array([0.02, 0.04, 0.06, 0.08, 0.1])
    rate = np.array([0.0, 0.02, 0.11, 0.05, 0.12])
    rng = np.random.default_rng(11)
    draws, n_drives, length = 400, 80, 10
    wrong = {True: 0, False: 0}
    for _ in range(draws):
        drive_hits = rng.random((n_drives, 1)) < rate
        collided = np.repeat(drive_hits, length, axis=0)
        o = CalibrationOutcomes(grid, np.ones_like(collided), collided,
                                groups=np.repeat(np.arange(n_drives), length))
        for by_group in (True, False):
            g = fit_guarantee(o, (0.1,), DELTA, by_group=by_group)
            if g.certified[0]:
                wrong[by_group] += rate[np.flatnonzero(grid == g.internal[0])[0]] > 0.1
    se = math.sqrt(DELTA * (1 - DELTA) / draws)
    assert wrong[True] / draws <= DELTA + 3 * se, wrong
    assert wrong[False] / draws > DELTA + 3 * se, wrong


# ---------------------------------------------------------------------------------------------
# Too few calibration frames
def test_too_few_frames_never_certify_and_say_how_many_are_needed():
    g = fit_guarantee(clean_outcomes(160), (0.01, 0.05, 0.1), DELTA)
    # (1 - 0.01)^160 = 0.20 > 0.1: not certified, 230 clean ok plans needed; 0.05 needs 45.
    np.testing.assert_array_equal(g.certified, [False, True, True])
    assert g.frames_needed[0] == 230 and g.frames_needed[1:].tolist() == [0, 0]
    assert g.internal[1] == 0.05 and g.internal[2] == 0.1
    internal, reason = g.internal_budget(0.01)
    assert internal is None and "230" in reason and "160" in reason
    # A requested budget between fitted ones uses the largest fitted one below it.
    assert g.internal_budget(0.07)[0] == 0.05
    assert g.internal_budget(0.005)[0] is None
    first = g.table().splitlines()[2].split()
    assert first == ["0.01", "none", "160", "0", f"{0.99**160:.3g}", "230"]


def test_planner_brakes_where_the_guarantee_certifies_nothing():
    cs = CorridorSet(paper_trajectories())
    empty = Perception.from_detections([[]], dt=0.5)
    g = fit_guarantee(clean_outcomes(160), (0.01, 0.05), DELTA,
                      metadata={"bound": "union", "candidates_digest": candidates_digest(cs)})
    plain = select_trajectory(empty, cs, 0.01)
    plan = select_trajectory(empty, cs, 0.01, guarantee=g)
    assert plain.status == "ok" and plan.status == "fallback" and plan.trajectory.braking
    assert "do not certify" in plan.info["guarantee"] and plan.info["internal_budget"] is None
    assert plan.budget == 0.01 and not plan.info["feasible"].any()
    ok = select_trajectory(empty, cs, 0.06, guarantee=g)
    assert ok.status == "ok" and ok.info["internal_budget"] == 0.05
    assert "via fitted budget 0.05" in ok.info["guarantee"]


def test_planner_holds_candidates_to_the_internal_budget():
    # One pedestrian ahead: the straight candidates carry risk ~ presence. Budget 0.3 would
    # take them; an internal budget of 0.05 must not.
    cs = CorridorSet(paper_trajectories())
    perc = Perception.from_detections([[Detection([15.0, 0.0], np.eye(2) * 0.25, 0.2)]],
                                      dt=0.5)
    grid = np.array([0.05, 0.3])
    ok = np.ones((400, 2), dtype=bool)
    collided = np.zeros_like(ok)
    collided[:140, 1] = True  # rate 0.35 at 0.3: not certified for 0.3, so 0.05 is used
    g = fit_guarantee(CalibrationOutcomes(grid, ok, collided), (0.3,), DELTA, start=0.1)
    assert g.internal[0] == 0.05
    risks = candidate_risks(perc, cs).total
    plan = select_trajectory(perc, cs, 0.3, guarantee=g)
    costs = objective_costs(cs.trajectories, "progress")
    assert plan.info["index"] == select_index(risks, costs, 0.05, cs.braking_index)[0]
    assert plan.info["index"] != select_index(risks, costs, 0.3, cs.braking_index)[0]
    assert plan.risk.total <= 0.05


def test_guarantee_of_another_set_or_bound_is_refused():
    cs = CorridorSet(paper_trajectories())
    empty = Perception.from_detections([[]] * 5, dt=0.5)
    g = fit_guarantee(clean_outcomes(300), (0.05,), DELTA,
                      metadata={"bound": "union", "candidates_digest": "0" * 16})
    with pytest.raises(ValueError, match="candidate set"):
        select_trajectory(empty, cs, 0.05, guarantee=g)
    g = fit_guarantee(clean_outcomes(300), (0.05,), DELTA, metadata={"bound": "union"})
    with pytest.raises(ValueError, match="bound"):
        select_trajectory(empty, cs, 0.05, bound="boole", guarantee=g)
    with pytest.raises(TypeError, match="guarantee"):
        select_trajectory(empty, cs, 0.05, guarantee={"budgets": [0.05]})


# ---------------------------------------------------------------------------------------------
# Saving
def test_to_dict_round_trips_through_json():
    g = fit_guarantee(clean_outcomes(160), (0.01, 0.05), DELTA, metadata={"method": "obj-cal"})
    data = json.loads(json.dumps(g.to_dict(), allow_nan=False))
    back = RiskGuarantee.from_dict(data)
    for name in ("budgets", "internal", "n_ok", "collisions", "p_values", "frames_needed",
                 "internal_budgets", "first_tested"):
        np.testing.assert_array_equal(getattr(back, name), getattr(g, name))
    assert back.delta == g.delta and back.n_frames == 160
    assert back.metadata["method"] == "obj-cal"
    assert back.internal_budget(0.05) == g.internal_budget(0.05)


@pytest.mark.parametrize(("change", "error", "match"), [
    ({"format": "other"}, ValueError, "format"),
    ({"format_version": 99}, ValueError, "format_version"),
    ({"delta": 1.5}, ValueError, "delta"),
    ({"internal": [0.5, 0.5]}, ValueError, "internal"),
    ({"n_ok": [1]}, ValueError, "length"),
])
def test_from_dict_rejects_bad_data(change, error, match):
    data = fit_guarantee(clean_outcomes(160), (0.01, 0.05), DELTA).to_dict()
    data.update(change)
    with pytest.raises(error, match=match):
        RiskGuarantee.from_dict(data)
    with pytest.raises(TypeError, match="data"):
        RiskGuarantee.from_dict([data])
    del data["delta"]
    with pytest.raises(ValueError):
        RiskGuarantee.from_dict(data)


# ---------------------------------------------------------------------------------------------
# Bad input
@pytest.mark.parametrize(("delta", "error"), [(0.0, ValueError), (1.0, ValueError),
                                              (-0.1, ValueError), (float("nan"), ValueError),
                                              ("0.1", TypeError), (None, TypeError)])
def test_delta_outside_the_open_unit_interval(delta, error):
    with pytest.raises(error, match="delta"):
        fit_guarantee(clean_outcomes(50), (0.1,), delta)


@pytest.mark.parametrize(("call", "error", "match"), [
    (lambda: fit_guarantee("outcomes"), TypeError, "outcomes"),
    (lambda: fit_guarantee(clean_outcomes(50), (0.0,)), ValueError, "risk_budget"),
    (lambda: fit_guarantee(clean_outcomes(50), ()), ValueError, "budgets"),
    (lambda: fit_guarantee(clean_outcomes(50), ("a",)), TypeError, "budgets"),
    (lambda: fit_guarantee(clean_outcomes(50), (0.1,), start=0.0), ValueError, "start"),
    (lambda: fit_guarantee(clean_outcomes(50, grid=(0.5,)), (0.1,)), ValueError,
     "internal_budgets"),
    (lambda: CalibrationOutcomes([0.1, 0.05], np.ones((3, 2), bool), np.ones((3, 2), bool)),
     ValueError, "increasing"),
    (lambda: CalibrationOutcomes([0.1], np.ones((3, 1)), np.ones((3, 1), bool)), TypeError,
     "ok"),
    (lambda: CalibrationOutcomes([0.1], np.ones((3, 1), bool), np.ones((2, 1), bool)),
     ValueError, "shape"),
    (lambda: CalibrationOutcomes([1.0], np.ones((3, 1), bool), np.ones((3, 1), bool)),
     ValueError, "risk_budget"),
    (lambda: fit_guarantee(clean_outcomes(50), (0.1,)).check_disjoint([1]), None, None),
])
def test_bad_input(call, error, match):
    if error is None:  # no frame positions recorded: nothing to check against
        call()
        return
    with pytest.raises(error, match=match):
        call()


def test_check_disjoint():
    o = CalibrationOutcomes([0.1], np.ones((3, 1), bool), np.zeros((3, 1), bool),
                            frames=[4, 5, 6])
    g = fit_guarantee(o, (0.1,))
    g.check_disjoint([0, 1, 7])
    with pytest.raises(ValueError, match="overlap"):
        g.check_disjoint([6, 7])


# ---------------------------------------------------------------------------------------------
# The selection rule for every budget at once
def test_outcomes_from_labels_is_select_index_per_budget():
    rng = np.random.default_rng(3)
    grid = default_internal_budgets((0.01, 0.1))
    for _ in range(50):
        m = int(rng.integers(2, 9))
        risks = rng.choice([0.0, 0.001, 0.01, 0.05, 0.2, 0.7], m) * rng.uniform(0.5, 1.5, m)
        risks = np.minimum(risks, 1.0)
        costs = rng.choice([-20.0, -15.0, -10.0, -5.0], m)  # ties broken by risk, then index
        labels = rng.random(m) < 0.3
        fb = int(rng.integers(m))
        ok, hit, prog = outcomes_from_labels(risks, labels, costs, fb, grid)
        for j, lam in enumerate(grid):
            idx, status = select_index(risks, costs, lam, fb)
            assert ok[j] == (status == "ok") and hit[j] == labels[idx]
            assert prog[j] == -costs[idx]


def test_calibration_outcomes_on_simulated_frames_match_the_planner():
    from perception.scenes.simulator import simulate_frames

    frames = list(simulate_frames(4, source="synthetic", seed=3))
    grid = [0.001, 0.01, 0.1, 0.5]
    cs = CorridorSet(paper_trajectories())
    o = calibration_outcomes(frames, candidates=cs, internal_budgets=grid, positions=[0, 2, 3])
    assert o.frames.tolist() == [0, 2, 3]
    import perception

    for row, i in enumerate((0, 2, 3)):
        f = frames[i]
        perc = perception.perceive(f.grid(), f.centres, dt=f.dt)
        labels = collision_labels(cs, f.gt_objects, f.gt_radii).any(axis=1)
        for j, lam in enumerate(grid):
            plan = select_trajectory(perc, cs, lam)
            assert o.ok[row, j] == (plan.status == "ok")
            assert o.collided[row, j] == labels[plan.info["index"]]
            assert o.progress[row, j] == pytest.approx(plan.progress)
    g = fit_on_frames(frames, (0.1,), candidates=cs, internal_budgets=grid, method="uncal")
    assert g.metadata["candidates_digest"] == candidates_digest(cs)
    assert g.metadata["bound"] == "union" and g.metadata["frames"] == [0, 1, 2, 3]
    assert o.groups.tolist() == [frames[i].sequence for i in (0, 2, 3)]
    assert not g.certified[0] and g.frames_needed[0] >= 22  # 4 frames certify nothing
    flat = calibration_outcomes(frames, candidates=cs, internal_budgets=grid, positions=[0],
                                by_sequence=False)
    assert flat.groups is None and "drives needed" in g.table()
    with pytest.raises(TypeError, match="perceive"):
        calibration_outcomes(frames, perceive="uncal")


# ---------------------------------------------------------------------------------------------
# Synthetic worlds: perception that under-states risk by a known factor
WORLD_FRAMES, CAL_FRAMES, SPLITS = 1500, 500, 200
BUDGETS = (0.05, 0.1)
BRAKING_PROGRESS = paper_trajectories()[-1].progress  # 10 m/s at 6 m/s²: 8.33 m


def synthetic_outcomes(factor, n_frames=WORLD_FRAMES, seed=1):
    """Per frame: pedestrians with Gaussian locations and presences p, and a Poisson field of
    undetected ones of intensity i, as the planner's perception; ground truth is one world
    drawn (perception.sampling) from the same detections with presences min(1, factor p) and
    intensity factor i. Outcomes of the selection rule on the default grid."""
    rng = np.random.default_rng(seed)
    trajs = paper_trajectories()
    cs = CorridorSet(trajs[::3] + [trajs[-1]])
    support = shapely.box(-5, -10, 30, 10)
    grid = default_internal_budgets(BUDGETS)
    costs = objective_costs(cs.trajectories, "progress")
    ok = np.zeros((n_frames, grid.size), dtype=bool)
    hit, prog = np.zeros_like(ok), np.zeros(ok.shape)
    for f in range(n_frames):
        k = rng.poisson(3) + 1
        means = np.column_stack([rng.uniform(3, 25, k), rng.uniform(-7, 7, k)])
        covs = [np.diag(s**2) for s in rng.uniform(0.3, 1.0, (k, 2))]
        p = rng.uniform(0.02, 0.3, k)
        intensity = rng.uniform(0, 4e-4)
        claimed = Perception.from_detections(
            [[Detection(means[i], covs[i], p[i]) for i in range(k)]],
            PoissonUndetected(support, intensity), dt=0.5)
        true_und = PoissonUndetected(support, factor * intensity)
        truth = Perception.from_detections(
            [[Detection(means[i], covs[i], min(1.0, factor * p[i])) for i in range(k)]],
            true_und, dt=0.5)
        labels = simulate_collisions(truth, cs, 1, rng, undetected=true_und)[0]
        table = candidate_risks(claimed, cs)
        ok[f], hit[f], prog[f] = outcomes_from_labels(table.total, labels, costs,
                                                      cs.braking_index, grid)
    return CalibrationOutcomes(grid, ok, hit, prog)


def resplit(outcomes, seed=0):
    """Fit on CAL_FRAMES random frames, judge on the rest, SPLITS times. Per budget: whether
    the ok plans' realized rate on the test frames is within the budget, whether the budget
    was certified, and the progress lost against planning with the budget itself."""
    rng = np.random.default_rng(seed)
    grid = outcomes.internal_budgets
    holds = np.zeros((SPLITS, len(BUDGETS)), dtype=bool)
    certified, lost = np.zeros_like(holds), np.zeros(holds.shape)
    for s in range(SPLITS):
        perm = rng.permutation(outcomes.n_frames)
        g = fit_guarantee(outcomes.subset(perm[:CAL_FRAMES]), BUDGETS, DELTA)
        test = outcomes.subset(perm[CAL_FRAMES:])
        n, k = test.counts()
        for i, b in enumerate(BUDGETS):
            plain = int(np.flatnonzero(np.isclose(grid, b))[0])
            certified[s, i] = g.certified[i]
            if g.certified[i]:
                j = int(np.flatnonzero(grid == g.internal[i])[0])
                holds[s, i] = k[j] <= b * n[j]
                lost[s, i] = test.progress[:, plain].mean() - test.progress[:, j].mean()
            else:  # every plan brakes: no ok plan, nothing to violate
                holds[s, i] = True
                lost[s, i] = test.progress[:, plain].mean() - BRAKING_PROGRESS
    return holds, certified, lost


def test_understated_perception_breaks_plain_budgets_and_conformal_ones_hold():
    # Risk under-stated fourfold (presences and undetected intensity).
    o = synthetic_outcomes(4.0)
    n, k = o.counts()
    for b in BUDGETS:
        j = int(np.flatnonzero(np.isclose(o.internal_budgets, b))[0])
        # Planning with the budget itself: the ok plans' rate is above it (99% CP interval).
        lo, _ = clopper_pearson(k[j], n[j], 0.99)
        assert lo > b, (b, k[j], n[j])
    holds, certified, _ = resplit(o)
    se = math.sqrt(DELTA * (1 - DELTA) / SPLITS)
    assert np.all(holds.mean(axis=0) >= 1 - DELTA - 3 * se), holds.mean(axis=0)
    # Not vacuous: most splits certify something.
    assert np.all(certified.mean(axis=0) >= 0.5), certified.mean(axis=0)


def test_exact_perception_costs_little_progress():
    o = synthetic_outcomes(1.0, seed=2)
    holds, certified, lost = resplit(o, seed=1)
    plain = [o.progress[:, int(np.flatnonzero(np.isclose(o.internal_budgets, b))[0])].mean()
             for b in BUDGETS]
    assert np.all(certified.mean(axis=0) >= 0.95)
    assert np.all(holds.mean(axis=0) >= 1 - DELTA)
    # Under 2% of the plain plans' mean progress (about 18 m) lost on average.
    assert np.all(lost.mean(axis=0) <= 0.02 * np.array(plain)), lost.mean(axis=0)
