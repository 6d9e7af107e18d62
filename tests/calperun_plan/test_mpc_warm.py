"""The MPC's warm start: the bicycle step, the shifted start and its tightenings."""

import copy

import casadi as ca
import numpy as np
import pytest
from scipy.integrate import solve_ivp

import calperun_plan.mpc as mpc_module
from calperun_plan.mpc import plan_mpc
from calperun_plan.mpc_program import bicycle_function
from calperun_plan.trajectories import Trajectory, constant_turn_poses
from tests.calperun_plan.test_speed import street

START = np.array([0.0, 0.0, 0.0, 10.0])


def reference(n_steps=30):
    return Trajectory(constant_turn_poses(10.0, 0.01, n_steps, 0.5), 0.5)


def bicycle_ode(_, x, u, wheelbase):
    lr = wheelbase / 2
    beta = np.arctan(lr / wheelbase * np.tan(u[1]))
    return [x[3] * np.cos(x[2] + beta), x[3] * np.sin(x[2] + beta),
            x[3] / lr * np.sin(beta), u[0]]


@pytest.mark.parametrize("u", [(0.0, 0.0), (1.5, 0.2), (-4.0, -0.4)])
def test_bicycle_step_matches_the_continuous_bicycle(u):
    # Two RK4 sub-steps of 0.25 s against an adaptive integration at 1e-11: the local error
    # of RK4 is O(h^5) with derivatives of order speed * yaw rate^4, well under 1e-4 m here.
    x0 = np.array([1.0, -2.0, 0.3, 8.0])
    step = bicycle_function(0.5, 2.8)
    got = np.asarray(step(x0, np.array(u))).ravel()
    ref = solve_ivp(bicycle_ode, (0.0, 0.5), x0, args=(np.array(u), 2.8), rtol=1e-11,
                    atol=1e-12).y[:, -1]
    np.testing.assert_allclose(got, ref, atol=1e-4)
    assert bicycle_function(0.5, 2.8) is step  # built once


def capture_warm(monkeypatch):
    """Patch the MPC's programs so that every warm solve records (program, arguments, the
    start the tightenings were computed from)."""
    real = mpc_module.mpc_program
    calls = []

    def patched(*args, **kwargs):
        prog = copy.copy(real(*args, **kwargs))
        solver, tighten = prog.warm, prog.start_tightenings

        def start_tightenings(z0, *rest):
            out = tighten(z0, *rest)
            calls.append({"prog": prog, "before": np.array(z0), "after": out})
            return out

        class Recording:
            def __call__(self, **kw):
                calls[-1]["args"] = kw
                return solver(**kw)

            def stats(self):
                return solver.stats()

        prog.start_tightenings = start_tightenings
        prog.warm = Recording()
        return prog

    monkeypatch.setattr(mpc_module, "mpc_program", patched)
    return calls


@pytest.fixture(scope="module")
def scene():
    perc, _ = street()
    return perc


def test_warm_start_meets_the_dynamics_and_the_new_halfspace_rows(monkeypatch, scene):
    calls = capture_warm(monkeypatch)
    plan = plan_mpc(scene, START, reference(), 0.05)
    assert plan.status == "ok" and "warm_start" in plan.info
    calls.clear()
    state = plan.info["states"][:, 1]
    warm = plan_mpc(scene, state, reference(), 0.05, warm_start=plan)
    assert warm.info["warm_started"] and warm.status == "ok"
    first = calls[0]
    prog, args = first["prog"], first["args"]
    g = ca.Function("g", [prog.nlp["x"], prog.nlp["p"]], [prog.nlp["g"]])
    rows = np.asarray(g(args["x0"], args["p"])).ravel()
    n = prog.n
    # The dynamics rows (start and N steps): the previous solution's, shifted and moved
    # rigidly, met to ipopt's tolerance; the last step driven on exactly (it was a step's
    # travel, ~5 m, short before).
    dyn = rows[:4 * (n + 1)].reshape(n + 1, 4)
    assert np.abs(dyn).max() < 1e-5
    assert np.abs(dyn[-1]).max() < 1e-9
    # The halfspace rows hold at the start with its tightenings and slacks.
    S, off = prog.n_pairs, prog.sizes[0] + prog.sizes[1]
    h = rows[prog.chance_start:prog.chance_start + prog.chance.n_halfspace]
    assert h.min() >= -1e-9
    y, e = args["x0"][off:off + S], args["x0"][off + S:off + 2 * S]
    lo, hi = args["lbx"][off:off + S], args["ubx"][off:off + S]
    assert np.all((y >= lo - 1e-12) & (y <= hi + 1e-12)) and np.all(e >= 0)
    # Tied tightenings (chain rows with both bounds 0) are equal.
    chain = rows[prog.chance_start + prog.chance.n_halfspace:prog.chance_end]
    lbg = args["lbg"][prog.chance_start + prog.chance.n_halfspace:prog.chance_end]
    ubg = args["ubg"][prog.chance_start + prog.chance.n_halfspace:prog.chance_end]
    tied = (lbg == 0) & (ubg == 0)
    assert tied.any() and np.abs(chain[tied]).max() < 1e-12
    # The largest such tightening: every slot below its upper bound has a row of its group at
    # zero (a larger y would break it), and slack only where y sits at its lower bound.
    group = np.arange(S)
    for i in np.flatnonzero(tied):
        group[i + prog.slots] = group[i]
    slot_min = np.full(S, np.inf)
    np.minimum.at(slot_min, prog.chance.row_slot, h)
    group_min = np.full(S, np.inf)
    np.minimum.at(group_min, group, slot_min)
    below = y < hi - 1e-9
    assert below.any()
    np.testing.assert_allclose(group_min[group[below]], 0.0, atol=1e-9)
    assert np.all((e <= 1e-12) | (np.abs(y - lo) <= 1e-12))
    # Only the tightenings and slacks differ from the start they were computed from.
    before, after = first["before"], first["after"]
    np.testing.assert_array_equal(np.delete(before, np.s_[off:off + 2 * S]),
                                  np.delete(after, np.s_[off:off + 2 * S]))


def test_warm_plans_keep_their_claims_in_closed_loop(scene):
    # Five receding-horizon steps on the street: every warm plan is verified (the claim is the
    # layer's exact re-check, within the budget) and progresses at least as far as the cold
    # plan from its state, less 0.5 m (a local optimum no worse than the cold start's; here
    # the warm plans go about 2 m further, using more of the budget).
    state, plan = START.copy(), None
    for _ in range(5):
        plan = plan_mpc(scene, state, reference(), 0.05, warm_start=plan)
        assert plan.status == "ok" and plan.risk.total <= 0.05
        state = plan.info["states"][:, 1]
    assert plan.info["warm_started"]
    last_state = plan.info["states"][:, 0]
    cold = plan_mpc(scene, last_state, reference(), 0.05)
    assert cold.status == "ok"
    assert plan.progress >= cold.progress - 0.5
