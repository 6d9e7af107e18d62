"""Footprints, trajectory sets and corridors, checked against closed-form circle geometry."""

import numpy as np
import pytest
import shapely
from shapely.geometry import Polygon

from calperun_plan.trajectories import (
    CORRIDOR_TOLERANCE,
    PAPER_TURN_RATES,
    Footprint,
    Trajectory,
    _simplify_outward,
    braking_poses,
    paper_trajectories,
    trajectory_set,
)


def arc_pose(speed, turn_rate, dt, s):
    """Pose after travelling for ``s`` steps (fractional) along a constant-turn arc from the
    origin: a circle of radius r = speed*dt/turn_rate, written out independently of the code."""
    if abs(turn_rate) < 1e-12:
        return np.array([speed * dt * s, 0.0, 0.0])
    r = speed * dt / turn_rate
    th = turn_rate * s
    return np.array([r * np.sin(th), r * (1 - np.cos(th)), th])


def rectangle(pose, length, width):
    x, y, th = pose
    c, s = np.cos(th), np.sin(th)
    local = [(length / 2, width / 2), (-length / 2, width / 2), (-length / 2, -width / 2),
             (length / 2, -width / 2)]
    return Polygon([(x + c * a - s * b, y + s * a + c * b) for a, b in local])


# ---------------------------------------------------------------------------------------------
def test_footprint_corners_match_rotated_rectangle():
    fp = Footprint(4.0, 2.0)
    pose = (1.0, -2.0, 0.7)
    got = Polygon(fp.corners(np.array(pose)))
    assert got.symmetric_difference(rectangle(pose, 4.0, 2.0)).area < 1e-12
    assert fp.circumradius == pytest.approx(np.hypot(2.0, 1.0))


@pytest.mark.parametrize("kw", [{"length": 0}, {"width": -1.0}, {"length": float("nan")},
                                {"width": float("inf")}, {"length": "4.5"}])
def test_footprint_rejects_bad_sizes(kw):
    name = next(iter(kw))
    with pytest.raises((ValueError, TypeError), match=name):
        Footprint(**kw)


def test_paper_set_geometry():
    trajs = paper_trajectories()
    assert len(trajs) == 26
    assert [t.braking for t in trajs] == [False] * 25 + [True]
    rates = np.array(PAPER_TURN_RATES)
    # -0.3 .. 0.3 rad per step in steps of 0.025, symmetric about zero.
    np.testing.assert_allclose(rates, np.linspace(-0.3, 0.3, 25), atol=1e-12)
    for t, w in zip(trajs[:25], rates):
        assert t.n_steps == 4 and t.dt == 0.5
        # Every step is an arc of 5 m (10 m/s for 0.5 s), whose chord is 2 r sin(w/2).
        chord = 5.0 if w == 0 else 2 * (5.0 / w) * np.sin(w / 2)
        np.testing.assert_allclose(t.step_lengths, abs(chord), rtol=1e-12)
        for k in range(5):
            np.testing.assert_allclose(t.poses[k], arc_pose(10.0, w, 0.5, k), atol=1e-12)
    # Mirrored: the trajectory of -w is the one of +w reflected in the x axis.
    for i in range(12):
        a, b = trajs[i].poses, trajs[24 - i].poses
        np.testing.assert_allclose(a[:, 0], b[:, 0], atol=1e-12)
        np.testing.assert_allclose(a[:, 1:], -b[:, 1:], atol=1e-12)
    # The straight one reaches 20 m; the sharpest turn r sin(1.2) with r = 5/0.3.
    assert trajs[12].progress == pytest.approx(20.0)
    assert trajs[0].progress == pytest.approx(5 / 0.3 * np.sin(1.2))
    without = paper_trajectories(include_braking=False)
    assert len(without) == 25 and not any(t.braking for t in without)


def test_braking_trajectory_is_constant_deceleration_to_a_stop():
    trajs = trajectory_set(speeds=(8.0,), turn_rates=(0.0,), steps=6, dt=0.5,
                           braking_deceleration=4.0)
    brake = trajs[-1]
    assert brake.braking and not trajs[0].braking
    t = np.arange(7) * 0.5
    # x(t) = v t - a t^2 / 2 until v/a = 2 s, then standing at v^2 / (2a) = 8 m.
    expected = np.where(t < 2.0, 8 * t - 2 * t**2, 8.0)
    np.testing.assert_allclose(brake.poses[:, 0], expected, atol=1e-12)
    np.testing.assert_allclose(brake.poses[:, 1:], 0.0)
    np.testing.assert_allclose(braking_poses(8.0, 4.0, 6, 0.5), brake.poses)
    # Starts from the fastest speed unless told otherwise.
    fast = trajectory_set(speeds=(5.0, 10.0), turn_rates=(0.1,), steps=2, dt=0.5)
    assert fast[-1].poses[1, 0] == pytest.approx(10 * 0.5 - 0.5 * 6.0 * 0.25)
    assert len(fast) == 3


@pytest.mark.parametrize("index", [0, 3, 9, 12, 20, 24, 25])
def test_corridor_contains_every_footprint_along_the_path(index):
    fp = Footprint()
    traj = paper_trajectories()[index]
    corridor = traj.corridor(fp)
    steps = traj.step_corridors(fp)
    assert len(steps) == traj.n_steps
    slack = 1e-9
    for k in range(1, traj.n_steps + 1):
        p0, p1 = traj.poses[k - 1], traj.poses[k]
        for f in np.linspace(0.0, 1.0, 41):
            if traj.braking:
                # Straight line: interpolating x is exact.
                pose = p0 + f * (p1 - p0)
            else:
                w = PAPER_TURN_RATES[index]
                pose = arc_pose(10.0, w, 0.5, k - 1 + f)
            box = rectangle(pose, fp.length, fp.width)
            assert shapely.buffer(steps[k - 1], slack).covers(box), (k, f)
            assert shapely.buffer(corridor, slack).covers(box), (k, f)


def test_corridor_is_tight():
    """The outward simplification adds at most a few tolerances around the exact sweep."""
    fp = Footprint(4.5, 2.0)
    straight = paper_trajectories()[12]
    exact = shapely.box(-2.25, -1.0, 22.25, 1.0)
    corridor = straight.corridor(fp)
    assert corridor.covers(exact)
    assert corridor.area - exact.area < 3 * CORRIDOR_TOLERANCE * exact.length
    # A turning corridor: larger than the straight one's exact area but not by much more
    # than the extra width swept by the turning corners.
    turning = paper_trajectories()[0].corridor(fp)
    assert exact.area < turning.area < 1.3 * exact.area


def test_trajectory_properties():
    poses = np.array([[0, 0, 0], [3, 4, 0.1], [6, 8, 0.2]], dtype=float)
    traj = Trajectory(poses, 0.5, name="x")
    assert traj.n_steps == 2
    np.testing.assert_allclose(traj.times, [0, 0.5, 1.0])
    np.testing.assert_allclose(traj.step_lengths, [5, 5])
    assert traj.arc_length == pytest.approx(10)
    assert traj.progress == pytest.approx(6)
    with pytest.raises(ValueError):
        traj.poses[0, 0] = 1.0  # read-only


@pytest.mark.parametrize(
    ("poses", "dt", "match"),
    [
        (np.full((5, 3), np.nan), 0.5, "poses"),
        (np.array([[0, 0, 0], [1, np.inf, 0]]), 0.5, "poses"),
        (np.zeros((5, 2)), 0.5, "poses"),
        (np.zeros((1, 3)), 0.5, "poses"),
        (np.zeros((3, 3)), 0.0, "dt"),
        (np.zeros((3, 3)), float("nan"), "dt"),
        (np.zeros((3, 3)), -0.5, "dt"),
        (np.zeros((3, 3)), "0.5", "dt"),
    ],
)
def test_trajectory_rejects_bad_input(poses, dt, match):
    with pytest.raises((ValueError, TypeError), match=match):
        Trajectory(poses, dt)


@pytest.mark.parametrize(
    ("kw", "match"),
    [
        ({"speeds": ()}, "speeds"),
        ({"speeds": (-1.0,)}, "speeds"),
        ({"speeds": (np.nan,)}, "speeds"),
        ({"turn_rates": ()}, "turn_rates"),
        ({"turn_rates": (np.inf,)}, "turn_rates"),
        ({"steps": 0}, "steps"),
        ({"steps": 2.5}, "steps"),
        ({"dt": 0.0}, "dt"),
        ({"braking_deceleration": 0.0}, "braking_deceleration"),
        ({"dt": None}, "dt"),
        ({"braking_deceleration": "6"}, "braking_deceleration"),
    ],
)
def test_trajectory_set_rejects_bad_input(kw, match):
    with pytest.raises((ValueError, TypeError), match=match):
        trajectory_set(**kw)


@pytest.mark.parametrize("index", [0, 7, 12, 25])
def test_prefix_corridors_are_nested_and_end_in_the_corridor(index):
    fp = Footprint()
    traj = paper_trajectories()[index]
    prefixes = traj.prefix_corridors(fp)
    steps = traj.step_corridors(fp)
    assert len(prefixes) == traj.n_steps
    assert prefixes[-1] is traj.corridor(fp)
    for k in range(traj.n_steps):
        grown = shapely.buffer(prefixes[k], 1e-9)
        for j in range(k + 1):
            assert grown.covers(steps[j])
        if k:
            assert grown.covers(prefixes[k - 1])
        # Not much more than the steps it covers.
        exact = shapely.union_all(steps[: k + 1])
        assert prefixes[k].area - exact.area < 5 * CORRIDOR_TOLERANCE * exact.length


def creeping_turn(n_steps):
    """Poses of a footprint turning on the spot while creeping forward 0.1 mm per step."""
    k = np.arange(n_steps + 1)
    return np.column_stack([k * 1e-4, np.zeros(n_steps + 1), k * 1e-3])


def test_simplification_contains_its_input_where_geos_oversteps_the_tolerance():
    # GEOS's topology-preserving simplification of this union moves one vertex about 1.08 cm,
    # past the 1 cm tolerance: growing back by the tolerance alone left a sliver uncovered.
    union = shapely.union_all(Trajectory(creeping_turn(13), 0.5).step_corridors(Footprint()))
    simplified = _simplify_outward(union)
    assert shapely.buffer(simplified, 1e-9).covers(union)
    assert simplified.area - union.area < 2 * CORRIDOR_TOLERANCE * union.length


def gentle_curve(n_steps, spacing=1.0, curvature=0.02):
    """Poses every ``spacing`` metres along a circle (the speed planner's stopping points)."""
    th = curvature * spacing * np.arange(n_steps + 1)
    return np.column_stack([np.sin(th) / curvature, (1 - np.cos(th)) / curvature, th])


@pytest.mark.parametrize("poses", [gentle_curve(60), gentle_curve(30, spacing=0.01),
                                   creeping_turn(20)], ids=["curve", "short-steps", "creep"])
def test_prefix_corridors_do_not_inflate_with_the_number_of_steps(poses):
    from calperun_plan.trajectories import PREFIX_MARGIN

    fp = Footprint()
    traj = Trajectory(poses, 1.0)
    steps = traj.step_corridors(fp)
    prefixes = traj.prefix_corridors(fp)
    exact = steps[0]
    for k, prefix in enumerate(prefixes):
        if k:
            exact = shapely.union(exact, steps[k])
            assert shapely.buffer(prefix, 1e-9).covers(prefixes[k - 1])
        assert shapely.buffer(prefix, 1e-9).covers(exact)
        # Farthest reach of the prefix outside the exact sweep of its steps: the margin of the
        # clip before the last step, the corridor's simplification at the last.
        outline = shapely.segmentize(prefix.exterior, 0.02)
        reach = shapely.distance(shapely.points(shapely.get_coordinates(outline)), exact).max()
        if k < len(prefixes) - 1:
            assert reach <= PREFIX_MARGIN + 1e-9
            assert prefix.area - exact.area < PREFIX_MARGIN * exact.length
        else:
            assert reach < 3 * CORRIDOR_TOLERANCE
            assert prefix.area - exact.area < 1.5 * CORRIDOR_TOLERANCE * exact.length


# ---------------------------------------------------------------------------------------------
# Headings wrapped at ±π
def wrap(h):
    """Headings wrapped to (-π, π], as a logger writes them."""
    return np.angle(np.exp(1j * np.asarray(h)))


def rotate_poses(poses, angle):
    c, s = np.cos(angle), np.sin(angle)
    x, y = poses[:, 0], poses[:, 1]
    return np.stack([c * x - s * y, s * x + c * y, poses[:, 2] + angle], axis=1)


@pytest.mark.parametrize("turn", [0.0, 0.2, -0.3])
def test_heading_across_pi_sweeps_the_same_corridor(turn):
    from calperun_plan.trajectories import constant_turn_poses

    fp = Footprint()
    base = constant_turn_poses(10.0, turn, 4, 0.5)  # heading 0 .. 4 turn, far from ±π
    # Rotate so that the heading crosses ±π mid-trajectory, then wrap it as a log would.
    angle = np.pi - 2 * turn - 0.05
    crossing = rotate_poses(base, angle)
    crossing[:, 2] = wrap(crossing[:, 2])
    assert np.any(np.abs(np.diff(crossing[:, 2])) > np.pi) or turn == 0.0
    ref = Trajectory(base, 0.5).corridor(fp)
    got = Trajectory(crossing, 0.5).corridor(fp)
    back = shapely.affinity.rotate(got, -angle, origin=(0, 0), use_radians=True)
    # A spin at the wrap sweeps a disc tens of metres across. Both corridors lie outside the
    # exact sweep by at most about the simplification tolerance (√2 of it at mitred corners),
    # so they differ by a few tolerances in distance and a perimeter's strip of it in area.
    assert abs(got.area - ref.area) <= ref.length * CORRIDOR_TOLERANCE
    assert back.hausdorff_distance(ref) <= 3 * CORRIDOR_TOLERANCE


def test_heading_change_is_the_shorter_turn():
    from calperun_plan.trajectories import heading_change

    np.testing.assert_allclose(heading_change(3.1, -3.1), 2 * np.pi - 6.2, atol=1e-12)
    np.testing.assert_allclose(heading_change(-3.1, 3.1), -(2 * np.pi - 6.2), atol=1e-12)
    np.testing.assert_allclose(heading_change(0.0, 0.3 + 4 * np.pi), 0.3, atol=1e-12)
    np.testing.assert_allclose(heading_change(1.0, 0.2), -0.8, atol=1e-12)


def test_step_corridor_of_a_wrapped_step_is_one_car_wide():
    # One step straight along -x, its headings logged as +π and -π.
    fp = Footprint()
    poses = np.array([[0.0, 0.0, np.pi], [-5.0, 0.0, -np.pi]])
    step = Trajectory(poses, 0.5).step_corridors(fp)[0]
    exact = shapely.geometry.box(-5.0 - 2.25, -1.0, 2.25, 1.0)
    assert step.symmetric_difference(exact).area < 0.05


# ---------------------------------------------------------------------------------------------
# Braking
@pytest.mark.parametrize(("v", "a", "dt"), [(8.0, 4.0, 0.5), (0.0, 6.0, 0.5), (10.0, 6.0, 0.3),
                                            (3.0, 9.0, 1.0)])
def test_braking_starts_at_the_origin_and_stops_at_v2_over_2a(v, a, dt):
    from calperun_plan.trajectories import braking_distances

    poses = braking_poses(v, a, 8, dt)
    np.testing.assert_array_equal(poses[0], [0.0, 0.0, 0.0])
    # Independent: integrate the speed v(t) = max(v - a t, 0) by fine trapezoids.
    fine = np.linspace(0, 8 * dt, 80001)
    speed = np.maximum(v - a * fine, 0.0)
    dist = np.concatenate([[0], np.cumsum(0.5 * (speed[1:] + speed[:-1]) * np.diff(fine))])
    np.testing.assert_allclose(poses[:, 0], dist[::10000], atol=1e-6)
    assert np.all(np.diff(poses[:, 0]) >= 0)
    assert poses[-1, 0] == pytest.approx(v * v / (2 * a))  # stopped within 8 steps here
    np.testing.assert_array_equal(braking_distances(v, a, np.arange(9) * dt), poses[:, 0])


def test_braking_follows_the_start_heading():
    poses = braking_poses(8.0, 4.0, 4, 0.5, start=(1.0, 2.0, np.pi / 2))
    np.testing.assert_allclose(poses[:, 0], 1.0, atol=1e-12)
    np.testing.assert_allclose(poses[:, 1], 2.0 + np.array([0, 3.5, 6, 7.5, 8]), atol=1e-12)
    np.testing.assert_allclose(poses[:, 2], np.pi / 2)


@pytest.mark.parametrize(
    ("call", "error", "match"),
    [
        (lambda: braking_poses(-1.0, 6.0, 4, 0.5), ValueError, "speed"),
        (lambda: braking_poses(float("nan"), 6.0, 4, 0.5), ValueError, "speed"),
        (lambda: braking_poses("8", 6.0, 4, 0.5), TypeError, "speed"),
        (lambda: braking_poses(8.0, 0.0, 4, 0.5), ValueError, "deceleration"),
        (lambda: braking_poses(8.0, -6.0, 4, 0.5), ValueError, "deceleration"),
        (lambda: braking_poses(8.0, 6.0, 0, 0.5), ValueError, "steps"),
        (lambda: braking_poses(8.0, 6.0, 4, 0.0), ValueError, "dt"),
        (lambda: braking_poses(8.0, 6.0, 4, 0.5, start=(0, 0)), ValueError, "start"),
        (lambda: trajectory_set(initial_speed=-2.0), ValueError, "initial_speed"),
        (lambda: trajectory_set(initial_speed="fast"), TypeError, "initial_speed"),
    ],
)
def test_braking_rejects_bad_input(call, error, match):
    with pytest.raises(error, match=match):
        call()
