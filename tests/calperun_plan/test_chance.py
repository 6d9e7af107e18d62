"""Chance-constraint reductions: the tail bound, majorants, object steps and nested events."""

import numpy as np
import pytest
from scipy import stats
from scipy.optimize import brentq

from calperun_plan.chance import (
    TailBound,
    anchored_majorant,
    anchored_majorants,
    check_budget,
    direction_key,
    inverse_tail,
    location_factor,
    object_steps,
    tail,
    z_direction,
)
from perception import Detection, Extent, Perception
from perception.sampling import sample_detected


def test_tail_and_inverse_match_scipy_down_to_tiny_risks():
    y = np.linspace(-3, 9, 241)
    np.testing.assert_allclose(tail(y), stats.norm.sf(y), rtol=1e-12, atol=1e-300)
    x = np.geomspace(1e-15, 0.99, 200)
    np.testing.assert_allclose(inverse_tail(x), stats.norm.isf(x), rtol=1e-10)
    for bad in (0.0, 1.0, -0.1, np.nan):
        with pytest.raises(ValueError, match="x must lie"):
            inverse_tail(bad)


def test_tail_is_convex_on_the_positive_half_line():
    # The reason chords bound it from above: Q''(y) = y phi(y) >= 0. Second differences on a
    # fine grid agree with the closed form and are never negative.
    y = np.linspace(0.0, 8.0, 8001)
    h = y[1] - y[0]
    second = (tail(y[2:]) - 2 * tail(y[1:-1]) + tail(y[:-2])) / h**2
    np.testing.assert_allclose(second, y[1:-1] * stats.norm.pdf(y[1:-1]), atol=1e-6)
    assert np.all(second >= -1e-9)


@pytest.mark.parametrize("bound", [TailBound(), TailBound(6.0, 0.5), TailBound(7.5, 0.05)])
def test_tail_bound_is_conservative_convex_and_exact_at_breakpoints(bound):
    y = np.concatenate([np.linspace(0, bound.y_max, 200_001), bound.breakpoints])
    q_hat, q = bound(y), stats.norm.sf(y)
    assert np.all(q_hat >= q - 1e-15)  # conservative: never below the true tail
    np.testing.assert_allclose(bound(bound.breakpoints), stats.norm.sf(bound.breakpoints),
                               rtol=1e-12)
    a, b = bound.lines
    assert np.all(np.diff(b) >= 0)  # slopes increase: the max of the lines is convex
    assert np.all(b <= 0) and np.all(b >= -stats.norm.pdf(0) - 1e-12)  # well-conditioned
    # Each chord lies *below* Q outside its own interval, which is why y must stay in
    # [0, y_max]: beyond y_max the last chord under-estimates the risk.
    beyond = bound.y_max + 0.5
    assert a[-1] + b[-1] * beyond < stats.norm.sf(beyond)
    with pytest.raises(ValueError, match="y must lie"):
        bound(beyond)
    assert bound.min_risk == pytest.approx(stats.norm.sf(bound.y_max), rel=1e-12)


def test_tail_bound_loss_in_tightening_is_small_and_as_stated():
    bound = TailBound()
    rng = np.random.default_rng(0)
    risks = np.concatenate([np.geomspace(bound.min_risk * 1.0001, 0.5, 300),
                            10 ** rng.uniform(-11.8, np.log10(0.5), 300)])
    losses = []
    for x in risks:
        # Tightening the bound needs: the y_hat with Q_hat(y_hat) = x (Q_hat is decreasing).
        y_hat = brentq(lambda y, x=x: bound(y) - x, 0.0, bound.y_max, xtol=1e-13)
        losses.append(y_hat - stats.norm.isf(x))
    losses = np.array(losses)
    assert np.all(losses >= -1e-9)  # never less tightening than exact
    assert losses.max() <= bound.max_tightening_loss + 1e-7
    # The stated scale y * spacing^2 / 8 (here 7 * 0.04 / 8 = 0.035 sd).
    assert bound.max_tightening_loss <= bound.y_max * bound.spacing**2 / 8 * 1.1
    assert bound.max_tightening_loss > 0.5 * losses.max()


def test_tail_bound_rejects_bad_parameters():
    with pytest.raises(ValueError, match="y_max"):
        TailBound(y_max=0)
    with pytest.raises(ValueError, match="spacing"):
        TailBound(spacing=-1)


@pytest.mark.parametrize("seed", range(6))
def test_anchored_majorant_bounds_monotone_piecewise_linear_functions(seed):
    rng = np.random.default_rng(seed)
    knots = np.cumsum(rng.uniform(0.1, 2.0, 40))
    values = np.cumsum(rng.exponential(1.0, 40) * (rng.random(40) < 0.5))  # steps and ramps
    dense = np.linspace(knots[0], knots[-1], 20_001)
    f = np.interp(dense, knots, values)
    for anchor in (knots[0], rng.uniform(knots[0], knots[-1]), knots[17], knots[-1]):
        m = anchored_majorant(knots, values, anchor)
        assert np.all(m(dense) >= f - 1e-9)
        assert m(anchor) == pytest.approx(np.interp(anchor, knots, values), abs=1e-12)
        assert m.left <= m.right  # convex


def test_batched_majorants_equal_the_one_at_a_time_reference():
    rng = np.random.default_rng(3)
    knots = np.cumsum(rng.uniform(0.1, 2.0, 30))
    values = np.cumsum(rng.exponential(1.0, (12, 30)) * (rng.random((12, 30)) < 0.5), axis=1)
    values[3] = 2.0 + 0.25 * knots  # linear: exact
    anchors = np.concatenate([[knots[0] - 1.0, knots[-1] + 1.0, knots[5]],
                              rng.uniform(knots[0], knots[-1], 9)])
    anchor, value, left, right, exact = anchored_majorants(knots, values, anchors)
    for i in range(len(anchors)):
        m = anchored_majorant(knots, values[i], anchors[i])
        assert anchor[i] == m.anchor
        assert value[i] == pytest.approx(m.value, abs=1e-12)
        assert left[i] == pytest.approx(m.left, rel=1e-12, abs=1e-12)
        assert right[i] == pytest.approx(m.right, rel=1e-12, abs=1e-12)
        assert exact[i] == bool(np.max(np.abs(m(knots) - values[i])) < 1e-9)
    assert exact[3] and not exact.all()


def test_anchored_majorant_is_exact_for_linear_and_tangent_for_concave():
    s = np.linspace(0, 10, 21)
    m = anchored_majorant(s, 3 + 0.5 * s, 4.0)
    np.testing.assert_allclose(m(s), 3 + 0.5 * s, atol=1e-12)
    concave = np.sqrt(s + 1)
    m = anchored_majorant(s, concave, 5.0)
    # Slopes are chord slopes of the knots next to the anchor (the tangent's discrete version).
    assert m.left == pytest.approx((np.sqrt(6) - np.sqrt(5.5)) / 0.5)
    assert m.right == pytest.approx(m.left)
    with pytest.raises(ValueError, match="increasing"):
        anchored_majorant([0, 0, 1], [0, 1, 2], 0.5)


def test_object_steps_hold_the_last_prediction_and_name_units():
    cov = np.diag([0.3, 0.1])
    per_t = [[Detection([5.0 + t, 0.0], cov, 0.6, t=t, track_id=7),
              Detection([9.0, 2.0], cov, 0.3, t=t, extent=Extent((0.2, 0.6)))]
             for t in range(3)]
    perc = Perception(per_t, dt=0.5, footprint_radius=0.25)
    steps, held = object_steps(perc, 5)
    assert held == [3, 4, 5]
    assert [o.step for o in steps] == [1, 1, 2, 2, 3, 3, 4, 4, 5, 5]
    assert [o.timestep for o in steps] == [1, 1, 2, 2, 2, 2, 2, 2, 2, 2]
    assert steps[0].unit == ("track", 7) and steps[1].unit == ("detection", 1, 1)
    # Held steps reuse the same detection, hence the same random object.
    assert steps[5].unit == steps[7].unit == ("detection", 2, 1)
    np.testing.assert_allclose(steps[8].mean, [7.0, 0.0])
    assert steps[1].radius == 0.6 and steps[0].radius == 0.25  # largest extent radius
    assert steps[0].presence == 0.6


def test_location_factor_is_the_samplers_and_survives_singular_covariances():
    cov = np.array([[2.0, 0.6], [0.6, 0.5]])
    np.testing.assert_array_equal(location_factor(cov), np.linalg.cholesky(cov + 1e-12 * np.eye(2)))
    big = np.full((2, 2), 1e8)  # rank one at 10 km: plain Cholesky fails by rounding
    with pytest.raises(np.linalg.LinAlgError):
        np.linalg.cholesky(big + 1e-12 * np.eye(2))
    L = location_factor(big)
    np.testing.assert_allclose(L @ L.T, big, rtol=1e-6, atol=1e-6 * np.trace(big))
    # The planners run on such an object and give a right answer. It lies on the line
    # x - y = 40 (spread 10 km along it, a hair across it), so a plan that keeps its
    # footprint, grown by the object's radius, on one side of the line is safe; both planners
    # drive up to that line and stop there, claiming next to nothing.
    from calperun_plan.mpc import plan_mpc
    from calperun_plan.speed import optimize_speed
    from calperun_plan.trajectories import Footprint, Trajectory, constant_turn_poses

    perc = Perception([[Detection([40.0, 0.0], big, 0.8, t=t, track_id=0)] for t in range(9)],
                      dt=0.5)
    reference = Trajectory(constant_turn_poses(10, 0, 8, 0.5), 0.5)
    for plan in (optimize_speed(perc, reference, 0.05),
                 plan_mpc(perc, [0.0, 0.0, 0.0, 10.0], reference, 0.05)):
        assert plan.status == "ok" and plan.risk.total <= 1e-12
        corners = Footprint().corners(plan.trajectory.poses).reshape(-1, 2)
        clearance = (40.0 - (corners[:, 0] - corners[:, 1])) / np.sqrt(2) - 0.25
        assert clearance.min() > 0.0  # the claim is right: the object cannot be reached
        assert clearance.min() < 2.0  # and the plan is not needlessly timid


def test_z_direction_reproduces_the_samplers_coupling():
    cov = np.array([[0.8, 0.3], [0.3, 0.5]])
    chol = np.linalg.cholesky(cov + 1e-12 * np.eye(2))
    d = np.array([np.cos(0.4), np.sin(0.4)])
    sigma, u = z_direction(chol, d)
    assert sigma == pytest.approx(np.sqrt(d @ cov @ d), rel=1e-9)
    assert np.linalg.norm(u) == pytest.approx(1.0)
    z = np.random.default_rng(0).standard_normal((100, 2))
    np.testing.assert_allclose((z @ chol.T) @ d, sigma * (z @ u), atol=1e-12)
    assert direction_key(u) == direction_key(u + 1e-12)
    assert direction_key(u) != direction_key(-u)


def test_nested_events_of_a_track_cost_the_largest_one():
    # A tracked object with proportional covariances: the halfspace events {d'x >= b_t} along
    # one direction are nested in z, so their union has probability p_max Q(min c_t), where
    # Boole would add them up. Checked on the world sampler's own draws.
    d = np.array([1.0, 0.0])
    means = [[10.0, 0.0], [11.0, 0.5], [12.5, 1.0]]
    scales = [1.0, 1.5, 2.2]
    presences = [0.7, 0.9, 0.8]
    cov0 = np.array([[0.5, 0.1], [0.1, 0.3]])
    per_t = [[Detection(m, s * cov0, p, t=t, track_id=1)]
             for t, (m, s, p) in enumerate(zip(means, scales, presences))]
    perc = Perception(per_t)
    b = [9.0, 10.5, 11.0]  # collision region of step t: {d'x <= b_t}
    c, keys = [], set()
    for m, s, bt in zip(means, scales, b):
        chol = np.linalg.cholesky(s * cov0 + 1e-12 * np.eye(2))
        sigma, u = z_direction(chol, -d)
        keys.add(direction_key(u))
        c.append((-bt + d @ m) / sigma)  # {(-d)'x >= -b} = {u'z >= c}
    assert len(keys) == 1
    claimed = max(presences) * tail(min(c))
    n = 200_000
    draws = sample_detected(perc, n, np.random.default_rng(3))
    hit = np.zeros(n, dtype=bool)
    for t, s in enumerate(draws):
        hit |= s.present[:, 0] & (s.centres[:, 0] @ d <= b[t])
    se = np.sqrt(claimed * (1 - claimed) / n)
    assert abs(hit.mean() - claimed) <= 4 * se
    boole = sum(p * tail(ci) for p, ci in zip(presences, c))
    assert boole > claimed + 10 * se  # the nesting is what makes it tight


@pytest.mark.parametrize("bad", [0, 1, 1.5, -0.1, np.nan, np.inf, "0.1", None, True])
def test_check_budget_rejects_non_probabilities(bad):
    with pytest.raises(ValueError, match="risk_budget"):
        check_budget(bad)


def test_check_budget_accepts_numbers_in_the_open_interval():
    assert check_budget(0.05) == 0.05
    assert check_budget(np.float32(0.25)) == pytest.approx(0.25)
