"""Settings of the nonlinear MPC (:func:`calperun_plan.mpc.plan_mpc`): vehicle, limits, cost
weights, ipopt options and how the chance constraints are built."""

from __future__ import annotations

from dataclasses import dataclass, field, fields

import numpy as np

from calperun_plan.chance import TailBound
from calperun_plan.trajectories import Footprint
from perception.validation import positive

UNDETECTED_MODES = ("static", "per_step")


@dataclass(frozen=True)
class Vehicle:
    """Kinematic bicycle with the reference point at the footprint's centre.

    Parameters
    ----------
    wheelbase : float, default=2.8
        Metres; the centre of gravity is taken midway (``l_r = wheelbase / 2``).
    footprint : Footprint
        Rectangle centred on the pose (default 4.5 × 2.0 m).
    """

    wheelbase: float = 2.8
    footprint: Footprint = field(default_factory=Footprint)

    def __post_init__(self):
        positive(self.wheelbase, "vehicle.wheelbase")
        if not isinstance(self.footprint, Footprint):
            raise ValueError("vehicle.footprint must be a Footprint")


@dataclass(frozen=True)
class MPCLimits:
    """State and input limits.

    Parameters
    ----------
    speed : float, default=10.0
        m/s (no reversing).
    acceleration, deceleration : float, default=2.5, 6.0
        m/s²; the deceleration limit is also the fallback's.
    steering : float, default=0.5
        Largest steering angle, rad.
    steering_rate : float, default=0.7
        rad/s.
    lateral_acceleration : float, default=4.0
        ``v² tan(delta) / wheelbase`` limit, m/s².
    lateral_deviation : float, default=2.0
        Largest distance of the ego's position from the reference path, metres.
    """

    speed: float = 10.0
    acceleration: float = 2.5
    deceleration: float = 6.0
    steering: float = 0.5
    steering_rate: float = 0.7
    lateral_acceleration: float = 4.0
    lateral_deviation: float = 2.0

    def __post_init__(self):
        for f in fields(self):
            positive(getattr(self, f.name), f"limits.{f.name}")


@dataclass(frozen=True)
class MPCWeights:
    """Cost weights (all >= 0).

    ``lateral``, ``heading``: squared distance from and heading error to the reference path;
    ``speed``: squared error to the reference's speed (off by default: the planner maximises
    progress, as the speed profile does, and the speed limit caps it); ``progress``: reward per
    metre of final progress along the path; ``progress_all``: reward of the mean progress over
    the steps; ``acceleration``, ``steering`` and their ``_rate`` variants:
    squared inputs and input changes per second; ``slack``: L1 and L2 penalty of the chance
    constraints' slacks.
    """

    lateral: float = 1.0
    heading: float = 2.0
    speed: float = 0.0
    progress: float = 1.0
    progress_all: float = 0.1
    acceleration: float = 0.1
    steering: float = 1.0
    acceleration_rate: float = 0.02
    steering_rate: float = 1.0
    slack: float = 1e4

    def __post_init__(self):
        for f in fields(self):
            positive(getattr(self, f.name), f"weights.{f.name}", allow_zero=True)


#: ipopt's linear solvers (which of them a build has is only known when ipopt starts: a missing
#: one gives a ValueError naming ``solver.linear_solver`` at the first solve).
LINEAR_SOLVERS = ("mumps", "ma27", "ma57", "ma77", "ma86", "ma97", "pardiso", "pardisomkl",
                  "spral", "wsmp")


@dataclass(frozen=True)
class SolverOptions:
    """ipopt options (quiet by default). ``acceptable_iter`` consecutive iterations within
    ``acceptable_tol`` end the solve (ipopt's default of 15 mostly polishes digits that the
    plan does not need)."""

    max_iter: int = 150
    tol: float = 1e-6
    acceptable_tol: float = 1e-4
    acceptable_iter: int = 2
    max_cpu_time: float = 5.0
    linear_solver: str = "mumps"
    print_level: int = 0

    def __post_init__(self):
        for name in ("max_iter", "print_level", "acceptable_iter"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int):
                raise TypeError(f"solver.{name} must be a non-negative integer, got {v!r}")
            if v < 0:
                raise ValueError(f"solver.{name} must be a non-negative integer, got {v!r}")
        if self.print_level > 12:
            raise ValueError(f"solver.print_level must lie in [0, 12], got {self.print_level}")
        if not isinstance(self.linear_solver, str):
            raise TypeError(f"solver.linear_solver must be a string, got "
                            f"{type(self.linear_solver).__name__}")
        if self.linear_solver not in LINEAR_SOLVERS:
            raise ValueError(f"solver.linear_solver must be one of {LINEAR_SOLVERS}, got "
                             f"{self.linear_solver!r}")
        for name in ("tol", "acceptable_tol", "max_cpu_time"):
            positive(getattr(self, name), f"solver.{name}")


@dataclass(frozen=True)
class MPCSettings:
    """Everything :func:`plan_mpc` needs besides the perception, state and reference.

    Parameters
    ----------
    vehicle, limits, weights, solver : dataclasses
    y_max : float, default=7.0
        Largest tightening, standard deviations (an event is charged at least ``Q(7)``).
    clear_fraction : float, default=0.1
        Share of the budget that constant ("clear") events may take.
    undetected : {"static", "per_step"}, default="static"
    passes : int, default=3
        Largest number of linearisation passes; a pass is repeated (re-linearised at its
        solution) only when it used slack beyond ``violation_tolerance`` or its verified claim
        missed the budget.
    terminal_braking : bool, default=True
        The last step's chance constraints also hold where the ego would stop braking at the
        deceleration limit from its final state (a constraint for safety beyond the horizon;
        the claimed risk covers steps 1..N).
    violation_tolerance : float, default=1e-3
        Slack (metres) below which a solution is accepted without another pass.
    support_smoothing : float, default=0.05
        ``|a|`` in the footprint support is replaced by ``sqrt(a² + eps²) >= |a|``.
    undetected_spacing : float, default=1.0
    undetected_points : int, default=25
        Stopping points of the undetected-risk tube, as in
        :class:`~calperun_plan.speed.SpeedSettings` (fewer: inside the NLP the tube only
        steers; the claim is the plan's exact corridor).
    """

    vehicle: Vehicle = field(default_factory=Vehicle)
    limits: MPCLimits = field(default_factory=MPCLimits)
    weights: MPCWeights = field(default_factory=MPCWeights)
    solver: SolverOptions = field(default_factory=SolverOptions)
    y_max: float = 7.0
    clear_fraction: float = 0.1
    undetected: str = "static"
    passes: int = 3
    terminal_braking: bool = True
    violation_tolerance: float = 1e-3
    support_smoothing: float = 0.05
    undetected_spacing: float = 1.0
    undetected_points: int = 25

    def __post_init__(self):
        for name, cls in (("vehicle", Vehicle), ("limits", MPCLimits), ("weights", MPCWeights),
                          ("solver", SolverOptions)):
            if not isinstance(getattr(self, name), cls):
                raise ValueError(f"settings.{name} must be a {cls.__name__}")
        TailBound(self.y_max)  # validates y_max
        if not (isinstance(self.clear_fraction, int | float)
                and np.isfinite(self.clear_fraction) and 0 <= self.clear_fraction < 1):
            raise ValueError(f"settings.clear_fraction must lie in [0, 1), "
                             f"got {self.clear_fraction!r}")
        if self.undetected not in UNDETECTED_MODES:
            raise ValueError(f"settings.undetected must be one of {UNDETECTED_MODES}, "
                             f"got {self.undetected!r}")
        for name in ("passes", "undetected_points"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"settings.{name} must be a positive integer, got {v!r}")
        positive(self.support_smoothing, "settings.support_smoothing")
        positive(self.violation_tolerance, "settings.violation_tolerance")
        if not isinstance(self.terminal_braking, bool):
            raise ValueError("settings.terminal_braking must be a bool")
        positive(self.undetected_spacing, "settings.undetected_spacing")

