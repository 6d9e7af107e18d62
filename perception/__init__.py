"""Calibrated perception uncertainty from probabilistic BEV segmentation.

The pipeline, one module per step::

    grid.py          BEVGrid: probabilities and ego-frame geometry
    detect.py        centres + weighted Gaussian mixture -> Detection list
    classes.py       ObjectClass: PEDESTRIAN, VEHICLE (sizes, thresholds, footprint model)
    detection.py     Detection (location, presence, mask, extent, track, class) and Extent
    boxes.py         BoxExtent: oriented-box footprints and their exact overlap
    regions.py       polygons -> cell sums and exact Gaussian masses
    occupancy.py     overlap, undetected probability, region occupancy query (ROQ)
    interface.py     Perception (the one object a planner sees) and perceive()
    calibration/     pixel (isotonic), presence and undetected (beta), location (quantile)
    metrics.py       ECE, NLL, Brier, AUC, quantile calibration curves
    plots.py         reliability diagrams, regression calibration plots
    evaluation.py    the uncal / pw-cal / obj-cal comparison on a logged dataset
    scenes/          BEV perception simulator over real pedestrian tracks
    io.py            the logged dataset format (Zarr)
    sampling.py      worlds sampled from a Perception's own model (Monte Carlo checks)

The calibration, data and plotting layers are imported on first use.
"""

import importlib

from perception.boxes import BoxExtent
from perception.classes import PEDESTRIAN, VEHICLE, ObjectClass
from perception.detect import detect_objects, find_centres, fit_weighted_gmm
from perception.detection import PEDESTRIAN_RADIUS, Detection, Extent
from perception.grid import BEVGrid
from perception.interface import GridUndetected, OccupancyQuery, Perception, perceive
from perception.occupancy import overlap_probability, region_occupancy, undetected_probability
from perception.regions import RegionSet, cell_mask

_LAZY = {
    "PerceptionCalibrator": "perception.calibration",
    "Frame": "perception.io",
    "MultiClassFrame": "perception.io",
    "open_dataset": "perception.io",
    "write_dataset": "perception.io",
    "write_model_outputs": "perception.io",
    "split_by_sequence": "perception.io",
    "simulate_frames": "perception.scenes",
    "simulate_dataset": "perception.scenes",
    "SimulatorSettings": "perception.scenes",
}

__all__ = [
    "BEVGrid",
    "BoxExtent",
    "Detection",
    "Extent",
    "GridUndetected",
    "ObjectClass",
    "OccupancyQuery",
    "PEDESTRIAN",
    "PEDESTRIAN_RADIUS",
    "Perception",
    "RegionSet",
    "VEHICLE",
    "cell_mask",
    "detect_objects",
    "find_centres",
    "fit_weighted_gmm",
    "overlap_probability",
    "perceive",
    "region_occupancy",
    "undetected_probability",
    *sorted(_LAZY),
]


def __getattr__(name):
    if name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted(__all__)
