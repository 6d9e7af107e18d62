"""Property fuzzing of the along-path layer in a user's problem: whatever the scene, a solution
stays a forward drive within reach, and its exact claim is at most what the program charged
(which is at most the budget) and at least the exact collision probability of its corridor."""

import cvxpy as cp
import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from shapely.geometry import box

from calperun_plan.constraints import ChanceConstraints
from calperun_plan.reference import ReferencePath
from calperun_plan.trajectories import Footprint, Trajectory, constant_turn_poses
from perception import Detection, Perception
from perception.sampling import PoissonUndetected

N, DT, V0 = 5, 0.5, 8.0
FUZZ = settings(max_examples=10, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.too_slow])


def scene(turn, objects, undetected):
    ref = ReferencePath(constant_turn_poses(10.0, turn, 2 * N, DT), 60.0)
    per_t = []
    for t in range(N + 1):
        row = []
        for i, (along, across, drift, sd, p) in enumerate(objects):
            q = ref.pose(along)[0]
            normal = np.array([-np.sin(q[2]), np.cos(q[2])])
            row.append(Detection(q[:2] + normal * (across + drift * DT * t),
                                 np.eye(2) * sd**2 * (1 + 0.1 * t), p, t=t, track_id=i))
        per_t.append(row)
    und = PoissonUndetected(box(-10, -30, 60, 30), 2e-5) if undetected else None
    return Perception(per_t, und, dt=DT, footprint_radius=0.25)


objects = st.lists(st.tuples(st.floats(10.0, 40.0), st.floats(-4.0, 4.0), st.floats(-1.5, 1.5),
                             st.floats(0.2, 1.5), st.floats(0.05, 1.0)), min_size=1, max_size=3)


@FUZZ
@given(turn=st.sampled_from([0.0, 0.03, -0.06]), objs=objects, undetected=st.booleans(),
       budget=st.sampled_from([0.01, 0.05]), mode=st.sampled_from(["static", "per_step"]))
def test_claim_is_bounded_by_the_program_and_bounds_the_corridor(turn, objs, undetected,
                                                                 budget, mode):
    perc = scene(turn, objs, undetected)
    cc = ChanceConstraints(perc, budget, undetected=mode)
    s, v, a = cp.Variable(N), cp.Variable(N + 1), cp.Variable(N)
    reach = 6.0 * np.arange(1, N + 1)
    cons = [v[0] == V0, v[1:] == v[:-1] + DT * a, a >= -6.0, a <= 2.5, v >= 0, v <= 11.0,
            s[0] == DT * (v[0] + v[1]) / 2]
    cons += [s[k] == s[k - 1] + DT * (v[k] + v[k + 1]) / 2 for k in range(1, N)]
    cons += cc.cvxpy_path(s, constant_turn_poses(10.0, turn, 2 * N, DT), reach=reach)
    problem = cp.Problem(cp.Maximize(s[N - 1] + 0.1 * cp.sum(s) / N), cons)
    assert problem.is_dpp()
    sol = cc.path_constraints.solve(problem)
    if sol is None:
        return  # braking is the user's fallback; nothing is claimed
    assert sol.s[0] >= -1e-7 and np.all(np.diff(sol.s) >= -1e-7)
    assert np.all(sol.s <= reach + 1e-6)
    claim = cc.path_constraints.risk(sol.s, sol.allocated)
    assert 0.0 <= claim.total <= 1.0
    assert claim.total <= sol.allocated + 1e-7
    assert sol.allocated <= budget * (1 + 1e-6)
    # The claim bounds the collision probability of each step's swept area at its timestep
    # (the perception's own ROQ), computed for a slightly smaller footprint against the
    # sweep's outward rounding.
    poses = cc.path_constraints.poses(sol.s)
    areas = Trajectory(poses, DT).step_corridors(Footprint(4.4, 1.9))
    worst = max(float(perc.occupancy(area, min(k, perc.n_timesteps - 1)))
                for k, area in enumerate(areas, start=1))
    assert worst <= claim.total + 1e-9
