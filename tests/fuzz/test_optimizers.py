"""Property and bad-input fuzzing of the optimisers: every case is a right answer or a named error.

A plan is checked against what must hold whatever the optimiser did: it starts from the given
state, its risk fields are probabilities that add up, an ``ok`` plan meets its budget and its
claim is at least the exact collision probability of the area it sweeps (the perception's own
region occupancy query of the swept corridor, computed for a slightly smaller footprint so
that the corridor's outward rounding cannot make the check fail spuriously), and an MPC plan's
states are what its controls drive. Bad arguments must raise ``TypeError`` (wrong type) or
``ValueError`` (wrong value) naming the argument.
"""

import numpy as np
import pytest
import shapely
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from shapely.geometry import box

from calperun_plan.mpc import MPCSettings, SolverOptions, plan_mpc
from calperun_plan.plan import Plan
from calperun_plan.risk import corridor_risk
from calperun_plan.speed import SpeedLimits, SpeedSettings, optimize_speed
from calperun_plan.swept import substep_poses, swept_prefixes, swept_steps, swept_union
from calperun_plan.trajectories import Footprint, Trajectory, constant_turn_poses
from perception import Detection, Perception
from perception.sampling import PoissonUndetected
from tests.calperun_plan.test_mpc import simulate_bicycle

FOOT = Footprint()
FUZZ = settings(max_examples=12, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.too_slow])


def scene(n_steps, mu, y0, sd, lateral_sd, rho, presence, undetected):
    """One static tracked object (a possibly singular covariance) and, optionally, a field of
    undetected objects over the road."""
    c = rho * sd * lateral_sd
    cov = np.array([[sd**2, c], [c, lateral_sd**2]])
    per_t = [[Detection([mu, y0], cov, presence, t=t, track_id=0)] for t in range(n_steps + 1)]
    und = PoissonUndetected(box(-10, -4, 200, 4), 5e-5) if undetected else None
    return Perception(per_t, und, dt=0.5, footprint_radius=0.25)


scenes = st.builds(scene, st.integers(2, 8), st.floats(6.0, 70.0), st.floats(-3.0, 3.0),
                   st.floats(0.0, 1.5), st.floats(0.0, 0.6), st.floats(-1.0, 1.0),
                   st.floats(0.05, 1.0), st.booleans())


def check_claim(plan: Plan, perception, shrink: float):
    r = plan.risk
    for v in (r.total, r.detected, r.undetected):
        assert 0.0 <= v <= 1.0
    assert np.all((r.per_step >= -1e-12) & (r.per_step <= 1.0))
    assert r.per_step.sum() == pytest.approx(r.total, abs=1e-9)
    assert r.allocation["delta"].sum() == pytest.approx(r.detected, abs=1e-9)
    if plan.status == "ok":
        assert r.total <= plan.budget * (1 + 1e-9)
    # The claim bounds the probability of a collision in the swept area (static world).
    small = Footprint(FOOT.length - 2 * shrink, FOOT.width - 2 * shrink)
    exact = corridor_risk(perception, plan.trajectory, small, bound="union").total
    assert r.total >= exact - 1e-12, (r.total, exact)


# ---------------------------------------------------------------------------------------------
@FUZZ
@given(perception=scenes, budget=st.floats(1e-6, 0.5), speed=st.floats(0.0, 20.0),
       turn=st.sampled_from([0.0, 0.03, -0.08]),
       undetected=st.sampled_from(["static", "per_step"]), jerk=st.sampled_from([None, 15.0]))
def test_speed_profile_is_valid_for_any_scene(perception, budget, speed, turn, undetected, jerk):
    n = perception.n_timesteps - 1
    path = Trajectory(constant_turn_poses(10.0, turn, 3 * n, 0.5), 0.5)
    limits = SpeedLimits(jerk=jerk)
    plan = optimize_speed(perception, path, budget, limits=limits, initial_speed=speed,
                          settings=SpeedSettings(undetected=undetected))
    np.testing.assert_allclose(plan.trajectory.poses[0], path.poses[0], atol=1e-9)
    check_claim(plan, perception, shrink=0.05)
    v, a = plan.info["speeds"], plan.info["accelerations"]
    assert np.all(v >= -1e-6)
    assert np.all(a >= -limits.deceleration - 1e-5)  # never brakes harder than it can
    if plan.status == "ok":
        assert np.all(a <= limits.acceleration + 1e-5)
        bound = np.maximum(10.0, speed - 6.0 * (np.arange(1, n + 1) - 0.5) * 0.5)
        assert np.all(v <= bound + 1e-5)


@FUZZ
@given(perception=scenes, budget=st.floats(1e-6, 0.5),
       state=st.tuples(st.floats(-1.0, 1.0), st.floats(-3.0, 3.0), st.floats(-1.0, 1.0),
                       st.floats(0.0, 16.0)),
       undetected=st.sampled_from(["static", "per_step"]), passes=st.integers(1, 3),
       max_iter=st.sampled_from([1, 5, 150]), warm=st.booleans())
def test_mpc_plan_starts_from_the_state_for_any_scene(perception, budget, state, undetected,
                                                      passes, max_iter, warm):
    n = perception.n_timesteps - 1
    reference = Trajectory(constant_turn_poses(10.0, 0.0, 3 * n, 0.5), 0.5)
    config = MPCSettings(undetected=undetected, passes=passes,
                         solver=SolverOptions(max_iter=max_iter))
    state = np.array(state)
    previous = None
    if warm:  # warm-started from the plan of a frame before (whatever it was)
        previous = plan_mpc(perception, state, reference, budget, settings=config)
        if previous.status == "ok" and "states" in previous.info:
            state = previous.info["states"][:, 1].copy()
    plan = plan_mpc(perception, state, reference, budget, settings=config,
                    warm_start=previous)
    np.testing.assert_allclose(plan.trajectory.poses[0], state[:3], atol=1e-6)
    check_claim(plan, perception, shrink=0.1)
    if plan.status == "ok" and plan.info["source"] == "mpc":
        X, U = plan.info["states"], plan.info["controls"]
        np.testing.assert_allclose(X[:, 0], state, atol=1e-6)
        np.testing.assert_allclose(simulate_bicycle(state, U, 0.5), X, atol=1e-3)
        assert np.all(X[3] <= np.maximum(10.0, state[3] - 6.0 * 0.5 * np.arange(n + 1)) + 1e-5)


# ---------------------------------------------------------------------------------------------
BAD_SPEED_ARGUMENTS = [
    ({"risk_budget": 0.0}, ValueError, "risk_budget"),
    ({"risk_budget": float("nan")}, ValueError, "risk_budget"),
    ({"initial_speed": -1.0}, ValueError, "initial_speed"),
    ({"initial_speed": 1e5}, ValueError, "initial_speed"),
    ({"initial_speed": "fast"}, TypeError, "initial_speed"),
    ({"horizon": 0}, ValueError, "horizon"),
    ({"horizon": 2.5}, TypeError, "horizon"),
    ({"dt": 0.25}, ValueError, "dt"),
    ({"path": "north"}, TypeError, "path"),
    ({"path": np.zeros((4, 2))}, ValueError, "path"),
    ({"limits": {"speed": 3.0}}, TypeError, "limits"),
    ({"settings": SpeedLimits()}, TypeError, "settings"),
]


@pytest.mark.parametrize("bad, error, name", BAD_SPEED_ARGUMENTS)
def test_speed_profile_bad_arguments_are_named(bad, error, name):
    perception = scene(4, 30.0, 0.0, 1.0, 0.2, 0.0, 0.8, False)
    args = {"perception": perception, "path": Trajectory(constant_turn_poses(10, 0, 8, 0.5), 0.5),
            "risk_budget": 0.05, "initial_speed": 10.0}
    args.update(bad)
    with pytest.raises(error, match=name):
        optimize_speed(**args)


def _broken_warm_start():
    perception = scene(4, 30.0, 0.0, 1.0, 0.2, 0.0, 0.8, False)
    reference = Trajectory(constant_turn_poses(10, 0, 8, 0.5), 0.5)
    plan = plan_mpc(perception, [0.0, 0.0, 0.0, 10.0], reference, 0.05)
    info = dict(plan.info)
    info["warm_start"] = dict(info["warm_start"], U=np.zeros((2, 7)))
    return Plan(plan.trajectory, plan.risk, plan.status, plan.budget, info)


BAD_MPC_ARGUMENTS = [
    ({"risk_budget": 1.0}, ValueError, "risk_budget"),
    ({"state": [0.0, 0.0, 0.0]}, ValueError, "state"),
    ({"state": [0.0, np.inf, 0.0, 1.0]}, ValueError, "state"),
    ({"state": "here"}, TypeError, "state"),
    ({"state": [0.0, 0.0, 0.0, -2.0]}, ValueError, "state speed"),
    ({"state": [0.0, 0.0, 0.0, 1e5]}, ValueError, "state speed"),
    ({"reference": np.zeros((5, 3))}, TypeError, "reference"),
    ({"horizon": -1}, ValueError, "horizon"),
    ({"dt": 1.0}, ValueError, "dt"),
    ({"settings": SpeedSettings()}, TypeError, "settings"),
    ({"warm_start": {"X": 1}}, TypeError, "warm_start"),
    ({"warm_start": "broken"}, ValueError, "warm_start"),
    ({"settings": "ma27"}, ValueError, "solver.linear_solver"),
]


@pytest.mark.parametrize("bad, error, name", BAD_MPC_ARGUMENTS)
def test_mpc_bad_arguments_are_named(bad, error, name):
    perception = scene(4, 30.0, 0.0, 1.0, 0.2, 0.0, 0.8, False)
    args = {"perception": perception, "state": [0.0, 0.0, 0.0, 10.0],
            "reference": Trajectory(constant_turn_poses(10, 0, 8, 0.5), 0.5),
            "risk_budget": 0.05}
    args.update(bad)
    if args.get("warm_start") == "broken":
        args["warm_start"] = _broken_warm_start()
    if args.get("settings") == "ma27":  # a solver this ipopt build does not have
        args["settings"] = MPCSettings(solver=SolverOptions(linear_solver="ma27"))
    with pytest.raises(error, match=name):
        plan_mpc(**args)


# ---------------------------------------------------------------------------------------------
@settings(max_examples=15, deadline=None, derandomize=True)
@given(steps=st.lists(st.tuples(st.floats(0.0, 6.0), st.floats(-0.4, 0.4)), min_size=1,
                      max_size=6))
def test_swept_areas_contain_every_footprint_on_the_way(steps):
    # Independent reference: the footprint at 60 poses per step along the arcs.
    poses = [np.zeros(3)]
    for length, turn in steps:
        x, y, th = poses[-1]
        poses.append(np.array([x + length * np.cos(th + turn / 2),
                               y + length * np.sin(th + turn / 2), th + turn]))
    poses = np.array(poses)
    fine = substep_poses(poses, 60)  # (N, 61, 3)
    footprints = shapely.polygons(FOOT.corners(fine))
    union = swept_union(poses, FOOT)
    assert union.covers(shapely.union_all(footprints.ravel()))
    for k, area in enumerate(swept_steps(poses, FOOT)):
        assert area.covers(shapely.union_all(footprints[k]))
    prefixes = swept_prefixes(poses, FOOT)
    assert prefixes[0].equals(FOOT.polygon(poses[0]))
    for k in range(1, len(poses)):
        assert prefixes[k].covers(shapely.union_all(footprints[:k].ravel()))
    # And not much more: within a 5 cm band of the sampled sweep (the hulls of sub-step
    # footprints fill thin gaps near the corners of a footprint turning on the spot).
    assert union.area <= shapely.union_all(footprints.ravel()).buffer(0.05).area


@settings(max_examples=6, deadline=None, derandomize=True)
@given(turn=st.floats(-0.1, 0.1), where=st.lists(st.floats(0.0, 1.0), min_size=1, max_size=2))
def test_undetected_tube_bounds_the_corridor_to_any_point(turn, where):
    # The tube's value at s must bound p_uo of the area swept from the start to s, computed
    # here independently (the trajectories module's corridor of a densely sampled path).
    from calperun_plan.reference import ReferencePath
    from calperun_plan.tube import undetected_tube

    path = ReferencePath(constant_turn_poses(10.0, turn, 8, 0.5), 60.0)
    perception = Perception([[]], PoissonUndetected(box(-10, -6, 80, 6), 2e-3), dt=0.5)
    tube = undetected_tube(perception, path, 0.0, 40.0, FOOT, [0], 1.0, 30)
    for f in where:
        s = 40.0 * f
        poses = path.pose(np.linspace(0.0, s, 6))
        corridor = Trajectory(poses, 1.0).corridor(FOOT) if s > 0 else FOOT.polygon(poses[0])
        assert perception.undetected(corridor, 0) <= tube.bound(s, 0) + 1e-12


def test_bounded_cache_keeps_the_most_recently_used():
    from calperun_plan.cache import BoundedCache

    cache, built = BoundedCache(2), []

    def build(key):
        return lambda: built.append(key) or key.upper()

    assert cache.get("a", build("a")) == "A"
    assert cache.get("b", build("b")) == "B"
    assert cache.get("a", build("a")) == "A"  # a hit, and now the most recent
    cache.get("c", build("c"))  # evicts b, the least recently used
    assert "a" in cache and "c" in cache and "b" not in cache and len(cache) == 2
    assert built == ["a", "b", "c"]
    with pytest.raises(ValueError, match="maxsize"):
        BoundedCache(0)


# ---------------------------------------------------------------------------------------------
# The public constraints layer in a user's problem: the program's own risk bound covers the
# exact claim, and a verified solution meets the budget, on arbitrary scenes.
@FUZZ
@given(st.lists(st.tuples(st.floats(3.0, 30.0), st.floats(-6.0, 6.0), st.floats(0.2, 2.0),
                          st.floats(0.05, 1.0), st.floats(-1.5, 1.5)), min_size=1, max_size=4),
       st.floats(-1.0, 1.0), st.sampled_from([1e-3, 0.01, 0.1]),
       st.sampled_from(["none", "infeasible"]))
def test_constraints_layer_risk_expression_bounds_the_exact_claim(objects, lane, budget,
                                                                  ignore):
    import cvxpy as cp

    from calperun_plan.constraints import ChanceConstraints

    n, dt, v0 = 4, 0.5, 5.0
    per_t = [[Detection([x, y + vy * dt * t], np.diag([sd**2, (0.5 * sd)**2]), p, t=t,
                        track_id=i) for i, (x, y, sd, p, vy) in enumerate(objects)]
             for t in range(n + 1)]
    perc = Perception(per_t, dt=dt, footprint_radius=0.25)
    cc = ChanceConstraints(perc, budget, ignore=ignore)
    s, a = cp.Variable(n), cp.Variable(n)
    v = v0 + dt * cp.cumsum(a)
    cons = [a >= -6.0, a <= 2.5, v >= 0, s[0] == v0 * dt + 0.5 * dt**2 * a[0]]
    cons += [s[k] == s[k - 1] + dt * v[k - 1] + 0.5 * dt**2 * a[k] for k in range(1, n)]
    cons += cc.cvxpy(s, lane + 0 * s, np.zeros(n), start=(0.0, lane, 0.0),
                     guess=np.column_stack([v0 * dt * np.arange(n + 1) / 4,
                                            np.full(n + 1, lane), np.zeros(n + 1)]))
    problem = cp.Problem(cp.Maximize(s[n - 1]), cons)
    assert problem.is_dpp()
    # Objects dropped (ignore="infeasible") are charged their whole presence in the program.
    dropped = sum(objects[int(label.split()[1])][3] for label in cc.ignored)
    assert ignore == "infeasible" or dropped == 0
    problem.solve(solver=cp.CLARABEL)
    if problem.status != cp.OPTIMAL:
        # E.g. an object under the nose: no plan meets the budget, or its presence alone
        # exceeds the budget when it is dropped.
        return
    assert float(cc.risk_expression.value) >= dropped - 1e-12
    poses = np.column_stack([np.r_[0.0, s.value], np.full(n + 1, lane), np.zeros(n + 1)])
    claim = cc.risk(poses)
    assert 0.0 <= claim.total <= 1.0
    assert claim.per_step.sum() == pytest.approx(claim.total, abs=1e-9)
    # Straight motion: the swept area is the hull of the two footprints the program keeps in
    # its halfspaces, and its chords lie above the tail, so its bound covers the claim.
    assert claim.total <= float(cc.risk_expression.value) + 1e-7
    assert claim.total <= budget * (1 + 1e-6)
