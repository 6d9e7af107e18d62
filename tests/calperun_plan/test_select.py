"""Trajectory selection under a risk budget: decision rule, Monte Carlo safety, monotonicity."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from calperun_plan.plan import Plan, get_planner, planner_names, register_planner
from calperun_plan.risk import CorridorSet, corridor_risk
from calperun_plan.select import (
    paper_candidates,
    select_index,
    select_planner,
    select_trajectory,
)
from calperun_plan.trajectories import Footprint, Trajectory, paper_trajectories, trajectory_set
from calperun_plan.validate import clopper_pearson, simulate_collisions
from perception import Detection, Perception
from tests.calperun_plan.test_risk import make_world

BUDGETS = (0.001, 0.01, 0.05, 0.1, 0.2, 0.5)


def blocked(presence=0.5, x=15.0, y=0.0, sd=0.0, n_timesteps=1):
    """One pedestrian on the road ahead."""
    cov = np.eye(2) * sd**2
    return Perception([[Detection([x, y], cov, presence, t=t, track_id=0)]
                       for t in range(n_timesteps)], dt=0.5)


# ---------------------------------------------------------------------------------------------
def test_chooses_the_most_progress_among_feasible_by_brute_force():
    perc, _ = make_world(seed=2)
    trajs = paper_trajectories()
    for budget in BUDGETS:
        plan = select_trajectory(perc, trajs, budget)
        risks = np.array([corridor_risk(perc, t).total for t in trajs])
        feasible = [i for i in range(len(trajs)) if risks[i] <= budget]
        assert isinstance(plan, Plan) and plan.budget == budget
        if feasible:
            best = max(trajs[i].progress for i in feasible)
            assert plan.status == "ok"
            assert plan.progress == pytest.approx(best)
            assert plan.risk.total <= budget
            assert plan.risk.total == pytest.approx(risks[plan.info["index"]], abs=1e-12)
        else:
            assert plan.status == "fallback" and plan.trajectory.braking
        np.testing.assert_allclose(plan.info["candidate_risks"], risks, atol=1e-12)
        assert 0 <= plan.risk.total <= 1


def test_straight_road_blocked_turns_away():
    # A certain point pedestrian 15 m ahead on the centre line: the straight trajectory and the
    # gentle turns hit it for sure, so the plan turns.
    plan = select_trajectory(blocked(presence=1.0), paper_trajectories(), 0.05)
    assert plan.status == "ok"
    assert abs(plan.trajectory.poses[-1, 1]) > 1.0
    assert plan.risk.total <= 0.05
    # Without the pedestrian the straight one wins.
    free = select_trajectory(Perception([[]], dt=0.5), paper_trajectories(), 0.05)
    assert free.trajectory.name == "v=10 w=+0.000" and free.risk.total == 0.0


def test_fallback_is_the_braking_trajectory_with_its_risk():
    # A pedestrian 3 m ahead is inside every corridor, braking included.
    perc = blocked(presence=0.4, x=3.0)
    plan = select_trajectory(perc, paper_trajectories(), 0.1)
    assert plan.status == "fallback"
    assert plan.trajectory.braking
    assert plan.risk.total == pytest.approx(0.4, abs=1e-9)  # carried, not hidden
    assert plan.risk.total > plan.budget
    assert not plan.info["feasible"].any()


def test_braking_is_chosen_as_ok_when_only_it_is_safe():
    # 12 m ahead: braking stops at 8.33 m (front bumper at 10.6 m) and misses it.
    perc = blocked(presence=1.0, x=12.0, y=0.0)
    trajs = trajectory_set(speeds=(10.0,), turn_rates=(-0.05, 0.0, 0.05), steps=4, dt=0.5)
    plan = select_trajectory(perc, trajs, 0.01)
    assert plan.status == "ok" and plan.trajectory.braking
    assert plan.risk.total < 0.01


def test_custom_objective():
    perc = Perception([[]], dt=0.5)
    trajs = paper_trajectories()
    # Minimise the final heading change to the left: chooses the sharpest right turn.
    plan = select_trajectory(perc, trajs, 0.1, objective=lambda t: t.poses[-1, 2])
    assert plan.trajectory is trajs[0]
    costs = np.arange(len(trajs), 0, -1.0)
    plan = select_trajectory(perc, trajs, 0.1, objective=costs)
    assert plan.trajectory is trajs[-1]


# ---------------------------------------------------------------------------------------------
# Monte Carlo: the chosen plan's realized collision rate is within its budget.
@pytest.mark.parametrize("seed", [1, 2, 4])
def test_realized_collision_rate_of_chosen_plan_meets_budget_union(seed):
    perc, und = make_world(seed=seed)
    cs = paper_candidates()
    n = 6000
    for budget in (0.05, 0.1, 0.2):
        plan = select_trajectory(perc, cs, budget)
        if plan.status != "ok":
            continue
        chosen = CorridorSet([plan.trajectory])
        hits = simulate_collisions(perc, chosen, n, np.random.default_rng(seed), "union",
                                   undetected=und)[:, 0]
        lower, upper = clopper_pearson(hits.sum(), n, 0.99)
        assert lower <= budget, (budget, hits.mean())
        # The claim is an exact probability of this event: it lies in the interval too.
        assert lower <= plan.risk.total <= upper


@pytest.mark.parametrize("seed", [1, 4])
def test_realized_collision_rate_of_chosen_plan_meets_budget_boole(seed):
    perc, und = make_world(seed=seed)
    cs = paper_candidates()
    n = 4000
    for budget in (0.1, 0.2):
        plan = select_trajectory(perc, cs, budget, bound="boole")
        if plan.status != "ok":
            continue
        hits = simulate_collisions(perc, CorridorSet([plan.trajectory]), n,
                                   np.random.default_rng(seed), "boole", undetected=und)
        k = hits[:, 0].any(axis=1).sum()
        lower, _ = clopper_pearson(k, n, 0.99)
        assert lower <= budget, (budget, k / n)


def test_overconfident_perception_breaks_the_budget():
    """The check can fail: planning on presences scaled down by 4 picks a trajectory whose true
    collision rate is clearly above the budget."""
    true, und = make_world(seed=5)
    presences = np.array([d.presence for d in true.objects(0)])
    overconfident, _ = make_world(seed=5, presence=presences / 4)
    budget = 0.1
    plan = select_trajectory(overconfident, paper_candidates(), budget)
    assert plan.status == "ok" and plan.risk.total <= budget
    n = 4000
    hits = simulate_collisions(true, CorridorSet([plan.trajectory]), n,
                               np.random.default_rng(0), "union", undetected=und)[:, 0]
    lower, _ = clopper_pearson(hits.sum(), n, 0.99)
    assert lower > budget


# ---------------------------------------------------------------------------------------------
# Monotonicity
@pytest.mark.parametrize("seed", range(6))
def test_larger_budget_never_lowers_progress(seed):
    perc, _ = make_world(seed=seed)
    progress = [select_trajectory(perc, paper_candidates(), b).progress for b in BUDGETS]
    assert np.all(np.diff(progress) >= 0), progress


@pytest.mark.parametrize("seed", range(4))
def test_larger_risk_never_raises_progress(seed):
    base, _ = make_world(seed=seed)
    presences = np.array([d.presence for d in base.objects(0)])
    budget = 0.1
    progress = []
    for scale in (0.25, 0.5, 1.0):
        perc, _ = make_world(seed=seed, presence=presences * scale)
        progress.append(select_trajectory(perc, paper_candidates(), budget).progress)
    assert np.all(np.diff(progress) <= 0), progress


@settings(max_examples=200, deadline=None)
@given(
    risks=st.lists(st.floats(0, 1), min_size=2, max_size=12),
    data=st.data(),
)
def test_decision_rule_properties(risks, data):
    risks = np.array(risks)
    costs = np.array(data.draw(st.lists(st.floats(-50, 50), min_size=len(risks),
                                        max_size=len(risks))))
    budgets = sorted(data.draw(st.lists(st.floats(1e-6, 1 - 1e-6), min_size=2, max_size=5)))
    fallback = len(risks) - 1
    chosen = [select_index(risks, costs, b, fallback) for b in budgets]
    ok_costs = []
    for b, (i, status) in zip(budgets, chosen):
        feasible = risks <= b
        if status == "ok":
            assert risks[i] <= b  # a risk above the budget never passes
            assert costs[i] == costs[feasible].min()
            ok_costs.append(costs[i])
        else:
            assert i == fallback and not feasible.any()
    # Larger budgets never choose a worse objective; once ok, always ok.
    assert all(a >= c for a, c in zip(ok_costs, ok_costs[1:]))
    statuses = [s for _, s in chosen]
    assert statuses == sorted(statuses, key=lambda s: s == "ok")


# ---------------------------------------------------------------------------------------------
# Bad input
@pytest.mark.parametrize("budget", [0, 0.0, 1, 1.0, -0.1, 1.5, float("nan"), float("inf")])
def test_budget_outside_open_unit_interval(budget):
    with pytest.raises(ValueError, match="risk_budget"):
        select_trajectory(Perception([[]], dt=0.5), paper_trajectories(), budget)


@pytest.mark.parametrize("budget", ["0.1", None, True, [0.1]])
def test_budget_of_the_wrong_type(budget):
    with pytest.raises(TypeError, match="risk_budget"):
        select_trajectory(Perception([[]], dt=0.5), paper_trajectories(), budget)


def test_empty_candidates():
    with pytest.raises(ValueError, match="candidates"):
        select_trajectory(Perception([[]], dt=0.5), [], 0.1)


def test_candidates_with_nan_poses():
    bad = np.zeros((5, 3))
    bad[1, 0] = np.nan
    with pytest.raises(ValueError, match="poses"):
        select_trajectory(Perception([[]], dt=0.5), [Trajectory(bad, 0.5)], 0.1)
    with pytest.raises(TypeError, match=r"candidates\[1\]"):
        select_trajectory(Perception([[]], dt=0.5), [paper_trajectories()[0], bad], 0.1)


def test_candidates_without_braking():
    with pytest.raises(ValueError, match="braking"):
        select_trajectory(Perception([[]], dt=0.5), paper_trajectories(False), 0.1)


def test_mismatched_dt_and_timesteps():
    trajs = trajectory_set(steps=4, dt=0.25)
    with pytest.raises(ValueError, match="dt"):
        select_trajectory(Perception([[]], dt=0.5), trajs, 0.1)
    with pytest.raises(ValueError, match="n_timesteps"):
        select_trajectory(blocked(n_timesteps=3), paper_trajectories(), 0.1, bound="boole")


def test_bad_objective_and_bound():
    perc = Perception([[]], dt=0.5)
    with pytest.raises(ValueError, match="objective"):
        select_trajectory(perc, paper_trajectories(), 0.1, objective="comfort")
    with pytest.raises(ValueError, match="objective"):
        select_trajectory(perc, paper_trajectories(), 0.1, objective=[1.0, 2.0])
    with pytest.raises(ValueError, match="objective"):
        select_trajectory(perc, paper_trajectories(), 0.1, objective=lambda t: np.nan)
    with pytest.raises(ValueError, match="bound"):
        select_trajectory(perc, paper_trajectories(), 0.1, bound="chernoff")
    with pytest.raises(ValueError, match="footprint"):
        select_trajectory(perc, paper_candidates(), 0.1, footprint=Footprint(5.0, 2.0))


# ---------------------------------------------------------------------------------------------
def test_planner_registry():
    assert "select" in planner_names()
    planner = get_planner("select")
    assert planner is select_planner
    plan = planner(blocked(presence=1.0), 0.05)
    assert plan.status == "ok" and plan.info["planner"] == "select"
    with pytest.raises(ValueError, match="planner"):
        get_planner("teleport")
    with pytest.raises(ValueError, match="does not take"):
        planner(blocked(), 0.05, horizon=3)

    def always_brake(perception, risk_budget, **kw):
        return select_planner(perception, 0.999999, **kw)

    register_planner("test-brake", always_brake)
    assert get_planner("test-brake") is always_brake
