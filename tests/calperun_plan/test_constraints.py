"""The public chance-constraint layer in users' own problems: closed forms, the built-in speed
optimiser, Monte Carlo on the perception's own generative model, DPP, and bad input."""

import casadi as ca
import cvxpy as cp
import numpy as np
import pytest
import shapely
from scipy import stats
from shapely.geometry import box

from calperun_plan.constraints import ChanceConstraints
from calperun_plan.plan import Plan, get_planner, register_planner
from calperun_plan.speed import SpeedLimits, SpeedSettings, optimize_speed
from calperun_plan.trajectories import Footprint, Trajectory, constant_turn_poses
from perception import Detection, Perception
from perception.sampling import PoissonUndetected
from tests.calperun_plan.test_speed import sampled_collisions

N, DT, V0 = 4, 0.5, 6.0
RADIUS = 0.25
FOOT = Footprint()


def static_scene(mu=14.0, sd=1.0, presence=0.8, y=0.0, n_timesteps=N + 1, undetected=None):
    per_t = [[Detection([mu, y], np.diag([sd**2, 0.04]), presence, t=t, track_id=0)]
             for t in range(n_timesteps)]
    return Perception(per_t, undetected, dt=DT, footprint_radius=RADIUS)


def crossing_scene(x=12.0, speed=1.5, presence=0.9):
    """A static pedestrian far ahead and one crossing the lane from the right."""
    per_t = [[Detection([30.0, 0.0], np.diag([1.0, 0.04]), 0.7, t=t, track_id=0),
              Detection([x, -4.0 + speed * DT * t], np.diag([0.2, 0.2]) * (1 + 0.1 * t),
                        presence, t=t, track_id=1)] for t in range(N + 1)]
    return Perception(per_t, dt=DT, footprint_radius=RADIUS)


def user_problem(cc, v0=V0, lane=0.0, passes=3):
    """A user's double integrator along the x axis at lateral offset ``lane``: maximise the
    final position under acceleration limits and the layer's chance constraints; re-solved
    from its solution (sequential convex programming). Returns poses, problem."""
    s, v, a = cp.Variable(N), cp.Variable(N + 1), cp.Variable(N)
    cons = [v[0] == v0, v[1:] == v[:-1] + DT * a, a >= -6.0, a <= 2.5, v >= 0, v <= 10.0,
            s[0] == v0 * DT + 0.5 * DT**2 * a[0]]
    cons += [s[k] == s[k - 1] + DT * v[k] + 0.5 * DT**2 * a[k] for k in range(1, N)]
    start = (0.0, lane, 0.0)
    cons += cc.cvxpy(s, np.full(N, lane) + 0 * s, np.zeros(N), start=start)
    problem = cp.Problem(cp.Maximize(s[N - 1]), cons)
    best = None
    for _ in range(passes):
        problem.solve(solver=cp.CLARABEL)
        if problem.status != cp.OPTIMAL:
            # E.g. the corridor's undetected charge at the last solution leaves no room.
            break
        poses = np.column_stack([np.r_[0.0, s.value], np.full(N + 1, lane), np.zeros(N + 1)])
        if cc.risk(poses).total <= cc.budget * (1 + 1e-9):
            best = poses
        cc.update(guess=poses)
    return best, problem


def straight():
    return Trajectory(constant_turn_poses(10.0, 0.0, N, DT), DT)


# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("budget", [1e-3, 0.01, 0.1])
def test_user_cvxpy_problem_hits_the_closed_form_and_the_built_in_optimiser(budget):
    # One static object N(mu, sd^2) ahead, presence p: the last pose may reach
    # s* = mu - L/2 - r - sd Q^{-1}(budget / p) (one event over the whole horizon).
    mu, sd, p = 14.0, 1.0, 0.8
    perc = static_scene(mu, sd, p)
    cc = ChanceConstraints(perc, budget)
    poses, problem = user_problem(cc, passes=1)
    assert problem.status == cp.OPTIMAL
    exact = mu - FOOT.length / 2 - RADIUS - sd * stats.norm.isf(budget / p)
    loss = sd * cc.tail_bound.max_tightening_loss
    assert exact - loss - 1e-6 <= poses[-1, 0] <= exact + 1e-6
    assert problem.is_dpp()
    claim = cc.risk(poses)
    assert claim.total == pytest.approx(p * stats.norm.sf((exact - poses[-1, 0]) / sd
                                                          + stats.norm.isf(budget / p)),
                                        rel=1e-6)
    assert claim.total <= budget
    assert float(cc.risk_expression.value) >= claim.total - 1e-9
    # The built-in optimiser, with the same kinematic freedom (no jerk limit, no braking
    # beyond the horizon), stops at the same point.
    plan = optimize_speed(perc, straight(), budget, initial_speed=V0,
                          limits=SpeedLimits(jerk=None),
                          settings=SpeedSettings(terminal_braking=False))
    assert plan.info["arc_positions"][-1] == pytest.approx(poses[-1, 0], abs=1e-5)
    assert plan.risk.total == pytest.approx(claim.total, rel=1e-4)


def test_crossing_pedestrian_user_problem_is_valid_and_close_to_the_built_in():
    perc = crossing_scene()
    budget = 0.01
    cc = ChanceConstraints(perc, budget)
    poses, _ = user_problem(cc)
    assert poses is not None
    claim = cc.risk(poses)
    assert claim.total <= budget
    assert claim.allocation["delta"].sum() == pytest.approx(claim.detected)
    plan = optimize_speed(perc, straight(), budget, initial_speed=V0,
                          limits=SpeedLimits(jerk=None),
                          settings=SpeedSettings(terminal_braking=False))
    # Different halfspaces (the built-in charges the crossing pedestrian through slabs), the
    # same chance constraint: the progress agrees to within a metre.
    assert abs(plan.info["arc_positions"][-1] - poses[-1, 0]) < 1.0
    # An independent check of the claim: the pedestrian at step k (mean x, y_k) meets the
    # footprint swept in the step; Monte Carlo below certifies the whole claim.
    hits = sampled_collisions(perc, Trajectory(poses, DT), 40_000, np.random.default_rng(3))
    se = np.sqrt(max(claim.total, 1e-4) / 40_000)
    assert hits.mean() <= claim.total + 3 * se


def random_scene(rng):
    k = int(rng.integers(1, 4))
    tracks = []
    for i in range(k):
        x0 = rng.uniform(8.0, 25.0)
        y0 = rng.uniform(-5.0, 5.0)
        vx, vy = rng.uniform(-1.0, 1.0), rng.uniform(-1.5, 1.5)
        sd = rng.uniform(0.3, 1.5, size=2)
        rho = rng.uniform(-0.6, 0.6)
        cov = np.array([[sd[0]**2, rho * sd[0] * sd[1]], [rho * sd[0] * sd[1], sd[1]**2]])
        tracks.append((x0, y0, vx, vy, cov, rng.uniform(0.3, 1.0), i))
    per_t = [[Detection([x0 + vx * DT * t, y0 + vy * DT * t], cov * (1 + 0.1 * t), p, t=t,
                        track_id=i) for x0, y0, vx, vy, cov, p, i in tracks]
             for t in range(N + 1)]
    und = PoissonUndetected(box(0, -4, 40, 4), 2e-4, radius=RADIUS)
    return Perception(per_t, und, dt=DT, footprint_radius=RADIUS), und


def test_monte_carlo_certifies_the_claim_on_random_scenes():
    rng = np.random.default_rng(7)
    n_worlds = 20_000
    checked = 0
    for i in range(6):
        perc, und = random_scene(rng)
        budget = float(rng.choice([0.01, 0.05, 0.1]))
        # Both undetected charges: static (exact for this Poisson field) and per step (Boole).
        cc = ChanceConstraints(perc, budget, undetected=("static", "per_step")[i % 2])
        poses, _ = user_problem(cc, lane=float(rng.uniform(-0.5, 0.5)), passes=2)
        if poses is None:
            continue
        claim = cc.risk(poses)
        assert claim.total <= budget
        assert claim.undetected > 0  # the corridor's undetected mass is charged
        hits = sampled_collisions(perc, Trajectory(poses, DT), n_worlds, rng, und)
        rate = hits.mean()
        se = np.sqrt(max(rate * (1 - rate), 1e-6) / n_worlds)
        assert rate <= claim.total + 3 * se, (rate, claim.total)
        assert rate <= budget + 3 * se
        checked += 1
    assert checked >= 4


def reference_claim(cc, poses, directions=None):
    """The detected part of ``cc.risk`` written as a plain loop: per object, the cheapest of
    (a) each step's best direction (among the layer's own candidates, and among all), (b) one
    direction for all steps, (c) the given directions; events of one object with the same
    z-space direction nested (counted once: largest presence times the tail of the smallest
    threshold)."""
    from calperun_plan.chance import direction_key, tail, z_direction
    from calperun_plan.constraints import ANGLES
    from calperun_plan.swept import departure, step_hulls

    n = len(poses) - 1
    objs = cc.object_steps(n)
    verts = [shapely.get_coordinates(row) for row in step_hulls(poses, cc.footprint)]
    gap = departure(poses, cc.footprint)
    directions = [None] * len(objs) if directions is None else directions
    total = 0.0
    for unit in dict.fromkeys(o.unit for o in objs):
        members = [i for i, o in enumerate(objs) if o.unit == unit]
        th = poses[objs[members[0]].step, 2]
        cands = [np.array([np.cos(th + a), np.sin(th + a)]) for a in ANGLES]
        for i in members:
            to = objs[i].mean - poses[objs[i].step, :2]
            cands.append(to / np.hypot(*to))
        own_cands = list(cands)
        cands += [np.asarray(directions[i]) / np.hypot(*directions[i]) for i in members
                  if directions[i] is not None]

        def event(i, d):
            o = objs[i]
            sigma, u = z_direction(o.chol, d)
            c = (d @ o.mean - np.max(verts[o.step - 1] @ d) - gap - o.radius) / sigma
            return direction_key(u), c, o.presence

        def cost(events):
            groups: dict = {}
            for key, c, p in events:
                pm, cm = groups.get(key, (0.0, np.inf))
                groups[key] = (max(pm, p), min(cm, c))
            return sum(min(1.0, pm * float(tail(cm))) for pm, cm in groups.values())

        best_each = [max((event(i, d) for d in cands), key=lambda e: e[1]) for i in members]
        best_own = [max((event(i, d) for d in own_cands), key=lambda e: e[1]) for i in members]
        options = [best_each, best_own] + [[event(i, d) for i in members] for d in cands]
        if any(directions[i] is not None for i in members):
            options.append([event(i, directions[i] / np.hypot(*directions[i]))
                            if directions[i] is not None else e
                            for i, e in zip(members, best_each)])
        total += min(cost(o) for o in options)
    return total


def test_the_claim_is_the_plain_loop_and_given_directions_only_lower_it():
    rng = np.random.default_rng(3)
    for _ in range(5):
        perc, _ = random_scene(rng)
        cc = ChanceConstraints(perc, 0.05)
        turn = rng.uniform(-0.15, 0.15)
        poses = constant_turn_poses(rng.uniform(3.0, 9.0), turn, N, DT)
        claim = cc.risk(poses)
        assert claim.detected == pytest.approx(reference_claim(cc, poses), rel=1e-9, abs=1e-15)
        # A direction per object-step (here: along the heading, as a path-following
        # program's ahead constraints): tried too, so the claim can only go down.
        objs = cc.object_steps(N)
        given = [np.array([np.cos(poses[o.step, 2]), np.sin(poses[o.step, 2])]) for o in objs]
        with_given = cc.risk(poses, directions=given, modes=["ahead"] * len(objs))
        assert with_given.detected <= claim.detected + 1e-15
        assert with_given.detected == pytest.approx(reference_claim(cc, poses, given),
                                                    rel=1e-9, abs=1e-15)
        assert set(with_given.allocation["modes"].ravel()) <= {"ahead", ""}


def bicycle_problem(cc, v0=V0, lane_change=0.0, passes=2):
    """A user's kinematic bicycle in casadi, maximising progress (and reaching ``lane_change``
    laterally if asked), with the layer's constraints; re-linearised at its solution."""
    poses = None
    guess = None
    for _ in range(passes):
        opti = ca.Opti()
        X, U = opti.variable(4, N + 1), opti.variable(2, N)
        opti.subject_to(X[:, 0] == ca.DM([0.0, 0.0, 0.0, v0]))
        for k in range(N):
            x, y, th, v = X[0, k], X[1, k], X[2, k], X[3, k]
            opti.subject_to(X[:, k + 1] == ca.vertcat(
                x + DT * v * ca.cos(th), y + DT * v * ca.sin(th),
                th + DT * v / 2.7 * ca.tan(U[1, k]), v + DT * U[0, k]))
        opti.subject_to(opti.bounded(-6.0, U[0, :], 2.5))
        opti.subject_to(opti.bounded(-0.4, U[1, :], 0.4))
        opti.subject_to(X[3, :] >= 0)
        for k in range(N + 1):
            opti.set_initial(X[:, k], [k * DT * v0 / 2, 0.0, 0.0, v0] if guess is None
                             else list(guess[k]) + [v0])
        risk = cc.casadi(opti, X[0, 1:].T, X[1, 1:].T, X[2, 1:].T, start=(0.0, 0.0, 0.0),
                         guess=guess)
        opti.minimize(-X[0, N] + 0.01 * ca.sumsqr(U) + lane_change * ca.sumsqr(X[1, N] - 3.5))
        opti.solver("ipopt", {"print_time": False}, {"print_level": 0, "sb": "yes"})
        sol = opti.solve()
        candidate = sol.value(X)[:3].T
        assert sol.value(risk) <= cc.budget * (1 + 1e-6)
        if cc.risk(candidate).total <= cc.budget * (1 + 1e-9):
            poses = candidate
        guess = candidate
    return poses


def test_casadi_bicycle_hits_the_closed_form():
    mu, sd, p, budget = 14.0, 1.0, 0.8, 0.01
    cc = ChanceConstraints(static_scene(mu, sd, p), budget)
    poses = bicycle_problem(cc)
    exact = mu - FOOT.length / 2 - RADIUS - sd * stats.norm.isf(budget / p)
    # Smoothing the support adds at most SMOOTHING * (L + W) / 2 of margin.
    assert exact - 5e-3 <= poses[-1, 0] <= exact + 1e-6
    assert cc.risk(poses).total <= budget


def test_casadi_bicycle_monte_carlo_on_a_random_scene():
    rng = np.random.default_rng(11)
    perc, und = random_scene(rng)
    cc = ChanceConstraints(perc, 0.05)
    poses = bicycle_problem(cc, lane_change=0.1)
    assert poses is not None
    claim = cc.risk(poses)
    hits = sampled_collisions(perc, Trajectory(poses, DT), 20_000, rng, und)
    se = np.sqrt(max(hits.mean(), 1e-4) / 20_000)
    assert hits.mean() <= claim.total + 3 * se
    assert claim.total <= 0.05


def test_problem_built_once_resolves_with_new_perception_data():
    budget = 0.01
    cc = ChanceConstraints(static_scene(14.0), budget)
    _, problem = user_problem(cc, passes=1)
    s_var = [v for v in problem.variables() if v.shape == (N,) and v.name().startswith("var")]
    # New data into the same (DPP) problem: a farther object.
    cc.update(static_scene(16.0))
    problem.solve(solver=cp.CLARABEL)
    assert problem.is_dpp()
    fresh = ChanceConstraints(static_scene(16.0), budget)
    poses, _ = user_problem(fresh, passes=1)
    assert problem.value == pytest.approx(poses[-1, 0], abs=1e-6)
    assert s_var  # the user's own variables are untouched by the layer


def test_undetected_region_is_charged_in_the_program_and_the_claim_covers_the_corridor():
    und = PoissonUndetected(box(0, -4, 60, 4), 1e-4, radius=RADIUS)
    perc = static_scene(30.0, undetected=und)
    region = box(-3, -2, 40, 2)
    cc = ChanceConstraints(perc, 0.05, undetected=region)
    poses, _ = user_problem(cc, passes=1)
    claim = cc.risk(poses)
    charged = float(und(region))
    assert cc._cvx["charge"] == pytest.approx(charged)
    assert claim.allocation["undetected_region_covers"]
    # The claim is the corridor's own p_uo, which the region's bounds from above.
    assert 0 < claim.undetected <= charged
    assert claim.total <= 0.05


def test_a_user_planner_joins_the_registry():
    def mine(perception, risk_budget, *, candidates=None, bound="union", **unused):
        cc = ChanceConstraints(perception, risk_budget)
        poses, _ = user_problem(cc, passes=1)
        return Plan(Trajectory(poses, DT), cc.risk(poses), "ok", risk_budget)

    register_planner("test-user-double-integrator", mine)
    plan = get_planner("test-user-double-integrator")(static_scene(), 0.01)
    assert plan.risk.total <= 0.01 and plan.risk.bound == "allocation"


# ---------------------------------------------------------------------------------------------
def nose_scene(p_nose=0.01, mu=14.0, sd=1.0, p=0.8):
    """An object under the ego's nose at the start (presence ``p_nose``) and the static
    object N(mu, sd^2) ahead."""
    per_t = [[Detection([1.5, 0.0], np.diag([0.04, 0.04]), p_nose, t=t, track_id=0),
              Detection([mu, 0.0], np.diag([sd**2, 0.04]), p, t=t, track_id=1)]
             for t in range(N + 1)]
    return Perception(per_t, dt=DT, footprint_radius=RADIUS)


@pytest.mark.parametrize("budget", [0.02, 0.1])
def test_ignoring_an_infeasible_object_charges_its_presence_and_keeps_the_closed_form(budget):
    mu, sd, p, p_nose = 14.0, 1.0, 0.8, 0.01
    perc = nose_scene(p_nose, mu, sd, p)
    # The object at 1.5 m overlaps the ego's footprint at the start: no halfspace holds.
    strict = ChanceConstraints(perc, budget)
    poses, problem = user_problem(strict, passes=1)
    assert poses is None and problem.status in (cp.INFEASIBLE, cp.INFEASIBLE_INACCURATE)
    assert strict.ignored == ()
    cc = ChanceConstraints(perc, budget, ignore="infeasible")
    poses, problem = user_problem(cc, passes=1)
    assert problem.status == cp.OPTIMAL and problem.is_dpp()
    assert cc.ignored == ("track 0",)
    # The rest of the budget goes to the object ahead: the closed form with budget - p_nose.
    exact = mu - FOOT.length / 2 - RADIUS - sd * stats.norm.isf((budget - p_nose) / p)
    loss = sd * cc.tail_bound.max_tightening_loss
    assert exact - loss - 1e-6 <= poses[-1, 0] <= exact + 1e-6
    # The program charged the dropped object's whole presence; the claim is exact (here the
    # ego drives through it: nearly its presence) and labels it.
    assert float(cc.risk_expression.value) >= p_nose + p * stats.norm.sf(
        (exact - poses[-1, 0]) / sd + stats.norm.isf((budget - p_nose) / p)) - 1e-9
    claim = cc.risk(poses)
    assert claim.total <= budget * (1 + 1e-9)
    assert claim.detected <= float(cc.risk_expression.value) + 1e-9
    modes = claim.allocation["modes"][claim.allocation["units"].index("track 0")]
    assert set(modes) == {"ignored"}
    # A presence above the budget cannot be ignored: still infeasible.
    heavy = ChanceConstraints(nose_scene(1.5 * budget), budget, ignore="infeasible")
    assert user_problem(heavy, passes=1)[0] is None
    # The casadi form drops it too and reaches the same point.
    bike = ChanceConstraints(perc, budget, ignore="infeasible")
    reached = bicycle_problem(bike)
    assert bike.ignored == ("track 0",)
    assert reached is not None and abs(reached[-1, 0] - exact) < 0.05


def test_slots_are_lanes_linked_by_a_vector_parameter():
    # Two tracked objects at every step and an untracked detection at step 2 only: three
    # lanes (rounded to 4); every parameter is a vector or a scalar (no slot-by-slot matrix).
    per_t = [[Detection([14.0, 0.0], np.eye(2), 0.5, t=t, track_id=0),
              Detection([20.0, 3.0], np.eye(2) * (1 + t), 0.5, t=t, track_id=1)]
             + ([Detection([9.0, -3.0], np.eye(2), 0.2, t=t)] if t == 2 else [])
             for t in range(N + 1)]
    perc = Perception(per_t, dt=DT, footprint_radius=RADIUS)
    cc = ChanceConstraints(perc, 0.05)
    poses, problem = user_problem(cc, passes=1)
    assert problem.is_dpp() and poses is not None
    assert all(par.ndim <= 1 for par in problem.parameters())
    assert cc.tightenings.shape == (N * 4,)
    # Each track is one run of nested events: its tightening is the same at every step.
    y = cc.tightenings.value.reshape(N, 4)
    lanes = [j for j in range(4) if np.ptp(y[:, j]) < 1e-7 and y[0, j] > 0]
    assert len(lanes) >= 2
    assert cc.risk(poses).total <= 0.05 * (1 + 1e-9)


def test_bad_input_names_the_argument():
    cc = ChanceConstraints(static_scene(), 0.01)
    s = cp.Variable(N)
    with pytest.raises(ValueError, match="x must be affine"):
        cc.cvxpy(cp.square(s), s, np.zeros(N))
    with pytest.raises(ValueError, match="y must have the shape"):
        cc.cvxpy(s, cp.Variable(N + 1), np.zeros(N))
    with pytest.raises(ValueError, match="x must have shape"):
        cc.cvxpy(cp.Variable((N, 2)), s, np.zeros(N))
    with pytest.raises(TypeError, match="x must be a cvxpy Expression"):
        cc.cvxpy(np.zeros(N), s, np.zeros(N))
    with pytest.raises(ValueError, match="headings contains NaN"):
        cc.cvxpy(s, s, np.r_[0.0, np.nan, 0.0, 0.0])
    with pytest.raises(ValueError, match="headings must have shape"):
        cc.cvxpy(s, s, np.zeros(N + 1))
    with pytest.raises(ValueError, match="poses must have shape"):
        cc.risk(np.zeros((N + 1, 2)))
    with pytest.raises(ValueError, match="poses contains NaN"):
        cc.risk(np.full((N + 1, 3), np.nan))
    poses = constant_turn_poses(V0, 0.0, N, DT)
    with pytest.raises(ValueError, match="directions must have one entry"):
        cc.risk(poses, directions=[None])
    with pytest.raises(ValueError, match="directions must be non-zero"):
        cc.risk(poses, directions=[np.zeros(2)] * N)
    with pytest.raises(ValueError, match="directions contains NaN"):
        cc.risk(poses, directions=[np.array([np.nan, 1.0])] * N)
    with pytest.raises(ValueError, match="modes must be"):
        cc.risk(poses, modes=["ahead"])
    with pytest.raises(ValueError, match="risk_budget"):
        ChanceConstraints(static_scene(), 1.5)
    with pytest.raises(TypeError, match="footprint"):
        ChanceConstraints(static_scene(), 0.1, footprint=(4.5, 2.0))
    with pytest.raises(ValueError, match="undetected"):
        ChanceConstraints(static_scene(), 0.1, undetected="sometimes")
    with pytest.raises(ValueError, match="ignore must be one of"):
        ChanceConstraints(static_scene(), 0.1, ignore="always")
    with pytest.raises(ValueError, match="dt must equal"):
        ChanceConstraints(static_scene(), 0.1, dt=0.1)
    with pytest.raises(ValueError, match="update needs"):
        ChanceConstraints(static_scene(), 0.1).update()
    cc.cvxpy(s, s, np.zeros(N), slots=1)
    two = Perception([[Detection([14.0, 0.0], np.eye(2), 0.5, t=t),
                       Detection([15.0, 0.0], np.eye(2), 0.5, t=t)] for t in range(N + 1)],
                     dt=DT, footprint_radius=RADIUS)
    with pytest.raises(ValueError, match="slots"):
        cc.update(two)
    opti = ca.Opti()
    xs = opti.variable(N)
    with pytest.raises(TypeError, match="opti"):
        cc.casadi(None, xs, xs, xs)
    with pytest.raises(ValueError, match="same number of elements"):
        cc.casadi(opti, xs, opti.variable(N + 1), xs)


def test_given_directions_never_raise_the_claim_for_the_same_poses():
    from calperun_plan.swept import departure, step_hulls

    # Per-step directions given for a crossing pedestrian (e.g. a program's own halfspaces):
    # taking each step's best among all candidates can split steps that shared one nested
    # event, so the layer also tries its own candidates alone; the claim with any given
    # directions is at most the claim without them.
    rng = np.random.default_rng(11)
    for _ in range(40):
        mean0 = np.array([rng.uniform(8.0, 30.0), rng.uniform(-5.0, 5.0)])
        vel = rng.uniform(-1.5, 1.5, size=2)
        cov = np.diag(rng.uniform(0.05, 1.0, size=2))
        per_t = [[Detection(mean0 + vel * DT * t, cov, 0.9, t=t, track_id=0)]
                 for t in range(N + 1)]
        cc = ChanceConstraints(Perception(per_t, dt=DT), 0.05)
        poses = constant_turn_poses(rng.uniform(3.0, 9.0), rng.uniform(-0.1, 0.1), N, DT)
        # Each step's own best direction on a fine grid of angles: better than any of the
        # layer's candidates step by step, different from step to step.
        objs = cc.object_steps(N)
        fine = np.linspace(0.0, 2 * np.pi, 720, endpoint=False)
        fine = np.column_stack([np.cos(fine), np.sin(fine)])
        verts = [shapely.get_coordinates(row) for row in step_hulls(poses, cc.footprint)]
        gap = departure(poses, cc.footprint)
        given = []
        for o in objs:
            sig = np.linalg.norm(fine @ o.chol, axis=1)
            c = (fine @ o.mean - np.max(verts[o.step - 1] @ fine.T, axis=0) - gap
                 - o.radius) / sig
            given.append(fine[np.argmax(c)])
        plain = cc.risk(poses).detected
        assert cc.risk(poses, directions=given).detected <= plain * (1 + 1e-12) + 1e-300
        assert cc.risk(poses, directions=given).detected == pytest.approx(
            reference_claim(cc, poses, given), rel=1e-9, abs=1e-15)


def test_batched_location_factors_equal_one_by_one():
    """The batched Cholesky factors are the per-object ones, bit for bit, and a covariance
    that needs more jitter (singular at a large scale) falls back to the per-object rule."""
    from calperun_plan.chance import location_factor, location_factors

    rng = np.random.default_rng(3)
    a = rng.normal(size=(40, 2, 2))
    covs = a @ np.swapaxes(a, 1, 2) + 1e-3 * np.eye(2)
    np.testing.assert_array_equal(location_factors(covs),
                                  np.stack([location_factor(c) for c in covs]))
    # Perfectly correlated axes of hundreds of metres: plain jitter fails for this one.
    bad = np.array([[1e6, 1e6], [1e6, 1e6]]) * (1 + 1e-16)
    mixed = np.concatenate([covs[:3], bad[None]])
    got = location_factors(mixed)
    np.testing.assert_array_equal(got[:3], np.stack([location_factor(c) for c in covs[:3]]))
    np.testing.assert_allclose(got[3] @ got[3].T, bad, rtol=1e-5)
    np.testing.assert_array_equal(got[3], location_factor(bad))


def test_unique_rows_matches_numpy():
    """The claim's grouping of rows (z-space keys, candidate directions) is numpy's
    ``unique(axis=0)``: same first occurrences, same inverse, signed zeros as one."""
    from calperun_plan.allocation import unique_rows

    rng = np.random.default_rng(5)
    for trial in range(400):
        m = int(rng.integers(1, 25))
        if trial % 2:
            a = rng.integers(-3, 3, (m, 2)).astype(np.int64)
        else:
            a = rng.choice([-0.0, 0.0, 0.5, -0.5, np.sqrt(0.5)], (m, 2))
        _, first, inverse = np.unique(a, axis=0, return_index=True, return_inverse=True)
        got_first, got_inverse = unique_rows(a)
        np.testing.assert_array_equal(got_first, first)
        np.testing.assert_array_equal(got_inverse, inverse.ravel())
