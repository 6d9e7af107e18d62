"""The speed program's solver reuse: a call's re-solves update one clarabel solver.

References: a fresh clarabel solver of the same data (what every solve used before) and
cvxpy's own ``Problem.solve`` of the parametrised problem; the reuse must agree with both
within the solver's tolerance, fall back to a fresh solver where clarabel refuses an update,
and leave every call independent of the calls before it.
"""

import clarabel
import cvxpy as cp
import numpy as np
import pytest

from calperun_plan.speed import SpeedLimits, SpeedSettings, _profile, optimize_speed
from calperun_plan.speed_program import SpeedProgram, capacity
from calperun_plan.trajectories import Trajectory, constant_turn_poses
from tests.calperun_plan.test_speed import straight, street

TOL, MAX_ITER = 1e-8, 200


class CountingSolver:
    """clarabel.DefaultSolver, counting constructions and updates (optionally refusing them)."""

    built = 0
    updates = 0
    allow = True
    fail_update = False

    def __init__(self, *args):
        type(self).built += 1
        self._inner = _CLARABEL(*args)

    def is_data_update_allowed(self):
        return type(self).allow and self._inner.is_data_update_allowed()

    def update(self, **kwargs):
        type(self).updates += 1
        if type(self).fail_update:
            raise RuntimeError("injected update failure")
        return self._inner.update(**kwargs)

    def solve(self):
        return self._inner.solve()


_CLARABEL = clarabel.DefaultSolver


@pytest.fixture
def counting(monkeypatch):
    CountingSolver.built = CountingSolver.updates = 0
    CountingSolver.allow, CountingSolver.fail_update = True, False
    monkeypatch.setattr(clarabel, "DefaultSolver", CountingSolver)
    return CountingSolver


def two_solves():
    """A program and the parameter values of two majorisation steps on a curved street (the
    second anchored at the first's solution, as the layer re-solves)."""
    perc, _ = street()
    path = Trajectory(constant_turn_poses(10.0, 0.02, 20, 0.5), 0.5)
    frame = _profile(perc, path.poses, 20, 0.5, 10.0, SpeedLimits(), SpeedSettings(), 0.05)
    layer = frame.layer
    groups, n_und = layer.needed
    prog = SpeedProgram(20, 0.5, capacity(groups, 4), n_und, SpeedSettings().tail)
    layer.bind(prog.chance)
    kin = dict(v0=10.0, vlim=frame.vlim, acc=2.5, dec=6.0, jerk=15.0, w_all=0.1, w_acc=0.01,
               w_jerk=0.001)
    first = {**layer.static_values(), **layer.majorant_values(*layer.initial_anchors())[0],
             **kin}
    sol = prog.solve(first, TOL, MAX_ITER)
    assert sol.status == cp.OPTIMAL
    second = {**first, **layer.majorant_values(*layer.anchors_at(sol.s))[0]}
    assert any(not np.array_equal(first[k], second[k]) for k in first)  # new data
    return prog, first, second


def test_reused_solver_agrees_with_fresh_solves_and_cvxpy(counting):
    prog, first, second = two_solves()
    counting.built = 0
    fresh = [prog.solve(v, TOL, MAX_ITER) for v in (first, second)]
    assert counting.built == 2 and counting.updates == 0
    counting.built = 0
    with prog.reusing():
        reused = [prog.solve(v, TOL, MAX_ITER) for v in (first, second)]
    assert counting.built == 1 and counting.updates == 1  # the second went through update
    # The first solve of a block is a fresh solver: the same numbers bit for bit.
    np.testing.assert_array_equal(reused[0].s, fresh[0].s)
    # The update keeps the first solve's equilibration: the same optimum to tolerance.
    assert reused[1].status == fresh[1].status == cp.OPTIMAL
    # (s is unique, the comfort terms make the cost strictly convex in it; the tightenings
    # of groups that do not bind are not, so they are not compared.)
    np.testing.assert_allclose(reused[1].s, fresh[1].s, atol=1e-6)
    assert reused[1].objective == pytest.approx(fresh[1].objective, rel=1e-7, abs=1e-7)
    reference = prog.solve_reference(second, TOL, MAX_ITER)
    assert reference.status == cp.OPTIMAL
    np.testing.assert_allclose(reused[1].s, prog.s.value, atol=1e-5)
    assert reused[1].objective == pytest.approx(reference.value, rel=1e-7, abs=1e-7)
    assert 0.0 < reused[1].solve_time


@pytest.mark.parametrize("refuse", ["not allowed", "update fails"])
def test_a_refused_update_solves_with_a_fresh_solver(counting, refuse):
    prog, first, second = two_solves()
    expected = [prog.solve(v, TOL, MAX_ITER) for v in (first, second)]
    counting.built = counting.updates = 0
    if refuse == "not allowed":
        counting.allow = False
    else:
        counting.fail_update = True
    with prog.reusing():
        got = [prog.solve(v, TOL, MAX_ITER) for v in (first, second)]
    assert counting.built == 2
    assert counting.updates == (0 if refuse == "not allowed" else 1)
    for g, e in zip(got, expected):  # fresh solvers of the same data: identical
        np.testing.assert_array_equal(g.s, e.s)
        assert g.objective == e.objective


def test_other_tolerances_in_a_block_start_a_fresh_solver(counting):
    prog, first, second = two_solves()
    counting.built = counting.updates = 0
    with prog.reusing():
        prog.solve(first, TOL, MAX_ITER)
        loose = prog.solve(second, 1e-6, MAX_ITER)
    assert counting.built == 2 and counting.updates == 0
    assert loose.status == cp.OPTIMAL


def test_a_call_does_not_depend_on_the_calls_before_it(counting):
    perc, _ = street()
    curved = Trajectory(constant_turn_poses(10.0, 0.02, 20, 0.5), 0.5)
    first = optimize_speed(perc, curved, 0.05)
    assert first.status == "ok" and first.info["solves"] >= 2
    assert counting.updates >= 1  # the call re-solved through an update
    optimize_speed(perc, straight(), 0.02)  # the same program, other data
    again = optimize_speed(perc, curved, 0.05)
    np.testing.assert_array_equal(again.info["arc_positions"], first.info["arc_positions"])
    assert again.risk.total == first.risk.total
    assert again.info["iterations"] == first.info["iterations"]
