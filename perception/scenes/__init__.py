"""Scene sources: a BEV perception simulator over real pedestrian tracks, and synthetic worlds.

    eth_ucy.py     ETH/UCY pedestrian tracks: loading, gap-aware resampling, packaged sample
    synthetic.py   random-walker scenes (no data files needed)
    settings.py    SimulatorSettings (every failure-mode knob), VehicleSettings, presets
    simulator.py   simulate_frames / simulate_dataset: frames with ground truth
    vehicles.py    lanes, parked cars and crossing streets; vehicle motion; box rasterising
    render.py      rendering known Gaussian blobs and blurred boxes into a grid
"""

from perception.scenes.settings import SimulatorSettings, VehicleSettings
from perception.scenes.simulator import SOURCES, simulate_dataset, simulate_frames

__all__ = ["SOURCES", "SimulatorSettings", "VehicleSettings", "simulate_dataset",
           "simulate_frames"]
