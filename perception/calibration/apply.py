"""Applying fitted object-level maps to a raw Perception: detections and undetected mass.

:func:`calibrate_detections` is the obj-cal step of one timestep, vectorised over its
detections (one call of the presence map, the axis frames and covariance rescaling as array
operations); :meth:`PerceptionCalibrator.calibrate_detection
<perception.calibration.PerceptionCalibrator.calibrate_detection>` is the same for a single
detection, written separately, and the two agree to rounding (tested to 1e-12).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from perception.boxes import BoxExtent
from perception.detection import Detection
from perception.gaussian import regularise_covariances
from perception.grid import BEVGrid
from perception.interface import GridUndetected
from perception.regions import RegionSet


class CalibratedUndetected(GridUndetected):
    """Undetected-object probability from a grid, passed through a per-timestep beta map.

    Parameters
    ----------
    grid, detections_per_timestep, expected_size :
        As in :class:`perception.GridUndetected`.
    calibrators : sequence of BetaCalibrator
        One per timestep; each maps ``min(raw p_uo, 1)`` to a probability.
    """

    def __init__(self, grid: BEVGrid, detections_per_timestep, expected_size: float,
                 calibrators):
        super().__init__(grid, detections_per_timestep, expected_size)
        self.calibrators = list(calibrators)

    def many(self, regions: RegionSet, t: int = 0) -> np.ndarray:
        raw = self.raw(regions, t)
        return self.calibrators[t].predict(np.minimum(raw, 1.0))


def calibrate_detections(detections, t: int, presence_map, location: dict,
                         extent_map=None) -> list[Detection]:
    """The obj-cal detections of one timestep.

    Parameters
    ----------
    detections : sequence of Detection
        Raw detections of timestep ``t``.
    t : int
        Their timestep (indexes ``extent_map``).
    presence_map : BetaCalibrator
        Maps ``min(raw presence, 1)`` to a probability.
    location : dict
        Axis name ("distance", "direction") -> fitted QuantileCalibrator (its Gaussian
        summary, shift and scale, is applied).
    extent_map : BoxExtentCalibrator, optional
        Calibrates the BoxExtents (other extents are kept).

    Returns
    -------
    list of Detection
        Means shifted along the radial and tangential axes, covariances ``B S Bᵀ Σ B S Bᵀ``,
        calibrated presence; masks, track ids, classes (and disc extents) kept.
    """
    detections = list(detections)
    if not detections:
        return []
    means = np.array([d.mean for d in detections])
    covs = np.array([d.cov for d in detections])
    r = np.hypot(means[:, 0], means[:, 1])
    far = r > 1e-9  # as axis_frame: a mean at the ego takes the x axis as radial
    u = np.where(far[:, None], means / np.where(far, r, 1.0)[:, None], [1.0, 0.0])
    v = np.stack([-u[:, 1], u[:, 0]], axis=1)
    sd_r = np.sqrt(np.maximum(np.einsum("ki,kij,kj->k", u, covs, u), 1e-24))
    sd_t = np.sqrt(np.maximum(np.einsum("ki,kij,kj->k", v, covs, v), 1e-24))
    m_r, s_r = location["distance"].shift_, location["distance"].scale_
    m_t, s_t = location["direction"].shift_, location["direction"].scale_
    basis = np.stack([u, v], axis=2)  # (K, 2, 2), columns u and v
    scale = basis @ np.diag([s_r, s_t]) @ basis.transpose(0, 2, 1)
    new_covs = scale @ covs @ scale.transpose(0, 2, 1)
    new_means = means + (m_r * sd_r)[:, None] * u + (m_t * sd_t)[:, None] * v
    # Raw presence is finite and >= 0 (Detection checks it); the map takes it clipped to 1.
    presence = presence_map.predict(np.minimum([d.presence for d in detections], 1.0))
    extents = [d.extent for d in detections]
    boxes = [i for i, e in enumerate(extents) if isinstance(e, BoxExtent)]
    if boxes and extent_map is not None:
        for i, e in zip(boxes, extent_map.calibrate([extents[i] for i in boxes], t)):
            extents[i] = e
    # One vectorised pass of the covariance rule Detection applies to each (symmetrised,
    # eigenvalue floor): the same numbers, and each Detection then takes its scalar fast path.
    new_covs = regularise_covariances(new_covs)
    out = []
    for k, d in enumerate(detections):
        # Built without re-validating what was computed here from validated detections.
        c = Detection._from_fit(new_means[k], new_covs[k], float(presence[k]), d.mask, t,
                                extents[k], d.object_class)
        out.append(c if d.track_id is None else dataclasses.replace(c, track_id=d.track_id))
    return out
