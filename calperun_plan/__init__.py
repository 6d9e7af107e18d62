"""Chance-constrained motion planning on calibrated perception.

The planner side of the pipeline, one module per step::

    trajectories.py   footprints, trajectory sets, swept corridors
    risk.py           collision risk of a corridor from region occupancy queries
    plan.py           Plan and Risk (what every planner returns), the planner registry
    select.py         choose among a discrete trajectory set under a risk budget
    chance.py         chance constraints: Gaussian tightening, risk allocation, tail bounds
    speed.py          convex speed profile along a path (cvxpy + clarabel)
    mpc.py            nonlinear MPC (casadi + ipopt)
    validate.py       plans and risks against logged ground truth; risk-budget sweeps
    cli.py            the ``calperun`` command line

The optimising planners and the validation pull in cvxpy, casadi and matplotlib, so their names
are imported on first use.
"""

import importlib

from calperun_plan.plan import Plan, Risk, get_planner, planner_names, register_planner
from calperun_plan.risk import CorridorSet, candidate_risks, corridor_risk
from calperun_plan.select import select_trajectory
from calperun_plan.trajectories import (
    Footprint,
    Trajectory,
    paper_trajectories,
    trajectory_set,
)

_LAZY = {
    "optimize_speed": "calperun_plan.speed",
    "SpeedLimits": "calperun_plan.speed",
    "SpeedSettings": "calperun_plan.speed",
    "plan_mpc": "calperun_plan.mpc",
    "MPCSettings": "calperun_plan.mpc",
    "MPCLimits": "calperun_plan.mpc",
    "MPCWeights": "calperun_plan.mpc",
    "SolverOptions": "calperun_plan.mpc",
    "Vehicle": "calperun_plan.mpc",
    "evaluate_logs": "calperun_plan.validate",
    "collision_labels": "calperun_plan.validate",
    "clopper_pearson": "calperun_plan.validate",
    "simulate_collisions": "calperun_plan.validate",
}

__all__ = [
    "CorridorSet",
    "Footprint",
    "Plan",
    "Risk",
    "Trajectory",
    "candidate_risks",
    "corridor_risk",
    "get_planner",
    "paper_trajectories",
    "planner_names",
    "register_planner",
    "select_trajectory",
    "trajectory_set",
    *sorted(_LAZY),
]


def __getattr__(name):
    if name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted(__all__)
