"""Regions the undetected-object map is fitted on: the paper's box, its tiles, by name.

:func:`default_region` and :func:`region_tiles` are also importable from
:mod:`perception.calibration.bundle`, where they were first defined.
"""

from __future__ import annotations

import numpy as np
from shapely.geometry import box

from perception.regions import RegionSet, as_region
from perception.validation import positive

#: Names ``undetected_regions`` may take instead of geometries (see PerceptionCalibrator).
REGION_NAMES = ("box", "tiles", "corridors")


def default_region():
    """The paper's safety-critical region: 20 m ahead of the ego, 10 m wide (x in [0, 20],
    y in [-5, 5])."""
    return box(0.0, -5.0, 20.0, 5.0)


def region_tiles(extent=(-50.0, 50.0, -50.0, 50.0), length: float = 20.0,
                 width: float = 10.0) -> list:
    """Copies of the 10×20 m box tiling a grid: every lattice box lying wholly inside it.

    The lattice is anchored on :func:`default_region` (x from 0 in steps of ``length``, y from
    -5 in steps of ``width``), so the paper's box is one of the tiles.

    Parameters
    ----------
    extent : (x_min, x_max, y_min, y_max), default=(-50, 50, -50, 50)
        Metric bounds, e.g. :attr:`perception.BEVGrid.extent`.
    length, width : float, default=20, 10
        Tile size along x and y, metres.

    Returns
    -------
    list of shapely Polygon
    """
    x_min, x_max, y_min, y_max = (float(v) for v in extent)
    length, width = positive(length, "length"), positive(width, "width")
    y_anchor = -width / 2
    xs = np.arange(np.ceil(x_min / length), np.floor(x_max / length)) * length
    ys = y_anchor + np.arange(np.ceil((y_min - y_anchor) / width),
                              np.floor((y_max - y_anchor) / width)) * width
    return [box(x, y, x + length, y + width) for x in xs for y in ys
            if x + length <= x_max + 1e-9 and y + width <= y_max + 1e-9]


def region_set(regions, extent=None, name: str = "regions") -> RegionSet:
    """Regions as a RegionSet: geometries, a RegionSet, or a name of :data:`REGION_NAMES`.

    Parameters
    ----------
    regions : shapely geometry, sequence of them, RegionSet or str
        "box": :func:`default_region`; "tiles": :func:`region_tiles` of ``extent``;
        "corridors": the paper's swept corridors
        (:func:`perception.calibration.corridor_family`).
    extent : (x_min, x_max, y_min, y_max), optional
        Grid bounds for "tiles"; default the 100 × 100 m grid.
    name : str
        Argument name for errors.

    Raises
    ------
    ValueError
        Naming ``name`` for an unknown name or a geometry that is no region.
    """
    if isinstance(regions, str):
        if regions not in REGION_NAMES:
            raise ValueError(f"{name} must be regions or one of {REGION_NAMES}, "
                             f"got {regions!r}")
        if regions == "box":
            regions = [default_region()]
        elif regions == "tiles":
            regions = region_tiles() if extent is None else region_tiles(extent)
            if not regions:
                raise ValueError(f"{name} 'tiles': no 20 × 10 m tile fits in the grid "
                                 f"extent {tuple(extent)}; pass the regions themselves")
        else:
            from perception.calibration.families import corridor_family

            regions = corridor_family()
    elif isinstance(regions, RegionSet):
        return regions
    elif not isinstance(regions, list | tuple):
        regions = [regions]
    return RegionSet([as_region(r, name) for r in regions])
