"""The layer's parametric casadi form (:class:`CasadiChanceProgram`) in a user's own NLP,
compiled once: its rows against a numpy evaluation, the closed-form stopping point, Monte
Carlo on the perception's generative model for two perceptions through one compiled solver,
the built-in MPC on the same scene with the same cost, and bad input."""

import casadi as ca
import numpy as np
import pytest
from scipy import stats
from shapely.geometry import box

from calperun_plan.constraints import ChanceConstraints
from calperun_plan.constraints_casadi import CasadiChanceProgram, smooth_support
from calperun_plan.mpc import MPCSettings, SolverOptions, plan_mpc
from calperun_plan.trajectories import Footprint, Trajectory, constant_turn_poses
from perception import Detection, Perception
from perception.sampling import PoissonUndetected
from tests.calperun_plan.test_speed import sampled_collisions

N, DT, V0 = 4, 0.5, 6.0
RADIUS = 0.25
FOOT = Footprint()
EPS = 0.05  # the MPC's default support smoothing


def static_scene(mu=14.0, sd=1.0, presence=0.8, undetected=None):
    per_t = [[Detection([mu, 0.0], np.diag([sd**2, 0.04]), presence, t=t, track_id=0)]
             for t in range(N + 1)]
    return Perception(per_t, undetected, dt=DT, footprint_radius=RADIUS)


def crossing_scene(undetected=None):
    """A pedestrian crossing the lane from the right ahead, and a standing one beyond."""
    per_t = [[Detection([30.0, 0.5], np.diag([1.0, 0.04]), 0.7, t=t, track_id=0),
              Detection([11.0, -4.0 + 1.5 * DT * t], np.diag([0.2, 0.2]) * (1 + 0.1 * t),
                        0.9, t=t, track_id=1)] for t in range(N + 1)]
    return Perception(per_t, undetected, dt=DT, footprint_radius=RADIUS)


def euler_bicycle(x, u):
    """The user's own model: a forward-Euler kinematic bicycle (rear axle, wheelbase 2.7)."""
    return ca.vertcat(x[0] + DT * x[3] * ca.cos(x[2]), x[1] + DT * x[3] * ca.sin(x[2]),
                      x[2] + DT * x[3] / 2.7 * ca.tan(u[1]), x[3] + DT * u[0])


def mpc_bicycle(x, u, wheelbase=2.8):
    """The built-in MPC's model (centre of gravity midway, two RK4 sub-steps per step)."""
    lr = wheelbase / 2

    def f(z):
        beta = ca.atan(lr / wheelbase * ca.tan(u[1]))
        return ca.vertcat(z[3] * ca.cos(z[2] + beta), z[3] * ca.sin(z[2] + beta),
                          z[3] / lr * ca.sin(beta), u[0])

    h = DT / 2
    for _ in range(2):
        k1 = f(x)
        k2 = f(x + h / 2 * k1)
        k3 = f(x + h / 2 * k2)
        k4 = f(x + h * k3)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


def progress_cost(X, U, prog):
    """Maximise progress, small inputs."""
    return -X[0, N] + 0.01 * ca.sumsqr(U) + 0.1 * ca.sumsqr(X[1, 1:])


def mpc_cost(X, U, prog):
    """The built-in MPC's cost (default weights) on a straight reference along x."""
    cost = 0
    for k in range(1, N + 1):
        cost += 1.0 * X[1, k] ** 2 + 2.0 * X[2, k] ** 2 - 0.1 / N * X[0, k]
    for k in range(N):
        prev = ca.DM.zeros(2) if k == 0 else U[:, k - 1]
        cost += DT * (0.1 * U[0, k] ** 2 + 1.0 * U[1, k] ** 2)
        cost += DT * (0.02 * ((U[0, k] - prev[0]) / DT) ** 2
                      + 1.0 * ((U[1, k] - prev[1]) / DT) ** 2)
    cost += -X[0, N]
    return cost + 1e-4 * ca.sumsqr(7.0 - prog.tightenings)


class UserBicycle:
    """A user's NLP (states, controls, the form's tightenings) compiled once with nlpsol;
    ``solve(cc)`` fills the form from ``cc`` and re-linearises at its own solution."""

    def __init__(self, prog, model=euler_bicycle, cost=progress_cost, steering=0.4):
        self.prog = prog
        X, U = ca.SX.sym("X", 4, N + 1), ca.SX.sym("U", 2, N)
        x0 = ca.SX.sym("x0", 4)
        g = [X[:, 0] - x0] + [X[:, k + 1] - model(X[:, k], U[:, k]) for k in range(N)]
        self.n_dyn = 4 * (N + 1)
        g += [prog.constraints(X[0, :].T, X[1, :].T, X[2, :].T), prog.budget_row()]
        nlp = {"x": ca.vertcat(ca.vec(X), ca.vec(U), prog.variables),
               "p": ca.vertcat(x0, prog.parameters), "f": cost(X, U, prog),
               "g": ca.vertcat(*g)}
        self.solver = ca.nlpsol("user", "ipopt", nlp, {
            "print_time": False, "ipopt.print_level": 0, "ipopt.sb": "yes",
            "ipopt.tol": 1e-9})
        self.steering = steering

    def solve(self, cc, passes=3, v0=V0):
        guess = np.column_stack([np.arange(N + 1) * DT * v0 / 2, np.zeros((N + 1, 2))])
        best = None
        for _ in range(passes):
            v = self.prog.values(cc, guess)
            X0 = np.vstack([guess.T, np.full(N + 1, v0)])
            z0 = np.concatenate([X0.T.ravel(), np.zeros(2 * N), v.x0])
            lbx = np.concatenate([np.tile([-np.inf, -np.inf, -np.inf, 0.0], N + 1),
                                  np.tile([-6.0, -self.steering], N), v.lbx])
            ubx = np.concatenate([np.tile([np.inf, np.inf, np.inf, 10.0], N + 1),
                                  np.tile([2.5, self.steering], N), v.ubx])
            sol = self.solver(x0=z0, p=np.concatenate([[0.0, 0.0, 0.0, v0], v.p]),
                              lbx=lbx, ubx=ubx,
                              lbg=np.concatenate([np.zeros(self.n_dyn), v.lbg, [-np.inf]]),
                              ubg=np.concatenate([np.zeros(self.n_dyn), v.ubg, [0.0]]))
            assert self.solver.stats()["success"]
            z = np.asarray(sol["x"]).ravel()
            poses = z[:4 * (N + 1)].reshape(N + 1, 4)[:, :3]
            if cc.risk(poses, directions=v.directions).total <= cc.budget * (1 + 1e-9):
                best = poses
                ys = z[6 * N + 4:6 * N + 4 + self.prog.size]
                # The program's own bound on the detected objects at its solution.
                self.bound = float(v.weights @ stats.norm.sf(ys))
            guess = poses
        return best


def test_rows_match_a_numpy_evaluation_and_groups_chain_consecutive_steps():
    per = crossing_scene()
    cc = ChanceConstraints(per, 0.05, footprint=FOOT)
    prog = cc.casadi_program(N, smoothing=EPS)
    assert prog.slots == 2  # two objects at once
    X = ca.SX.sym("X", 3, N + 1)
    g = prog.constraints(X[0, :].T, X[1, :].T, X[2, :].T)
    f = ca.Function("f", [X, prog.variables, prog.parameters], [g, prog.risk])
    rng = np.random.default_rng(3)
    poses = np.column_stack([np.linspace(0, 9, N + 1), rng.normal(0, 0.3, N + 1),
                             rng.normal(0, 0.1, N + 1)])
    v = prog.values(cc, poses)
    y = rng.uniform(0.5, 4.0, prog.size)
    rows, risk = (np.asarray(a).ravel() for a in f(poses.T, y, v.p))
    objs = cc.object_steps(N)
    expected_risk = 0.0
    for i, o in enumerate(objs):
        d, j = v.directions[i], v.slot_of[i]
        sigma = float(np.sqrt(d @ o.cov @ d))
        for a, pose in enumerate(poses[o.step - 1:o.step + 1]):
            want = (d @ (o.mean - pose[:2]) - smooth_support(d, pose[2], FOOT, EPS) - RADIUS
                    - sigma * y[j])
            assert rows[2 * j + a] == pytest.approx(want, abs=1e-9)
            assert prog.row_slot[2 * j + a] == j  # the slot each halfspace row belongs to
    # Nested groups: consecutive steps of one object with the same z-space direction are
    # chained (rows bounded to 0, else open); a group's presence is weighted once, at its
    # first step; every tightening is at least Q^-1(budget / p).
    step_of = {(o.unit, o.step): i for i, o in enumerate(objs)}
    tied_any = split_any = False
    for i, o in enumerate(objs):
        j = v.slot_of[i]
        assert v.lbx[j] == pytest.approx(stats.norm.isf(0.05 / o.presence), rel=1e-9)
        before = step_of.get((o.unit, o.step - 1))
        tied = before is not None and np.allclose(
            z_dir(o, v.directions[i]), z_dir(objs[before], v.directions[before]), atol=1e-9)
        if o.step >= 2:
            row = 2 * prog.size + j - prog.slots
            assert (v.lbg[row], v.ubg[row]) == ((0.0, 0.0) if tied else (-np.inf, np.inf))
        tied_any |= tied
        split_any |= o.step >= 2 and not tied
        if tied:
            assert v.weights[j] == 0.0
        else:
            assert v.weights[j] == o.presence
            expected_risk += o.presence * stats.norm.sf(y[j])
    assert tied_any and split_any  # both cases occur in this scene
    assert prog.n_halfspace == len(prog.row_slot) == 2 * prog.size
    np.testing.assert_array_equal(prog.row_slot, np.repeat(np.arange(prog.size), 2))
    assert risk[0] == pytest.approx(expected_risk, rel=1e-12)


def z_dir(o, d):
    g = np.linalg.cholesky(o.cov).T @ d
    return g / np.hypot(*g)


def test_user_bicycle_hits_the_closed_form():
    mu, sd, p, budget = 14.0, 1.0, 0.8, 0.01
    cc = ChanceConstraints(static_scene(mu, sd, p), budget)
    poses = UserBicycle(cc.casadi_program(N)).solve(cc)
    exact = mu - FOOT.length / 2 - RADIUS - sd * stats.norm.isf(budget / p)
    # The support is smoothed by SMOOTHING = 1e-3: at most (L + W) / 2 * 1e-3 of margin.
    assert exact - 5e-3 <= poses[-1, 0] <= exact + 1e-6
    assert cc.risk(poses).total <= budget


def test_compiled_once_on_two_perceptions_certified_by_monte_carlo():
    """One compiled solver, two perceptions: each claim meets the budget and bounds the
    collision rate sampled from that perception's generative model (3 SE)."""
    und = PoissonUndetected(box(0, -4, 40, 4), 2e-4, radius=RADIUS)
    budget = 0.05
    first = ChanceConstraints(static_scene(undetected=und), budget)
    user = UserBicycle(first.casadi_program(N, slots=4))
    solver = user.solver
    rng = np.random.default_rng(5)
    ends = []
    for per in (static_scene(undetected=und), crossing_scene(undetected=und)):
        cc = ChanceConstraints(per, budget)
        poses = user.solve(cc)
        assert user.solver is solver  # nothing rebuilt
        assert poses is not None
        claim = cc.risk(poses)
        assert claim.total <= budget * (1 + 1e-9)
        n_worlds = 20_000
        hits = sampled_collisions(per, Trajectory(poses, DT), n_worlds, rng, und)
        se = np.sqrt(max(hits.mean() * (1 - hits.mean()), 1e-4) / n_worlds)
        assert hits.mean() <= claim.total + 3 * se
        # The exact re-check never exceeds what the program's constraints bound.
        assert claim.detected <= user.bound + 1e-9
        ends.append(poses[-1, 0])
    assert ends[0] != pytest.approx(ends[1], abs=0.1)  # the data did change the plan


def test_user_nlp_with_the_mpc_cost_matches_plan_mpc():
    mu, sd, p, budget = 14.0, 1.0, 0.8, 0.01
    per = static_scene(mu, sd, p)
    # Solved to a tight tolerance (the MPC's default stops at ipopt's acceptable level).
    settings = MPCSettings(terminal_braking=False, solver=SolverOptions(
        tol=1e-9, acceptable_tol=1e-9, acceptable_iter=15))
    ref = Trajectory(constant_turn_poses(V0, 0.0, N, DT), DT)
    plan = plan_mpc(per, [0.0, 0.0, 0.0, V0], ref, budget, N, settings=settings)
    assert plan.status == "ok" and plan.info["source"] == "mpc"
    cc = ChanceConstraints(per, budget, footprint=settings.vehicle.footprint)
    prog = cc.casadi_program(N, smoothing=settings.support_smoothing)
    poses = UserBicycle(prog, model=mpc_bicycle, cost=mpc_cost, steering=0.5).solve(cc)
    np.testing.assert_allclose(poses, plan.trajectory.poses, atol=1e-6)
    assert cc.risk(poses).total == pytest.approx(plan.risk.total, rel=1e-2)


def test_bad_input_names_the_argument():
    cc = ChanceConstraints(crossing_scene(), 0.05)
    with pytest.raises(ValueError, match="n"):
        cc.casadi_program(0)
    with pytest.raises(ValueError, match="slots"):
        CasadiChanceProgram(N, 0, FOOT, y_max=7.0)
    with pytest.raises(TypeError, match="footprint"):
        CasadiChanceProgram(N, 2, "car", y_max=7.0)
    with pytest.raises(ValueError, match="y_max"):
        CasadiChanceProgram(N, 2, FOOT, y_max=-1.0)
    prog = cc.casadi_program(N)
    with pytest.raises(ValueError, match="constraints"):
        prog.values(cc, np.zeros((N + 1, 3)))
    X = ca.SX.sym("X", 3, N + 1)
    with pytest.raises(TypeError, match="x must be a casadi SX"):
        prog.constraints(ca.MX.sym("x", N + 1), X[1, :].T, X[2, :].T)
    with pytest.raises(ValueError, match="headings must have N"):
        prog.constraints(X[0, :].T, X[1, :].T, X[2, 1:].T)
    with pytest.raises(ValueError, match="terminal"):
        prog.constraints(X[0, :].T, X[1, :].T, X[2, :].T, terminal=(X[0, 0],))
    prog.constraints(X[0, :].T, X[1, :].T, X[2, :].T)
    guess = np.zeros((N + 1, 3))
    with pytest.raises(TypeError, match="cc must be a ChanceConstraints"):
        prog.values("perception", guess)
    with pytest.raises(ValueError, match="guess"):
        prog.values(cc, np.zeros((N, 3)))
    with pytest.raises(ValueError, match="guess"):
        prog.values(cc, np.full((N + 1, 3), np.nan))
    with pytest.raises(ValueError, match="guess is required"):
        prog.values(cc)
    with pytest.raises(ValueError, match="directions"):
        prog.values(cc, directions=[None])
    other = ChanceConstraints(crossing_scene(), 0.05, footprint=Footprint(3.0, 1.5))
    with pytest.raises(ValueError, match="footprint"):
        prog.values(other, guess)
    narrow = CasadiChanceProgram(N, 1, FOOT, y_max=7.0)
    narrow.constraints(X[0, :].T, X[1, :].T, X[2, :].T)
    with pytest.raises(ValueError, match="slots"):
        narrow.values(cc, guess)


def test_row_slot_with_a_terminal_pose_gives_the_last_step_three_rows():
    # The terminal pose adds a row to each slot of step N, after its two: counted from the
    # row order of constraints() (per slot its poses in turn).
    prog = CasadiChanceProgram(N, 2, FOOT, y_max=7.0)
    X = ca.SX.sym("X", 3, N + 1)
    g = prog.constraints(X[0, :].T, X[1, :].T, X[2, :].T, terminal=(X[0, N], X[1, N], X[2, N]))
    per_slot = [2] * (prog.size - prog.slots) + [3] * prog.slots
    np.testing.assert_array_equal(prog.row_slot, np.repeat(np.arange(prog.size), per_slot))
    assert prog.n_halfspace == sum(per_slot) == g.shape[0] - (prog.size - prog.slots)
