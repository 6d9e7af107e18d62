"""Corridor risk: closed forms for simple worlds, Monte Carlo on the perception's own model."""

import numpy as np
import pytest
import shapely
from scipy.stats import norm

from calperun_plan.risk import (
    CorridorSet,
    candidate_risks,
    corridor_risk,
    corridor_risks,
    risk_of,
)
from calperun_plan.trajectories import Footprint, Trajectory, paper_trajectories, trajectory_set
from calperun_plan.validate import clopper_pearson, disc_hits, simulate_collisions
from perception import Detection, Perception
from perception.sampling import PoissonUndetected, sample_detected

RADIUS = 0.25
#: Regions are grown by a polygon that circumscribes the footprint disc (docs/design.md §5.2: never
#: under-estimate overlap), which pushes straight edges out by this instead of RADIUS.
GROWN = RADIUS / np.cos(np.pi / 32)


def make_world(seed=0, n_objects=4, n_timesteps=5, intensity=0.001, dt=0.5, presence=None):
    """Pedestrians with known Gaussians walking at constant velocity, tracked over timesteps,
    and a Poisson field of undetected ones ahead of the ego."""
    rng = np.random.default_rng(seed)
    means = np.column_stack([rng.uniform(4, 22, n_objects), rng.uniform(-10, 10, n_objects)])
    velocity = rng.normal(0.0, 1.2, (n_objects, 2))
    sds = rng.uniform(0.3, 1.0, (n_objects, 2))
    angles = rng.uniform(0, np.pi, n_objects)
    p = rng.uniform(0.2, 0.95, n_objects) if presence is None else np.asarray(presence)
    per_t = []
    for t in range(n_timesteps):
        dets = []
        for i in range(n_objects):
            c, s = np.cos(angles[i]), np.sin(angles[i])
            rot = np.array([[c, -s], [s, c]])
            cov = rot @ np.diag((sds[i] * (1 + 0.3 * t)) ** 2) @ rot.T
            dets.append(Detection(means[i] + velocity[i] * t * dt, cov, p[i], t=t,
                                  track_id=i))
        per_t.append(dets)
    undetected = PoissonUndetected(shapely.box(-5, -15, 35, 15), intensity)
    return Perception(per_t, undetected, dt=dt, footprint_radius=RADIUS), undetected


def candidates():
    trajs = paper_trajectories()
    return CorridorSet(trajs[::4] + [trajs[-1]])


def within_3se(claimed, sampled, n):
    se = np.sqrt(np.maximum(claimed * (1 - claimed), 1e-12) / n)
    return np.abs(sampled - claimed) <= 3 * se


def straight(steps=4, speed=10.0, dt=0.5):
    return trajectory_set((speed,), (0.0,), steps=steps, dt=dt)[0]


# ---------------------------------------------------------------------------------------------
# Closed forms
def band(mu, sd, half_width):
    """P(|y| <= half_width) for y ~ N(mu, sd^2)."""
    return norm.cdf((half_width - mu) / sd) - norm.cdf((-half_width - mu) / sd)


def test_single_object_beside_a_straight_corridor_matches_normal_cdf():
    # Straight corridor [-2.25, 22.25] x [-1, 1]; grown by the 0.25 m disc it is |y| <= 1.25
    # far from its rounded ends, so an object at x = 10 overlaps it with probability
    # P(|y| <= 1.25) for y ~ N(1.0, 0.3^2) (the x extent is 40 sigma away). The circumscribing
    # dilation may add the mass of a 1.2 mm strip, never less.
    det = Detection([10.0, 1.0], np.diag([0.09, 0.09]), 0.7)
    perc = Perception([[det]], dt=0.5, footprint_radius=RADIUS)
    risk = corridor_risk(perc, straight())
    exact, upper = 0.7 * band(1.0, 0.3, 1 + RADIUS), 0.7 * band(1.0, 0.3, 1 + GROWN)
    assert exact - 1e-9 <= risk.total <= upper + 1e-7
    assert upper - exact < 1e-3
    assert risk.detected == risk.total
    assert risk.undetected == 0.0
    assert risk.bound == "union"


def test_independent_objects_and_undetected_combine_as_complements():
    dets = [Detection([10.0, 1.0], np.diag([0.09, 0.09]), 0.7),
            Detection([15.0, -1.1], np.diag([0.04, 0.16]), 0.4)]
    # Undetected: Poisson with intensity lam over a support box inside the straight corridor's
    # middle, so the probability is 1 - exp(-lam * area(box)) exactly.
    support = shapely.box(5.0, -0.5, 6.0, 0.5)
    und = PoissonUndetected(support, 0.3)
    perc = Perception([dets], und, dt=0.5, footprint_radius=RADIUS)
    risk = corridor_risk(perc, straight())
    pu = 1 - np.exp(-0.3 * 1.0)
    assert risk.undetected == pytest.approx(pu, abs=1e-9)
    bounds = []
    for half in (1 + RADIUS, 1 + GROWN):  # exact disc, circumscribing polygon
        m1 = 0.7 * band(1.0, 0.3, half)
        m2 = 0.4 * band(-1.1, 0.4, half)
        det = 1 - (1 - m1) * (1 - m2)
        bounds.append((det, 1 - (1 - det) * (1 - pu)))
    (det_lo, tot_lo), (det_hi, tot_hi) = bounds
    assert det_lo - 1e-9 <= risk.detected <= det_hi + 1e-7
    assert tot_lo - 1e-9 <= risk.total <= tot_hi + 1e-7
    assert risk.total <= risk.detected + risk.undetected


def test_union_per_step_is_first_contact_step_for_a_point_object():
    # A certain, point-located object at x = 13 is first touched in step 3 of the straight
    # trajectory (step k sweeps x in [5(k-1) - 2.25, 5k + 2.25], grown by 0.25 m).
    det = Detection([13.0, 0.0], np.zeros((2, 2)), 0.8)
    perc = Perception([[det]], dt=0.5, footprint_radius=RADIUS)
    risk = corridor_risk(perc, straight())
    np.testing.assert_allclose(risk.per_step, [0.0, 0.0, 0.8, 0.0], atol=1e-9)
    assert risk.per_step.sum() == pytest.approx(risk.total)


def test_boole_sums_per_step_occupancy_of_the_predicted_objects():
    # An object crossing the road at x = 10: at timestep k it is at y = 3 - 1.5 k. Step k's
    # corridor covers x = 10 for k = 2, 3 (x in [2.75, 12.25] and [7.75, 17.25]), so the per-step
    # risks are P(|y_k| <= 1.25) there and zero for k = 1 (x <= 7.25) and k = 4 (x >= 12.75),
    # both more than 8 sigma from the object.
    sd = 0.3
    per_t = [[Detection([10.0, 3 - 1.5 * t], np.diag([sd**2, sd**2]), 0.6, t=t, track_id=0)]
             for t in range(5)]
    perc = Perception(per_t, dt=0.5, footprint_radius=RADIUS)
    risk = corridor_risk(perc, straight(), bound="boole")
    exact, upper = np.zeros(4), np.zeros(4)
    for k in (2, 3):
        y = 3 - 1.5 * k
        exact[k - 1] = 0.6 * band(y, sd, 1 + RADIUS)
        upper[k - 1] = 0.6 * band(y, sd, 1 + GROWN)
    assert np.all(exact - 1e-9 <= risk.per_step) and np.all(risk.per_step <= upper + 1e-7)
    assert exact.sum() - 1e-9 <= risk.total <= upper.sum() + 1e-7
    assert risk.detected == risk.total
    # The union (static) risk sees the object where it stands now, 3 m to the side.
    static = corridor_risk(perc, straight(), bound="union")
    assert 0.6 * band(3, sd, 1 + RADIUS) - 1e-9 <= static.total
    assert static.total <= 0.6 * band(3, sd, 1 + GROWN) + 1e-7
    assert static.total < 1e-4 < 0.1 < risk.total


def test_boole_counts_a_standing_object_once_per_step():
    # A certain object standing at x = 10 on the centre line sits in the step 2 and step 3
    # corridors: Boole counts it twice (capped at 1), the union bound once.
    per_t = [[Detection([10.0, 0.0], np.zeros((2, 2)), 0.3, t=t, track_id=0)] for t in range(5)]
    perc = Perception(per_t, dt=0.5, footprint_radius=RADIUS)
    boole = corridor_risk(perc, straight(), bound="boole")
    union = corridor_risk(perc, straight(), bound="union")
    np.testing.assert_allclose(boole.per_step, [0, 0.3, 0.3, 0], atol=1e-9)
    assert boole.total == pytest.approx(0.6)
    assert union.total == pytest.approx(0.3)


def test_boole_total_is_capped_at_one():
    per_t = [[Detection([5.0 * t, 0.0], np.zeros((2, 2)), 1.0, t=t, track_id=0)]
             for t in range(5)]
    risk = corridor_risk(Perception(per_t, dt=0.5), straight(), bound="boole")
    assert risk.per_step.sum() > 1
    assert risk.total == 1.0 and risk.detected == 1.0


# ---------------------------------------------------------------------------------------------
# Monte Carlo against the generative model
def test_union_risk_matches_sampled_worlds_within_3se():
    perc, und = make_world(seed=1)
    cs = candidates()
    table = candidate_risks(perc, cs, "union")
    n = 4000
    rng = np.random.default_rng(11)
    total = simulate_collisions(perc, cs, n, rng, "union", undetected=und).mean(axis=0)
    detected = simulate_collisions(perc, cs, n, rng, "union").mean(axis=0)
    no_objects = Perception([[] for _ in range(5)], und, dt=0.5)
    undetected = simulate_collisions(no_objects, cs, n, rng, "union", undetected=und).mean(0)
    for p in (table.total, table.detected, table.undetected):
        assert np.all((p >= 0) & (p <= 1))
    # A spread of risks, so the check is not trivially about zeros.
    assert table.total.min() < 0.1 and table.total.max() > 0.3
    assert np.all(within_3se(table.total, total, n)), (table.total, total)
    assert np.all(within_3se(table.detected, detected, n)), (table.detected, detected)
    assert np.all(within_3se(table.undetected, undetected, n)), (table.undetected, undetected)


def test_union_per_step_matches_sampled_first_contact():
    perc, und = make_world(seed=2)
    traj = paper_trajectories()[10]
    risk = corridor_risk(perc, traj)
    prefixes = traj.prefix_corridors(Footprint())
    n = 5000
    rng = np.random.default_rng(5)
    s = sample_detected(perc, n, rng)[0]
    u_centres, u_world = und.sample(n, rng)
    world, obj = np.nonzero(s.present)
    hit = np.zeros((n, len(prefixes)), dtype=bool)
    for k, region in enumerate(prefixes):
        h = disc_hits(region, s.centres[world, obj], s.radii[world, obj])
        hit[world[h], k] = True
        hu = disc_hits(region, u_centres, RADIUS)
        hit[u_world[hu], k] = True
    first = np.where(hit.any(axis=1), hit.argmax(axis=1), -1)
    sampled = np.array([(first == k).mean() for k in range(len(prefixes))])
    assert risk.per_step.sum() == pytest.approx(risk.total, abs=1e-12)
    assert np.all(within_3se(risk.per_step, sampled, n)), (risk.per_step, sampled)


def test_boole_bounds_sampled_time_indexed_collisions():
    perc, und = make_world(seed=4)
    cs = candidates()
    table = candidate_risks(perc, cs, "boole")
    assert table.total.max() < 1  # the cap would make the bound trivial
    n = 4000
    hits = simulate_collisions(perc, cs, n, np.random.default_rng(8), "boole", undetected=und)
    # Each step's risk is an exact ROQ: it matches the sampled per-step rate.
    marginal = hits.mean(axis=0)
    assert np.all(within_3se(table.per_step, marginal, n)), (table.per_step, marginal)
    # Their sum bounds the rate of "hit in some step" (which coupled tracks make smaller).
    k = hits.any(axis=2).sum(axis=0)
    lower, _ = clopper_pearson(k, n, 0.99)
    assert np.all(lower <= table.total)
    assert np.all(table.total >= k / n - 1e-12)


def test_monte_carlo_check_detects_a_wrong_model():
    """The 3-SE check can fail: claims from a perception that halves every presence do not
    match worlds sampled from the true presences."""
    true, und = make_world(seed=1)
    presences = [d.presence for d in true.objects(0)]
    wrong, _ = make_world(seed=1, presence=np.array(presences) / 2)
    cs = candidates()
    claimed = candidate_risks(wrong, cs, "union").total
    n = 4000
    sampled = simulate_collisions(true, cs, n, np.random.default_rng(11), "union",
                                  undetected=und).mean(axis=0)
    assert not np.all(within_3se(claimed, sampled, n))


# ---------------------------------------------------------------------------------------------
# Batching, caching, input checks
def test_batched_risks_equal_one_at_a_time():
    perc, _ = make_world(seed=4)
    cs = candidates()
    for bound in ("union", "boole"):
        batch = corridor_risks(perc, cs, bound)
        for i, traj in enumerate(cs.trajectories):
            single = corridor_risk(perc, traj, bound=bound)
            assert batch[i].total == pytest.approx(single.total, abs=1e-12)
            np.testing.assert_allclose(batch[i].per_step, single.per_step, atol=1e-12)
            assert batch[i].bound == bound
        table = candidate_risks(perc, cs, bound)
        r = risk_of(perc, cs, 2, bound, table)
        assert r.total == pytest.approx(batch[2].total)


def test_mismatched_dt_is_rejected():
    perc, _ = make_world(dt=0.5)
    traj = trajectory_set((10.0,), (0.0,), steps=4, dt=0.25)[0]
    for bound in ("union", "boole"):
        with pytest.raises(ValueError, match="dt"):
            corridor_risk(perc, traj, bound=bound)


def test_boole_needs_every_predicted_timestep():
    # Step k's corridor is checked against timestep k, so N steps need timesteps 0..N: one
    # fewer is refused (naming the numbers), exactly N + 1 is used up to its last timestep.
    for n_timesteps in (3, 4):
        perc, _ = make_world(n_timesteps=n_timesteps)
        with pytest.raises(ValueError, match=rf"0\.\.4 .*n_timesteps is {n_timesteps}"):
            corridor_risk(perc, straight(steps=4), bound="boole")
    # A certain point pedestrian far to the side until t = 3, then at t = 4 on the road where
    # step 4 sweeps (x in [15, 20] m, footprint 4.5 m long): only the last timestep sees it.
    away = [Detection([10.0, 30.0], np.zeros((2, 2)), 1.0, t=t, track_id=0) for t in range(4)]
    last = Detection([18.0, 0.0], np.zeros((2, 2)), 1.0, t=4, track_id=0)
    perc = Perception([[d] for d in away] + [[last]], dt=0.5, footprint_radius=RADIUS)
    boole = corridor_risk(perc, straight(steps=4), bound="boole")
    np.testing.assert_allclose(boole.per_step, [0.0, 0.0, 0.0, 1.0], atol=1e-12)
    assert boole.total == pytest.approx(1.0)
    # The static bound only needs t = 0, where the pedestrian is out of the way.
    assert corridor_risk(perc, straight(steps=4), bound="union").total == pytest.approx(0.0)
    assert corridor_risk(make_world(n_timesteps=1)[0], straight(steps=4)).total > 0


@pytest.mark.parametrize(
    ("call", "error", "match"),
    [
        (lambda p: corridor_risk(p, straight(), bound="max"), ValueError, "bound"),
        (lambda p: corridor_risk(p, np.zeros((5, 3))), TypeError, "trajectory"),
        (lambda p: candidate_risks(p, [straight()]), TypeError, "corridors"),
        (lambda p: CorridorSet([]), ValueError, "candidates"),
        (lambda p: CorridorSet([straight(), np.zeros((5, 3))]), TypeError, r"candidates\[1\]"),
        (lambda p: CorridorSet([straight(steps=4), straight(steps=3)]), ValueError, "steps"),
        (lambda p: CorridorSet([straight(dt=0.5), straight(dt=0.25)]), ValueError, "dt"),
        (lambda p: CorridorSet([straight()], footprint=(4.5, 2.0)), TypeError, "footprint"),
    ],
)
def test_bad_input(call, error, match):
    perc, _ = make_world()
    with pytest.raises(error, match=match):
        call(perc)


def test_trajectory_with_nan_cannot_be_built():
    poses = np.zeros((5, 3))
    poses[2, 1] = np.nan
    with pytest.raises(ValueError, match="poses"):
        Trajectory(poses, 0.5)
