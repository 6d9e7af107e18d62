"""Chance-constrained motion planning on calibrated perception."""

from calperun_plan.trajectories import (
    Footprint,
    Trajectory,
    paper_trajectories,
    trajectory_set,
)

__all__ = ["Footprint", "Trajectory", "paper_trajectories", "trajectory_set"]
