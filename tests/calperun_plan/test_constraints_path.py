"""The along-path form of the chance-constraint layer in a user's own speed-profile problem."""

import cvxpy as cp
import numpy as np
import pytest
from scipy import stats
from shapely.geometry import box

from calperun_plan.constraints import ChanceConstraints
from calperun_plan.constraints_path import PathOptions
from calperun_plan.reference import ReferencePath
from calperun_plan.speed import SpeedLimits, SpeedSettings, optimize_speed
from calperun_plan.trajectories import Footprint, Trajectory, constant_turn_poses
from perception import Detection, Perception
from perception.sampling import PoissonUndetected
from tests.calperun_plan.test_speed import sampled_collisions

N, DT, V0 = 4, 0.5, 6.0
RADIUS = 0.25
FOOT = Footprint()
#: Generous upper bounds on the arc positions of the user's problem below (v <= 10 m/s).
REACH = 6.0 * np.arange(1, N + 1)


def path_poses(turn=0.0):
    return constant_turn_poses(10.0, turn, 2 * N, DT)


def static_scene(mu=14.0, sd=1.0, presence=0.8, turn=0.0, undetected=None):
    """One pedestrian standing on the path, ``mu`` metres along it."""
    p = ReferencePath(path_poses(turn), 40.0).pose(mu)[0]
    per_t = [[Detection(p[:2], np.diag([sd**2, sd**2]), presence, t=t, track_id=0)]
             for t in range(N + 1)]
    return Perception(per_t, undetected, dt=DT, footprint_radius=RADIUS)


def crossing_scene(turn=0.0):
    """A pedestrian crossing the path from the right and one standing far ahead."""
    ref = ReferencePath(path_poses(turn), 40.0)
    far, near = ref.pose(28.0)[0], ref.pose(13.0)[0]
    normal = np.array([-np.sin(near[2]), np.cos(near[2])])
    per_t = [[Detection(far[:2], np.diag([1.0, 1.0]), 0.7, t=t, track_id=0),
              Detection(near[:2] + normal * (-4.0 + 1.5 * DT * t),
                        np.diag([0.2, 0.2]) * (1 + 0.1 * t), 0.9, t=t, track_id=1)]
             for t in range(N + 1)]
    und = PoissonUndetected(box(-5, -8, 45, 8), 2e-4, radius=RADIUS)
    return Perception(per_t, und, dt=DT, footprint_radius=RADIUS), und


def user_problem(cc, path, cost="progress", braking=False):
    """A user's double integrator along ``path`` with their own cost and the layer's
    along-path chance constraints, solved by the layer's re-anchoring loop."""
    s, v, a = cp.Variable(N), cp.Variable(N + 1), cp.Variable(N)
    cons = [v[0] == V0, v[1:] == v[:-1] + DT * a, a >= -6.0, a <= 2.5, v >= 0, v <= 10.0,
            s[0] == V0 * DT + 0.5 * DT**2 * a[0]]
    cons += [s[k] == s[k - 1] + DT * v[k] + 0.5 * DT**2 * a[k] for k in range(1, N)]
    extra = {}
    if braking:
        b = cp.Variable(nonneg=True)  # stopping distance at 6 m/s² from the final speed
        cons.append(12.0 * b >= cp.square(v[N]))
        extra = {"braking": b, "braking_reach": 100.0 / 12.0}
    cons += cc.cvxpy_path(s, path, reach=REACH, **extra)
    objective = (cp.Maximize(s[N - 1]) if cost == "progress"
                 else cp.Minimize(cp.sum_squares(v[1:] - 10.0)))  # track 10 m/s
    problem = cp.Problem(objective, cons)
    solution = cc.path_constraints.solve(problem)
    return solution, problem


def built_in(perc, turn, budget):
    # The same kinematic freedom as the user's problem: no jerk limit, no braking beyond
    # the horizon.
    return optimize_speed(perc, Trajectory(path_poses(turn), DT), budget, N, initial_speed=V0,
                          limits=SpeedLimits(jerk=None),
                          settings=SpeedSettings(terminal_braking=False))


# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("cost", ["progress", "track"])
@pytest.mark.parametrize("budget", [1e-3, 0.05])
def test_straight_path_hits_the_closed_form_and_the_built_in_optimiser(budget, cost):
    # One static object N(mu, sd^2) on the path, presence p: the last pose may reach
    # s* = mu - L/2 - r - sd Q^{-1}(budget / p) (one event over the whole horizon).
    mu, sd, p = 14.0, 1.0, 0.8
    perc = static_scene(mu, sd, p)
    cc = ChanceConstraints(perc, budget)
    sol, problem = user_problem(cc, path_poses(), cost)
    assert problem.is_dpp()
    exact = mu - FOOT.length / 2 - RADIUS - sd * stats.norm.isf(budget / p)
    loss = sd * cc.tail_bound.max_tightening_loss
    assert exact - loss - 1e-6 <= sol.s[-1] <= exact + 1e-6
    claim = cc.path_constraints.risk(sol.s)
    assert claim.total == pytest.approx(p * stats.norm.sf((exact - sol.s[-1]) / sd
                                                          + stats.norm.isf(budget / p)),
                                        rel=1e-6)
    assert claim.total <= budget
    assert float(cc.risk_expression.value) >= claim.total - 1e-9
    plan = built_in(perc, 0.0, budget)
    assert plan.info["arc_positions"][-1] == pytest.approx(sol.s[-1], abs=1e-5)
    assert plan.risk.total == pytest.approx(claim.total, rel=1e-4)


@pytest.mark.parametrize("cost", ["progress", "track"])
def test_curved_path_stops_where_the_built_in_optimiser_stops(cost):
    # On a curve the positions are not affine in s: G(s) enters through majorants,
    # re-anchored by the layer's loop; the built-in optimiser uses the same layer.
    perc = static_scene(14.0, 1.0, 0.8, turn=0.05)
    cc = ChanceConstraints(perc, 0.01)
    sol, problem = user_problem(cc, path_poses(0.05), cost)
    assert problem.is_dpp()
    plan = built_in(perc, 0.05, 0.01)
    assert plan.status == "ok"
    assert sol.s[-1] == pytest.approx(plan.info["arc_positions"][-1], abs=1e-4)
    claim = cc.path_constraints.risk(sol.s)
    assert claim.total <= 0.01
    assert claim.total == pytest.approx(plan.risk.total, rel=0.02)


@pytest.mark.parametrize("turn", [0.0, 0.05])
def test_monte_carlo_certifies_the_user_claim(turn):
    # The claim is >= the collision rate in worlds drawn from the perception's own
    # generative model (its detections and the undetected Poisson field), within 3 SE.
    perc, und = crossing_scene(turn)
    for mode in ("static", "per_step"):
        cc = ChanceConstraints(perc, 0.05, undetected=mode)
        sol, _ = user_problem(cc, path_poses(turn), braking=True)
        assert sol is not None
        claim = cc.path_constraints.risk(sol.s)
        assert claim.total <= 0.05
        assert claim.undetected > 0
        n_worlds = 20_000
        poses = cc.path_constraints.poses(sol.s)
        hits = sampled_collisions(perc, Trajectory(poses, DT), n_worlds,
                                  np.random.default_rng(11), und)
        rate = hits.mean()
        se = np.sqrt(max(rate * (1 - rate), 1e-6) / n_worlds)
        assert rate <= claim.total + 3 * se, (rate, claim.total)


def test_built_once_resolves_with_new_perception_data():
    # DPP: update() refills the parameters; the re-solve equals a problem built afresh.
    first, second = static_scene(14.0), static_scene(18.0, sd=0.7)
    cc = ChanceConstraints(first, 0.01)
    _, problem = user_problem(cc, path_poses(0.05))
    pc = cc.path_constraints
    pc.update(second)
    again = pc.solve(problem)
    fresh, _ = user_problem(ChanceConstraints(second, 0.01), path_poses(0.05))
    # (Only the final position is determined: the cost is progress.)
    assert again.s[-1] == pytest.approx(fresh.s[-1], abs=1e-6)
    assert again.objective == pytest.approx(fresh.objective, abs=1e-6)
    assert again.s[-1] > 1.0  # it moved on: the object is farther and surer


def test_terminal_braking_stops_before_the_object():
    # With braking, the last step's constraint holds at s_N + b: the ego can still stop
    # before the object's tightened position.
    perc = static_scene(22.0, 0.5, 0.8)
    cc = ChanceConstraints(perc, 0.01)
    sol, problem = user_problem(cc, path_poses(), braking=True)
    v_last = problem.variables()
    assert sol is not None
    limit = 22.0 - FOOT.length / 2 - RADIUS - 0.5 * stats.norm.isf(0.01 / 0.8)
    b = next(x for x in v_last if x.shape == () and x.is_nonneg())
    assert sol.s[-1] + float(b.value) <= limit + 1e-5
    free, _ = user_problem(ChanceConstraints(perc, 0.01), path_poses(), braking=False)
    assert free.s[-1] > sol.s[-1] + 0.1


def test_bad_input_names_the_argument():
    cc = ChanceConstraints(static_scene(), 0.05)
    s = cp.Variable(N)
    with pytest.raises(TypeError, match="s must be"):
        cc.cvxpy_path(np.zeros(N), path_poses(), reach=REACH)
    with pytest.raises(ValueError, match="s must be affine"):
        cc.cvxpy_path(cp.square(s), path_poses(), reach=REACH)
    with pytest.raises(ValueError, match="s must have shape"):
        cc.cvxpy_path(cp.Variable((N, 2)), path_poses(), reach=REACH)
    bad = path_poses().copy()
    bad[2, 0] = np.nan
    with pytest.raises(ValueError, match="path"):
        cc.cvxpy_path(s, bad, reach=REACH)
    with pytest.raises(ValueError, match="path"):
        cc.cvxpy_path(s, np.zeros((5, 2)), reach=REACH)
    with pytest.raises(TypeError, match="path"):
        cc.cvxpy_path(s, "straight", reach=REACH)
    with pytest.raises(ValueError, match="path must reach"):
        cc.cvxpy_path(s, ReferencePath(path_poses()[:2], 5.0), reach=REACH)
    with pytest.raises(ValueError, match="reach"):
        cc.cvxpy_path(s, path_poses(), reach=np.ones(N + 1))
    with pytest.raises(ValueError, match="reach"):
        cc.cvxpy_path(s, path_poses(), reach=[1.0, np.nan, 2.0, 3.0])
    with pytest.raises(ValueError, match="reach"):
        cc.cvxpy_path(s, path_poses(), reach=[4.0, 3.0, 2.0, 1.0])
    with pytest.raises(ValueError, match="braking_reach"):
        cc.cvxpy_path(s, path_poses(), reach=REACH, braking=cp.Variable())
    with pytest.raises(ValueError, match="braking"):
        cc.cvxpy_path(s, path_poses(), reach=REACH, braking=cp.square(cp.Variable()),
                      braking_reach=5.0)
    with pytest.raises(TypeError, match="options"):
        cc.cvxpy_path(s, path_poses(), reach=REACH, options={"spacing": 0.1})
    with pytest.raises(ValueError, match="options.clear_fraction"):
        PathOptions(clear_fraction=1.5)
    with pytest.raises(ValueError, match="groups"):
        cc.cvxpy_path(s, path_poses(), reach=REACH, groups=0)
    cc.cvxpy_path(s, path_poses(), reach=REACH, groups=1)
    with pytest.raises(ValueError, match="groups"):
        two = Perception([[Detection([14.0, 0.0], np.eye(2), 0.8, t=t, track_id=0),
                           Detection([20.0, 0.0], np.eye(2), 0.8, t=t, track_id=1)]
                          for t in range(N + 1)], dt=DT, footprint_radius=RADIUS)
        cc.path_constraints.update(two)
    with pytest.raises(TypeError, match="solve"):
        cc.path_constraints.solve("clarabel")
