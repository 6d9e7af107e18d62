"""A distribution-free risk budget: Learn-then-Test on logged calibration frames.

A planner asked for risk budget Δ plans under an *internal* budget λ: it takes the best
candidate whose claimed risk is at most λ, and brakes when none is. With a perception that
under-states risk, λ = Δ lets ok plans collide more often than Δ. This module learns, from
calibration frames with ground truth, the loosest λ that is *certified*: with probability at
least 1 - δ over the draw of the calibration frames, ok plans made under it collide at a rate of
at most Δ. It makes no assumption on the perception, the planner or the scenes beyond
exchangeability.

The guarantee
-------------
For an internal budget λ let ``ok(λ)`` be the event that the plan of a frame has status "ok",
and ``r(λ) = P(collision | ok(λ))`` the collision rate of ok plans (a collision: the plan meets
a ground-truth pedestrian, see :func:`calperun_plan.validate.collision_labels`). Fix a grid
λ_1 < ... < λ_m of internal budgets *before* looking at the calibration frames.

* Hypotheses. For the requested Δ, ``H_j: r(λ_j) > Δ`` for each grid point
  ``start * Δ <= λ_j <= Δ``.
* p-values. Of the n_j calibration frames whose plan is ok at λ_j, k_j collide. If the frames
  are exchangeable (i.i.d. draws of one scene distribution, test frames included), then given
  n_j the k_j collisions are Bin(n_j, r(λ_j)): each ok frame collides independently with
  probability r(λ_j). So ``p_j = P(Bin(n_j, Δ) <= k_j)`` is a valid p-value for H_j: under
  H_j, k_j is stochastically at least Bin(n_j, Δ), hence ``P(p_j <= δ | n_j) <= δ``, and so
  unconditionally. (n_j = 0 gives p_j = 1: no evidence.)
* Fixed-sequence testing (Learn-then-Test, Angelopoulos et al. 2021). Test the H_j in order
  from strict to loose, at level δ each, and stop at the first p_j > δ; the certified budget
  λ̂(Δ) is the loosest λ_j rejected before stopping. (``start`` = 0.1 by default, fixed in
  advance: the strictest budgets leave too few frames ok to count, and a sequence begun there
  would stop at once.) For any true null to be rejected, the
  first true null in the (fixed) order must be, which happens with probability at most δ:
  family-wise error <= δ. This needs no monotonicity of r(λ) in λ, and no independence between
  the p-values of different λ (they share the frames).

Hence ``P(r(λ̂(Δ)) <= Δ) >= 1 - δ`` over the calibration draw, for each requested Δ separately
(a guarantee per budget, not simultaneous over budgets). When even the first tested point is
not rejected nothing is certified: that Δ is not answered with a looser map; the planner brakes
(status "fallback") and says why. Certifying Δ needs at least ``ln δ / ln(1 - Δ)`` ok plans
without a collision at the first tested point (230 for Δ = 0.01, δ = 0.1; 160 calibration
frames cannot do it).

The map only ever tightens: grid points above Δ are not tested, so an ok plan also meets the
perception's own claim (risk <= λ̂ <= Δ). For a requested budget between the fitted ones, the
map uses the certified λ̂ of the largest fitted Δ' below it (whose guarantee, rate <= Δ' <= Δ,
covers it).

Frames of one drive share pedestrians, so they are not independent: counted as independent
trials, they over-state the evidence (on simulated drives of 10 frames, certified budgets were
then exceeded on held-out drives far more often than δ). When the outcomes carry each frame's
drive (``groups``; :func:`calibration_outcomes` records ``frame.sequence``), the fit takes drives
as the exchangeable units instead: one loss in [0, 1] per drive and the Hoeffding-Bentkus
p-value of their mean (see :func:`fit_guarantee`), the same fixed sequence, and certifying Δ
needs at least ``ln δ / ln(1 - Δ)`` *drives* planned ok throughout without a collision.

Assumptions, stated plainly: the calibration and test units (frames, or drives with groups) are
exchangeable (same scenes, ego speeds, perception model, calibrator, candidate set, footprint
and bound); calibration and test are disjoint (split by drive, e.g.
:func:`perception.io.split_by_sequence`); the grid and ``start`` are fixed before the
calibration outcomes are seen. The guarantee is on the *rate* r(λ̂) (a property of the scene
distribution), not on the fraction in any one finite test set, which fluctuates around it.

References
----------
A. N. Angelopoulos, S. Bates, E. J. Candès, M. I. Jordan, L. Lei, "Learn then Test:
Calibrating predictive algorithms to achieve risk control", 2021.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, field

import numpy as np
from scipy import special

from calperun_plan.chance import check_budget
from perception.tables import format_table
from perception.validation import integer, real_number

#: Name and version of :meth:`RiskGuarantee.to_dict` output.
GUARANTEE_FORMAT = "calperun-plan-risk-guarantee"
GUARANTEE_VERSION = 1
#: The fixed sequence for a requested Δ begins at this fraction of Δ (see fit_guarantee).
DEFAULT_START = 0.1
#: Requested budgets fitted by default (those of the validation sweep).
DEFAULT_BUDGETS = (0.001, 0.01, 0.05, 0.1, 0.2)




def check_format(data, format_name: str, version: int) -> None:
    """Check that ``data`` is a dict saved as ``format_name`` at ``version`` (for from_dict)."""
    if not isinstance(data, dict):
        raise TypeError(f"data must be a dict, got {type(data).__name__}")
    if data.get("format") != format_name:
        raise ValueError(f"data is not a {format_name!r} document (format "
                         f"{data.get('format')!r})")
    if data.get("format_version") != version:
        raise ValueError(f"unknown format_version {data.get('format_version')!r} (this "
                         f"version reads {version})")

def _binomial_cdf(k, n, p):
    """P(Bin(n, p) <= k), through scipy.special so that planning never loads scipy.stats
    (``bdtr`` is NaN for k > n, where the probability is 1)."""
    k, n = np.asarray(k, dtype=float), np.asarray(n)
    return np.where(k >= n, 1.0, special.bdtr(np.minimum(k, n), n, p))

def default_internal_budgets(budgets=DEFAULT_BUDGETS) -> np.ndarray:
    """The default grid of internal budgets: 40 points log-spaced from 1e-5 to the largest
    requested budget, with every requested budget added (so λ = Δ is always tried last)."""
    budgets = np.asarray([check_budget(b) for b in np.atleast_1d(budgets)], dtype=float)
    grid = np.geomspace(1e-5, max(budgets.max(), 1e-5), 40)
    return np.unique(np.concatenate([grid, budgets]))


def check_delta(delta) -> float:
    """δ, the allowed probability that the calibration draw certifies a wrong budget: (0, 1)."""
    d = real_number(delta, "delta")
    if not 0.0 < d < 1.0:
        raise ValueError(f"delta must lie in (0, 1), got {d}")
    return d


def binomial_p_value(collisions, n_ok, budget) -> np.ndarray:
    """``P(Bin(n_ok, budget) <= collisions)``: the p-value of ``H: rate > budget`` after
    ``collisions`` of ``n_ok`` ok plans collided (1 where n_ok = 0)."""
    k = np.asarray(collisions)
    n = np.asarray(n_ok)
    if np.any(k < 0) or np.any(k > n):
        raise ValueError(f"collisions must lie in [0, n_ok], got {k} of {n}")
    return np.where(n > 0, _binomial_cdf(k, n, budget), 1.0)


def hoeffding_bentkus_p_value(mean, n, budget) -> np.ndarray:
    """p-value of ``H: E[Z] > budget`` from the mean of n i.i.d. losses Z in [0, 1] (Bates et al.
    2021): ``min(exp(-n h(min(mean, budget), budget)), e P(Bin(n, budget) <= ceil(n mean)))``
    with ``h(a, b) = a ln(a/b) + (1-a) ln((1-a)/(1-b))``, capped at 1."""
    m = np.asarray(mean, dtype=float)
    b = float(budget)
    a = np.minimum(m, b)
    with np.errstate(divide="ignore", invalid="ignore"):
        h = (np.where(a > 0, a * np.log(a / b), 0.0)
             + np.where(a < 1, (1 - a) * np.log((1 - a) / (1 - b)), 0.0))
    hoeffding = np.exp(-n * h)
    # The count is rounded to 9 decimals first so that n * mean = 3 stays 3 in floating point.
    bentkus = np.e * _binomial_cdf(np.ceil(np.round(n * m, 9)), n, b)
    return np.minimum(1.0, np.minimum(hoeffding, bentkus))


def min_ok_plans(budget, delta) -> int:
    """Fewest ok plans, none colliding, that certify ``budget`` at ``delta``: the smallest n
    with ``(1 - budget)^n <= delta``."""
    b, d = check_budget(budget), check_delta(delta)
    n = math.ceil(math.log(d) / math.log1p(-b))
    # Guard the ceiling against rounding on either side.
    while n > 1 and (1 - b) ** (n - 1) <= d:
        n -= 1
    while (1 - b) ** n > d:
        n += 1
    return n


# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class CalibrationOutcomes:
    """What the planner did on each calibration frame under each internal budget.

    Parameters
    ----------
    internal_budgets : array_like (m,)
        Ascending grid of internal budgets in (0, 1).
    ok : array_like of bool (F, m)
        Whether frame f's plan under budget j has status "ok".
    collided : array_like of bool (F, m)
        Whether that plan collides with the frame's ground truth.
    progress : array_like (F, m), optional
        Its forward progress, metres (for reporting what the guarantee costs).
    frames : array_like of int (F,), optional
        Dataset positions of the frames (to check disjointness from test frames).
    groups : array_like (F,), optional
        The drive (sequence) of each frame. Frames of one drive share pedestrians and are not
        exchangeable with each other; with groups, :func:`fit_guarantee` treats whole drives
        as the exchangeable units (see there).
    """

    internal_budgets: np.ndarray
    ok: np.ndarray
    collided: np.ndarray
    progress: np.ndarray | None = None
    frames: np.ndarray | None = None
    groups: np.ndarray | None = None

    def __post_init__(self):
        grid = np.asarray(self.internal_budgets, dtype=float)
        if grid.ndim != 1 or grid.size == 0:
            raise ValueError(f"internal_budgets must be a non-empty 1-D array, got shape "
                             f"{grid.shape}")
        for b in grid:
            check_budget(float(b))
        if np.any(np.diff(grid) <= 0):
            raise ValueError("internal_budgets must be strictly increasing")
        ok, collided = (_bool_matrix(v, name, grid.size)
                        for v, name in ((self.ok, "ok"), (self.collided, "collided")))
        if ok.shape != collided.shape:
            raise ValueError(f"ok and collided must have one shape, got {ok.shape} and "
                             f"{collided.shape}")
        object.__setattr__(self, "internal_budgets", grid)
        object.__setattr__(self, "ok", ok)
        object.__setattr__(self, "collided", collided)
        if self.progress is not None:
            progress = np.asarray(self.progress, dtype=float)
            if progress.shape != ok.shape or not np.all(np.isfinite(progress)):
                raise ValueError(f"progress must be finite of shape {ok.shape}")
            object.__setattr__(self, "progress", progress)
        if self.frames is not None:
            frames = np.asarray(self.frames)
            if frames.shape != (ok.shape[0],) or not np.issubdtype(frames.dtype, np.integer):
                raise ValueError(f"frames must hold one integer per frame ({ok.shape[0]})")
            object.__setattr__(self, "frames", frames.astype(np.int64))
        if self.groups is not None:
            groups = np.asarray(self.groups)
            if groups.shape != (ok.shape[0],):
                raise ValueError(f"groups must hold one label per frame ({ok.shape[0]}), got "
                                 f"shape {groups.shape}")
            object.__setattr__(self, "groups", groups)

    @property
    def n_frames(self) -> int:
        return self.ok.shape[0]

    def subset(self, rows) -> CalibrationOutcomes:
        """The outcomes of some frames (positions into this object's rows)."""
        rows = np.asarray(rows)
        return CalibrationOutcomes(self.internal_budgets, self.ok[rows], self.collided[rows],
                                   None if self.progress is None else self.progress[rows],
                                   None if self.frames is None else self.frames[rows],
                                   None if self.groups is None else self.groups[rows])

    def counts(self) -> tuple[np.ndarray, np.ndarray]:
        """Ok plans and ok plans that collided, per internal budget: (n (m,), k (m,))."""
        return self.ok.sum(axis=0), (self.ok & self.collided).sum(axis=0)

    def group_losses(self, budget: float) -> np.ndarray:
        """Per drive and internal budget, ``Z = (collided ok plans - budget * ok plans) / L +
        budget`` with L the longest drive's frame count: in [0, 1], and its mean is at most
        ``budget`` exactly when the ok plans' pooled collision rate is (shape (G, m))."""
        if self.groups is None:
            raise ValueError("these outcomes carry no groups")
        _, inverse = np.unique(self.groups, return_inverse=True)
        longest = np.bincount(inverse).max()
        excess = (self.ok & self.collided).astype(float) - budget * self.ok
        sums = np.zeros((inverse.max() + 1, self.ok.shape[1]))
        np.add.at(sums, inverse, excess)
        # Rounding keeps "no collision in a drive that was ok throughout" at exactly 0.
        return np.clip(np.round(sums / longest + budget, 12), 0.0, 1.0)

    def ok_rate(self) -> np.ndarray:
        """Realized collision rate of ok plans per internal budget (NaN where none is ok)."""
        n, k = self.counts()
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(n > 0, k / np.maximum(n, 1), np.nan)


def _bool_matrix(value, name, m) -> np.ndarray:
    arr = np.asarray(value)
    if arr.dtype != bool:
        raise TypeError(f"{name} must be a bool array, got dtype {arr.dtype}")
    if arr.ndim != 2 or arr.shape[1] != m or arr.shape[0] == 0:
        raise ValueError(f"{name} must have shape (n_frames >= 1, {m}), got {arr.shape}")
    return arr


# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class RiskGuarantee:
    """A fitted map from the requested budget Δ to the certified internal budget λ̂(Δ).

    Made by :func:`fit_guarantee`; pass it to a planner
    (``select_trajectory(..., guarantee=g)``). See the module docstring for the guarantee.

    Attributes
    ----------
    delta : float
    budgets : ndarray (B,)
        Requested budgets Δ, ascending.
    internal : ndarray (B,)
        Certified internal budget per Δ; NaN where none is certified.
    n_ok, collisions : ndarray of int (B,)
        Ok plans and their collisions on the calibration frames at the certified budget
        (at the first tested budget where none is certified).
    p_values : ndarray (B,)
        Fixed-sequence p-value at the certified budget (at the first failure otherwise).
    frames_needed : ndarray of int (B,)
        For an uncertified Δ, calibration frames that would be needed at the least (0 where
        certified): ``ceil(min_ok_plans / share of frames ok at the first tested budget)``.
    n_frames : int
        Calibration frames.
    internal_budgets : ndarray (m,)
        The grid the outcomes were computed on.
    first_tested : ndarray (B,)
        The internal budget each Δ's sequence began with (its strictest test).
    metadata : dict
        JSON-safe description of what it was fitted with (bound, candidates, perception
        method, calibration frame positions ...); planners check ``bound`` and
        ``candidates_digest`` where present.
    """

    delta: float
    budgets: np.ndarray
    internal: np.ndarray
    n_ok: np.ndarray
    collisions: np.ndarray
    p_values: np.ndarray
    frames_needed: np.ndarray
    n_frames: int
    internal_budgets: np.ndarray
    first_tested: np.ndarray
    metadata: dict = field(default_factory=dict)

    @property
    def certified(self) -> np.ndarray:
        """Whether each requested budget has a certified internal budget."""
        return np.isfinite(self.internal)

    def internal_budget(self, risk_budget) -> tuple[float | None, str]:
        """The internal budget for a requested one, and why.

        Returns
        -------
        internal : float or None
            The certified λ̂ of the largest fitted Δ' <= ``risk_budget``; None when that Δ' is
            not certified or ``risk_budget`` is below every fitted Δ (the planner brakes).
        reason : str
        """
        b = check_budget(real_number(risk_budget, "risk_budget"))
        below = np.flatnonzero(self.budgets <= b * (1 + 1e-12))
        if below.size == 0:
            return None, (f"risk budget {b:g} is below every budget the guarantee was fitted "
                          f"for (smallest {self.budgets[0]:g}); nothing certifies it")
        i = int(below[-1])
        fitted = float(self.budgets[i])
        if not self.certified[i]:
            return None, (f"the {self.n_frames} calibration frames do not certify budget "
                          f"{fitted:g} at delta={self.delta:g}: "
                          f"{self._shortfall(i)}")
        via = "" if fitted == b else f" (via fitted budget {fitted:g})"
        return float(self.internal[i]), (f"certified internal budget "
                                         f"{self.internal[i]:.4g} for {b:g}{via}")

    def _shortfall(self, i) -> str:
        need = min_ok_plans(self.budgets[i], self.delta)
        if self.metadata.get("unit") == "group":
            units = (f"at least {int(self.frames_needed[i])} drives, each planned ok "
                     f"throughout without a collision, are needed (the calibration has "
                     f"{self.metadata.get('n_units')})")
        else:
            units = (f"at least {need} ok plans without a collision are needed, about "
                     f"{int(self.frames_needed[i])} frames")
        return (f"{int(self.collisions[i])} of {int(self.n_ok[i])} ok plans collided at the "
                f"first tested internal budget {self.first_tested[i]:.3g} (p = "
                f"{self.p_values[i]:.3g} > delta); {units}")

    def check_disjoint(self, frames) -> None:
        """Raise ValueError when ``frames`` share positions with the calibration frames (the
        guarantee needs test frames it was not fitted on)."""
        cal = self.metadata.get("frames")
        if cal is None:
            return
        shared = np.intersect1d(np.asarray(cal), np.asarray(frames))
        if shared.size:
            raise ValueError(f"frames overlap the calibration frames of the guarantee "
                             f"({shared.size} shared, e.g. {shared[:5].tolist()})")

    def table(self) -> str:
        """Requested budget, certified internal budget and the evidence, as a text table."""
        rows = []
        for i, b in enumerate(self.budgets):
            rows.append([f"{b:g}", f"{self.internal[i]:.4g}" if self.certified[i] else "none",
                         int(self.n_ok[i]), int(self.collisions[i]), f"{self.p_values[i]:.3g}",
                         "" if self.certified[i] else int(self.frames_needed[i])])
        unit = "drives" if self.metadata.get("unit") == "group" else "frames"
        return format_table(["budget", "internal budget", "ok plans", "collisions", "p",
                             f"{unit} needed"], rows)

    def to_dict(self) -> dict:
        """JSON-safe, versioned dict (NaN internal budgets as None)."""
        return {"format": GUARANTEE_FORMAT, "format_version": GUARANTEE_VERSION,
                "delta": self.delta, "budgets": self.budgets.tolist(),
                "internal": [None if not np.isfinite(v) else float(v) for v in self.internal],
                "n_ok": self.n_ok.tolist(), "collisions": self.collisions.tolist(),
                "p_values": self.p_values.tolist(), "frames_needed": self.frames_needed.tolist(),
                "n_frames": self.n_frames, "internal_budgets": self.internal_budgets.tolist(),
                "first_tested": self.first_tested.tolist(), "metadata": self.metadata}

    @classmethod
    def from_dict(cls, data: dict) -> RiskGuarantee:
        """Inverse of :meth:`to_dict`.

        Raises
        ------
        TypeError
            When ``data`` is not a dict.
        ValueError
            On another format, an unknown version, or missing or inconsistent fields.
        """
        check_format(data, GUARANTEE_FORMAT, GUARANTEE_VERSION)
        keys = ("delta", "budgets", "internal", "n_ok", "collisions", "p_values",
                "frames_needed", "n_frames", "internal_budgets", "first_tested")
        missing = [k for k in keys if k not in data]
        if missing:
            raise ValueError(f"data lacks {missing}")
        budgets = np.asarray(data["budgets"], dtype=float)
        internal = np.asarray([np.nan if v is None else v for v in data["internal"]],
                              dtype=float)
        arrays = [np.asarray(data[k]) for k in ("n_ok", "collisions", "p_values",
                                               "frames_needed", "first_tested")]
        if budgets.ndim != 1 or any(a.shape != budgets.shape for a in [internal, *arrays]):
            raise ValueError("data's per-budget lists must have one length")
        for b in budgets:
            check_budget(float(b))
        ok = np.isfinite(internal)
        if np.any(internal[ok] <= 0) or np.any(internal[ok] > budgets[ok]):
            raise ValueError("data's internal budgets must lie in (0, budget]")
        return cls(check_delta(data["delta"]), budgets, internal,
                   arrays[0].astype(np.int64), arrays[1].astype(np.int64),
                   arrays[2].astype(float), arrays[3].astype(np.int64),
                   integer(data["n_frames"], "n_frames", minimum=1),
                   np.asarray(data["internal_budgets"], dtype=float),
                   arrays[4].astype(float), dict(data.get("metadata") or {}))


# ---------------------------------------------------------------------------------------------
def fit_guarantee(outcomes: CalibrationOutcomes, budgets=DEFAULT_BUDGETS, delta: float = 0.1,
                  *, start: float = DEFAULT_START, by_group: bool = True,
                  metadata: dict | None = None) -> RiskGuarantee:
    """Learn-then-Test: the certified internal budget for each requested budget.

    Parameters
    ----------
    outcomes : CalibrationOutcomes
        Per calibration frame and internal budget: ok?, collided? (e.g. from
        :func:`calibration_outcomes`). Its grid must have been fixed before the outcomes were
        seen.
    budgets : sequence of float, default=(0.001, 0.01, 0.05, 0.1, 0.2)
        Requested budgets Δ in (0, 1).
    delta : float, default=0.1
        Allowed probability, over the calibration draw, that a certified budget is wrong (its
        ok plans collide at a rate above Δ). In (0, 1).
    start : float, default=0.1
        The sequence for Δ begins at the first grid point >= ``start * Δ``, in (0, 1]. The
        strictest budgets leave few frames ok, so few plans to count; a sequence begun there
        stops at once. A perception that under-states risk by much more than ``1 / start``
        gets nothing certified (and the fit says so); lower ``start`` for it, before looking
        at the outcomes.
    by_group : bool, default=True
        When the outcomes carry ``groups`` (drives), treat drives, not frames, as the
        exchangeable units (see Notes). False uses the per-frame binomial test even then.
    metadata : dict, optional
        JSON-safe description stored with the fit (merged with the outcomes' frame positions).

    Returns
    -------
    RiskGuarantee

    Notes
    -----
    For each Δ, the grid points ``start * Δ <= λ_j <= Δ`` are tested in ascending order with
    ``p_j = P(Bin(n_j, Δ) <= k_j)`` at level δ, stopping at the first p_j > δ; λ̂(Δ) is the last
    rejected λ_j (see the module docstring for why ``P(r(λ̂) <= Δ) >= 1 - δ``).

    Frames of one drive are correlated (the same pedestrians over consecutive frames), so the
    per-frame binomial p-value over-states the evidence when they are counted as independent.
    With ``groups``, each of the G drives gives one loss
    ``Z_g = (collided ok plans - Δ ok plans) / L + Δ`` in [0, 1] (L the longest drive), whose
    mean is at most Δ exactly when the pooled collision rate of ok plans is
    (``E[collided ok] <= Δ E[ok]``); drives are i.i.d., so the Hoeffding-Bentkus p-value of
    their mean is valid (:func:`hoeffding_bentkus_p_value`), and the fixed sequence is the
    same. ``frames_needed`` then counts drives (each ok throughout, no collision).
    """
    if not isinstance(outcomes, CalibrationOutcomes):
        raise TypeError(f"outcomes must be CalibrationOutcomes, got {type(outcomes).__name__}")
    delta = check_delta(delta)
    budgets = np.atleast_1d(np.asarray(budgets, dtype=object))
    if budgets.size == 0:
        raise ValueError("budgets must hold at least one budget")
    budgets = np.unique([check_budget(real_number(b, "budgets")) for b in budgets])
    start = real_number(start, "start")
    if not 0.0 < start <= 1.0:
        raise ValueError(f"start must lie in (0, 1], got {start}")
    if metadata is not None and not isinstance(metadata, dict):
        raise TypeError(f"metadata must be a dict, got {type(metadata).__name__}")
    grid = outcomes.internal_budgets
    n, k = outcomes.counts()
    grouped = outcomes.groups is not None and by_group
    n_units = len(np.unique(outcomes.groups)) if grouped else outcomes.n_frames
    out = {name: np.zeros(budgets.size, dtype=dtype) for name, dtype in
           (("internal", float), ("n_ok", np.int64), ("collisions", np.int64),
            ("p_values", float), ("frames_needed", np.int64), ("first", float))}
    for i, b in enumerate(budgets):
        usable = np.flatnonzero((grid <= b * (1 + 1e-12)) & (grid >= start * b * (1 - 1e-12)))
        if usable.size == 0:
            raise ValueError(f"internal_budgets has no point in [{start * b:g}, {b:g}] "
                             f"(start * budget .. budget) for budget {b:g}")
        if grouped:
            z = outcomes.group_losses(b)[:, usable]
            p = hoeffding_bentkus_p_value(z.mean(axis=0), n_units, b)
        else:
            p = binomial_p_value(k[usable], n[usable], b)
        passed = np.cumprod(p <= delta).astype(bool)  # the fixed sequence's rejections
        last = int(np.flatnonzero(passed)[-1]) if passed[0] else 0
        j = int(usable[last])
        out["p_values"][i], out["n_ok"][i], out["collisions"][i] = p[last], n[j], k[j]
        out["first"][i] = grid[usable[0]]
        if passed[0]:
            out["internal"][i] = grid[j]
        else:
            out["internal"][i] = np.nan
            need = min_ok_plans(b, delta)
            if grouped:  # drives, each ok throughout without a collision
                out["frames_needed"][i] = need
            else:
                share = n[j] / outcomes.n_frames
                out["frames_needed"][i] = math.ceil(need / share) if share > 0 else need
    meta = dict(metadata or {})
    if outcomes.frames is not None:
        meta.setdefault("frames", outcomes.frames.tolist())
    meta.setdefault("start", start)
    meta["unit"] = "group" if grouped else "frame"
    meta["n_units"] = int(n_units)
    return RiskGuarantee(delta, budgets, out["internal"], out["n_ok"], out["collisions"],
                         out["p_values"], out["frames_needed"], outcomes.n_frames, grid,
                         out["first"], meta)


# ---------------------------------------------------------------------------------------------
def candidates_digest(corridors) -> str:
    """A short fingerprint of a candidate set (poses, dt, braking flags, footprint), so a
    guarantee fitted on one set is not used with another."""
    h = hashlib.sha256()
    for t in corridors.trajectories:
        h.update(np.round(t.poses, 9).tobytes())
        h.update(f"{t.dt!r}{t.braking}".encode())
    h.update(f"{corridors.footprint.length!r}x{corridors.footprint.width!r}".encode())
    return h.hexdigest()[:16]


def outcomes_from_labels(risks, labels, costs, fallback: int, internal_budgets,
                         progress=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The selection rule under every internal budget at once, for one frame.

    Parameters
    ----------
    risks : array_like (M,)
        Claimed risk of each candidate (the planner's risk table).
    labels : array_like of bool (M,)
        Whether each candidate collides in the frame's ground truth.
    costs : array_like (M,)
        Objective costs (lower is better).
    fallback : int
        The braking candidate.
    internal_budgets : array_like (m,)
    progress : array_like (M,), optional
        Forward progress of each candidate (default ``-costs``).

    Returns
    -------
    ok, collided, progress : ndarray (m,)
    """
    risks = np.asarray(risks, dtype=float)
    costs = np.asarray(costs, dtype=float)
    labels = np.asarray(labels, dtype=bool)
    grid = np.asarray(internal_budgets, dtype=float)
    progress = -costs if progress is None else np.asarray(progress, dtype=float)
    if not (risks.shape == costs.shape == labels.shape == progress.shape) or risks.ndim != 1:
        raise ValueError(f"risks, labels, costs and progress must be 1-D of one shape, got "
                         f"{risks.shape}, {labels.shape}, {costs.shape}, {progress.shape}")
    # select_index's rule for every budget at once: candidates in its order (cost, then risk,
    # then index); the choice is the first one whose risk fits, else the fallback.
    order = np.lexsort((np.arange(risks.size), risks, costs))
    fits = risks[order][None, :] <= grid[:, None]  # (m, M)
    ok = fits.any(axis=1)
    chosen = np.where(ok, order[np.argmax(fits, axis=1)], fallback)
    return ok, labels[chosen], progress[chosen]


def check_guarantee(guarantee, corridors=None, bound: str | None = None) -> RiskGuarantee:
    """Check that ``guarantee`` is a RiskGuarantee fitted with this candidate set and bound
    (where its metadata records them)."""
    if not isinstance(guarantee, RiskGuarantee):
        raise TypeError(f"guarantee must be a RiskGuarantee, got {type(guarantee).__name__}")
    meta = guarantee.metadata
    if bound is not None and meta.get("bound", bound) != bound:
        raise ValueError(f"guarantee was fitted with bound={meta['bound']!r}, the plan uses "
                         f"bound={bound!r}")
    if corridors is not None and "candidates_digest" in meta:
        if meta["candidates_digest"] != candidates_digest(corridors):
            raise ValueError("guarantee was fitted with another candidate set or footprint")
    return guarantee


def __getattr__(name):
    # The fit on logged frames runs the select planner, and select checks guarantees with
    # this module: importing it here at the top would be a cycle, so it is found on use.
    if name in ("calibration_outcomes", "fit_on_frames"):
        from calperun_plan import conformal_frames

        return getattr(conformal_frames, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
