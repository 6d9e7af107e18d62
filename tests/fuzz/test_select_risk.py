"""Property and bad-input fuzzing of trajectories, corridor risk and trajectory selection.

Every generated case has a right answer: a closed form (point pedestrians, whose overlap with a
corridor is 0 or 1, so the risk is ``1 - prod(1 - p_i hit_i)``), Monte Carlo on the
perception's own model (:mod:`perception.sampling`), brute force over the candidates, or an
error of the right type that names the argument.
"""

import numpy as np
import pytest
import shapely
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from calperun_plan.risk import (
    CorridorSet,
    candidate_risks,
    check_timing,
    corridor_risk,
    risk_of,
)
from calperun_plan.select import select_index, select_trajectory
from calperun_plan.trajectories import (
    Footprint,
    Trajectory,
    braking_poses,
    constant_turn_poses,
    trajectory_set,
)
from calperun_plan.validate import simulate_collisions
from perception import Detection, Perception
from perception.gaussian import COV_FLOOR

FUZZ = settings(max_examples=25, deadline=None,
                suppress_health_check=[HealthCheck.too_slow])
RADIUS = 0.25
#: The ROQ grows regions by a 32-gon circumscribing the footprint disc: a point within
#: [RADIUS, GROWN] of a corridor may count as a hit.
GROWN = RADIUS / np.cos(np.pi / 32) + 1e-9

speeds = st.floats(0.5, 15.0)
turns = st.floats(-0.3, 0.3)
steps = st.integers(1, 5)
dts = st.sampled_from([0.25, 0.5, 1.0])
footprints = st.builds(Footprint, st.floats(1.0, 6.0), st.floats(0.5, 3.0))


@st.composite
def trajectory_sets(draw, min_size=1, max_size=4):
    """A few constant-turn candidates with one dt and step count, plus braking."""
    n, dt = draw(steps), draw(dts)
    k = draw(st.integers(min_size, max_size))
    out = [Trajectory(constant_turn_poses(draw(speeds), draw(turns), n, dt), dt, name=str(i))
           for i in range(k)]
    out.append(Trajectory(braking_poses(draw(speeds), draw(st.floats(2.0, 9.0)), n, dt), dt,
                          name="braking", braking=True))
    return out


@st.composite
def point_worlds(draw, n_timesteps=1):
    """Point pedestrians (zero covariance) with presences, one list per timestep."""
    k = draw(st.integers(1, 4))
    per_t = []
    for t in range(n_timesteps):
        # Mostly around the candidates' reach, so that many worlds hit some corridor.
        per_t.append([Detection([draw(st.floats(-3.0, 30.0)), draw(st.floats(-4.0, 4.0))],
                                np.zeros((2, 2)), draw(st.floats(0.0, 1.0)), t=t, track_id=i)
                      for i in range(k)])
    return per_t


#: A zero covariance is floored to COV_FLOOR m² (perception.gaussian): a "point" is a Gaussian
#: of sd 1e-6 m, so within a few sd of the hit distance its mass is anywhere in [0, 1] (0.5 on
#: the dilated edge itself). The closed form decides only points farther than this from it.
POINT_SD_MARGIN = 8 * np.sqrt(COV_FLOOR)


def point_bounds(region, detections):
    """The closed-form risk of point pedestrians against one region: lower (hit when the disc
    meets the region) and upper (hit within the circumscribing polygon's reach), a point
    within ``POINT_SD_MARGIN`` of the hit distance counted as a miss below and a hit above."""
    lo = hi = 1.0
    for d in detections:
        dist = shapely.distance(region, shapely.Point(d.mean))
        p = d.presence_probability
        lo *= 1.0 - p * (dist <= RADIUS - POINT_SD_MARGIN)
        hi *= 1.0 - p * (dist <= GROWN + POINT_SD_MARGIN)
    return 1.0 - lo, 1.0 - hi


# ---------------------------------------------------------------------------------------------
# Risk against closed forms and Monte Carlo
@FUZZ
@given(trajectory_sets(), point_worlds(), footprints)
# A point on the dilated edge of the corridor (mass 0.5 of its floored Gaussian), once found.
@example([Trajectory(np.array([[0.0, 0.0, 0.0], [0.25, 0.0, 0.0]]), 0.25, name="0"),
          Trajectory(np.array([[0.0, 0.0, 0.0], [0.1875, 0.0, 0.0]]), 0.25, name="braking",
                     braking=True)],
         [[Detection([0.0, 0.5], np.zeros((2, 2)), 1.0, t=0, track_id=0)]],
         Footprint(1.0, 0.5))
def test_union_risk_of_point_pedestrians_is_the_closed_form(trajs, per_t, footprint):
    perc = Perception.from_detections(per_t, dt=trajs[0].dt, footprint_radius=RADIUS)
    cs = CorridorSet(trajs, footprint)
    table = candidate_risks(perc, cs, "union")
    for i, region in enumerate(cs.union.geometries):
        lo, hi = point_bounds(region, per_t[0])
        assert lo - 1e-9 <= table.total[i] <= hi + 1e-9
        assert table.undetected[i] == 0.0


@FUZZ
@given(st.data())
def test_boole_risk_of_point_pedestrians_sums_the_per_step_closed_forms(data):
    trajs = data.draw(trajectory_sets(max_size=2))
    n = trajs[0].n_steps
    per_t = data.draw(point_worlds(n_timesteps=n + 1))
    perc = Perception.from_detections(per_t, dt=trajs[0].dt, footprint_radius=RADIUS)
    cs = CorridorSet(trajs)
    table = candidate_risks(perc, cs, "boole")
    for i in range(len(cs)):
        los, his = zip(*(point_bounds(cs.steps[k].geometries[i], per_t[k + 1])
                         for k in range(n)))
        assert np.all(np.array(los) - 1e-9 <= table.per_step[i])
        assert np.all(table.per_step[i] <= np.array(his) + 1e-9)
        assert min(1.0, sum(los)) - 1e-9 <= table.total[i] <= min(1.0, sum(his)) + 1e-9


@settings(max_examples=6, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_union_risk_of_gaussian_pedestrians_matches_monte_carlo(seed):
    rng = np.random.default_rng(seed)
    dets = []
    for _ in range(rng.integers(1, 4)):
        a = rng.uniform(0.2, 1.5, 2)
        rot = np.linalg.qr(rng.normal(size=(2, 2)))[0]
        dets.append(Detection([rng.uniform(3, 25), rng.uniform(-4, 4)],
                              rot @ np.diag(a**2) @ rot.T, rng.uniform(0.1, 1.0)))
    perc = Perception.from_detections([dets], dt=0.5, footprint_radius=RADIUS)
    trajs = trajectory_set((10.0,), tuple(rng.uniform(-0.3, 0.3, 3)), steps=4, dt=0.5)
    cs = CorridorSet(trajs)
    claimed = candidate_risks(perc, cs, "union").total
    n = 4000
    sampled = simulate_collisions(perc, cs, n, np.random.default_rng(seed + 1)).mean(axis=0)
    se = np.sqrt(np.maximum(claimed * (1 - claimed), 1e-4) / n)
    # 4 SE for 4 candidates x 6 draws, plus the circumscribing dilation (a 1 mm strip).
    assert np.all(np.abs(sampled - claimed) <= 4 * se + 2e-3)


# ---------------------------------------------------------------------------------------------
# Selection against brute force
@FUZZ
@given(trajectory_sets(), point_worlds(), st.floats(1e-6, 1 - 1e-6), st.sampled_from(
    ["union", "boole"]))
def test_select_is_the_best_feasible_candidate_by_brute_force(trajs, per_t, budget, bound):
    n = trajs[0].n_steps
    per_t = per_t + [[Detection(d.mean, d.cov, d.presence, t=t, track_id=d.track_id)
                      for d in per_t[0]] for t in range(1, n + 1)]
    perc = Perception.from_detections(per_t, dt=trajs[0].dt, footprint_radius=RADIUS)
    plan = select_trajectory(perc, trajs, budget, bound=bound)
    risks = np.array([corridor_risk(perc, t, bound=bound).total for t in trajs])
    feasible = [i for i in range(len(trajs)) if risks[i] <= budget]
    assert plan.info["index"] in range(len(trajs))
    np.testing.assert_allclose(plan.info["candidate_risks"], risks, atol=1e-12)
    if feasible:
        best = max(trajs[i].progress for i in feasible)
        assert plan.status == "ok" and plan.progress == pytest.approx(best)
        assert plan.risk.total <= budget
    else:
        assert plan.status == "fallback" and plan.trajectory.braking
        assert plan.risk.total == pytest.approx(risks[-1])
    # The per-step split adds up to the total it claims.
    assert plan.risk.per_step.sum() == pytest.approx(plan.risk.total, abs=1e-9) or (
        bound == "boole" and plan.risk.total == 1.0)


@FUZZ
@given(st.lists(st.floats(0.0, 1.0), min_size=1, max_size=8), st.data())
def test_select_index_is_the_lowest_cost_within_budget(risks, data):
    risks = np.array(risks)
    costs = np.array(data.draw(st.lists(st.floats(-10, 10), min_size=len(risks),
                                        max_size=len(risks))))
    budget = data.draw(st.floats(1e-6, 1 - 1e-6))
    fallback = data.draw(st.integers(0, len(risks) - 1))
    j, status = select_index(risks, costs, budget, fallback)
    ok = [i for i in range(len(risks)) if risks[i] <= budget]
    if ok:
        best = min(ok, key=lambda i: (costs[i], risks[i], i))
        assert (j, status) == (best, "ok")
    else:
        assert (j, status) == (fallback, "fallback")


# ---------------------------------------------------------------------------------------------
# Bad input: the right error type, naming the argument
EMPTY = Perception.from_detections([[]] * 5, dt=0.5)
SET = trajectory_set((10.0,), (-0.1, 0.0, 0.1), steps=4, dt=0.5)

bad_budget_values = st.one_of(
    st.sampled_from([0, 0.0, 1, 1.0, float("nan"), float("inf"), -float("inf")]),
    st.floats(max_value=0.0, allow_nan=False), st.floats(min_value=1.0, allow_nan=False))
bad_budget_types = st.one_of(st.text(max_size=5), st.none(), st.booleans(),
                             st.lists(st.floats(0.1, 0.9), max_size=2))


@FUZZ
@given(bad_budget_values)
def test_budget_values_outside_the_open_unit_interval(budget):
    with pytest.raises(ValueError, match="risk_budget"):
        select_trajectory(EMPTY, SET, budget)
    with pytest.raises(ValueError, match="risk_budget"):
        select_index([0.0], [0.0], budget, 0)


@FUZZ
@given(bad_budget_types)
def test_budgets_of_the_wrong_type(budget):
    with pytest.raises(TypeError, match="risk_budget"):
        select_trajectory(EMPTY, SET, budget)


@pytest.mark.parametrize("perception", [None, [], [[]], "perception", 3.0, {"dt": 0.5},
                                        np.zeros((3, 3))])
@pytest.mark.parametrize("call", [
    lambda p: select_trajectory(p, SET, 0.1),
    lambda p: candidate_risks(p, CorridorSet(SET)),
    lambda p: corridor_risk(p, SET[0]),
    lambda p: risk_of(p, CorridorSet(SET), 0),
    lambda p: check_timing(p, 4, 0.5, "union"),
])
def test_perception_of_the_wrong_type(perception, call):
    with pytest.raises(TypeError, match="perception"):
        call(perception)


@pytest.mark.parametrize(("candidates", "error", "match"), [
    (None, TypeError, "candidates"),
    (SET[0], TypeError, "candidates"),
    ("braking", TypeError, "candidates"),
    ([], ValueError, "candidates"),
    ([SET[0], None], TypeError, r"candidates\[1\]"),
    ([SET[0], np.zeros((5, 3))], TypeError, r"candidates\[1\]"),
    (SET[:-1], ValueError, "braking"),
    ([*SET, trajectory_set(steps=3)[0]], ValueError, "steps"),
    ([*SET, trajectory_set(steps=4, dt=0.25)[0]], ValueError, "dt"),
])
def test_bad_trajectory_sets(candidates, error, match):
    with pytest.raises(error, match=match):
        select_trajectory(EMPTY, candidates, 0.1)


@FUZZ
@given(st.sampled_from(["length", "width"]),
       st.one_of(st.floats(max_value=0.0), st.just(float("nan")), st.just(float("inf")),
                 st.text(max_size=3), st.none()))
def test_bad_footprints(name, value):
    with pytest.raises((TypeError, ValueError), match=name):
        Footprint(**{name: value})
    for fp in ((4.5, 2.0), "car", 4.5):
        with pytest.raises(TypeError, match="footprint"):
            select_trajectory(EMPTY, SET, 0.1, footprint=fp)


@FUZZ
@given(st.one_of(st.text(max_size=8).filter(lambda s: s not in ("union", "boole")),
                 st.none(), st.integers(), st.just(["union"])))
def test_bad_bounds(bound):
    error = ValueError if isinstance(bound, str) else TypeError
    for call in (lambda: select_trajectory(EMPTY, SET, 0.1, bound=bound),
                 lambda: candidate_risks(EMPTY, CorridorSet(SET), bound),
                 lambda: corridor_risk(EMPTY, SET[0], bound=bound)):
        with pytest.raises(error, match="bound"):
            call()


@FUZZ
@given(dts, st.sampled_from([0.2, 0.5, 0.75, 2.0]), steps, st.integers(1, 6))
def test_timing_dt_and_timesteps(traj_dt, perc_dt, n_steps, n_timesteps):
    perc = Perception.from_detections([[]] * n_timesteps, dt=perc_dt)
    traj = trajectory_set((5.0,), (0.0,), steps=n_steps, dt=traj_dt)[0]
    for bound in ("union", "boole"):
        if traj_dt != perc_dt:
            with pytest.raises(ValueError, match="dt"):
                corridor_risk(perc, traj, bound=bound)
            with pytest.raises(ValueError, match="dt"):
                check_timing(perc, n_steps, traj_dt, bound)
        elif bound == "boole" and n_timesteps < n_steps + 1:
            with pytest.raises(ValueError, match="n_timesteps"):
                corridor_risk(perc, traj, bound=bound)
        else:
            check_timing(perc, n_steps, traj_dt, bound)
            assert corridor_risk(perc, traj, bound=bound).total == 0.0


@pytest.mark.parametrize(("args", "error", "match"), [
    ((0, 0.5, "union"), ValueError, "n_steps"),
    ((-2, 0.5, "union"), ValueError, "n_steps"),
    ((2.5, 0.5, "union"), TypeError, "n_steps"),
    (("4", 0.5, "union"), TypeError, "n_steps"),
    ((4, 0.0, "union"), ValueError, "dt"),
    ((4, float("nan"), "union"), ValueError, "dt"),
    ((4, "0.5", "union"), TypeError, "dt"),
    ((4, 0.5, "max"), ValueError, "bound"),
])
def test_check_timing_arguments(args, error, match):
    with pytest.raises(error, match=match):
        check_timing(EMPTY, *args)


def test_risk_of_index_and_table():
    cs = CorridorSet(SET)
    table = candidate_risks(EMPTY, cs, "union")
    for i, error in ((len(SET), ValueError), (-1, ValueError), (1.0, TypeError),
                     ("0", TypeError)):
        with pytest.raises(error, match="i must"):
            risk_of(EMPTY, cs, i, "union", table)
    with pytest.raises(ValueError, match="bound"):
        risk_of(EMPTY, cs, 0, "boole", table)
    with pytest.raises(ValueError, match="bound"):
        select_trajectory(EMPTY, cs, 0.1, bound="boole", table=table)
    with pytest.raises(TypeError, match="table"):
        select_trajectory(EMPTY, cs, 0.1, table=table.total)
    short = candidate_risks(EMPTY, CorridorSet(SET[1:]), "union")
    with pytest.raises(ValueError, match="table"):
        select_trajectory(EMPTY, cs, 0.1, table=short)
