"""Box-box collision events: logged-truth labels, the optimisers' box support, Monte Carlo.

Independent references: a separating-axis test written here for the labels, a dense
heading sweep for the box's support bound, closed-form stopping points for a box ahead, and
sampled worlds (boxes drawn with their headings, intersected with the swept step areas by
shapely) for the optimisers' claims.
"""

import math

import numpy as np
import pytest
import shapely
from scipy import stats

from calperun_plan.chance import HEADING_SIGMAS, object_steps, reaches
from calperun_plan.constraints import ChanceConstraints
from calperun_plan.mpc import plan_mpc
from calperun_plan.speed import optimize_speed
from calperun_plan.trajectories import (
    Footprint,
    Trajectory,
    constant_turn_poses,
    paper_trajectories,
)
from calperun_plan.validate import collision_labels, frame_collision_labels
from perception import BoxExtent, Detection, Extent, Perception
from perception.boxes import box_corners, box_support
from perception.io import Frame, MultiClassFrame
from perception.sampling import sample_detected

FOOT = Footprint()
CAR = dict(length=4.5, width=1.9)
RADIUS = 0.25


# ---------------------------------------------------------------------------------------------
# Independent geometry
def sat_overlap(a: np.ndarray, b: np.ndarray, tol: float = 1e-12) -> bool:
    """Separating-axis test of two convex quadrilaterals (4, 2): they meet (touching counts)
    unless their projections on some edge normal of either are disjoint."""
    for poly in (a, b):
        edges = np.roll(poly, -1, axis=0) - poly
        for e in edges:
            n = np.array([-e[1], e[0]])
            pa, pb = a @ n, b @ n
            if pa.max() < pb.min() - tol or pb.max() < pa.min() - tol:
                return False
    return True


def old_collision_labels(trajectories, gt_objects, gt_radii, footprint=FOOT):
    """The disc labels as they were before boxes (the reference for unchanged results)."""
    poses = np.stack([t.poses for t in trajectories])
    boxes = shapely.polygons(footprint.corners(poses[:, 1:]))
    out = np.zeros(boxes.shape, dtype=bool)
    for k in range(1, poses.shape[1]):
        centres = np.asarray(gt_objects[k], dtype=float).reshape(-1, 2)
        radii = np.asarray(gt_radii[k], dtype=float).reshape(-1)
        if len(centres) == 0:
            continue
        d = shapely.distance(boxes[:, k - 1, None], shapely.points(centres)[None, :])
        out[:, k - 1] = np.any(d <= radii[None, :], axis=1)
    return out


def random_boxes(rng, n_t=5, n=30):
    centres = [rng.uniform((-2, -12), (28, 12), (n, 2)) for _ in range(n_t)]
    rows = [np.column_stack([rng.uniform(-np.pi, np.pi, n), rng.uniform(0.5, 5.0, n),
                             rng.uniform(0.4, 2.2, n)]) for _ in range(n_t)]
    return centres, rows


# ---------------------------------------------------------------------------------------------
# 1. Labels against logged boxes
def test_box_labels_match_a_separating_axis_test():
    rng = np.random.default_rng(0)
    trajs = paper_trajectories()
    centres, rows = random_boxes(rng)
    radii = [0.5 * np.hypot(r[:, 1], r[:, 2]) for r in rows]
    labels = collision_labels(trajs, centres, radii, gt_boxes=rows)
    expected = np.zeros_like(labels)
    for m, t in enumerate(trajs):
        for k in range(1, 5):
            ego = FOOT.corners(t.poses[k])
            expected[m, k - 1] = any(
                sat_overlap(ego, box_corners(r[1], r[2], r[0]) + c)
                for c, r in zip(centres[k], rows[k]))
    np.testing.assert_array_equal(labels, expected)
    assert 0 < labels.sum() < labels.size  # a mixed case
    # The circumscribed discs (what the labels read before boxes) claim more collisions.
    discs = collision_labels(trajs, centres, radii)
    assert np.all(discs >= labels) and discs.sum() > labels.sum()


def test_disc_labels_are_unchanged():
    rng = np.random.default_rng(1)
    trajs = paper_trajectories()
    gt = [rng.uniform((-5, -15), (30, 15), (60, 2)) for _ in range(5)]
    radii = [rng.uniform(0.2, 0.6, 60) for _ in range(5)]
    np.testing.assert_array_equal(collision_labels(trajs, gt, radii),
                                  old_collision_labels(trajs, gt, radii))
    frame = Frame(np.zeros((5, 4, 4)), np.zeros((5, 4, 4), bool), gt, "s", 10.0,
                  gt_radii=radii)
    np.testing.assert_array_equal(frame_collision_labels(trajs, frame),
                                  old_collision_labels(trajs, gt, radii))


def test_a_car_beside_the_lane_and_one_ahead():
    # The straight 10 m/s ego (poses x = 5, 10, 15, 20 at steps 1..4, half width 1 m).
    traj = [Trajectory(constant_turn_poses(10.0, 0.0, 4, 0.5), 0.5)]
    # Parked along the lane, its long side 0.1 m from the ego's side: its circumscribed disc
    # (2.44 m) reaches over the lane, the box does not.
    beside = np.array([[10.0, 1.0 + 0.95 + 0.1]])
    row = np.array([[0.0, 4.5, 1.9]])
    n_t = 5
    assert not collision_labels(traj, [beside] * n_t, [np.array([2.44])] * n_t,
                                gt_boxes=[row] * n_t).any()
    np.testing.assert_array_equal(
        collision_labels(traj, [beside] * n_t, [np.array([2.44])] * n_t),
        [[False, True, False, False]])
    # Across the lane ahead (heading 90°): the ego's nose at step 4 is at x = 22.25; the
    # car's near side at 23.2 - 0.95 = 22.25 touches it.
    ahead = np.array([[23.2, 0.0]])
    across = np.array([[np.pi / 2, 4.5, 1.9]])
    labels = collision_labels(traj, [ahead] * n_t, [np.array([2.44])] * n_t,
                              gt_boxes=[across] * n_t)
    np.testing.assert_array_equal(labels, [[False, False, False, True]])
    ahead_gap = np.array([[23.21, 0.0]])
    assert not collision_labels(traj, [ahead_gap] * n_t, [np.array([2.44])] * n_t,
                                gt_boxes=[across] * n_t).any()


def test_multiclass_frame_labels_are_the_union_of_its_classes():
    rng = np.random.default_rng(2)
    trajs = paper_trajectories()
    n_t = 5
    ped = [rng.uniform((0, -8), (25, 8), (6, 2)) for _ in range(n_t)]
    cars, rows = random_boxes(rng, n_t, 4)
    zeros = np.zeros((n_t, 4, 4))
    walkers = Frame(zeros, zeros > 0, ped, "s", 10.0)
    vehicles = Frame(zeros, zeros > 0, cars, "s", 10.0, object_class="vehicle", gt_boxes=rows)
    both = frame_collision_labels(trajs, MultiClassFrame([walkers, vehicles]))
    a = collision_labels(trajs, ped, walkers.gt_radii)
    b = collision_labels(trajs, cars, vehicles.gt_radii, gt_boxes=rows)
    np.testing.assert_array_equal(both, a | b)
    np.testing.assert_array_equal(frame_collision_labels(trajs, vehicles), b)
    assert (a & ~b).any() and (b & ~a).any()  # both classes matter


def test_bad_boxes_name_the_argument():
    trajs = paper_trajectories()
    gt = [np.zeros((1, 2))] * 5
    radii = [np.ones(1)] * 5
    good = np.array([[0.0, 4.5, 1.9]])
    for bad, match in (([good] * 4, "gt_boxes must hold one entry"),
                       ([good] * 4 + [np.zeros((1, 2))], r"gt_boxes\[4\] must have shape"),
                       ([good] * 4 + [np.array([[0.0, 0.0, 1.9]])], r"gt_boxes\[4\]"),
                       ([good] * 4 + [np.array([[np.nan, 4.5, 1.9]])], r"gt_boxes\[4\]"),
                       ([good] * 4 + [np.zeros((2, 3))], r"gt_boxes\[4\]")):
        with pytest.raises(ValueError, match=match):
            collision_labels(trajs, gt, radii, gt_boxes=bad)


# ---------------------------------------------------------------------------------------------
# 2. The optimisers' box support
def test_box_support_bounds_every_heading_of_the_interval():
    rng = np.random.default_rng(3)
    for _ in range(300):
        length, width = rng.uniform(0.3, 6.0, 2)
        heading, spread = rng.uniform(-4, 4), rng.choice([0.0, rng.uniform(0, 1.2)])
        phi = rng.uniform(-np.pi, np.pi)
        d = np.array([np.cos(phi), np.sin(phi)])
        thetas = np.linspace(heading - spread, heading + spread, 2001)
        dense = float(np.max(sampled_corners(length, width, thetas) @ d))
        got = float(box_support(length, width, heading, d, spread))
        assert got >= dense - 1e-12
        # The dense sweep misses the maximum by at most R (1 - cos(step / 2)).
        step = 2 * spread / 2000
        assert got - dense <= 0.5 * math.hypot(length, width) * (1 - math.cos(step / 2)) + 1e-12
        assert got <= 0.5 * math.hypot(length, width) + 1e-12


def test_object_steps_reach_discs_exactly_and_boxes_by_their_support():
    cov = np.diag([0.4, 0.1])
    car = BoxExtent(**CAR, heading=0.3, heading_sd=0.02)
    dets = [[Detection([10, 2], cov, 0.9, t=t, track_id=0, extent=car),
             Detection([12, -3], cov, 0.5, t=t, track_id=1),
             Detection([15, 0], cov, 0.7, t=t, extent=Extent((0.2, 0.45), (0.5, 0.5)))]
            for t in range(3)]
    objs, _ = object_steps(Perception(dets, footprint_radius=0.31), 2)
    rng = np.random.default_rng(4)
    dirs = rng.normal(size=(len(objs), 7, 2))
    dirs /= np.hypot(dirs[..., 0], dirs[..., 1])[..., None]
    got = reaches(objs, dirs)
    for i, o in enumerate(objs):
        np.testing.assert_array_equal(got[i], o.reach(dirs[i]))
        if o.box is None:
            assert np.all(got[i] == o.radius)  # exactly the disc radius
        else:
            assert o.box == (4.5, 1.9, 0.3, HEADING_SIGMAS * 0.02)
            np.testing.assert_allclose(got[i], box_support(4.5, 1.9, 0.3, dirs[i], 0.1))
    assert [o.radius for o in objs[:3]] == [car.circumscribed_radius, 0.31, 0.45]


def box_ahead(mu=40.0, sd=1.0, presence=0.8, heading=0.0, n_timesteps=21, heading_sd=0.0):
    car = BoxExtent(**CAR, heading=heading, heading_sd=heading_sd)
    per_t = [[Detection([mu, 0.0], np.diag([sd**2, 0.04]), presence, t=t, track_id=0,
                        extent=car)] for t in range(n_timesteps)]
    return Perception(per_t, dt=0.5, footprint_radius=RADIUS)


@pytest.mark.parametrize("heading, half", [(0.0, 4.5 / 2), (np.pi / 2, 1.9 / 2)])
def test_speed_profile_stops_at_the_box_closed_form(heading, half):
    # A static car on the lane, along it or across it: the grown footprint reaches it when
    # s + L/2 + half >= x, half the car's extent along the path (not its 2.44 m half
    # diagonal), so s* = mu - L/2 - half - sd Q^{-1}(budget / p).
    mu, sd, p, budget = 40.0, 1.0, 0.8, 0.01
    path = Trajectory(constant_turn_poses(10.0, 0.0, 20, 0.5), 0.5)
    plan = optimize_speed(box_ahead(mu, sd, p, heading), path, budget)
    exact = mu - FOOT.length / 2 - half - sd * stats.norm.isf(budget / p)
    s_final = plan.info["arc_positions"][-1]
    assert plan.status == "ok"
    assert exact - 0.05 * sd <= s_final <= exact + 1e-6
    assert plan.risk.total == pytest.approx(p * stats.norm.sf((mu - 2.25 - half - s_final) / sd))


def test_mpc_and_the_constraint_layer_stop_at_the_box_closed_form():
    mu, sd, p, budget = 40.0, 1.0, 0.8, 0.05
    exact = mu - FOOT.length / 2 - 4.5 / 2 - sd * stats.norm.isf(budget / p)
    ref = Trajectory(constant_turn_poses(10.0, 0.0, 20, 0.5), 0.5)
    plan = plan_mpc(box_ahead(mu, sd, p), np.array([0.0, 0.0, 0.0, 10.0]), ref, budget)
    assert plan.status == "ok" and plan.info["source"] == "mpc"
    # The MPC's smoothed support costs at most (W/2) 0.05 m (as for discs).
    assert exact - 0.1 <= plan.trajectory.poses[-1, 0] <= exact + 1e-4
    # The layer's exact re-check of poses at the closed-form point claims the budget.
    n = 4
    cc = ChanceConstraints(box_ahead(20.0, sd, p, n_timesteps=n + 1), budget)
    stop = 20.0 - FOOT.length / 2 - 4.5 / 2 - sd * stats.norm.isf(budget / p)
    poses = np.column_stack([np.linspace(0, stop, n + 1), np.zeros(n + 1), np.zeros(n + 1)])
    assert cc.risk(poses).detected == pytest.approx(budget, rel=1e-6)


def sampled_corners(length, width, headings):
    """Corners (n, 4, 2) of a box at each heading: rotate the half sides by hand."""
    half = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]]) * [length / 2, width / 2]
    c, s = np.cos(headings)[:, None], np.sin(headings)[:, None]
    return np.stack([c * half[:, 0] - s * half[:, 1], s * half[:, 0] + c * half[:, 1]], axis=-1)


def sampled_box_collisions(perception, trajectory, n_worlds, rng):
    """Worlds in which some sampled object (boxes as boxes, at their sampled headings) meets
    the area the footprint sweeps in a step, timestep k against step k."""
    detected = sample_detected(perception, n_worlds, rng)
    hit = np.zeros(n_worlds, dtype=bool)
    for k, region in enumerate(trajectory.step_corridors(FOOT), start=1):
        s = detected[min(k, perception.n_timesteps - 1)]
        x0, y0, x1, y1 = region.bounds
        for i in range(s.present.shape[1]):
            # Only objects whose circumscribed disc reaches the region's bounding box can meet
            # it (a cheap cut; the test below is exact).
            c, r = s.centres[:, i], s.radii[:, i]
            worlds = np.flatnonzero(s.present[:, i] & (c[:, 0] >= x0 - r) & (c[:, 0] <= x1 + r)
                                    & (c[:, 1] >= y0 - r) & (c[:, 1] <= y1 + r))
            if not len(worlds):
                continue
            if s.is_box[i]:
                meet = shapely.intersects(region, shapely.polygons(
                    sampled_corners(s.lengths[i], s.widths[i], s.headings[worlds, i])
                    + s.centres[worlds, i, None]))
            else:
                meet = (shapely.distance(region, shapely.points(s.centres[worlds, i]))
                        <= s.radii[worlds, i])
            hit[worlds[meet]] = True
    return hit


def traffic(n_timesteps=21, heading_sd=0.1):
    """A car parked beside the lane (long side 0.6 m from the ego's, 6 lateral sd) and one on
    the lane ahead, turned by 0.4 rad with an uncertain heading."""
    return Perception([[
        Detection([22.0, 2.55], np.diag([0.3, 0.01]), 0.9, t=t, track_id=0,
                  extent=BoxExtent(**CAR, heading=0.02, heading_sd=0.03)),
        Detection([40.0, 0.5], np.diag([1.0, 0.1]), 0.8, t=t, track_id=1,
                  extent=BoxExtent(**CAR, heading=0.4, heading_sd=heading_sd))]
        for t in range(n_timesteps)], dt=0.5, footprint_radius=RADIUS)


def test_claims_bound_the_sampled_box_collision_rate():
    perc = traffic()
    path = Trajectory(constant_turn_poses(10.0, 0.0, 20, 0.5), 0.5)
    rng = np.random.default_rng(5)
    n = 20_000
    for budget in (0.02, 0.1):
        for plan in (optimize_speed(perc, path, budget),
                     plan_mpc(perc, np.array([0.0, 0.0, 0.0, 10.0]), path, budget)):
            assert plan.status == "ok"
            hits = sampled_box_collisions(perc, plan.trajectory, n, rng)
            rate = hits.mean()
            se = math.sqrt(max(rate * (1 - rate), 1.0 / n) / n)
            assert rate <= plan.risk.total + 3 * se, (budget, plan.risk.total, rate)
            assert plan.risk.total <= budget * (1 + 1e-9)
            if budget == 0.1:
                # Not vacuous: with the car ahead binding, the claim is near the sampled rate
                # (measured 0.099 vs 0.090 for the speed profile, 0.079 vs 0.075 for the MPC).
                assert rate >= 0.75 * plan.risk.total, (plan.risk.total, rate)


def test_the_box_passes_a_car_the_circumscribed_disc_would_stop_for():
    # The parked car alone: its 2.44 m disc would reach 0.89 m into the ego's path; the box
    # leaves 0.6 m (6 lateral sd), so the ego passes at the speed limit with little risk.
    per_t = [[Detection([22.0, 2.55], np.diag([0.3, 0.01]), 0.9, t=t, track_id=0,
                        extent=BoxExtent(**CAR, heading=0.0))] for t in range(21)]
    perc = Perception(per_t, dt=0.5, footprint_radius=RADIUS)
    disc = Perception([[Detection(d.mean, d.cov, 0.9, t=d.t, track_id=0,
                                  extent=Extent.disc(d.extent.circumscribed_radius))
                        for d in ds] for ds in per_t], dt=0.5, footprint_radius=RADIUS)
    path = Trajectory(constant_turn_poses(10.0, 0.0, 20, 0.5), 0.5)
    as_box = optimize_speed(perc, path, 0.01)
    as_disc = optimize_speed(disc, path, 0.01)
    assert as_box.status == as_disc.status == "ok"
    assert as_box.info["arc_positions"][-1] > as_disc.info["arc_positions"][-1] + 20
    hits = sampled_box_collisions(perc, as_box.trajectory, 20_000, np.random.default_rng(6))
    assert hits.mean() <= as_box.risk.total + 3 * math.sqrt(max(hits.mean(), 5e-5) / 20_000)
