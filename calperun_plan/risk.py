"""Collision risk of trajectories from region occupancy queries (ROQ).

A trajectory's risk is the probability of at least one collision with a pedestrian, detected or
not, while the ego footprint sweeps its corridor. The ROQ (docs/design.md §5.3) gives the
probability that a region is occupied; two ways of turning it into a trajectory risk are offered.

``bound="union"`` (static world)
    One ROQ of the swept union corridor (every footprint from t = 0 to N dt) against the
    objects as perceived **now** (timestep 0). It is the exact probability, under the
    perception's own generative model (independent Bernoulli presences, Gaussian centres, disc
    footprints, undetected objects independent of the detected ones), of the event "some object,
    standing where it is at t = 0, meets the corridor". It covers collisions with objects that
    do not move during the horizon; it misses objects that walk into the corridor and
    over-counts objects that walk out of it before the ego arrives. ``per_step[k-1]`` is the
    probability that the first such contact is in step k (differences of the ROQs of the nested
    prefix corridors), so ``per_step`` sums to ``total``.

``bound="boole"`` (time-indexed)
    Event E_k: some object, located as predicted for timestep k, meets step k's corridor (the
    area swept between poses k-1 and k). ``per_step[k-1] = ROQ(step k corridor, t = k)`` and
    ``total = min(1, sum_k per_step)``, an upper bound on P(E_1 ∪ ... ∪ E_N) by Boole's
    inequality that needs no assumption on how an object's positions at different timesteps
    are coupled. It covers moving objects (through the predicted future detections and the
    future undetected mass); it treats an object as standing at its timestep-k position for the
    whole of step k.

Which is tighter? Boole sums, so it counts an object N times when it threatens every step (a
pedestrian standing ahead overlaps the overlapping step corridors) and exceeds the union value
there; it is close to exact when the per-step risks are small and caused by different objects,
and it can be far below the union value when objects move out of the ego's way (the union
corridor charges them where they stand now). Neither bounds the other in general: they are
probabilities of different events. Budgets are checked against ``total``.

Both split into ``detected`` (collision with a detected object: ``1 - prod_k (1 - p_obj,k
p_overlap,k)``, summed over steps for Boole) and ``undetected`` (``p_uo``, summed over steps for
Boole); ``total = 1 - (1 - detected)(1 - undetected) <= detected + undetected`` for the union
bound and ``total <= detected + undetected`` for Boole.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import shapely

from calperun_plan.plan import Risk
from calperun_plan.trajectories import Footprint, Trajectory
from perception.interface import query_many
from perception.regions import RegionSet
from perception.validation import index, integer, positive

#: The ways per-step occupancy is combined into a trajectory risk (see the module docstring).
BOUNDS = ("union", "boole")


def check_bound(bound) -> str:
    """Validate a ``bound`` name."""
    if not isinstance(bound, str):
        raise TypeError(f"bound must be one of {BOUNDS}, got {type(bound).__name__}")
    if bound not in BOUNDS:
        raise ValueError(f"bound must be one of {BOUNDS}, got {bound!r}")
    return bound


def check_perception(perception, name: str = "perception"):
    """Check that ``perception`` is a Perception, or anything with ``query(regions, t)``, ``dt``
    and ``n_timesteps`` (the planners' only boundary with perception); TypeError otherwise."""
    missing = [a for a in ("query", "dt", "n_timesteps") if not hasattr(perception, a)]
    if missing or not callable(perception.query):
        raise TypeError(f"{name} must be a Perception (with query, dt and n_timesteps), got "
                        f"{type(perception).__name__}")
    return perception


class CorridorSet:
    """Candidate trajectories with their corridors as RegionSets, built once, reused per frame.

    A :class:`perception.RegionSet` validates its polygons, extracts their edges and caches
    their dilations by object footprints; building one per frame would cost more than the
    risk evaluation itself, so planners take a CorridorSet and keep it across frames.

    Parameters
    ----------
    trajectories : sequence of Trajectory
        Non-empty; all with the same ``dt`` and number of steps.
    footprint : Footprint, optional
        Ego footprint (default 4.5 × 2.0 m).

    Attributes
    ----------
    trajectories : tuple of Trajectory
    footprint : Footprint
    dt : float
    n_steps : int
    """

    def __init__(self, trajectories: Sequence[Trajectory], footprint: Footprint | None = None):
        if isinstance(trajectories, CorridorSet):
            footprint = trajectories.footprint if footprint is None else footprint
            trajectories = trajectories.trajectories
        if isinstance(trajectories, Trajectory | str) or not isinstance(
            trajectories, Sequence | np.ndarray
        ):
            raise TypeError(f"candidates must be a sequence of Trajectory, got "
                            f"{type(trajectories).__name__}")
        trajectories = tuple(trajectories)
        if len(trajectories) == 0:
            raise ValueError("candidates must hold at least one trajectory")
        for i, t in enumerate(trajectories):
            if not isinstance(t, Trajectory):
                raise TypeError(f"candidates[{i}] must be a Trajectory, got {type(t).__name__}")
        footprint = Footprint() if footprint is None else footprint
        if not isinstance(footprint, Footprint):
            raise TypeError(f"footprint must be a Footprint, got {type(footprint).__name__}")
        dts = {t.dt for t in trajectories}
        if len(dts) != 1:
            raise ValueError(f"candidates must share one dt, got {sorted(dts)}")
        steps = {t.n_steps for t in trajectories}
        if len(steps) != 1:
            raise ValueError(f"candidates must share one number of steps, got {sorted(steps)}")
        self.trajectories = trajectories
        self.footprint = footprint
        self.dt = dts.pop()
        self.n_steps = steps.pop()
        self._union = None
        self._steps = None
        self._prefixes: dict[int, object] = {}
        self._footprints = None

    def __len__(self) -> int:
        return len(self.trajectories)

    def __getitem__(self, i: int) -> Trajectory:
        return self.trajectories[i]

    @property
    def braking_index(self) -> int | None:
        """Index of the first braking trajectory, or None."""
        for i, t in enumerate(self.trajectories):
            if t.braking:
                return i
        return None

    @property
    def union(self):
        """RegionSet of the union corridors, one per candidate."""
        if self._union is None:
            self._union = RegionSet([t.corridor(self.footprint) for t in self.trajectories])
        return self._union

    @property
    def steps(self) -> list:
        """One RegionSet per step k = 1..N, holding every candidate's step-k corridor."""
        if self._steps is None:
            per_traj = [t.step_corridors(self.footprint) for t in self.trajectories]
            self._steps = [RegionSet([c[k] for c in per_traj]) for k in range(self.n_steps)]
        return self._steps

    @property
    def footprints(self) -> np.ndarray:
        """Object array (M, N) of shapely polygons: the ego footprint of candidate m at pose
        k = 1..N (what collision labels test against the logged objects), built once."""
        if self._footprints is None:
            poses = np.stack([t.poses for t in self.trajectories])  # (M, N+1, 3)
            self._footprints = shapely.polygons(self.footprint.corners(poses[:, 1:]))
        return self._footprints

    def prefixes(self, i: int) -> RegionSet | None:
        """RegionSet of candidate ``i``'s nested prefix corridors for k = 1..N-1 (the one for
        k = N is the union corridor); None when N = 1."""
        if i not in self._prefixes:
            prefixes = self.trajectories[i].prefix_corridors(self.footprint)[:-1]
            self._prefixes[i] = RegionSet(prefixes) if prefixes else None
        return self._prefixes[i]


@dataclass(frozen=True)
class RiskTable:
    """Risks of every candidate of a :class:`CorridorSet` (arrays of shape (M,)).

    Attributes
    ----------
    total, detected, undetected : ndarray (M,)
        As in :class:`~calperun_plan.plan.Risk`.
    bound : str
    per_step : ndarray (M, N) or None
        Filled for ``bound="boole"`` (it comes free); None for ``"union"``, whose per-step
        split needs the prefix corridors (see :func:`corridor_risk`).
    """

    total: np.ndarray
    detected: np.ndarray
    undetected: np.ndarray
    bound: str
    per_step: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.total)


def check_timing(perception, n_steps: int, dt: float, bound: str) -> None:
    """Check that a trajectory's dt matches the perception's and, for the time-indexed bound,
    that the perception predicts every timestep 1..N.

    Raises
    ------
    TypeError
        For a non-Perception or non-numeric ``n_steps`` / ``dt``.
    ValueError
        For ``n_steps < 1``, ``dt <= 0``, an unknown bound, dt differing from the perception's,
        or (``bound="boole"``) fewer than N + 1 perception timesteps.
    """
    check_perception(perception)
    n_steps = integer(n_steps, "n_steps", minimum=1)
    dt = positive(dt, "dt")
    bound = check_bound(bound)
    if abs(dt - perception.dt) > 1e-9 * max(abs(dt), abs(perception.dt)):
        raise ValueError(
            f"trajectory dt ({dt} s) must equal the perception's dt ({perception.dt} s)"
        )
    if bound == "boole" and perception.n_timesteps < n_steps + 1:
        raise ValueError(
            f"bound='boole' needs perception timesteps 0..{n_steps} for {n_steps} steps, but "
            f"perception.n_timesteps is {perception.n_timesteps}"
        )


def _check_probabilities(name: str, p: np.ndarray) -> np.ndarray:
    if not np.all(np.isfinite(p)) or np.any(p < -1e-12) or np.any(p > 1 + 1e-12):
        raise ValueError(f"{name} must be probabilities in [0, 1], got {p}")
    return p


def candidate_risks(perception, corridors: CorridorSet, bound: str = "union") -> RiskTable:
    """Risk of every candidate at once (one batched ROQ per timestep used).

    Parameters
    ----------
    perception : Perception
        Anything with ``query(regions, t)``, ``dt`` and ``n_timesteps``.
    corridors : CorridorSet
    bound : {"union", "boole"}

    Returns
    -------
    RiskTable
    """
    bound = check_bound(bound)
    check_perception(perception)
    if not isinstance(corridors, CorridorSet):
        raise TypeError(f"corridors must be a CorridorSet, got {type(corridors).__name__}")
    check_timing(perception, corridors.n_steps, corridors.dt, bound)
    return _tables([perception], corridors, (bound,))[0][bound]


def risk_tables(perceptions, corridors: CorridorSet, bounds=BOUNDS) -> list[dict]:
    """:func:`candidate_risks` of several perceptions under several bounds, in one pass.

    Every ROQ behind the tables (the union corridors at t = 0, each step's corridors at its
    timestep, for every perception) goes to :func:`perception.interface.query_many` at once,
    so the Gaussian masses of all of them are integrated in one batched kernel call. The
    tables hold the same numbers as :func:`candidate_risks` of each (perception, bound).

    Parameters
    ----------
    perceptions : sequence of Perception
        E.g. one frame's perception under each method.
    corridors : CorridorSet
    bounds : sequence of {"union", "boole"}, default=("union", "boole")

    Returns
    -------
    list of dict of str to RiskTable
        One dict per perception, bound name -> its RiskTable.

    Raises
    ------
    TypeError, ValueError
        As :func:`candidate_risks`, for any of the perceptions or bounds.
    """
    if isinstance(bounds, str):
        bounds = (bounds,)
    bounds = tuple(check_bound(b) for b in bounds)
    perceptions = list(perceptions)
    for p in perceptions:
        check_perception(p)
    if not isinstance(corridors, CorridorSet):
        raise TypeError(f"corridors must be a CorridorSet, got {type(corridors).__name__}")
    for p in perceptions:
        for b in bounds:
            check_timing(p, corridors.n_steps, corridors.dt, b)
    return _tables(perceptions, corridors, bounds)


def _tables(perceptions, corridors: CorridorSet, bounds) -> list[dict]:
    """The risk tables of checked arguments (see :func:`risk_tables`)."""
    requests = []
    for p in perceptions:
        for b in bounds:
            if b == "union":
                requests.append((p, corridors.union, 0))
            else:
                requests.extend((p, regions, k) for k, regions in enumerate(corridors.steps, 1))
    answers = iter(query_many(requests))
    out = []
    for _ in perceptions:
        tables = {}
        for b in bounds:
            if b == "union":
                q = next(answers)
                detected = _check_probabilities("detected risk", q.detected)
                undetected = _check_probabilities("undetected risk", q.undetected)
                total = 1.0 - (1.0 - undetected) * (1.0 - detected)
                tables[b] = RiskTable(total, detected, undetected, b)
                continue
            det = np.empty((len(corridors), corridors.n_steps))
            und = np.empty_like(det)
            for k in range(corridors.n_steps):
                q = next(answers)
                det[:, k] = _check_probabilities("detected risk", q.detected)
                und[:, k] = _check_probabilities("undetected risk", q.undetected)
            per_step = 1.0 - (1.0 - und) * (1.0 - det)
            # Boole: a sum of probabilities bounds the union; above 1 it says nothing more.
            tables[b] = RiskTable(np.minimum(per_step.sum(axis=1), 1.0),
                                  np.minimum(det.sum(axis=1), 1.0),
                                  np.minimum(und.sum(axis=1), 1.0), b, per_step)
        out.append(tables)
    return out


def check_table(table, corridors: CorridorSet, bound: str) -> RiskTable:
    """Check that ``table`` is a RiskTable of ``corridors``' candidates under ``bound``."""
    if not isinstance(table, RiskTable):
        raise TypeError(f"table must be a RiskTable, got {type(table).__name__}")
    if len(table.total) != len(corridors):
        raise ValueError(f"table has {len(table.total)} candidates, expected {len(corridors)}")
    if table.bound != bound:
        raise ValueError(f"table was computed with bound={table.bound!r}, not {bound!r}")
    return table


def risk_of(perception, corridors: CorridorSet, i: int, bound: str = "union",
            table: RiskTable | None = None) -> Risk:
    """The full :class:`Risk` (with ``per_step``) of candidate ``i``.

    For the union bound, ``per_step[k-1] = ROQ(prefix k) - ROQ(prefix k-1)`` over the nested
    prefix corridors at t = 0: the probability that the first contact happens in step k.
    ``table`` (from :func:`candidate_risks` with the same perception) saves recomputing the
    totals.
    """
    bound = check_bound(bound)
    if table is None:
        table = candidate_risks(perception, corridors, bound)
    else:
        check_table(table, corridors, bound)
    i = index(i, "i", len(corridors))
    if bound == "boole":
        per_step = table.per_step[i]
    else:
        prefixes = corridors.prefixes(i)
        occ = np.zeros(0) if prefixes is None else perception.query(prefixes, 0).occupancy
        # The prefixes are nested, so their exact occupancy is non-decreasing and the last
        # prefix is the union corridor. Dilating corners by circumscribed polygons can break
        # that order by a hair (the polygons of nested regions are not nested); the running
        # maximum attributes such a hair to the earlier step, so per_step is >= 0 and sums
        # to the total exactly.
        total = float(table.total[i])
        levels = np.minimum(np.maximum.accumulate(np.concatenate([[0.0], occ])), total)
        per_step = np.diff(np.concatenate([levels, [total]]))
    return Risk(total=float(table.total[i]), per_step=per_step,
                detected=float(table.detected[i]), undetected=float(table.undetected[i]),
                bound=bound)


def corridor_risk(perception, trajectory: Trajectory, footprint: Footprint | None = None,
                  bound: str = "union") -> Risk:
    """Probability of at least one collision along ``trajectory`` (see the module docstring).

    Parameters
    ----------
    perception : Perception
    trajectory : Trajectory
        Its ``dt`` must equal ``perception.dt``; for ``bound="boole"`` the perception must
        predict timesteps 1..N.
    footprint : Footprint, optional
        Ego footprint (default 4.5 × 2.0 m).
    bound : {"union", "boole"}, default="union"

    Returns
    -------
    Risk
        ``total``, ``per_step`` (N,), and the split into ``detected`` and ``undetected``.

    Raises
    ------
    TypeError
        For a non-Perception, a non-Trajectory or a footprint that is no Footprint.
    ValueError
        For an unknown bound, or mismatched dt / timesteps.
    """
    if not isinstance(trajectory, Trajectory):
        raise TypeError(f"trajectory must be a Trajectory, got {type(trajectory).__name__}")
    corridors = CorridorSet([trajectory], footprint)
    return risk_of(perception, corridors, 0, bound)


def corridor_risks(perception, corridors: CorridorSet, bound: str = "union") -> list[Risk]:
    """Full :class:`Risk` of every candidate (per-step split included), for tables and plots."""
    table = candidate_risks(perception, corridors, bound)
    return [risk_of(perception, corridors, i, bound, table) for i in range(len(corridors))]
