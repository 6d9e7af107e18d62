"""The risk sweep: plans under each budget judged on logged collisions, with honest verdicts.

A planner's promise is about the plans that claim to meet the budget ("ok" plans, not the
braking fallback): among them the collision rate is at most the budget Δ. Over a finite set of
frames the rate is only known up to its Clopper-Pearson interval, so each (method, budget) row
gets one of four verdicts (:func:`verdict`):

* ``held``: the interval's upper end is at most Δ (the data show the promise kept);
* ``violated``: its lower end is above Δ (the data refute the promise);
* ``not refuted``: the interval straddles Δ (too few plans or collisions to tell);
* ``no plans``: no ok plan at this budget.

The **oracle** (:func:`oracle_choice`) sees the logged future: per frame, the candidate with the
most progress that collides with no logged pedestrian, or braking when every candidate collides.
It bounds the progress any planner could make on the candidates, and its own collisions (its
braking fallback can still be hit by walkers) show how many collisions no candidate could avoid.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy import stats

from perception.tables import format_table
from perception.validation import probability, real_number

#: Verdicts of a sweep row, see :func:`verdict`.
VERDICTS = ("held", "not refuted", "violated", "no plans")
#: Name of the oracle's rows.
ORACLE = "oracle"


def _counts(value, name: str) -> np.ndarray:
    if isinstance(value, str | bytes) or value is None:
        raise TypeError(f"{name} must be a number or an array of numbers, got "
                        f"{type(value).__name__}")
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"{name} must be a number or an array of numbers, got "
                        f"{type(value).__name__}") from exc
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {value!r}")
    if np.any(arr != np.round(arr)):
        raise ValueError(f"{name} must hold whole numbers, got {value!r}")
    return arr


def clopper_pearson(k, n, confidence: float = 0.99) -> tuple[np.ndarray, np.ndarray]:
    """Exact (Clopper-Pearson) two-sided confidence interval for a binomial rate.

    Parameters
    ----------
    k : int or array_like
        Number of events, whole numbers in [0, n].
    n : int or array_like
        Number of trials, whole numbers > 0 (broadcast against ``k``).
    confidence : float, default=0.99
        In (0, 1).

    Returns
    -------
    lower, upper : ndarray
        ``lower = Beta(alpha/2; k, n-k+1)`` (0 when k = 0), ``upper = Beta(1-alpha/2; k+1, n-k)``
        (1 when k = n).

    Raises
    ------
    TypeError
        For counts that are not numbers.
    ValueError
        Naming the argument, for NaN, infinite, fractional or negative counts, ``n <= 0``,
        ``k > n``, shapes that do not broadcast or a confidence outside (0, 1).
    """
    k = _counts(k, "k")
    n = _counts(n, "n")
    try:
        k, n = np.broadcast_arrays(k, n)
    except ValueError as exc:
        raise ValueError(f"k and n must broadcast, got shapes {k.shape} and {n.shape}") from exc
    if np.any(n <= 0):
        raise ValueError(f"n must be > 0, got {n}")
    if np.any(k < 0):
        raise ValueError(f"k must be >= 0, got {k}")
    if np.any(k > n):
        raise ValueError(f"k must be <= n, got k={k}, n={n}")
    confidence = real_number(confidence, "confidence")
    if not 0 < confidence < 1:
        raise ValueError(f"confidence must lie in (0, 1), got {confidence}")
    alpha = 1.0 - confidence
    with np.errstate(invalid="ignore"):
        lower = np.where(k > 0, stats.beta.ppf(alpha / 2, k, n - k + 1), 0.0)
        upper = np.where(k < n, stats.beta.ppf(1 - alpha / 2, k + 1, n - k), 1.0)
    return lower, upper


def verdict(collisions: int, plans: int, budget: float, confidence: float = 0.99) -> str:
    """What ``collisions`` among ``plans`` ok plans say about the promise "rate <= budget".

    Parameters
    ----------
    collisions, plans : int
        Collisions among the ok plans and their number (0 plans gives ``"no plans"``).
    budget : float
        The risk budget Δ, in [0, 1].
    confidence : float, default=0.99
        Of the Clopper-Pearson interval.

    Returns
    -------
    {"held", "violated", "not refuted", "no plans"}
        ``held`` when the interval's upper end is <= Δ, ``violated`` when its lower end is > Δ,
        ``not refuted`` otherwise.
    """
    budget = probability(budget, "budget")
    plans, collisions = _counts(plans, "plans"), _counts(collisions, "collisions")
    if plans.ndim or collisions.ndim:
        raise ValueError("collisions and plans must be single counts")
    if plans < 0 or collisions < 0 or collisions > plans:
        raise ValueError(f"collisions and plans must satisfy 0 <= collisions <= plans, got "
                         f"collisions={collisions}, plans={plans}")
    if plans == 0:
        return "no plans"
    lo, hi = clopper_pearson(collisions, plans, confidence)
    if hi <= budget:
        return "held"
    if lo > budget:
        return "violated"
    return "not refuted"


def oracle_choice(collides, progress, braking_index: int) -> tuple[int, bool]:
    """The candidate a planner that sees the logged future would take.

    Parameters
    ----------
    collides : array_like of bool (M,)
        Whether each candidate collides with a logged pedestrian.
    progress : array_like (M,)
        Forward progress of each candidate.
    braking_index : int
        The braking candidate, taken when every candidate collides.

    Returns
    -------
    index : int
        The non-colliding candidate with the most progress (the first of equals), else
        ``braking_index``.
    fallback : bool
        True when every candidate collides.
    """
    collides = np.asarray(collides)
    if collides.dtype != bool or collides.ndim != 1 or collides.size == 0:
        raise ValueError(f"collides must be a non-empty 1-D bool array, got {collides!r}")
    progress = np.asarray(progress, dtype=float)
    if progress.shape != collides.shape or not np.all(np.isfinite(progress)):
        raise ValueError(f"progress must hold one finite value per candidate "
                         f"({collides.size}), got {progress!r}")
    braking_index = int(braking_index)
    if not 0 <= braking_index < collides.size:
        raise ValueError(f"braking_index must index a candidate, got {braking_index}")
    free = np.flatnonzero(~collides)
    if free.size == 0:
        return braking_index, True
    return int(free[np.argmax(progress[free])]), False


def json_safe(rows):
    """NaN (undefined metrics) as None, since JSON has no NaN."""
    def fix(v):
        return None if isinstance(v, float) and not np.isfinite(v) else v
    return [{k: fix(v) for k, v in r.items()} for r in rows]


@dataclass
class SweepResult:
    """Plans of every frame under each budget and planning method, judged on logged labels.

    Attributes
    ----------
    budgets : ndarray (B,)
    collided, fallback : dict of str to ndarray of bool (B, F)
        Whether the chosen plan collides (any step) and whether it is the braking fallback.
    claimed, progress : dict of str to ndarray (B, F)
        The plan's claimed risk and forward progress (metres).
    confidence : float
        Of the Clopper-Pearson intervals.
    oracle_collided, oracle_fallback : ndarray of bool (F,), optional
        The oracle's plan per frame (it does not depend on the budget): whether it collides
        and whether it is braking because every candidate collides.
    oracle_progress : ndarray (F,), optional
    """

    budgets: np.ndarray
    collided: dict[str, np.ndarray] = field(default_factory=dict)
    fallback: dict[str, np.ndarray] = field(default_factory=dict)
    claimed: dict[str, np.ndarray] = field(default_factory=dict)
    progress: dict[str, np.ndarray] = field(default_factory=dict)
    confidence: float = 0.99
    oracle_collided: np.ndarray | None = None
    oracle_fallback: np.ndarray | None = None
    oracle_progress: np.ndarray | None = None

    @property
    def names(self) -> list[str]:
        """The planning methods (without the oracle)."""
        return list(self.collided)

    @property
    def has_oracle(self) -> bool:
        return self.oracle_collided is not None

    def _row(self, name, budget, hit, fb, claimed, prog, oracle_total) -> dict:
        n, k = hit.size, int(hit.sum())
        lo, hi = clopper_pearson(k, n, self.confidence)
        ok = ~fb
        n_ok = int(ok.sum())
        row = {"method": name, "budget": float(budget), "n": int(n), "collisions": k,
               "rate": k / n, "rate_lo": float(lo), "rate_hi": float(hi),
               "n_ok": n_ok, "ok_plans": n_ok,
               "mean_claimed": float(claimed.mean()) if claimed is not None else float("nan"),
               "mean_progress": float(prog.mean()), "progress": float(prog.mean()),
               "progress_share": (float(prog.sum() / oracle_total) if oracle_total
                                  else float("nan")),
               "fallback_rate": float(fb.mean())}
        if n_ok:
            k_ok = int(hit[ok].sum())
            lo_ok, hi_ok = clopper_pearson(k_ok, n_ok, self.confidence)
            row.update(ok_collisions=k_ok, ok_rate=k_ok / n_ok, ok_rate_lo=float(lo_ok),
                       ok_rate_hi=float(hi_ok),
                       ok_mean_claimed=(float(claimed[ok].mean()) if claimed is not None
                                        else float("nan")))
        else:
            row.update(ok_collisions=0, ok_rate=float("nan"), ok_rate_lo=float("nan"),
                       ok_rate_hi=float("nan"), ok_mean_claimed=float("nan"))
        row["verdict"] = verdict(row["ok_collisions"], n_ok, float(budget), self.confidence)
        # Kept for readers of the previous format: true unless the data refute the budget.
        row["ok_within_budget"] = row["verdict"] != "violated"
        return row

    def summary(self) -> list[dict]:
        """One row per (planning method, budget), then the oracle's row per budget.

        Each row: ``method``, ``budget``, ``verdict`` (see :func:`verdict`), ``n`` plans and
        their ``collisions``, ``rate`` with its Clopper-Pearson interval (``rate_lo``,
        ``rate_hi``), the ok plans (``ok_plans``, also ``n_ok``; ``ok_collisions``, ``ok_rate``
        and its interval, ``ok_mean_claimed``), ``mean_claimed`` risk, ``progress`` (mean
        forward progress, also ``mean_progress``), ``progress_share`` (total progress over the
        oracle's; NaN without an oracle), ``fallback_rate`` and ``ok_within_budget``
        (``verdict != "violated"``, the previous format's column). The oracle claims no risk
        (``mean_claimed`` NaN); its fallback is braking where every candidate collides.
        """
        oracle_total = (float(self.oracle_progress.sum()) if self.has_oracle else 0.0)
        rows = []
        for name in self.names:
            for b, budget in enumerate(self.budgets):
                rows.append(self._row(name, budget, self.collided[name][b],
                                      self.fallback[name][b], self.claimed[name][b],
                                      self.progress[name][b], oracle_total))
        if self.has_oracle:
            for budget in self.budgets:
                rows.append(self._row(ORACLE, budget, self.oracle_collided,
                                      self.oracle_fallback, None, self.oracle_progress,
                                      oracle_total))
        return rows

    def rows(self) -> list[dict]:
        """:meth:`summary` ready for JSON (NaN as None)."""
        return json_safe(self.summary())

    def to_dict(self) -> dict:
        """The sweep as JSON-ready data: confidence, budgets and :meth:`rows`."""
        return {"confidence": float(self.confidence),
                "budgets": [float(b) for b in self.budgets], "rows": self.rows()}

    def table(self) -> str:
        """The summary as a text table."""
        pct = int(round(100 * self.confidence))
        rows = []
        for r in self.summary():
            rows.append([r["method"], f"{r['budget']:g}",
                         f"{r['rate']:.4f} [{r['rate_lo']:.4f}, {r['rate_hi']:.4f}]",
                         r["ok_plans"],
                         f"{r['ok_rate']:.4f} [{r['ok_rate_lo']:.4f}, {r['ok_rate_hi']:.4f}]",
                         r["verdict"], f"{r['mean_claimed']:.4f}", f"{r['progress']:.2f}",
                         f"{r['progress_share']:.3f}", f"{r['fallback_rate']:.3f}"])
        return format_table(["method", "budget", f"realized rate [{pct}% CP]", "ok plans",
                             f"ok plans: rate [{pct}% CP]", "verdict", "mean claimed",
                             "mean progress", "share of oracle", "fallback"], rows)

    def figure(self):
        """The sweep figure (:func:`calperun_plan.plots.sweep_figure`)."""
        from calperun_plan.plots import sweep_figure

        return sweep_figure(self)
