"""What every planner returns: a trajectory, the risk it claims, and how that risk was found."""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from calperun_plan.trajectories import Trajectory

#: Plan statuses: a plan that meets its budget, or the braking fallback taken when none does
#: (or when a solver fails).
STATUSES = ("ok", "fallback")


@dataclass(frozen=True, eq=False)
class Risk:
    """Claimed probability of at least one collision along a trajectory.

    Attributes
    ----------
    total : float
        The claimed collision probability (an upper bound for ``bound="boole"``).
    per_step : ndarray of shape (N,)
        Risk attributed to each step k = 1..N.
    detected : float
        Part of ``total`` due to detected objects.
    undetected : float
        Part of ``total`` due to undetected objects.
    bound : str
        How the events were combined (e.g. "union", "boole", "allocation").
    allocation : dict, optional
        For optimising planners, the risk allocated to each (object, step) and to undetected
        objects, as returned by the planner.
    """

    total: float
    per_step: np.ndarray
    detected: float
    undetected: float
    bound: str
    allocation: dict | None = None

    def __post_init__(self):
        for name in ("total", "detected", "undetected"):
            v = float(getattr(self, name))
            if not (np.isfinite(v) and -1e-12 <= v <= 1 + 1e-12):
                raise ValueError(f"{name} must be a probability in [0, 1], got {v}")
            object.__setattr__(self, name, min(max(v, 0.0), 1.0))
        per_step = np.asarray(self.per_step, dtype=float)
        if per_step.ndim != 1 or not np.all(np.isfinite(per_step)):
            raise ValueError(f"per_step must be a finite 1-D array, got {per_step!r}")
        object.__setattr__(self, "per_step", per_step)


@dataclass(frozen=True, eq=False)
class Plan:
    """A planner's decision.

    Attributes
    ----------
    trajectory : Trajectory
        The chosen trajectory (``.poses``).
    risk : Risk
        The risk the planner claims for it.
    status : str
        "ok" when the risk meets the budget, "fallback" for the braking fallback.
    budget : float
        The risk budget the plan was made under.
    info : dict
        Planner diagnostics (solver status, iterations, constraint violation, timing ...).
    """

    trajectory: Trajectory
    risk: Risk
    status: str
    budget: float
    info: dict = field(default_factory=dict)

    def __post_init__(self):
        if self.status not in STATUSES:
            raise ValueError(f"status must be one of {STATUSES}, got {self.status!r}")
        if not isinstance(self.trajectory, Trajectory):
            raise TypeError(f"trajectory must be a Trajectory, got "
                            f"{type(self.trajectory).__name__}")
        if not isinstance(self.risk, Risk):
            raise TypeError(f"risk must be a Risk, got {type(self.risk).__name__}")

    @property
    def progress(self) -> float:
        """Forward progress of the chosen trajectory, metres."""
        return self.trajectory.progress


# ---------------------------------------------------------------------------------------------
# Planner registry: name -> callable(perception, risk_budget, **settings) -> Plan.
#
# The CLI (``calperun plan / sweep / validate --planner NAME``) and
# :func:`calperun_plan.validate.evaluate_logs` call a planner as
#     planner(perception, risk_budget, candidates=CorridorSet, bound="union" | "boole", **extra)
# so every planner accepts ``candidates`` and ``bound`` (it may ignore them, e.g. an optimiser
# that builds its own trajectory) and returns a Plan whose ``risk.total`` is what it claims.
#: Planners that register themselves when their module is imported; the registry imports the
#: module on first use, so the CLI can list them without importing every solver.
BUILTIN_PLANNERS = {"select": "calperun_plan.select", "speed": "calperun_plan.speed",
                    "mpc": "calperun_plan.mpc"}
_PLANNERS: dict[str, Callable[..., Plan]] = {}


def register_planner(name: str, planner: Callable[..., Plan]) -> None:
    """Make ``planner(perception, risk_budget, **settings) -> Plan`` available as ``name``."""
    if not isinstance(name, str) or not name:
        raise ValueError(f"name must be a non-empty string, got {name!r}")
    if not callable(planner):
        raise ValueError(f"planner must be callable, got {type(planner).__name__}")
    _PLANNERS[name] = planner


def planner_names() -> list[str]:
    """Names of every available planner (registered or built in)."""
    return sorted(set(_PLANNERS) | set(BUILTIN_PLANNERS))


def get_planner(name: str) -> Callable[..., Plan]:
    """The planner registered as ``name`` (importing its module if it is a built-in one)."""
    if name not in _PLANNERS and name in BUILTIN_PLANNERS:
        importlib.import_module(BUILTIN_PLANNERS[name])
    if name not in _PLANNERS:
        raise ValueError(f"planner must be one of {planner_names()}, got {name!r}")
    return _PLANNERS[name]
