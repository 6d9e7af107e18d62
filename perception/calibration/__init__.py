"""Calibration maps for every level of the perception output (method paper §4.2).

* :class:`PixelCalibrator` — isotonic regression of cell probabilities (floored at 1/n_val);
* :class:`BetaCalibrator` — beta calibration of presence and undetected-object probabilities;
* :class:`QuantileCalibrator` — quantile remapping of location CDF values, per axis;
* :class:`PerceptionCalibrator` — all of them fitted on logged validation frames of one object
  class, applied by ``perceive(frame, method="uncal" | "pw-cal" | "obj-cal" | "roq-cal")``;
* :class:`BoxExtentCalibrator` — length, width and heading-spread maps of box detections
  (vehicles), fitted from ground-truth boxes inside ``PerceptionCalibrator.fit``;
* :class:`MultiClassCalibrator` — one PerceptionCalibrator per class, Perceptions merged;
* :class:`RegionUndetectedCalibrator`, :class:`ROQMap`, :class:`ROQCalibration` — the
  region-level maps of "roq-cal" (beyond the paper), fitted on :class:`RegionFamily` regions
  (:func:`default_families`: the paper's swept corridors, step boxes, tiles).
"""

from perception.calibration.beta import BetaCalibrator
from perception.calibration.bundle import (
    ALL_METHODS,
    PerceptionCalibrator,
    default_region,
    region_tiles,
)
from perception.calibration.bundle import METHODS as PAPER_METHODS
from perception.calibration.classes import MultiClassCalibrator
from perception.calibration.extent import BoxExtentCalibrator
from perception.calibration.families import (
    RegionFamily,
    corridor_family,
    default_families,
    step_boxes,
)
from perception.calibration.pixel import PixelCalibrator, PixelCounts
from perception.calibration.quantile import QuantileCalibrator
from perception.calibration.roq import RegionUndetectedCalibrator, ROQMap, region_covariates
from perception.calibration.roq_perception import ROQCalibration, ROQPerception
from perception.calibration.roq_samples import RegionSamples, collect_region_samples

#: Every method of :meth:`PerceptionCalibrator.perceive`, the region-level "roq-cal" included:
#: the one list of method names (commands and reports take theirs from here).
METHODS = ALL_METHODS
#: The method paper's three (the defaults where "roq-cal" would need :meth:`PerceptionCalibrator.
#: fit_roq`): ``METHODS`` without "roq-cal".
PAPER_METHODS = PAPER_METHODS

__all__ = [
    "METHODS",
    "PAPER_METHODS",
    "BetaCalibrator",
    "BoxExtentCalibrator",
    "MultiClassCalibrator",
    "PerceptionCalibrator",
    "PixelCalibrator",
    "PixelCounts",
    "QuantileCalibrator",
    "ROQCalibration",
    "ROQMap",
    "ROQPerception",
    "RegionFamily",
    "RegionSamples",
    "RegionUndetectedCalibrator",
    "collect_region_samples",
    "corridor_family",
    "default_families",
    "default_region",
    "region_covariates",
    "region_tiles",
    "step_boxes",
]
