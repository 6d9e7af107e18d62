"""The ``"roq-cal"`` Perception: obj-cal detections, region-aware p_uo, final monotone ROQ map.

:class:`ROQCalibration` holds the two region-level maps of :mod:`perception.calibration.roq`
and is fitted from :class:`~perception.calibration.roq_samples.RegionSamples` of validation
frames: first the undetected map (region-aware, or the paper's per-timestep beta map already
in the calibrator), then the final ROQ map on the ROQ composed with it and the obj-cal
detections. :class:`ROQPerception` applies them. It behaves as :class:`perception.Perception`
except that

* ``undetected(region, t)`` is the region-aware calibrated p_uo (or the paper's map);
* ``occupancy(region, t)`` and ``query(region, t).occupancy`` are the final map applied to the
  composed ROQ ``1 - (1 - p_uo) prod_k (1 - p_k o_k)``;
* ``query(region, t).detected`` and ``.undetected`` are the composition's two terms rescaled
  so that they combine into the mapped ROQ, ``1 - (1 - undetected)(1 - detected) = mapped``
  (see :func:`split_mapped`): a planner that splits the risk into them (the select planner,
  :func:`calperun_plan.risk.candidate_risks`) plans on the mapped ROQ with no change. The
  terms before the map stay available as ``.composed_detected`` / ``.composed_undetected``;
  ``presence`` and ``overlap`` are the obj-cal objects' own;
* both take an optional ``family=`` naming the map to use (default: by region shape).

Planners that constrain every detected object on its own (the convex speed profile, the MPC)
read ``objects(t)`` and ``undetected(region, t)``, not the ROQ: under roq-cal they get the
obj-cal objects and the region-aware p_uo, without the final map (a map of the whole ROQ does
not say which object it corrects).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from perception.calibration import state as st
from perception.calibration.roq import (
    RegionUndetectedCalibrator,
    ROQMap,
    frame_covariates,
    region_covariates,
)
from perception.calibration.roq_guard import CovariateGuard, frame_rows
from perception.calibration.roq_samples import RegionSamples, compose
from perception.detection import PEDESTRIAN_RADIUS
from perception.interface import GridUndetected, OccupancyQuery, Perception
from perception.occupancy import as_region_set, combine_occupancy
from perception.regions import RegionSet
from perception.validation import check_fitted

#: Undetected maps the roq-cal composition can use.
UNDETECTED_MODES = ("region", "paper")


class RegionAwareUndetected(GridUndetected):
    """p_uo from a grid through the region-aware maps of a :class:`ROQCalibration`."""

    def __init__(self, grid, detections_per_timestep, expected_size: float,
                 calibration: ROQCalibration):
        super().__init__(grid, detections_per_timestep, expected_size)
        self.calibration = calibration

    def many(self, regions: RegionSet, t: int = 0) -> np.ndarray:
        raw = np.minimum(self.raw(regions, t), 1.0)
        cov = region_covariates(self.grid, self.detections_per_timestep[t], regions)
        return self.calibration.predict_undetected(raw, cov, t)


def split_mapped(undetected, detected, mapped) -> tuple[np.ndarray, np.ndarray]:
    """Rescale the two ROQ terms so that they combine into the mapped ROQ.

    Each term is turned into a hazard, ``h = -ln(1 - p)``; both hazards are multiplied by the
    one factor ``ln(1 - mapped) / ln((1 - undetected)(1 - detected))``, so each keeps its share
    of the region's total hazard and ``1 - (1 - u')(1 - d') = mapped`` (to rounding). Where the
    composed ROQ is 0 and the map is not, nothing says which term the map found: the whole of
    it goes to the undetected term (the mass the detector did not see). A term that is exactly
    1 has an infinite hazard; where both are finite the split above is used, otherwise the
    mapped ROQ is shared among the terms equal to 1.

    Parameters
    ----------
    undetected, detected, mapped : array_like (M,)
        The composition's terms and the mapped ROQ, in [0, 1].

    Returns
    -------
    undetected, detected : ndarray (M,)
        In [0, 1].
    """
    u = np.clip(np.asarray(undetected, dtype=float), 0.0, 1.0)
    d = np.clip(np.asarray(detected, dtype=float), 0.0, 1.0)
    m = np.clip(np.asarray(mapped, dtype=float), 0.0, 1.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        hu, hd, hm = -np.log1p(-u), -np.log1p(-d), -np.log1p(-m)
        total = hu + hd
        # Shares first (in [0, 1]), then the mapped hazard: hm / total overflows for tiny
        # composed ROQs, and inf * 0 would be NaN.
        u_out = -np.expm1(-hm * (hu / total))
        d_out = -np.expm1(-hm * (hd / total))
    nothing = total == 0.0
    u_out[nothing], d_out[nothing] = m[nothing], 0.0
    # Infinite hazards: a term equal to 1 (it carries the mapped ROQ; two such terms share it
    # as 1 - sqrt(1 - m) each), or a mapped ROQ of 1 (every term above 0 becomes 1).
    ones = (np.isinf(total) | np.isinf(hm)) & ~nothing
    if ones.any():
        carry_u = np.where(np.isinf(total), u == 1.0, hu > 0)
        carry_d = np.where(np.isinf(total), d == 1.0, hd > 0)
        share = np.where(carry_u & carry_d, 1.0 - np.sqrt(1.0 - m), m)
        u_out[ones] = np.where(carry_u, share, 0.0)[ones]
        d_out[ones] = np.where(carry_d, share, 0.0)[ones]
    return np.clip(u_out, 0.0, 1.0), np.clip(d_out, 0.0, 1.0)


@dataclass(frozen=True)
class MappedQuery(OccupancyQuery):
    """An :class:`~perception.interface.OccupancyQuery` whose terms combine into the mapped ROQ.

    ``undetected`` and ``detected`` are the rescaled terms of :func:`split_mapped`;
    ``presence`` and ``overlap`` the obj-cal objects' own.

    Attributes
    ----------
    mapped : ndarray (M,)
        The final map applied to the composed ROQ.
    detected_term : ndarray (M,)
        The rescaled detected term (what ``detected`` returns).
    composed_undetected : ndarray (M,)
        p_uo of the composition, before the final map.
    """

    mapped: np.ndarray
    detected_term: np.ndarray
    composed_undetected: np.ndarray

    @classmethod
    def of(cls, query: OccupancyQuery, mapped) -> MappedQuery:
        """The mapped query of a composition's ``query`` and its mapped ROQ."""
        mapped = np.asarray(mapped, dtype=float)
        u, d = split_mapped(query.undetected, query.detected, mapped)
        return cls(u, query.presence, query.overlap, mapped, d,
                   np.asarray(query.undetected, dtype=float))

    @property
    def detected(self) -> np.ndarray:
        """The rescaled detected term, (M,)."""
        return self.detected_term

    @property
    def composed_detected(self) -> np.ndarray:
        """Probability that some detected object occupies each region, before the map."""
        return OccupancyQuery.detected.fget(self)

    @property
    def composed(self) -> np.ndarray:
        """The ROQ before the final map."""
        return combine_occupancy(self.composed_undetected, self.presence, self.overlap)

    @property
    def occupancy(self) -> np.ndarray:
        """The mapped ROQ of each region, (M,)."""
        return self.mapped


class ROQPerception(Perception):
    """A Perception whose ROQ passes through a final monotone map (see the module docstring).

    Parameters
    ----------
    detections_per_timestep, undetected, dt, footprint_radius, grid :
        As in :class:`perception.Perception`.
    roq_map : ROQMap
        Fitted final map.
    guard : CovariateGuard, optional
        Weight of the final map by the frame's scene covariates
        (:mod:`perception.calibration.roq_guard`); None: the map at full weight.
    """

    def __init__(self, detections_per_timestep, undetected=None, *, roq_map: ROQMap,
                 dt: float = 0.5, footprint_radius: float = PEDESTRIAN_RADIUS, grid=None,
                 guard: CovariateGuard | None = None):
        super().__init__(detections_per_timestep, undetected, dt=dt,
                         footprint_radius=footprint_radius, grid=grid)
        check_fitted(roq_map, "maps_")
        if self.n_timesteps > roq_map.n_timesteps_:
            raise ValueError(f"roq_map covers {roq_map.n_timesteps_} timesteps, the "
                             f"perception has {self.n_timesteps}")
        self.roq_map = roq_map
        if guard is not None:
            check_fitted(guard, "centre_")
            if self.n_timesteps > guard.n_timesteps_:
                raise ValueError(f"guard covers {guard.n_timesteps_} timesteps, the "
                                 f"perception has {self.n_timesteps}")
        self.guard = guard

    def map_weight(self, t: int = 0) -> float:
        """Weight in [0, 1] of the final map at timestep ``t`` (1 without a guard)."""
        t = self.check_t(t)
        if self.guard is None:
            return 1.0
        scene = frame_covariates(self.grid, self.objects(t))
        return float(self.guard.weight(scene[None, :], t)[0])

    def occupancy(self, region, t: int = 0, family: str | None = None):
        """Mapped ROQ: probability that ``region`` is not free at timestep ``t``."""
        regions, single = as_region_set(region)
        p = self.query(regions, t, family).occupancy
        return float(p[0]) if single else p

    def query(self, region, t: int = 0, family: str | None = None) -> MappedQuery:
        """The ROQ terms for a batch of regions: the mapped ROQ as ``occupancy``, and ``detected``
        and ``undetected`` rescaled to combine into it (:func:`split_mapped`)."""
        regions, _ = as_region_set(region)
        q = super().query(regions, t)
        t = self.check_t(t)
        composed = np.clip(q.occupancy, 0.0, 1.0)
        mapped = self.roq_map.predict(composed, t, family, regions)
        if self.guard is not None:
            mapped = self.guard.blend(composed, mapped, self.map_weight(t))
        return MappedQuery.of(q, mapped)


class ROQCalibration:
    """The region-level maps of method "roq-cal".

    Parameters
    ----------
    undetected : {"region", "paper"}, default="region"
        p_uo map of the composition: region-aware (:class:`RegionUndetectedCalibrator`) or
        the paper's per-timestep beta map of the calibrator.
    min_class_samples : int, default=10
        Fewest samples of each class for a (family, t) ROQ map of its own.
    guard : bool, default=False
        Weigh the final map by how familiar the frame's scene covariates are
        (:class:`~perception.calibration.roq_guard.CovariateGuard`, fitted on the validation
        frames): the composed ROQ, unmapped, where the scene is unlike every validation scene.
        Off by default: on the benchmark's two test sets (``benchmarks/roq_calibration.py``)
        it changed no corridor ECE and raised the tiles' slightly.

    Attributes
    ----------
    undetected_ : list of RegionUndetectedCalibrator, or None
        One per timestep, fitted on that timestep's regions of every family; a timestep with
        fewer than ``min_class_samples`` samples of either class uses the model pooled over
        timesteps (with a timestep indicator). None when ``undetected="paper"``.
    undetected_source_ : list of str
        "own" or "pooled", per timestep.
    map_ : ROQMap
    guard_ : CovariateGuard or None
        None when ``guard=False`` (or loaded from a file written before the guard existed).
    """

    def __init__(self, undetected: str = "region", min_class_samples: int = 10,
                 guard: bool = False):
        if undetected not in UNDETECTED_MODES:
            raise ValueError(f"undetected must be one of {UNDETECTED_MODES}, got {undetected!r}")
        if not isinstance(guard, (bool, np.bool_)):
            raise TypeError(f"guard must be a bool, got {type(guard).__name__}")
        self.undetected = undetected
        self.min_class_samples = min_class_samples
        self.guard = bool(guard)

    def fit(self, samples: RegionSamples) -> ROQCalibration:
        """Fit both maps on validation samples (see the module docstring)."""
        if not isinstance(samples, RegionSamples):
            raise TypeError(f"samples must be RegionSamples, got {type(samples).__name__}")
        keys = sorted(samples.keys())
        self.undetected_ = None
        if self.undetected == "region":
            self.undetected_, self.undetected_source_ = [], []
            pooled = None
            for t in range(samples.n_timesteps):
                mine = [k for k in keys if k[1] == t]
                y = (np.concatenate([samples.get(f, tt, "undetected") for f, tt in mine])
                     if mine else np.zeros(0))
                if min(y.sum(), y.size - y.sum()) >= self.min_class_samples:
                    self.undetected_.append(_fit_undetected(samples, mine, 1))
                    self.undetected_source_.append("own")
                    continue
                if pooled is None:
                    pooled = _fit_undetected(samples, keys, samples.n_timesteps)
                self.undetected_.append(pooled)
                self.undetected_source_.append("pooled")
        fit_on = {(f, t): (self.composed(samples, f, t), samples.get(f, t, "occupied"),
                           np.column_stack([samples.get(f, t, "log_area"),
                                            samples.get(f, t, "log_shape")]),
                           samples.get(f, t, "group"))
                  for f, t in keys}
        self.map_ = ROQMap().fit(fit_on, samples.n_timesteps, self.min_class_samples)
        self.guard_ = None
        if self.guard:
            # Every family holds the same frames at t: one row per frame from any of them.
            per_t = []
            for t in range(samples.n_timesteps):
                key = next(k for k in keys if k[1] == t)
                per_t.append(frame_rows(samples.get(*key, "frame_covariates"),
                                        samples.get(*key, "frame")))
            self.guard_ = CovariateGuard().fit(per_t)
        return self

    def calibrated_undetected(self, samples: RegionSamples, family: str, t: int) -> np.ndarray:
        """The p_uo this calibration composes with, for one (family, t) of ``samples``."""
        if self.undetected_ is None:
            return samples.get(family, t, "uo_objcal")
        return self.predict_undetected(samples.get(family, t, "raw_uo"),
                                       samples.get(family, t, "covariates"), t)

    def predict_undetected(self, p, covariates, t: int) -> np.ndarray:
        """Region-aware p_uo of raw values ``p`` (clipped to 1) with their covariates at t."""
        check_fitted(self, "undetected_")
        if self.undetected_ is None:
            raise ValueError("this ROQCalibration uses the paper's undetected map "
                             "(undetected='paper')")
        model = self.undetected_[t]
        # A timestep's own model has no timestep indicator; the pooled one has one per t.
        return model.predict(p, covariates, t if model.n_timesteps_ > 1 else 0)

    def composed(self, samples: RegionSamples, family: str, t: int) -> np.ndarray:
        """The ROQ before the final map, for one (family, t) of ``samples``."""
        return compose(self.calibrated_undetected(samples, family, t),
                       samples.get(family, t, "detected_objcal"))

    def predict(self, samples: RegionSamples, family: str, t: int) -> np.ndarray:
        """The roq-cal ROQ of one (family, t) of ``samples`` (the family's own map, guarded)."""
        return self.mapped(samples, family, t)

    def mapped(self, samples: RegionSamples, family: str, t: int, regions=None) -> np.ndarray:
        """The roq-cal ROQ of one (family, t) of ``samples`` as a planner's query gets it.

        Each region goes through the map :meth:`ROQMap.family_of` assigns it (``regions``: the
        family's RegionSet at ``t``, the same in every frame; None: the family's own map),
        weighed by the guard on its frame's scene covariates.
        """
        check_fitted(self, "map_")
        composed = np.clip(self.composed(samples, family, t), 0.0, 1.0)
        if regions is None:
            mapped = self.map_.predict(composed, t, family)
        else:
            assigned = self.map_.family_of(regions, t)
            assigned = np.tile(assigned, composed.size // max(assigned.size, 1))
            mapped = np.empty(composed.size)
            for f in set(assigned):
                rows = assigned == f
                mapped[rows] = self.map_.predict(composed[rows], t, f)
        guard = getattr(self, "guard_", None)
        if guard is None:
            return mapped
        w = guard.weight(samples.get(family, t, "frame_covariates"), t)
        return guard.blend(composed, mapped, w)

    def perception(self, objcal: Perception, expected_size: float) -> ROQPerception:
        """The roq-cal Perception of an obj-cal one (same detections, grid and settings)."""
        check_fitted(self, "map_")
        per_t = [objcal.objects(t) for t in range(objcal.n_timesteps)]
        undetected = objcal._undetected
        if self.undetected_ is not None:
            undetected = RegionAwareUndetected(objcal.grid, per_t, expected_size, self)
        return ROQPerception(per_t, undetected, roq_map=self.map_, dt=objcal.dt,
                             footprint_radius=objcal.footprint_radius, grid=objcal.grid,
                             guard=getattr(self, "guard_", None))

    def to_dict(self) -> dict:
        """Learned state as plain JSON types."""
        check_fitted(self, "map_")
        return {"kind": "roq-calibration", "undetected_mode": self.undetected,
                "min_class_samples": int(self.min_class_samples),
                "undetected": (None if self.undetected_ is None
                               else [m.to_dict() for m in self.undetected_]),
                "undetected_source": (None if self.undetected_ is None
                                      else list(self.undetected_source_)),
                "map": self.map_.to_dict(),
                "guard": None if self.guard_ is None else self.guard_.to_dict()}

    @classmethod
    def from_dict(cls, state: dict, name: str = "state") -> ROQCalibration:
        """Rebuild from :meth:`to_dict` output, every field checked (ValueError naming it)."""
        st.kind(state, name, "roq-calibration", "ROQCalibration.to_dict")
        out = cls(st.choice(state, "undetected_mode", name, UNDETECTED_MODES),
                  st.whole(state, "min_class_samples", name, minimum=1))
        und = st.field(state, "undetected", name)
        if (und is None) != (out.undetected == "paper"):
            raise ValueError(f"{st.where(name, 'undetected')} must be null exactly when "
                             "undetected_mode is 'paper'")
        out.map_ = ROQMap.from_dict(st.field(state, "map", name), st.where(name, "map"))
        out.undetected_ = None
        if und is not None:
            upath = st.where(name, "undetected")
            out.undetected_ = [RegionUndetectedCalibrator.from_dict(m, f"{upath}[{t}]")
                               for t, m in enumerate(st.seq(und, upath, out.map_.n_timesteps_))]
            spath = st.where(name, "undetected_source")
            src = st.seq(st.field(state, "undetected_source", name), spath,
                         out.map_.n_timesteps_)
            if any(s not in ("own", "pooled") for s in src):
                raise ValueError(f"{spath} must hold 'own' or 'pooled' per timestep")
            for t, (m, s) in enumerate(zip(out.undetected_, src)):
                if (m.n_timesteps_ == 1) != (s == "own") and out.map_.n_timesteps_ > 1:
                    raise ValueError(f"{upath}[{t}] does not match {spath}[{t}]")
            out.undetected_source_ = list(src)
        # Files written before the guard existed have no "guard": the map at full weight.
        gstate = state.get("guard")
        out.guard = gstate is not None
        out.guard_ = None
        if gstate is not None:
            out.guard_ = CovariateGuard.from_dict(gstate, st.where(name, "guard"))
            if out.guard_.n_timesteps_ != out.map_.n_timesteps_:
                raise ValueError(f"{st.where(name, 'guard')} must cover "
                                 f"{out.map_.n_timesteps_} timesteps")
        return out


def _fit_undetected(samples: RegionSamples, keys, n_timesteps: int):
    """A RegionUndetectedCalibrator on the (family, t) entries ``keys`` of ``samples``; with
    ``n_timesteps == 1`` the timesteps are not told apart (a timestep's own model)."""
    p = np.concatenate([samples.get(f, t, "raw_uo") for f, t in keys])
    y = np.concatenate([samples.get(f, t, "undetected") for f, t in keys])
    cov = np.vstack([samples.get(f, t, "covariates") for f, t in keys])
    ts = np.concatenate([np.full(samples.get(f, t, "raw_uo").size, t if n_timesteps > 1 else 0)
                         for f, t in keys])
    return RegionUndetectedCalibrator().fit(p, cov, ts, y, n_timesteps=n_timesteps)
