"""Calibrated perception uncertainty from probabilistic BEV segmentation.

The pipeline, one module per step::

    grid.py        BEVGrid: probabilities and ego-frame geometry
    detect.py      centres + weighted Gaussian mixture -> Detection list
    regions.py     polygons -> cell sums and Gaussian masses
    occupancy.py   overlap, undetected probability, region occupancy query (ROQ)
    interface.py   Perception (the one object a planner sees) and perceive()
"""

from perception.detect import detect_objects, find_centres, fit_weighted_gmm
from perception.detection import PEDESTRIAN_RADIUS, Detection, Extent
from perception.grid import BEVGrid
from perception.interface import GridUndetected, OccupancyQuery, Perception, perceive
from perception.occupancy import overlap_probability, region_occupancy, undetected_probability
from perception.regions import RegionSet, cell_mask

__all__ = [
    "BEVGrid",
    "Detection",
    "Extent",
    "GridUndetected",
    "OccupancyQuery",
    "PEDESTRIAN_RADIUS",
    "Perception",
    "RegionSet",
    "cell_mask",
    "detect_objects",
    "find_centres",
    "fit_weighted_gmm",
    "overlap_probability",
    "perceive",
    "region_occupancy",
    "undetected_probability",
]
