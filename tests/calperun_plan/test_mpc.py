"""Nonlinear MPC: closed form, Monte Carlo against the generative model, limits, fallbacks."""

import copy

import cvxpy as cp
import numpy as np
import pytest
from scipy import stats

import calperun_plan.mpc as mpc_module
from calperun_plan.mpc import MPCLimits, MPCSettings, MPCWeights, SolverOptions, plan_mpc
from calperun_plan.trajectories import Footprint, Trajectory, constant_turn_poses
from perception import Detection, Perception
from tests.calperun_plan.test_speed import (
    RADIUS,
    clopper_pearson_lower,
    sampled_collisions,
    static_object,
    street,
)

FOOT = Footprint()
START = np.array([0.0, 0.0, 0.0, 10.0])


def reference(turn=0.0, n_steps=20):
    return Trajectory(constant_turn_poses(10.0, turn, n_steps, 0.5), 0.5)


def check_plan(plan):
    r = plan.risk
    for v in (r.total, r.detected, r.undetected):
        assert 0.0 <= v <= 1.0
    assert np.all((r.per_step >= -1e-12) & (r.per_step <= 1.0))
    assert r.per_step.sum() == pytest.approx(r.total, abs=1e-9)
    a = r.allocation
    assert a["delta"].shape == (len(a["units"]), plan.trajectory.n_steps)
    assert a["delta"].sum() == pytest.approx(r.detected, abs=1e-9)
    if plan.status == "ok":
        assert r.total <= plan.budget * (1 + 1e-9)
        assert plan.info["violation"] <= 1e-3 or r.total <= plan.budget


@pytest.mark.parametrize("budget", [1e-3, 0.05, 0.2])
def test_static_gaussian_object_closed_form_stopping_point(budget):
    # As for the speed profile: the largest admissible stop is mu - L/2 - r - sd Q^{-1}(b/p).
    # The MPC's footprint support is smoothed from above by eps = 0.05 (|a| -> sqrt(a² +
    # eps²)), which costs at most (W/2) eps = 0.05 m here.
    mu, sd, p = 40.0, 1.0, 0.8
    plan = plan_mpc(static_object(mu, sd, presence=p), START, reference(), budget)
    exact = mu - FOOT.length / 2 - RADIUS - sd * stats.norm.isf(budget / p)
    x_final = plan.trajectory.poses[-1, 0]
    assert plan.status == "ok" and plan.info["source"] == "mpc"
    assert x_final == pytest.approx(exact, rel=0.01)
    assert exact - 0.1 <= x_final <= exact + 1e-4
    assert abs(plan.trajectory.poses[-1, 1]) < 0.05  # stays in lane
    assert plan.info["states"][3, -1] == pytest.approx(0.0, abs=0.05)  # stopped
    check_plan(plan)
    # The claim is a bound for the planned poses: at least the straight-ahead tail at the
    # final position, and close to it (the chosen halfspace direction and small heading
    # deviations can only add).
    straight_ahead = p * stats.norm.sf((mu - 2.5 - x_final) / sd)
    assert straight_ahead * (1 - 1e-6) <= plan.risk.total <= 1.1 * straight_ahead


def test_realized_collision_rate_within_budget_monte_carlo():
    perc, und = street()
    rng = np.random.default_rng(7)
    n = 20_000
    for turn, budgets in ((0.0, (0.01, 0.05, 0.2)), (0.04, (0.05,))):
        for budget in budgets:
            plan = plan_mpc(perc, START, reference(turn), budget)
            assert plan.status == "ok", plan.info.get("fallback_reason")
            assert plan.info["source"] == "mpc", plan.info.get("mpc_failure")
            check_plan(plan)
            hits = sampled_collisions(perc, plan.trajectory, n, rng, und)
            k = int(hits.sum())
            lower = clopper_pearson_lower(k, n)
            assert lower <= budget, (turn, budget, k / n)
            assert lower <= plan.risk.total, (turn, budget, plan.risk.total, k / n)
            if turn == 0.0:
                assert k / n >= 0.4 * plan.risk.total  # not vacuous on the straight road


def test_larger_budget_never_less_progress_on_a_static_object():
    perc = static_object(mu=40.0, sd=1.5, presence=0.6)
    progress = [plan_mpc(perc, START, reference(), b).trajectory.progress
                for b in (1e-6, 1e-3, 0.01, 0.05, 0.2, 0.5)]
    assert np.all(np.diff(progress) >= -1e-3), progress


def test_tiny_budget_stops_short_of_the_object():
    perc = static_object(mu=40.0, sd=1.0, presence=0.9)
    plan = plan_mpc(perc, START, reference(), 1e-9)
    assert plan.status == "ok" and plan.risk.total <= 1e-9
    front = plan.trajectory.poses[:, 0] + FOOT.length / 2 + RADIUS
    assert np.all(40.0 - front >= 5.5)  # Q^{-1}(1e-9 / 0.9) = 6.0 sd of 1 m


def test_no_objects_reaches_the_speed_limit():
    perc = Perception([[] for _ in range(21)], dt=0.5)
    settings = MPCSettings(limits=MPCLimits(speed=8.0))
    plan = plan_mpc(perc, [0.0, 0.0, 0.0, 0.0], reference(), 0.01, settings=settings)
    v = plan.info["states"][3]
    assert plan.status == "ok"
    assert v.max() <= 8.0 + 1e-6
    assert v[-1] == pytest.approx(8.0, abs=0.05)
    assert np.all(np.diff(v) <= 2.5 * 0.5 + 1e-6)  # acceleration limit
    assert plan.risk.total == 0.0


def test_follows_a_curved_reference_within_the_lateral_limit():
    perc = Perception([[] for _ in range(21)], dt=0.5)
    ref = reference(turn=0.1)  # radius 50 m
    plan = plan_mpc(perc, START, ref, 0.05)
    xy = plan.trajectory.poses[:, :2]
    dist = np.abs(np.hypot(xy[:, 0], xy[:, 1] - 50.0) - 50.0)
    assert dist.max() <= 0.2
    u = plan.info["controls"]
    assert np.all(np.abs(u[1]) <= 0.5 + 1e-9)


def test_passes_a_pedestrian_beside_the_lane_without_stopping():
    per_t = [[Detection([30.0, 3.0], np.diag([0.1, 0.04]), 0.95, t=t, track_id=0)]
             for t in range(21)]
    perc = Perception(per_t, dt=0.5, footprint_radius=RADIUS)
    plan = plan_mpc(perc, START, reference(), 0.01)
    assert plan.status == "ok"
    assert plan.trajectory.progress > 90.0
    assert plan.risk.total <= 0.01


def test_warm_start_in_closed_loop():
    # Receding horizon on a static object: each call starts from the previous plan's second
    # state and is warm-started from it; the plans stay consistent and within budget.
    perc = static_object(mu=40.0, sd=1.0, presence=0.8)
    state, plan = START.copy(), None
    finals = []
    for _ in range(4):
        plan = plan_mpc(perc, state, reference(n_steps=40), 0.05, warm_start=plan)
        assert plan.status == "ok"
        check_plan(plan)
        finals.append(plan.trajectory.poses[-1, 0])
        state = plan.info["states"][:, 1]
    assert plan.info["warm_started"]
    np.testing.assert_allclose(finals, finals[0], atol=0.05)  # same stopping point


def test_terminal_braking_keeps_a_stop_before_the_object_beyond_the_horizon():
    # Four steps only: the object (certain position, 30 m ahead) is out of reach within the
    # horizon, but the final state must still be able to stop before it.
    per_t = [[Detection([30.0, 0.0], np.diag([1e-4, 1e-4]), 1.0, t=t, track_id=0)]
             for t in range(5)]
    perc = Perception(per_t, dt=0.5, footprint_radius=RADIUS)
    plan = plan_mpc(perc, START, reference(n_steps=4), 0.01)
    x, v = plan.trajectory.poses[-1, 0], plan.info["states"][3, -1]
    assert plan.status == "ok"
    assert x + v**2 / (2 * 6.0) + FOOT.length / 2 + RADIUS <= 30.0 + 1e-3
    free = plan_mpc(perc, START, reference(n_steps=4), 0.01,
                    settings=MPCSettings(terminal_braking=False))
    x_free, v_free = free.trajectory.poses[-1, 0], free.info["states"][3, -1]
    assert x_free + v_free**2 / (2 * 6.0) + FOOT.length / 2 + RADIUS > 30.0 + 0.1


def test_infeasible_budget_gives_a_braking_fallback():
    per_t = [[Detection([4.0, 0.0], np.diag([0.04, 0.04]), 1.0, t=t, track_id=0)]
             for t in range(21)]
    plan = plan_mpc(Perception(per_t, dt=0.5), START, reference(), 0.01)
    assert plan.status == "fallback"
    assert plan.trajectory.braking
    x = plan.trajectory.poses[:, 0]
    np.testing.assert_allclose(x[:3], [0.0, 4.25, 7.0])  # 6 m/s² from 10 m/s
    assert plan.risk.total > 0.01
    check_plan(plan)


def test_solver_exception_gives_a_fallback(monkeypatch):
    real = mpc_module.mpc_program

    def raising(**kwargs):
        raise RuntimeError("injected ipopt failure")

    def patched(*args, **kwargs):
        prog = copy.copy(real(*args, **kwargs))
        prog.cold = prog.warm = raising
        return prog

    monkeypatch.setattr(mpc_module, "mpc_program", patched)
    # The convex speed profile along the reference (the cold start's guide) meets the budget
    # and is used instead, saying so.
    plan = plan_mpc(static_object(), START, reference(), 0.05)
    assert plan.status == "ok"
    assert plan.info["source"] == "speed profile"
    assert "injected" in plan.info["mpc_failure"]
    assert plan.risk.total <= 0.05
    # With that failing too, the braking fallback.
    import calperun_plan.speed_program as speed_program_module

    def broken(self, values, tol, max_iter):
        raise cp.error.SolverError("injected clarabel failure")

    monkeypatch.setattr(speed_program_module.SpeedProgram, "solve", broken)
    plan = plan_mpc(static_object(), START, reference(), 0.05)
    assert plan.status == "fallback" and plan.trajectory.braking
    assert "injected" in plan.info["solver_status"]
    check_plan(plan)


def test_iteration_limit_gives_a_fallback_not_an_exception(monkeypatch):
    # ipopt stops after one iteration (far from converged), and the speed-profile guide is
    # made to fail too: the plan must be the braking fallback, saying why, not an exception
    # and not an unverified solution.
    import calperun_plan.speed_program as speed_program_module

    def no_guide(self, values, tol, max_iter):
        raise cp.error.SolverError("injected clarabel failure")

    monkeypatch.setattr(speed_program_module.SpeedProgram, "solve", no_guide)
    settings = MPCSettings(solver=SolverOptions(max_iter=1))
    plan = plan_mpc(static_object(), START, reference(), 0.05, settings=settings)
    assert plan.status == "fallback" and plan.trajectory.braking
    assert plan.info["solver_status"] == "Maximum_Iterations_Exceeded"
    assert "fallback_reason" in plan.info
    x = plan.trajectory.poses[:, 0]
    np.testing.assert_allclose(x[:3], [0.0, 4.25, 7.0])  # 6 m/s² from 10 m/s
    check_plan(plan)


def simulate_bicycle(state, controls, dt, wheelbase=2.8):
    """The documented kinematic bicycle (reference point at the centre, l_r = L / 2), two RK4
    sub-steps per step: the states the controls drive from ``state``."""
    lr = wheelbase / 2

    def f(x, u):
        beta = np.arctan(lr / wheelbase * np.tan(u[1]))
        return np.array([x[3] * np.cos(x[2] + beta), x[3] * np.sin(x[2] + beta),
                         x[3] / lr * np.sin(beta), u[0]])

    xs = [np.asarray(state, dtype=float)]
    for u in controls.T:
        x = xs[-1]
        for _ in range(2):
            h = dt / 2
            k1 = f(x, u)
            k2 = f(x + h / 2 * k1, u)
            k3 = f(x + h / 2 * k2, u)
            k4 = f(x + h * k3, u)
            x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        xs.append(x)
    return np.array(xs).T


def test_above_the_speed_limit_starts_from_the_state_and_brakes_at_the_limit():
    # 14 m/s with a 10 m/s limit on an empty road: the plan starts from the state, brakes at
    # 6 m/s² until under the limit, and its states are what its controls drive.
    perc = Perception([[] for _ in range(21)], dt=0.5)
    state = np.array([0.0, 0.0, 0.0, 14.0])
    plan = plan_mpc(perc, state, reference(), 0.05)
    X, U = plan.info["states"], plan.info["controls"]
    assert plan.status == "ok" and plan.info["source"] == "mpc"
    np.testing.assert_allclose(X[:, 0], state, atol=1e-6)
    np.testing.assert_allclose(X[3, 1], 11.0, atol=1e-3)
    assert np.all(X[3] <= np.maximum(10.0, 14.0 - 6.0 * 0.5 * np.arange(21)) + 1e-6)
    assert np.all(U[0] >= -6.0 - 1e-9)
    np.testing.assert_allclose(simulate_bicycle(state, U, 0.5), X, atol=1e-4)


@pytest.fixture
def failing_ipopt(monkeypatch):
    real = mpc_module.mpc_program

    def raising(**kwargs):
        raise RuntimeError("injected ipopt failure")

    def patched(*args, **kwargs):
        prog = copy.copy(real(*args, **kwargs))
        prog.cold = prog.warm = raising
        return prog

    monkeypatch.setattr(mpc_module, "mpc_program", patched)


def test_guide_plan_starts_from_the_state_or_the_fallback_says_why(failing_ipopt):
    perc = Perception([[] for _ in range(21)], dt=0.5)
    # Above the limit: the guide brakes from the state's speed (not from the limit).
    fast = plan_mpc(perc, [0.0, 0.0, 0.0, 14.0], reference(), 0.05)
    assert fast.status == "ok" and fast.info["source"] == "speed profile"
    assert fast.info["speeds"][0] == pytest.approx(14.0 - 6.0 * 0.25, abs=1e-4)
    # A small heading error: the guide is the reference turned onto the state.
    state = np.array([0.0, 0.0, 0.01, 10.0])
    plan = plan_mpc(perc, state, reference(), 0.05)
    assert plan.status == "ok" and plan.info["source"] == "speed profile"
    np.testing.assert_allclose(plan.trajectory.poses[0], state[:3], atol=1e-9)
    # Far from the reference's heading: no plan that follows the path starts here; brake.
    state = np.array([0.0, 0.0, 0.6, 10.0])
    plan = plan_mpc(perc, state, reference(), 0.05)
    assert plan.status == "fallback" and plan.trajectory.braking
    assert "guide is not feasible from the state" in plan.info["fallback_reason"]
    assert "injected" in plan.info["fallback_reason"]
    np.testing.assert_allclose(plan.trajectory.poses[0], state[:3])
    d = plan.trajectory.poses[-1, :2]
    assert np.arctan2(d[1], d[0]) == pytest.approx(0.6)  # straight along its own heading


def test_bad_warm_starts_and_solver_options_name_the_argument():
    perc = static_object()
    plan = plan_mpc(perc, START, reference(), 0.05)
    state = plan.info["states"][:, 1]
    info = dict(plan.info)
    info["warm_start"] = dict(info["warm_start"], X=info["warm_start"]["X"][:, :5])
    broken = type(plan)(plan.trajectory, plan.risk, plan.status, plan.budget, info)
    with pytest.raises(ValueError, match="warm_start"):
        plan_mpc(perc, state, reference(), 0.05, warm_start=broken)
    with pytest.raises(ValueError, match="warm_start"):
        plan_mpc(perc, state, reference(), 0.05, horizon=10, warm_start=plan)
    # ipopt of this build has no HSL solvers: refused at the first solve, named.
    with pytest.raises(ValueError, match="solver.linear_solver"):
        plan_mpc(perc, START, reference(), 0.05,
                 settings=MPCSettings(solver=SolverOptions(linear_solver="ma27")))


def test_bad_arguments():
    perc = static_object()
    with pytest.raises(ValueError, match="risk_budget"):
        plan_mpc(perc, START, reference(), 1.0)
    with pytest.raises(ValueError, match="state"):
        plan_mpc(perc, [0.0, np.nan, 0.0, 1.0], reference(), 0.1)
    with pytest.raises(ValueError, match="state"):
        plan_mpc(perc, [0.0, 0.0, 1.0], reference(), 0.1)
    with pytest.raises(TypeError, match="state"):
        plan_mpc(perc, "north", reference(), 0.1)
    with pytest.raises(ValueError, match="speed"):
        plan_mpc(perc, [0.0, 0.0, 0.0, -1.0], reference(), 0.1)
    with pytest.raises(TypeError, match="reference"):
        plan_mpc(perc, START, reference().poses, 0.1)
    with pytest.raises(ValueError, match="dt"):
        plan_mpc(perc, START, reference(), 0.1, dt=0.25)
    with pytest.raises(ValueError, match="horizon"):
        plan_mpc(perc, START, reference(), 0.1, horizon=-2)
    with pytest.raises(TypeError, match="warm_start"):
        plan_mpc(perc, START, reference(), 0.1, warm_start={"X": 1})
    with pytest.raises(ValueError, match="limits.steering"):
        MPCLimits(steering=0.0)
    with pytest.raises(ValueError, match="weights.slack"):
        MPCWeights(slack=-1.0)
    with pytest.raises(ValueError, match="settings.undetected"):
        MPCSettings(undetected="never")
    with pytest.raises(TypeError, match="solver.max_iter"):
        SolverOptions(max_iter=1.5)
    with pytest.raises(ValueError, match="solver.linear_solver"):
        SolverOptions(linear_solver="gauss")
    with pytest.raises(ValueError, match="solver.print_level"):
        SolverOptions(print_level=13)
    with pytest.raises(ValueError, match="state speed"):
        plan_mpc(perc, [0.0, 0.0, 0.0, 1e5], reference(), 0.1)


def test_registry_entry_follows_the_straightest_candidate():
    from calperun_plan.plan import get_planner
    from calperun_plan.select import paper_candidates

    cs = paper_candidates()
    perc = static_object(mu=16.0, n_timesteps=5)
    plan = get_planner("mpc")(perc, 0.05, candidates=cs, bound="union")
    assert plan.status == "ok" and plan.trajectory.n_steps == cs.n_steps
    assert np.all(np.abs(plan.trajectory.poses[:, 1]) < 0.05)
    assert plan.risk.total <= 0.05
    with pytest.raises(ValueError, match="does not take"):
        get_planner("mpc")(perc, 0.05, candidates=cs, objective="progress")
    with pytest.raises(ValueError, match="bound must be one of"):
        get_planner("mpc")(perc, 0.05, candidates=cs, bound="max")


def test_guarantee_plans_under_the_internal_budget_and_brakes_when_uncertified():
    from tests.calperun_plan.test_speed import made_guarantee

    perc = static_object(mu=40.0, presence=0.8)
    state = (0.0, 0.0, 0.0, 10.0)
    g = made_guarantee()
    plan = plan_mpc(perc, state, reference(), 0.01, guarantee=g)
    inner = plan_mpc(perc, state, reference(), 0.004)
    assert plan.budget == 0.01 and plan.info["internal_budget"] == 0.004
    assert plan.status == inner.status == "ok"
    np.testing.assert_allclose(plan.trajectory.poses, inner.trajectory.poses, atol=1e-6)
    assert plan.risk.total <= 0.004 * (1 + 1e-9)
    brake = plan_mpc(perc, state, reference(), 0.1, guarantee=g)
    assert brake.status == "fallback" and brake.trajectory.braking
    assert "do not certify" in brake.info["guarantee"]
    with pytest.raises(ValueError, match="planner"):
        plan_mpc(perc, state, reference(), 0.01, guarantee=made_guarantee(planner="speed"))


def oblique_object(mean=(40.0, 1.0), angle=1.0, sds=(1.5, 0.2), presence=0.8):
    """A standing pedestrian just off the lane whose location covariance is elongated at
    ``angle`` to the road: its tightest halfspace is oblique, off the layer's own grid of
    directions (every 15° from the heading) and off the directions to the ego's poses."""
    c, s = np.cos(angle), np.sin(angle)
    rot = np.array([[c, -s], [s, c]])
    cov = rot @ np.diag(np.square(sds)) @ rot.T
    per_t = [[Detection(list(mean), cov, presence, t=t, track_id=0)] for t in range(21)]
    return Perception(per_t, dt=0.5, footprint_radius=RADIUS), np.asarray(mean), cov, presence


def own_halfspace_bound(pairs, poses, mean, cov, presence, start):
    """The risk the program's own halfspaces bound for ``poses``, computed here from the
    closed form: per event, the standardised gap ``min_j (d'(m - p_j) - supp(d, theta_j) -
    r) / sqrt(d' cov d)`` over the step's two poses with the exact rectangle support and d
    from the ego towards the object (the NLP's direction for a constrained step, the
    direction from the start for a clear one); events along one direction of one object
    with one covariance are nested (the smallest gap counts), different directions add."""
    gaps: dict = {}
    for p in pairs:
        k = p.obj.step
        d = -p.direction if p.mode == "constrained" else mean - start[:2]
        d = d / np.hypot(*d)
        sig = np.sqrt(d @ cov @ d)
        gap = np.inf
        for j in (k - 1, k):
            th = poses[j, 2]
            supp = (FOOT.length / 2 * abs(d @ [np.cos(th), np.sin(th)])
                    + FOOT.width / 2 * abs(d @ [-np.sin(th), np.cos(th)]))
            gap = min(gap, (d @ (mean - poses[j, :2]) - supp - RADIUS) / sig)
        key = tuple(np.round(d, 9))
        gaps[key] = min(gaps.get(key, np.inf), gap)
    return sum(presence * stats.norm.sf(g) for g in gaps.values())


def test_claim_holds_the_programs_own_oblique_halfspace():
    # The NLP's halfspace directions are passed to the exact re-check from the ego towards
    # the object (the layer's convention), so they are candidates there: the plan's claim is
    # at most what the program's constraints held (its allocated risk), and within budget at
    # the first pass. With the directions reversed they were never usable, and the re-check
    # of the first solution found 0.0114 > 0.01 with the layer's own candidates only.
    perc, mean, cov, p = oblique_object()
    plan = plan_mpc(perc, START, reference(), 0.01)
    assert plan.status == "ok" and plan.info["source"] == "mpc"
    check_plan(plan)
    allocated = plan.risk.allocation["allocated"]
    assert plan.risk.total <= allocated * (1 + 1e-6), (plan.risk.total, allocated)
    assert plan.info["passes"] == 1
    # The claim bounds the realized collision rate in worlds sampled from the perception's
    # own model (3 standard errors).
    n = 20_000
    hits = sampled_collisions(perc, plan.trajectory, n, np.random.default_rng(11))
    rate = hits.mean()
    assert rate <= plan.risk.total + 3 * np.sqrt(max(rate * (1 - rate), 1e-6) / n)


def test_claimed_equals_the_own_halfspace_bound_for_the_same_poses():
    # For the same poses and halfspace directions, the claim equals the closed-form bound of
    # the program's own halfspaces (here the tightest candidate; up to the small margin the
    # layer adds for the footprint's rotation within a step), and is well below the claim
    # with the directions reversed, which is the layer's own candidates' claim.
    from calperun_plan.mpc_frame import MPCFrame

    perc, mean, cov, p = oblique_object()
    poses = plan_mpc(perc, START, reference(), 0.01).trajectory.poses
    problem = MPCFrame(perc, START, reference(), 20, 0.5, 0.01, MPCSettings())
    pairs = problem.pairs(poses)
    assert {q.mode for q in pairs} == {"clear", "constrained"}
    claim = mpc_module._claimed(problem, pairs, poses).total
    own = own_halfspace_bound(pairs, poses, mean, cov, p, START)
    assert claim == pytest.approx(own, rel=5e-3)
    assert claim >= own * (1 - 1e-9)  # the layer's swept area contains the two footprints'
    reversed_dirs = [q.direction if q.mode == "constrained" else q.obj.mean - START[:2]
                     for q in pairs]
    reversed_claim = problem.layer.risk(poses, directions=reversed_dirs).total
    layer_only = problem.layer.risk(poses).total
    assert reversed_claim == pytest.approx(layer_only, rel=1e-12)
    assert claim <= 0.8 * reversed_claim, (claim, reversed_claim)
    # Monte Carlo on the same poses: the claim is a bound of the realized rate.
    n = 20_000
    traj = Trajectory(poses, 0.5)
    hits = sampled_collisions(perc, traj, n, np.random.default_rng(12))
    rate = hits.mean()
    assert rate <= claim + 3 * np.sqrt(max(rate * (1 - rate), 1e-6) / n)


def test_claim_is_never_above_the_layers_own_candidates_claim():
    # A pedestrian crossing towards the lane: taking each step's best direction among all
    # candidates, the NLP's per-step directions included, splits steps that shared one nested
    # event (0.0078 against 0.0063 without the NLP's directions, for the same poses). The
    # layer tries that option over its own candidates too, so the claim with the program's
    # directions is at most the one without them, and at most the program's own halfspaces'
    # bound.
    from calperun_plan.mpc_frame import MPCFrame

    mean0, cov, p = np.array([30.0, -4.0]), np.diag([1.0, 0.09]), 0.9
    per_t = [[Detection(mean0 + np.array([-0.5, 0.3]) * t, cov, p, t=t, track_id=0)]
             for t in range(21)]
    perc = Perception(per_t, dt=0.5, footprint_radius=RADIUS)
    poses = plan_mpc(perc, START, reference(), 0.05).trajectory.poses
    problem = MPCFrame(perc, START, reference(), 20, 0.5, 0.05, MPCSettings())
    pairs = problem.pairs(poses)
    claim = mpc_module._claimed(problem, pairs, poses)
    given = [-q.direction if q.mode == "constrained" else q.obj.mean - START[:2]
             for q in pairs]
    with_given = problem.layer.risk(poses, directions=given).total
    clear_only = [None if q.mode == "constrained" else g for q, g in zip(pairs, given)]
    alone = problem.layer.risk(poses, directions=clear_only).total
    assert claim.total == pytest.approx(with_given, rel=1e-12)
    assert claim.total <= alone * (1 + 1e-12)
    # The program's own halfspaces' closed-form bound (each object-step its own event, added)
    # is at least the claim.
    own = sum(own_halfspace_bound([q], poses, q.obj.mean, cov, p, START) for q in pairs)
    assert claim.total <= own * (1 + 1e-9)
    n = 20_000
    hits = sampled_collisions(perc, Trajectory(poses, 0.5), n, np.random.default_rng(13))
    rate = hits.mean()
    assert rate <= claim.total + 3 * np.sqrt(max(rate * (1 - rate), 1e-6) / n)
