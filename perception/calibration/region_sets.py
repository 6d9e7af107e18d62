"""Regions the undetected-object map is fitted on: the paper's box, its tiles, by name.

:func:`default_region` and :func:`region_tiles` are defined with the other region families
(:mod:`perception.calibration.families`) and also importable from here and from
:mod:`perception.calibration.bundle`, where they were first defined.
"""

from __future__ import annotations

from perception.calibration.families import corridor_family, default_region, region_tiles
from perception.regions import RegionSet, as_region

__all__ = ["REGION_NAMES", "default_region", "region_set", "region_tiles"]

#: Names ``undetected_regions`` may take instead of geometries (see PerceptionCalibrator).
REGION_NAMES = ("box", "tiles", "corridors")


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
            regions = corridor_family()
    elif isinstance(regions, RegionSet):
        return regions
    elif not isinstance(regions, list | tuple):
        regions = [regions]
    return RegionSet([as_region(r, name) for r in regions])
