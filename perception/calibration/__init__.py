"""Calibration maps for every level of the perception output (method paper §4.2).

* :class:`PixelCalibrator` — isotonic regression of cell probabilities (floored at 1/n_val);
* :class:`BetaCalibrator` — beta calibration of presence and undetected-object probabilities;
* :class:`QuantileCalibrator` — quantile remapping of location CDF values, per axis;
* :class:`PerceptionCalibrator` — all of them fitted on logged validation frames, applied by
  ``perceive(frame, method="uncal" | "pw-cal" | "obj-cal")``.
"""

from perception.calibration.beta import BetaCalibrator
from perception.calibration.bundle import PerceptionCalibrator, default_region, region_tiles
from perception.calibration.pixel import PixelCalibrator, PixelCounts
from perception.calibration.quantile import QuantileCalibrator

__all__ = [
    "BetaCalibrator",
    "PerceptionCalibrator",
    "PixelCalibrator",
    "PixelCounts",
    "QuantileCalibrator",
    "default_region",
    "region_tiles",
]
