"""Braking at constant deceleration to a stop: the optimisers' fallback and the bound on where
an ego can be.

One implementation of the kinematics (exact, including a stop part-way through a step) for
every planner that falls back on braking.
"""

from __future__ import annotations

import numpy as np


def braking_distances(speed: float, deceleration: float, steps: int, dt: float) -> np.ndarray:
    """Distance travelled at t = 0, dt, ..., steps * dt braking from ``speed`` at constant
    ``deceleration`` until stopped, (steps + 1,)."""
    t = np.arange(steps + 1) * dt
    t_stop = speed / deceleration if deceleration > 0 else np.inf
    tc = np.minimum(t, t_stop)
    # As calperun_plan.trajectories.braking_distances writes it: both factors are >= 0 for
    # tc <= v / a, so the distance is >= 0 exactly, and the two agree bit for bit.
    return tc * (speed - 0.5 * deceleration * tc)


def braking_speeds(speed: float, deceleration: float, steps: int, dt: float) -> np.ndarray:
    """Speed at t = 0, dt, ..., steps * dt of the same braking manoeuvre, (steps + 1,)."""
    return np.maximum(speed - deceleration * np.arange(steps + 1) * dt, 0.0)


def straight_braking_poses(pose, speed: float, deceleration: float, steps: int,
                           dt: float) -> np.ndarray:
    """Poses (steps + 1, 3) braking straight ahead from ``pose`` (x, y, heading)."""
    x, y, th = (float(v) for v in pose)
    d = braking_distances(speed, deceleration, steps, dt)
    return np.stack([x + d * np.cos(th), y + d * np.sin(th), np.full_like(d, th)], axis=1)
