"""Convex speed profile: closed forms, Monte Carlo against the generative model, limits."""

import cvxpy as cp
import numpy as np
import pytest
import shapely
from scipy import stats
from shapely.geometry import box

import calperun_plan.speed_program as speed_program_module
from calperun_plan.plan import Plan
from calperun_plan.speed import (
    ReferencePath,
    SpeedLimits,
    SpeedSettings,
    optimize_speed,
)
from calperun_plan.trajectories import Footprint, Trajectory, constant_turn_poses
from perception import Detection, Perception
from perception.sampling import PoissonUndetected, sample_detected

RADIUS = 0.25
FOOT = Footprint()


# ---------------------------------------------------------------------------------------------
# Monte Carlo on the perception's own generative model (independent of the planners' algebra)
def sampled_collisions(perception, trajectory, n_worlds, rng, undetected=None,
                       footprint=FOOT):
    """Worlds (bool array) in which some object meets the area the footprint sweeps in a step.

    Step k's swept area (between poses k-1 and k) is checked against the objects sampled for
    timestep k (the last timestep held beyond the perception's horizon) and against the static
    undetected objects.
    """
    detected = sample_detected(perception, n_worlds, rng)
    if undetected is not None:
        u_centres, u_world = undetected.sample(n_worlds, rng)
    hit = np.zeros(n_worlds, dtype=bool)

    def check(region, centres, radii, world):
        if len(centres) == 0:
            return
        x0, y0, x1, y1 = region.bounds
        near = ((centres[:, 0] >= x0 - radii) & (centres[:, 0] <= x1 + radii)
                & (centres[:, 1] >= y0 - radii) & (centres[:, 1] <= y1 + radii))
        if near.any():
            d = shapely.distance(region, shapely.points(centres[near]))
            hit[world[near][d <= radii[near]]] = True

    for k, region in enumerate(trajectory.step_corridors(footprint), start=1):
        s = detected[min(k, perception.n_timesteps - 1)]
        world, obj = np.nonzero(s.present)
        check(region, s.centres[world, obj], s.radii[world, obj], world)
        if undetected is not None:
            check(region, u_centres, np.full(len(u_centres), undetected.radius), u_world)
    return hit


def clopper_pearson_lower(k, n, confidence=0.99):
    return 0.0 if k == 0 else stats.beta.ppf((1 - confidence) / 2, k, n - k + 1)


def straight(n_steps=20, speed=10.0, dt=0.5):
    return Trajectory(constant_turn_poses(speed, 0.0, n_steps, dt), dt)


def static_object(mu=40.0, sd=1.0, lateral_sd=0.2, presence=0.8, n_timesteps=21, y=0.0):
    per_t = [[Detection([mu, y], np.diag([sd**2, lateral_sd**2]), presence, t=t, track_id=0)]
             for t in range(n_timesteps)]
    return Perception(per_t, dt=0.5, footprint_radius=RADIUS)


def street(n_timesteps=21, intensity=5e-5, dt=0.5):
    """A static pedestrian on the lane, one crossing it (tracked, growing uncertainty), one on
    the pavement, two short-lived untracked detections of low presence, and a Poisson field of
    undetected pedestrians over the road."""
    per_t = []
    for t in range(n_timesteps):
        grow = 1 + 0.05 * t
        dets = [Detection([35.0, 0.0], np.diag([1.0, 0.09]), 0.7, t=t, track_id=0),
                Detection([22.0, -6 + 1.2 * dt * t], np.diag([0.3, 0.2]) * grow, 0.9, t=t,
                          track_id=1),
                Detection([15.0, 3.5], np.diag([0.09, 0.09]), 0.95, t=t, track_id=2)]
        if t in (3, 7):
            dets.append(Detection([12.0 + t, 0.5], np.diag([0.5, 0.5]), 0.05, t=t))
        per_t.append(dets)
    und = PoissonUndetected(box(0, -4, 90, 4), intensity, radius=RADIUS)
    return Perception(per_t, und, dt=dt, footprint_radius=RADIUS), und


def check_risk_fields(plan: Plan):
    r = plan.risk
    for v in (r.total, r.detected, r.undetected):
        assert 0.0 <= v <= 1.0
    assert np.all((r.per_step >= -1e-12) & (r.per_step <= 1.0))
    assert r.per_step.sum() == pytest.approx(r.total, abs=1e-9)
    assert r.total == pytest.approx(r.detected + r.undetected, abs=1e-12)
    a = r.allocation
    assert a["delta"].shape == (len(a["units"]), plan.trajectory.n_steps)
    assert np.all((a["delta"] >= 0) & (a["delta"] <= 1))
    assert a["delta"].sum() == pytest.approx(r.detected, abs=1e-9)
    assert a["undetected"] == pytest.approx(r.undetected)
    if plan.status == "ok":
        assert r.total <= plan.budget + 1e-9
        # The optimiser charged the piecewise-linear bound, which is above the exact tails.
        assert a["allocated"] >= r.total - 1e-7


# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("budget", [1e-4, 1e-3, 0.01, 0.05, 0.2])
def test_static_gaussian_object_closed_form_stopping_point(budget):
    # One static object straight ahead, N(mu, sd^2) along the path, presence p: the ego's
    # grown footprint reaches it when s + L/2 + r >= x, so P(collision) = p * Phi((s + L/2 + r
    # - mu) / sd) over the whole horizon (one event: the track is nested), and the largest
    # admissible stopping point is s* = mu - L/2 - r - sd * Phi^{-1}(1 - budget / p).
    mu, sd, p = 40.0, 1.0, 0.8
    plan = optimize_speed(static_object(mu, sd, presence=p), straight(), budget)
    exact = mu - FOOT.length / 2 - RADIUS - sd * stats.norm.isf(budget / p)
    s_final = plan.info["arc_positions"][-1]
    assert plan.status == "ok"
    assert s_final == pytest.approx(exact, rel=0.01)
    assert s_final <= exact + 1e-6  # never past the exact point (conservative)
    assert exact - s_final < 0.05 * sd  # and close: the tail bound loses < 0.035 sd
    assert plan.info["speeds"][-1] == pytest.approx(0.0, abs=0.05)  # stopped
    check_risk_fields(plan)
    assert plan.risk.total == pytest.approx(p * stats.norm.sf((mu - 2.5 - s_final) / sd))
    assert plan.risk.total <= budget


def test_closed_form_for_an_offset_object_with_rotated_covariance():
    # Object 0.4 m left of the centre line with correlated uncertainty: on a straight path the
    # ahead halfspace is along x, so only the x-marginal matters: sd_x = sqrt(cov_xx).
    cov = np.array([[2.0, 0.5], [0.5, 0.4]])
    per_t = [[Detection([50.0, 0.4], cov, 0.9, t=t, track_id=3)] for t in range(21)]
    perc = Perception(per_t, dt=0.5, footprint_radius=0.3)
    plan = optimize_speed(perc, straight(), 0.02)
    exact = 50.0 - 2.25 - 0.3 - np.sqrt(2.0) * stats.norm.isf(0.02 / 0.9)
    assert plan.info["arc_positions"][-1] == pytest.approx(exact, rel=0.01)


@pytest.mark.parametrize("cov", [np.diag([1.0, 0.0]), np.array([[1.0, 0.5], [0.5, 0.25]]),
                                 np.zeros((2, 2))])
def test_singular_covariances_give_the_closed_form(cov):
    # Singular covariances (no lateral spread; perfectly correlated axes; no spread at all):
    # only the x-marginal matters on a straight path, sd = sqrt(cov_xx), and a certain
    # position (sd = 0) is a hard stop at mu - L/2 - r.
    mu, p, budget = 40.0, 0.8, 0.05
    per_t = [[Detection([mu, 0.0], cov, p, t=t, track_id=0)] for t in range(21)]
    plan = optimize_speed(Perception(per_t, dt=0.5, footprint_radius=RADIUS), straight(), budget)
    sd = np.sqrt(cov[0, 0])
    exact = mu - FOOT.length / 2 - RADIUS - sd * stats.norm.isf(budget / p)
    assert plan.status == "ok"
    assert exact - 0.05 * max(sd, 0.01) - 1e-3 <= plan.info["arc_positions"][-1] <= exact + 1e-6
    assert plan.risk.total <= budget


def test_fast_solve_matches_cvxpys_own_solve():
    # The program hands clarabel the compiled problem data directly; cvxpy's own
    # Problem.solve of the same parametrised problem is the reference.
    from calperun_plan.speed import _profile
    from calperun_plan.speed_program import SpeedProgram, capacity

    perc, _ = street()
    frame = _profile(perc, straight().poses, 20, 0.5, 10.0, SpeedLimits(), SpeedSettings(),
                     0.05)
    layer = frame.layer
    groups, n_und = layer.needed
    prog = SpeedProgram(20, 0.5, capacity(groups, 4), n_und, SpeedSettings().tail)
    layer.bind(prog.chance)
    values = layer.static_values()
    values.update(layer.majorant_values(np.zeros(len(layer.events.pairs)) + 20.0,
                                        frame.layer.reach.copy())[0])
    values.update(v0=10.0, vlim=frame.vlim, acc=2.5, dec=6.0, jerk=15.0, w_all=0.1,
                  w_acc=0.01, w_jerk=0.001)
    fast = prog.solve(values, 1e-8, 200)
    reference = prog.solve_reference(values, 1e-8, 200)
    assert fast.status == reference.status == cp.OPTIMAL
    np.testing.assert_allclose(fast.s, prog.s.value, atol=1e-5)
    np.testing.assert_allclose(fast.y, prog.y.value, atol=1e-4)
    assert fast.objective == pytest.approx(reference.value, rel=1e-7, abs=1e-7)


def test_above_the_speed_limit_brakes_at_the_limit_until_under_it():
    # 16 m/s with a 10 m/s limit: the only profiles from this state brake at 6 m/s² until
    # under the limit; step k's mean speed is then 16 - 6 (k - 1/2) dt.
    perc = Perception([[] for _ in range(21)], dt=0.5)
    plan = optimize_speed(perc, straight(), 0.05, initial_speed=16.0)
    assert plan.status == "ok"
    v, a = plan.info["speeds"], plan.info["accelerations"]
    np.testing.assert_allclose(v[:2], [16 - 6 * 0.25, 16 - 6 * 0.75], atol=1e-4)
    assert np.all(a >= -6.0 - 1e-6)
    assert np.all(v[3:] <= 10.0 + 1e-6)
    assert v[-1] == pytest.approx(10.0, abs=1e-3)
    with pytest.raises(ValueError, match="initial_speed"):
        optimize_speed(perc, straight(), 0.05, initial_speed=1e5)  # refused, not hours


def test_low_presence_object_is_ignored_through_the_allocation():
    # Presence 0.01 under a budget of 0.05: charging its whole presence is cheaper than any
    # tightening, so the ego drives through at the speed limit and claims 0.01.
    plan = optimize_speed(static_object(mu=30.0, presence=0.01), straight(), 0.05)
    assert plan.status == "ok"
    np.testing.assert_allclose(plan.info["speeds"], 10.0, atol=1e-4)
    assert plan.risk.total == pytest.approx(0.01)
    assert set(plan.risk.allocation["modes"].ravel()) == {"ignored"}
    # With a budget below its presence it has to be respected.
    strict = optimize_speed(static_object(mu=30.0, presence=0.01), straight(), 0.005)
    assert strict.info["arc_positions"][-1] < 30.0 - 2.5


@pytest.mark.parametrize("path_turn", [0.0, 0.04])
def test_realized_collision_rate_within_budget_monte_carlo(path_turn):
    perc, und = street()
    path = Trajectory(constant_turn_poses(10.0, path_turn, 20, 0.5), 0.5)
    rng = np.random.default_rng(42)
    n = 20_000
    progress = []
    for budget in (0.01, 0.05, 0.2):
        plan = optimize_speed(perc, path, budget)
        assert plan.status == "ok"
        check_risk_fields(plan)
        hits = sampled_collisions(perc, plan.trajectory, n, rng, und)
        k = int(hits.sum())
        lower = clopper_pearson_lower(k, n)
        assert lower <= budget, (budget, k / n)
        assert lower <= plan.risk.total, (plan.risk.total, k / n)
        progress.append(plan.info["arc_positions"][-1])
        if path_turn == 0.0:
            # On the straight road the bound is tight: realized close to claimed.
            assert k / n >= 0.8 * plan.risk.total
    assert np.all(np.diff(progress) >= -1e-3)


def test_larger_budget_never_less_progress():
    perc, _ = street()
    budgets = [1e-6, 1e-4, 1e-3, 0.003, 0.01, 0.03, 0.1, 0.3, 0.6]
    progress = [optimize_speed(perc, straight(), b).info["arc_positions"][-1] for b in budgets]
    assert np.all(np.diff(progress) >= -1e-3), progress
    assert progress[-1] > progress[0] + 1.0


def test_tiny_budget_stops_short_of_every_uncertain_object():
    perc, _ = street(intensity=0.0)
    budget = 1e-9
    plan = optimize_speed(perc, straight(), budget)
    assert plan.status == "ok" and plan.risk.total <= budget
    front = plan.info["arc_positions"] + FOOT.length / 2 + RADIUS
    # Every object on the lane at a step (|y| within the half width) is at least 5.5 sd
    # (Phi^{-1}(1 - 1e-9) = 6.0) beyond the front at that step.
    for k in range(1, 21):
        for d in perc.objects(k):
            sd = np.sqrt(d.cov[0, 0])
            if abs(d.mean[1]) < FOOT.width / 2 + RADIUS and d.mean[0] > 0:
                assert d.mean[0] - front[k - 1] >= 5.5 * sd


def test_no_objects_reaches_the_speed_limit():
    perc = Perception([[] for _ in range(21)], dt=0.5)
    limits = SpeedLimits(speed=12.0, acceleration=2.0)
    plan = optimize_speed(perc, straight(), 0.01, limits=limits, initial_speed=0.0)
    v = plan.info["speeds"]
    assert plan.status == "ok"
    assert v[-1] == pytest.approx(12.0, abs=1e-4)
    # Fastest possible from standing: step means v_k = min(12, 2 (k - 1/2) 0.5), i.e. constant
    # acceleration at the limit until the speed limit.
    best = np.cumsum(np.minimum(12.0, 1.0 * (np.arange(1, 21) - 0.5)) * 0.5)[-1]
    assert plan.info["arc_positions"][-1] == pytest.approx(best, rel=0.005)
    assert np.all(v <= 12.0 + 1e-6)
    assert np.all(np.abs(plan.info["accelerations"]) <= 2.0 + 1e-5)
    assert plan.risk.total == 0.0


def test_lateral_acceleration_caps_speed_on_a_curve():
    perc = Perception([[] for _ in range(21)], dt=0.5)
    path = Trajectory(constant_turn_poses(10.0, 0.2, 20, 0.5), 0.5)  # kappa = 0.04 / m
    plan = optimize_speed(perc, path, 0.05, limits=SpeedLimits(lateral_acceleration=2.0),
                          initial_speed=5.0)
    assert plan.status == "ok"
    vmax = np.sqrt(2.0 / 0.04)
    assert np.all(plan.info["speeds"] <= vmax + 1e-5)
    assert plan.info["speeds"][-1] == pytest.approx(vmax, abs=1e-3)
    # The poses lie on the path's arc (radius 25 m around (0, 25)).
    xy = plan.trajectory.poses[:, :2]
    np.testing.assert_allclose(np.hypot(xy[:, 0], xy[:, 1] - 25.0), 25.0, atol=2e-3)


def test_per_step_undetected_mode_is_valid_and_more_conservative():
    # "per_step" charges every step's corridor against its timestep's undetected mass (a
    # Boole bound for time-varying mass); for a static field that is about N times the static
    # charge, so the budget is larger here.
    perc, und = street(intensity=2e-5)
    static = optimize_speed(perc, straight(), 0.2)
    per_step = optimize_speed(perc, straight(), 0.2,
                              settings=SpeedSettings(undetected="per_step"))
    assert per_step.status == "ok" and per_step.risk.total <= 0.2
    assert per_step.risk.undetected >= static.risk.undetected
    assert per_step.info["arc_positions"][-1] <= static.info["arc_positions"][-1] + 1e-3
    n = 20_000
    hits = sampled_collisions(perc, per_step.trajectory, n, np.random.default_rng(1), und)
    assert clopper_pearson_lower(int(hits.sum()), n) <= per_step.risk.total


def test_undetected_risk_is_charged_for_the_corridor_actually_swept():
    # Only undetected objects: the ego can go as far as the corridor's p_uo allows. A Poisson
    # field of intensity lam over the lane gives p_uo(S) = 1 - exp(-lam * area), area growing
    # by (W + 2 r) per metre: the stopping point solves p_uo(S) = budget.
    lam = 5e-4
    und = PoissonUndetected(box(-10, -10, 200, 10), lam, radius=RADIUS)
    perc = Perception([[] for _ in range(21)], und, dt=0.5)
    budget = 0.05
    plan = optimize_speed(perc, straight(), budget)
    assert plan.status == "ok"
    assert plan.risk.undetected <= budget
    s = plan.info["arc_positions"][-1]
    assert s < 90  # well short of where it would get unconstrained (100 m)
    # Area of the grown corridor to s: rectangle (s + L + 2r) x (W + 2r) minus the rounded
    # corners' deficit; the plan's claimed p_uo matches it.
    w, length = FOOT.width + 2 * RADIUS, s + FOOT.length + 2 * RADIUS
    area = w * length - (4 - np.pi) * RADIUS**2
    assert plan.risk.undetected == pytest.approx(-np.expm1(-lam * area), rel=0.01)
    # The optimum solves p_uo(S) = budget; the risk between stopping points (here every
    # 100 m / 59 = 1.7 m) is bounded by the next one's, which costs up to two spacings.
    s_exact = -np.log1p(-budget) / lam / w - FOOT.length - 2 * RADIUS
    assert s_exact - 2 * 1.7 <= s <= s_exact + 1e-6
    fine = optimize_speed(perc, straight(), budget,
                          settings=SpeedSettings(undetected_spacing=0.25, undetected_points=400))
    assert s_exact - 2 * 0.25 <= fine.info["arc_positions"][-1] <= s_exact + 1e-6


def test_terminal_braking_keeps_a_stop_before_the_object_beyond_the_horizon():
    per_t = [[Detection([30.0, 0.0], np.diag([1e-4, 1e-4]), 1.0, t=t, track_id=0)]
             for t in range(5)]
    perc = Perception(per_t, dt=0.5, footprint_radius=RADIUS)
    plan = optimize_speed(perc, straight(4), 0.01)
    s, v = plan.info["arc_positions"][-1], plan.info["speeds"][-1]
    assert plan.status == "ok"
    assert s + v**2 / (2 * 6.0) + FOOT.length / 2 + RADIUS <= 30.0 + 1e-4
    free = optimize_speed(perc, straight(4), 0.01,
                          settings=SpeedSettings(terminal_braking=False))
    s_free, v_free = free.info["arc_positions"][-1], free.info["speeds"][-1]
    assert s_free + v_free**2 / (2 * 6.0) + FOOT.length / 2 + RADIUS > 30.0 + 0.1


def test_held_predictions_are_reported():
    plan = optimize_speed(static_object(n_timesteps=5), straight(), 0.05, horizon=20)
    assert plan.info["held_steps"] == list(range(5, 21))
    assert plan.trajectory.n_steps == 20


def test_object_under_the_nose_gives_a_braking_fallback():
    per_t = [[Detection([3.5, 0.0], np.diag([0.04, 0.04]), 1.0, t=t, track_id=0)]
             for t in range(21)]
    perc = Perception(per_t, dt=0.5)
    plan = optimize_speed(perc, straight(), 0.01)
    assert plan.status == "fallback"
    assert plan.trajectory.braking
    # Braking at 6 m/s² from 10 m/s: s(t) = 10 t - 3 t², stopped after 5/3 s at 8.33 m.
    t = np.minimum(0.5 * np.arange(1, 21), 10 / 6)
    np.testing.assert_allclose(plan.info["arc_positions"], 10 * t - 3 * t**2, atol=1e-9)
    assert plan.risk.total > 0.01  # the risk it carries, honestly reported
    assert "fallback_reason" in plan.info


def test_solver_failure_gives_a_fallback_not_an_exception(monkeypatch):
    def broken(self, values, tol, max_iter):
        raise cp.error.SolverError("injected failure")

    monkeypatch.setattr(speed_program_module.SpeedProgram, "solve", broken)
    plan = optimize_speed(static_object(), straight(), 0.05)
    assert plan.status == "fallback"
    assert "injected failure" in plan.info["solver_status"]
    check_risk_fields(plan)


@pytest.mark.parametrize("bad", [0.0, 1.0, -0.2, np.nan, np.inf, "0.1", None])
def test_bad_budget(bad):
    with pytest.raises(ValueError, match="risk_budget"):
        optimize_speed(static_object(), straight(), bad)


def test_bad_arguments():
    perc = static_object()
    with pytest.raises(ValueError, match="dt"):
        optimize_speed(perc, straight(), 0.1, dt=0.1)
    with pytest.raises(ValueError, match="horizon"):
        optimize_speed(perc, straight(), 0.1, horizon=0)
    with pytest.raises(TypeError, match="horizon"):
        optimize_speed(perc, straight(), 0.1, horizon=2.5)
    with pytest.raises(TypeError, match="initial_speed"):
        optimize_speed(perc, straight(), 0.1, initial_speed="fast")
    with pytest.raises(ValueError, match="initial_speed"):
        optimize_speed(perc, straight(), 0.1, initial_speed=-1.0)
    with pytest.raises(ValueError, match="initial_speed"):
        optimize_speed(perc, straight().poses, 0.1)
    bad_path = straight().poses.copy()
    bad_path[3, 1] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        optimize_speed(perc, bad_path, 0.1, initial_speed=5.0)
    with pytest.raises(TypeError, match="path"):
        optimize_speed(perc, "north", 0.1)
    with pytest.raises(ValueError, match="limits.speed"):
        SpeedLimits(speed=0.0)
    with pytest.raises(ValueError, match="limits.jerk"):
        SpeedLimits(jerk=np.nan)
    with pytest.raises(ValueError, match="settings.undetected"):
        SpeedSettings(undetected="sometimes")
    with pytest.raises(ValueError, match="settings.max_iterations"):
        SpeedSettings(max_iterations=0)
    with pytest.raises(TypeError, match="limits"):
        optimize_speed(perc, straight(), 0.1, limits={"speed": 3})


def test_reference_path_follows_arcs_and_extends_straight():
    poses = constant_turn_poses(10.0, 0.2, 4, 0.5)  # radius 25 m
    path = ReferencePath(poses, length=40.0, spacing=0.1)
    inside = (path.s >= 0) & (path.s <= 20.0)
    np.testing.assert_allclose(np.hypot(path.xy[inside, 0], path.xy[inside, 1] - 25.0), 25.0,
                               atol=1e-9)
    # Arc length is the sampled polyline's: its chords are 7e-7 shorter than the arcs here.
    np.testing.assert_allclose(path.heading[inside], path.s[inside] / 25.0, rtol=1e-5, atol=1e-12)
    assert path.length >= 40.0
    end = path.pose([35.0])[0]
    np.testing.assert_allclose(end[2], 0.8)  # straight extension keeps the last heading
    xi, q, t, n = path.project([[0.0, 25.0 - 27.0]])  # 2 m outside the arc, at angle 0
    assert xi[0] == pytest.approx(0.0, abs=0.01)
    np.testing.assert_allclose(t[0], [1.0, 0.0], atol=0.01)
    with pytest.raises(ValueError, match="NaN"):
        ReferencePath([[0, 0, np.nan]], 10.0)


def test_registry_entry_follows_the_straightest_candidate():
    from calperun_plan.plan import get_planner, planner_names
    from calperun_plan.select import paper_candidates

    assert {"select", "speed", "mpc"} <= set(planner_names())
    cs = paper_candidates()
    perc = static_object(mu=16.0, n_timesteps=5)
    plan = get_planner("speed")(perc, 0.05, candidates=cs, bound="union")
    assert plan.trajectory.n_steps == cs.n_steps
    direct = optimize_speed(perc, cs[12], 0.05, horizon=4)  # w = 0: the straight one
    np.testing.assert_allclose(plan.trajectory.poses, direct.trajectory.poses, atol=1e-6)
    boole = get_planner("speed")(perc, 0.05, candidates=cs, bound="boole")
    assert boole.status == "ok"
    with pytest.raises(ValueError, match="does not take"):
        get_planner("speed")(perc, 0.05, candidates=cs, objective="progress")
    with pytest.raises(ValueError, match="bound must be one of"):
        get_planner("speed")(perc, 0.05, candidates=cs, bound="max")


def test_registry_path_defaults_and_the_bound_charge():
    from calperun_plan.select import paper_candidates
    from calperun_plan.speed import registry_path, undetected_for_bound

    perc = static_object(mu=16.0, n_timesteps=5)
    cs = paper_candidates()
    path, horizon = registry_path(perc, cs)
    assert path is cs[12] and horizon == cs.n_steps  # w = 0: the straight one
    given = cs[3]
    assert registry_path(perc, cs, given) == (given, cs.n_steps)
    path, horizon = registry_path(perc)
    assert horizon is None and path.dt == perc.dt and path.n_steps == 4
    np.testing.assert_allclose(path.poses[:, 0], 10.0 * perc.dt * np.arange(5))
    assert undetected_for_bound(SpeedSettings(), "boole").undetected == "per_step"
    assert undetected_for_bound(SpeedSettings(), "union").undetected == "static"
    per_step = SpeedSettings(undetected="per_step")
    assert undetected_for_bound(per_step, "union") is per_step


# ---------------------------------------------------------------------------------------------
def made_guarantee(internal=(0.004, np.nan), bound="union", planner=None):
    """A RiskGuarantee certifying budget 0.01 with internal budget ``internal[0]`` and not
    certifying 0.1 (built directly: what the planner does with it is under test)."""
    from calperun_plan.conformal import RiskGuarantee

    meta = {"bound": bound}
    if planner is not None:
        meta["planner"] = planner
    z = np.zeros(2, dtype=int)
    return RiskGuarantee(0.1, np.array([0.01, 0.1]), np.array(internal, dtype=float), z, z,
                         np.array([0.01, 0.5]), np.array([0, 500]), 100,
                         np.array([0.001, 0.004, 0.01]), np.array([0.001, 0.01]), meta)


def test_guarantee_plans_under_the_certified_internal_budget():
    perc = static_object(mu=40.0, presence=0.8)
    g = made_guarantee()
    plan = optimize_speed(perc, straight(), 0.01, guarantee=g)
    inner = optimize_speed(perc, straight(), 0.004)
    assert plan.status == "ok" and plan.budget == 0.01
    assert plan.info["internal_budget"] == 0.004
    assert "certified internal budget" in plan.info["guarantee"]
    np.testing.assert_allclose(plan.info["arc_positions"], inner.info["arc_positions"])
    assert plan.risk.total == pytest.approx(inner.risk.total)
    # An uncertified budget brakes, saying why.
    brake = optimize_speed(perc, straight(), 0.1, guarantee=g)
    assert brake.status == "fallback" and brake.info["internal_budget"] is None
    assert "do not certify" in brake.info["guarantee"]
    assert brake.info["fallback_reason"] == brake.info["guarantee"]
    np.testing.assert_allclose(brake.info["speeds"][0], 10.0 - 6.0 * 0.25)


def test_guarantee_of_another_bound_or_planner_or_type_is_refused():
    perc = static_object()
    with pytest.raises(ValueError, match="bound"):
        optimize_speed(perc, straight(), 0.01, guarantee=made_guarantee(bound="boole"))
    with pytest.raises(ValueError, match="planner"):
        optimize_speed(perc, straight(), 0.01, guarantee=made_guarantee(planner="select"))
    with pytest.raises(TypeError, match="guarantee"):
        optimize_speed(perc, straight(), 0.01, guarantee={"internal": 0.01})


def test_reference_path_heading_crossing_pi_is_the_same_path_as_unwrapped():
    # Driving towards -x and turning left through heading pi: logged headings wrap from
    # +3.1 to -3.1. The path must be the one of the unwrapped headings, not a loop.
    poses = constant_turn_poses(8.0, 0.05, 8, 0.5, start=(0.0, 0.0, np.pi - 0.12))
    wrapped = poses.copy()
    wrapped[:, 2] = np.angle(np.exp(1j * poses[:, 2]))
    assert np.any(wrapped[:, 2] < 0) and np.any(wrapped[:, 2] > 0)
    a, b = ReferencePath(poses, 40.0), ReferencePath(wrapped, 40.0)
    np.testing.assert_allclose(b.s, a.s, atol=1e-9)
    np.testing.assert_allclose(b.xy, a.xy, atol=1e-9)
    np.testing.assert_allclose(np.angle(np.exp(1j * (b.heading - a.heading))), 0.0, atol=1e-9)
    # ... and it passes through the logged positions, 4 m of arc apart (CTRV steps).
    np.testing.assert_allclose(b.pose(4.0 * np.arange(9))[:, :2], poses[:, :2], atol=1e-3)
