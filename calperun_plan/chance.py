"""Chance constraints on Gaussian objects, reduced to deterministic constraints.

The optimising planners (:mod:`calperun_plan.speed`, :mod:`calperun_plan.mpc`) bound the
probability of at least one collision over the horizon by Boole's inequality over *events*, and
each event by a halfspace of the object's location Gaussian:

* An object at a planning step collides only if its centre lies in the ego footprint grown by the
  object's radius. Any halfspace ``{x : d'x <= b}`` that contains that grown footprint turns the
  collision into a one-dimensional Gaussian tail: ``P(collision) <= p_obj * Q((b - d'mean) /
  sigma)`` with ``sigma = sqrt(d' cov d)`` and ``Q(y) = 1 - Phi(y)``. The planners choose the
  halfspace (projected on the path, or on the direction at a linearisation point); containment
  is what makes the bound valid, the choice only makes it tight or loose.
* The tightening ``y`` (the distance to keep, in standard deviations) is the decision variable
  and its risk ``Q(y)`` is charged to the budget: the allocation of risk over objects and steps
  is part of the optimisation, not a fixed split.
* A vehicle's footprint is an oriented box (:class:`perception.BoxExtent`). The grown
  footprint's reach along ``d`` is then the ego's support plus the box's support
  ``h(d) = |d'u| L/2 + |d'v| W/2`` (u, v the box's axes) rather than the circumscribed radius
  (:meth:`ObjectStep.reach`). An uncertain heading θ ~ N(heading, sd²) is covered by the
  largest ``h`` over ``heading ± HEADING_SIGMAS sd`` (closed form,
  :func:`perception.boxes.box_support`). The bound: with the heading inside that interval the
  event is contained in the halfspace as above; outside it (probability ``2 Q(k)``, 5.7e-7
  for k = 5) it is not counted, so a box object's claimed risk can miss its true risk by at
  most ``p_obj 2 Q(k)`` in all (the sampler draws one heading deviation per object,
  :mod:`perception.sampling`, so this is once per object, not per step). Discs keep their
  radius exactly.
* Events that are *nested* count once. The perception's generative model
  (:mod:`perception.sampling`) moves a tracked object with one standard normal vector ``z``
  (``x_t = mean_t + L_t z``, ``L_t`` the Cholesky factor of ``cov_t``) and decides its presence
  with one uniform draw. Halfspace events of one track whose directions in ``z`` coincide,
  ``{u'z >= c_i}``, are nested, so their union is the one with the smallest ``c`` and costs
  ``p_max * Q(min_i c_i)`` rather than the sum. A static object on a straight path is one event
  over the whole horizon, which is what gives the closed-form stopping point.

This module holds the pieces both planners share: the Gaussian tail and its inverse, a convex
conservative piecewise-linear bound of the tail for convex programs, anchored convex majorants
of monotone functions (for quantities such as the undetected-object risk of a corridor, known
on a grid of stopping points), the detected objects per planning step, and the grouping of
nested events.
"""

from __future__ import annotations

from collections.abc import Hashable
from dataclasses import dataclass

import numpy as np
from scipy.special import ndtr, ndtri

from perception.boxes import BoxExtent, box_support

#: Jitter added to a covariance before its Cholesky factor, as the world sampler does.
COV_JITTER = 1e-12
#: Two directions in z-space within this distance are treated as the same direction (nested
#: events); anything farther apart is kept as separate events (Boole), which is always valid.
DIRECTION_TOLERANCE = 1e-9
#: A box object's heading is covered over its mean ± this many standard deviations (see the
#: module notes: the claim leaves out a heading-tail probability of 2 Q(5) = 5.7e-7 per box
#: object).
HEADING_SIGMAS = 5.0


def tail(y):
    """Gaussian upper tail ``Q(y) = 1 - Phi(y)``, accurate for large ``y``."""
    return ndtr(-np.asarray(y, dtype=float))


def inverse_tail(x):
    """``Q^{-1}(x) = Phi^{-1}(1 - x)``: the tightening (in standard deviations) for risk ``x``.

    Computed as ``-Phi^{-1}(x)``, which keeps full precision for tiny ``x``.
    """
    x = np.asarray(x, dtype=float)
    if np.any(~np.isfinite(x)) or np.any((x <= 0) | (x >= 1)):
        raise ValueError(f"x must lie in (0, 1), got {x}")
    return -ndtri(x)


# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class TailBound:
    """Convex, conservative piecewise-linear bound ``Q_hat(y) >= Q(y)`` on ``[0, y_max]``.

    ``Q`` is convex and decreasing on ``y >= 0`` (``Q'' = y phi(y) >= 0``), so the chords between
    breakpoints lie above it and their maximum is convex: ``r >= Q(y)`` becomes the linear
    constraints ``r >= a_i + b_i y``, exact at the breakpoints. Outside ``[0, y_max]`` an extended
    chord lies *below* ``Q``, so ``y`` must be constrained to that interval. Working in ``y``
    rather than in the risk ``x = Q(y)`` keeps every slope in ``[-phi(0), 0]`` (well-conditioned
    for interior-point solvers), and the loss in tightening is at most about
    ``y * spacing**2 / 8`` standard deviations (see :attr:`max_tightening_loss`).

    Parameters
    ----------
    y_max : float, default=7.0
        Largest tightening (Q(7) = 1.3e-12): the smallest risk an event can be charged.
    spacing : float, default=0.2
        Distance between breakpoints, standard deviations.
    """

    y_max: float = 7.0
    spacing: float = 0.2

    def __post_init__(self):
        if not (np.isfinite(self.y_max) and 0 < self.y_max <= 37):
            raise ValueError(f"y_max must lie in (0, 37], got {self.y_max!r}")
        if not (np.isfinite(self.spacing) and 0 < self.spacing <= self.y_max):
            raise ValueError(f"spacing must lie in (0, y_max], got {self.spacing!r}")

    @property
    def breakpoints(self) -> np.ndarray:
        """Breakpoints from 0 to ``y_max`` (the last interval may be shorter)."""
        n = int(np.ceil(self.y_max / self.spacing - 1e-9))
        return np.linspace(0.0, self.y_max, n + 1)

    @property
    def lines(self) -> tuple[np.ndarray, np.ndarray]:
        """Intercepts ``a`` and slopes ``b`` of the chords, ``Q_hat(y) = max_i a_i + b_i y``."""
        y = self.breakpoints
        q = tail(y)
        b = np.diff(q) / np.diff(y)
        return q[:-1] - b * y[:-1], b

    def chords(self, y_lo: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """Chords over ``[y_lo, y_max]`` with as many pieces as over ``[0, y_max]`` (so finer):
        intercepts and slopes of a bound that is conservative for ``y`` in that interval.

        A planner that knows no event can use less tightening than ``y_lo`` (its risk would
        exceed the budget) spends its pieces where they matter.
        """
        n = len(self.breakpoints) - 1
        y_lo = float(np.clip(y_lo, 0.0, self.y_max * (1 - 1e-9)))
        y = np.linspace(y_lo, self.y_max, n + 1)
        q = tail(y)
        b = np.diff(q) / np.diff(y)
        return q[:-1] - b * y[:-1], b

    def __call__(self, y):
        """``Q_hat(y)`` for ``y`` in ``[0, y_max]``."""
        y = np.asarray(y, dtype=float)
        if np.any(y < -1e-12) or np.any(y > self.y_max + 1e-12):
            raise ValueError(f"y must lie in [0, {self.y_max}], got {y}")
        a, b = self.lines
        return np.max(a + b * y[..., None], axis=-1)

    @property
    def min_risk(self) -> float:
        """``Q(y_max)``, the least risk any event is charged."""
        return float(tail(self.y_max))

    @property
    def max_tightening_loss(self) -> float:
        """Largest ``y_hat - y`` over risks ``x`` in ``[Q(y_max), 1/2]``, where ``Q_hat(y_hat) = x =
        Q(y)``: how many standard deviations the bound gives away against the exact tightening.

        On each chord the loss is largest where the chord's value equals ``Q``'s at the point of
        largest vertical gap; evaluated on a fine grid per interval.
        """
        y = self.breakpoints
        a, b = self.lines
        worst = 0.0
        for i in range(len(b)):
            yy = np.linspace(y[i], y[i + 1], 401)
            x = a[i] + b[i] * yy  # chord value = Q_hat(yy)
            worst = max(worst, float(np.max(yy - inverse_tail(x))))
        return worst


# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Majorant:
    """Convex two-piece linear function ``value + max(left (s - anchor), right (s - anchor))``."""

    anchor: float
    value: float
    left: float
    right: float

    def __call__(self, s):
        d = np.asarray(s, dtype=float) - self.anchor
        return self.value + np.maximum(self.left * d, self.right * d)


def anchored_majorant(s, values, anchor: float) -> Majorant:
    """Convex majorant, exact at ``anchor``, of the piecewise-linear function through
    ``(s, values)``.

    The slope to the left is the smallest chord slope from any knot left of the anchor to the
    anchor, the slope to the right the largest chord slope from the anchor to any knot on its
    right (raised to the left slope if smaller, for convexity). A line through the anchor lies
    above a piecewise-linear function on an interval iff it lies above its knots, so the
    majorant bounds the function on ``[s[0], s[-1]]``. Re-anchoring at each new solution is a
    majorisation-minimisation step: the previous solution stays feasible, so the objective never
    gets worse.

    Parameters
    ----------
    s : array_like of shape (M,)
        Increasing knots.
    values : array_like of shape (M,)
    anchor : float
        Where the majorant touches the function; clipped into ``[s[0], s[-1]]``.

    Returns
    -------
    Majorant
    """
    s = np.asarray(s, dtype=float)
    v = np.asarray(values, dtype=float)
    if s.ndim != 1 or v.shape != s.shape or len(s) < 2 or np.any(np.diff(s) <= 0):
        raise ValueError("s must be increasing knots (M >= 2) and values of the same shape")
    if not (np.all(np.isfinite(s)) and np.all(np.isfinite(v))):
        raise ValueError("s and values must be finite")
    a = float(np.clip(anchor, s[0], s[-1]))
    va = float(np.interp(a, s, v))
    lo, hi = s < a - 1e-12, s > a + 1e-12
    left = float(np.min((va - v[lo]) / (a - s[lo]))) if lo.any() else 0.0
    right = float(np.max((v[hi] - va) / (s[hi] - a))) if hi.any() else left
    if not lo.any():
        left = right
    return Majorant(a, va, left, max(left, right))


def anchored_majorants(s, values, anchors):
    """:func:`anchored_majorant` of many functions on the same knots at once.

    Parameters
    ----------
    s : array_like of shape (M,)
        Increasing knots (M >= 2).
    values : array_like of shape (P, M)
    anchors : array_like of shape (P,)

    Returns
    -------
    anchor, value, left, right : ndarray (P,)
        As the fields of :class:`Majorant`, one per function.
    exact : ndarray of bool (P,)
        Whether each majorant equals its function at every knot (to 1e-9).
    """
    s = np.asarray(s, dtype=float)
    v = np.asarray(values, dtype=float)
    a = np.clip(np.asarray(anchors, dtype=float), s[0], s[-1])
    j = np.clip(np.searchsorted(s, a, side="right") - 1, 0, len(s) - 2)
    rows = np.arange(len(a))
    slope = (v[rows, j + 1] - v[rows, j]) / (s[j + 1] - s[j])
    va = v[rows, j] + slope * (a - s[j])
    gap = s[None, :] - a[:, None]
    lo, hi = gap < -1e-12, gap > 1e-12
    with np.errstate(divide="ignore", invalid="ignore"):
        chord = (v - va[:, None]) / gap
    left = np.where(lo, chord, np.inf).min(axis=1)
    right = np.where(hi, chord, -np.inf).max(axis=1)
    has_lo, has_hi = lo.any(axis=1), hi.any(axis=1)
    left = np.where(has_lo, left, 0.0)
    right = np.where(has_hi, right, left)
    left = np.where(has_lo, left, right)
    right = np.maximum(left, right)
    fitted = va[:, None] + np.maximum(left[:, None] * gap, right[:, None] * gap)
    exact = np.max(np.abs(fitted - v), axis=1) < 1e-9
    return a, va, left, right, exact


# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class ObjectStep:
    """One detected object at one planning step.

    Attributes
    ----------
    unit : hashable
        The random object behind the detection: ``("track", id)`` for tracked detections (one
        object over all timesteps), ``("detection", t, i)`` otherwise.
    step : int
        Planning step k = 1..N.
    timestep : int
        Perception timestep the detection comes from (``min(k, T - 1)``).
    mean : ndarray (2,)
    cov : ndarray (2, 2)
    chol : ndarray (2, 2)
        Cholesky factor of ``cov + COV_JITTER I`` (:func:`location_factor`): how ``z`` moves
        the centre.
    presence : float
        Clipped presence probability.
    radius : float
        Footprint radius; the largest radius of the detection's extent distribution (the
        collision region only grows with the radius, so this is conservative); for a box its
        circumscribed radius (half the diagonal), a bound in every direction.
    box : tuple of float, optional
        (length, width, heading, spread) of a box footprint, ``spread`` the half-width of the
        heading interval covered (``HEADING_SIGMAS`` heading standard deviations); None for
        disc footprints.
    """

    unit: Hashable
    step: int
    timestep: int
    mean: np.ndarray
    cov: np.ndarray
    chol: np.ndarray
    presence: float
    radius: float
    box: tuple[float, float, float, float] | None = None

    def reach(self, directions) -> np.ndarray | float:
        """How far the footprint reaches from the centre along unit ``directions`` (..., 2).

        ``radius`` for a disc; for a box the largest support over its heading interval
        (:func:`perception.boxes.box_support`), never more than ``radius``. A float for one
        direction (2,), else an array of shape ``directions.shape[:-1]``.
        """
        d = np.asarray(directions, dtype=float)
        if self.box is None:
            out = np.full(d.shape[:-1], self.radius)
        else:
            length, width, heading, spread = self.box
            out = box_support(length, width, heading, d, spread)
        return float(out) if d.ndim == 1 else out


def location_factor(cov) -> np.ndarray:
    """Lower Cholesky factor of ``cov + COV_JITTER I``, the world sampler's ``L`` (so that
    nested events are nested in its model too).

    A covariance that is singular at a large scale (e.g. perfectly correlated axes of
    hundreds of metres) can fail that factorisation by rounding; then the jitter is raised,
    relative to the covariance's scale, until it succeeds: the object is treated as very
    slightly more uncertain (by at most 1e-6 of its trace), which changes its risks by as
    little, where the sampler itself could not draw it.
    """
    cov = np.asarray(cov, dtype=float)
    eye = np.eye(2)
    try:
        return np.linalg.cholesky(cov + COV_JITTER * eye)
    except np.linalg.LinAlgError:
        pass
    scale = max(float(np.trace(cov)), 1.0)
    for k in range(1, 7):
        try:
            return np.linalg.cholesky(cov + COV_JITTER * 10.0**k * scale * eye)
        except np.linalg.LinAlgError:
            continue
    raise ValueError(f"cov must be positive semi-definite, got {cov.tolist()}")


def location_factors(covs) -> np.ndarray:
    """:func:`location_factor` of many covariances (K, 2, 2) at once: one batched
    factorisation (the same LAPACK call per matrix, so the same factors), falling back to
    :func:`location_factor` one by one when any of them needs more jitter."""
    covs = np.asarray(covs, dtype=float).reshape(-1, 2, 2)
    try:
        return np.linalg.cholesky(covs + COV_JITTER * np.eye(2))
    except np.linalg.LinAlgError:
        return np.stack([location_factor(c) for c in covs]) if len(covs) else covs.copy()


def object_steps(perception, n_steps: int) -> tuple[list[ObjectStep], list[int]]:
    """The detected objects at every planning step k = 1..N.

    Step k uses the perception's timestep k. Beyond the last timestep ``T - 1`` the last
    prediction is held (the objects are assumed to stay where they were last predicted); the
    second return value lists the steps where that happened.
    """
    last = perception.n_timesteps - 1
    # The objects of each timestep used, read once (held steps share the last timestep's),
    # and all their Cholesky factors in one batched call.
    timesteps = sorted({min(k, last) for k in range(1, n_steps + 1)})
    rows: dict = {}
    covs = []
    for t in timesteps:
        rows[t] = []
        for i, d in enumerate(perception.objects(t)):
            unit = ("track", d.track_id) if d.track_id is not None else ("detection", t, i)
            radius = perception.footprint_radius if d.extent is None else max(d.extent.radii)
            box = None
            if isinstance(d.extent, BoxExtent):
                e = d.extent
                box = (e.length, e.width, e.heading, HEADING_SIGMAS * e.heading_sd)
            rows[t].append((unit, d.mean, d.cov, len(covs), d.presence_probability,
                            float(radius), box))
            covs.append(d.cov)
    chol = location_factors(covs) if covs else np.zeros((0, 2, 2))
    out = []
    for k in range(1, n_steps + 1):
        t = min(k, last)
        for unit, mean, cov, j, presence, radius, box in rows[t]:
            out.append(ObjectStep(unit, k, t, mean, cov, chol[j], presence, radius, box))
    held = [k for k in range(1, n_steps + 1) if k > last]
    return out, held


def reaches(objects, directions) -> np.ndarray:
    """:meth:`ObjectStep.reach` of many object-steps at once.

    Parameters
    ----------
    objects : sequence of ObjectStep (K,)
    directions : array_like of shape (K, ..., 2)
        Unit directions, the first axis per object.

    Returns
    -------
    ndarray of shape (K, ...)
        The radius for disc objects (exactly), the box support bound for box objects.
    """
    d = np.asarray(directions, dtype=float)
    radius = np.array([o.radius for o in objects], dtype=float)
    out = np.broadcast_to(radius.reshape((-1,) + (1,) * (d.ndim - 2)), d.shape[:-1]).copy()
    rows = [i for i, o in enumerate(objects) if o.box is not None]
    if rows:
        box = np.array([objects[i].box for i in rows]).reshape((len(rows), 4)
                                                              + (1,) * (d.ndim - 2))
        out[rows] = box_support(box[:, 0], box[:, 1], box[:, 2], d[rows], box[:, 3])
    return out


def z_direction(chol: np.ndarray, d) -> tuple[float, np.ndarray]:
    """Standard deviation ``sigma`` of ``d'x`` and the unit z-space direction ``u`` with
    ``d'(x - mean) = sigma u'z``."""
    g = chol.T @ np.asarray(d, dtype=float)
    sigma = float(np.hypot(g[0], g[1]))
    return sigma, g / sigma


def z_directions(chol: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`z_direction` of many (Cholesky factor, direction) pairs: (K, 2, 2) and (K, 2)
    -> sigma (K,), u (K, 2)."""
    g = np.einsum("kji,kj->ki", chol, d)
    sigma = np.hypot(g[:, 0], g[:, 1])
    return sigma, g / sigma[:, None]


def direction_keys(u: np.ndarray) -> list[tuple]:
    """:func:`direction_key` of each row of ``u`` (K, 2)."""
    return [tuple(r) for r in np.round(np.asarray(u, dtype=float) / DIRECTION_TOLERANCE)
            .astype(np.int64).tolist()]


def direction_key(u) -> tuple:
    """Hashable key of a z-space direction (rounded to ``DIRECTION_TOLERANCE``)."""
    return tuple(np.round(np.asarray(u, dtype=float) / DIRECTION_TOLERANCE).astype(np.int64))


def unit_label(unit) -> str:
    """Readable name of an object unit for tables and allocations."""
    if unit[0] == "track":
        return f"track {unit[1]}"
    return f"t{unit[1]}#{unit[2]}"


def check_budget(risk_budget) -> float:
    """Validate a risk budget: a finite number in (0, 1)."""
    if isinstance(risk_budget, bool) or not isinstance(risk_budget, int | float | np.floating):
        raise ValueError(f"risk_budget must be a number in (0, 1), got {risk_budget!r}")
    b = float(risk_budget)
    if not (np.isfinite(b) and 0.0 < b < 1.0):
        raise ValueError(f"risk_budget must lie in (0, 1), got {risk_budget!r}")
    return b
