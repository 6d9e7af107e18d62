"""Chance-constrained motion planning on calibrated perception.

The planner side of the pipeline, one module per step::

    trajectories.py   footprints, trajectory sets, swept corridors, braking
    risk.py           collision risk of a corridor from region occupancy queries
    plan.py           Plan and Risk (what every planner returns), the planner registry
    select.py         choose among a discrete trajectory set under a risk budget
    conformal.py      a distribution-free risk budget (Learn-then-Test) for every planner
    chance.py         chance constraints: Gaussian tightening, tail bounds, nested events
    constraints.py    the chance constraints for users' own problems (cvxpy, casadi, the exact
                      re-check cc.risk; constraints_path.py: along a fixed path;
                      constraints_casadi.py: a casadi form compiled once), which the
                      optimisers are built on
    allocation.py     the claimed Risk and its allocation over objects and steps
    reference.py      the reference path of the optimisers; horizon and timing checks
    tube.py, swept.py the undetected-object tube; areas swept by planned poses
    braking.py        braking kinematics (every planner's fallback)
    speed.py          convex speed profile along a path (cvxpy + clarabel) on the layer's
                      along-path constraints (speed_events.py: the path's events;
                      speed_program.py: kinematics + the layer's program, compiled once)
    mpc.py            nonlinear MPC (casadi + ipopt; mpc_frame.py, mpc_program.py,
                      mpc_settings.py) on the layer's compiled casadi form
    validate.py       plans and risks against logged ground truth (the Table-1 analogue)
    sweep.py          risk-budget sweeps: verdicts, the oracle, Clopper-Pearson intervals
    plots.py          planner figures
    cli.py            the ``calperun`` command line (one module per command in commands/)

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
    "SweepResult": "calperun_plan.sweep",
    "verdict": "calperun_plan.sweep",
    "RiskGuarantee": "calperun_plan.conformal",
    "fit_guarantee": "calperun_plan.conformal",
    "fit_on_frames": "calperun_plan.conformal_frames",
    "calibration_outcomes": "calperun_plan.conformal_frames",
    "CalibrationOutcomes": "calperun_plan.conformal",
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
