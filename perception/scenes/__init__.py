"""Scene sources: a BEV perception simulator over real pedestrian tracks, and synthetic worlds.

    eth_ucy.py     ETH/UCY pedestrian tracks: loading, gap-aware resampling, packaged sample
    synthetic.py   random-walker scenes (no data files needed)
    settings.py    SimulatorSettings: every failure-mode knob of the simulator
    simulator.py   simulate_frames / simulate_dataset: frames with ground truth
    render.py      rendering known Gaussian blobs into a grid (for tests and demos)
"""

from perception.scenes.settings import SimulatorSettings
from perception.scenes.simulator import SOURCES, simulate_dataset, simulate_frames

__all__ = ["SOURCES", "SimulatorSettings", "simulate_dataset", "simulate_frames"]
