"""Object classes: what differs between pedestrians and vehicles in the perception pipeline.

An :class:`ObjectClass` holds the class-specific settings that were constants while everything
was a pedestrian: the expected object size S_exp (cells one object of presence 1 covers, the
denominator of the presence score and of the undetected probability), the centre threshold of
the peak finder, the footprint model (a disc, or an oriented box estimated from the blob) and
the name of the region family its calibration maps are fitted on by default.
"""

from __future__ import annotations

from dataclasses import dataclass

from perception.validation import positive

#: Footprint models a class may use.
FOOTPRINTS = ("disc", "box")


@dataclass(frozen=True)
class ObjectClass:
    """Class-specific settings of detection and the ROQ.

    Parameters
    ----------
    name : str
        Class name carried by each detection (``Detection.object_class``).
    expected_size : float
        S_exp in cells of the grid the class is detected on (> 0).
    centre_threshold : float
        Peaks of the centre heatmap below this value are discarded (> 0).
    footprint : {"disc", "box"}
        "disc": the footprint radius given to the query (or the detection's ``Extent``);
        "box": each detection carries a :class:`~perception.boxes.BoxExtent` estimated from
        its blob.
    region_family : str
        Name of the region family its calibration maps are fitted on by default.
    centre_smoothing : float, default=0.0
        Standard deviation (metres) of a Gaussian the segmentation is smoothed with before its
        peaks are taken as centres, when no centre heatmap is given (>= 0). A vehicle's blob
        has a flat top (probabilities near 1 over its whole box), and rounding in that plateau
        makes several local maxima, i.e. several components for one car; the box smoothed by
        a Gaussian is log-concave, so it has one peak. 0 (pedestrians) leaves peak finding as
        it was.
    """

    name: str
    expected_size: float
    centre_threshold: float = 0.1
    footprint: str = "disc"
    region_family: str = "tiles"
    centre_smoothing: float = 0.0

    def __post_init__(self):
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"name must be a non-empty string, got {self.name!r}")
        object.__setattr__(self, "expected_size", positive(self.expected_size, "expected_size"))
        object.__setattr__(self, "centre_threshold",
                           positive(self.centre_threshold, "centre_threshold"))
        if self.footprint not in FOOTPRINTS:
            raise ValueError(f"footprint must be one of {FOOTPRINTS}, got {self.footprint!r}")
        object.__setattr__(self, "centre_smoothing",
                           positive(self.centre_smoothing, "centre_smoothing", allow_zero=True))
        if not isinstance(self.region_family, str) or not self.region_family:
            raise ValueError(f"region_family must be a non-empty string, "
                             f"got {self.region_family!r}")


#: Pedestrians: S_exp = 5 cells of 0.5 m (docs/design.md §4.4), disc footprints, the paper's tiles.
PEDESTRIAN = ObjectClass("pedestrian", expected_size=5.0, centre_threshold=0.1,
                         footprint="disc", region_family="tiles")

#: Vehicles: a 4.5 m x 1.9 m car covers 8.55 m², i.e. 34.2 cells of 0.25 m² at 0.5 m
#: resolution, so S_exp = 34; oriented-box footprints; centres from the segmentation smoothed
#: over half a car's width (0.95 m), so that one flat-topped blob gives one peak.
VEHICLE = ObjectClass("vehicle", expected_size=34.0, centre_threshold=0.1,
                      footprint="box", region_family="tiles", centre_smoothing=0.95)

#: The known classes by name.
CLASSES = {c.name: c for c in (PEDESTRIAN, VEHICLE)}


def object_class(value, name: str = "object_class") -> ObjectClass:
    """An :class:`ObjectClass` from itself or from a known class name.

    Raises
    ------
    TypeError
        Naming ``name`` when ``value`` is neither an ObjectClass nor a string.
    ValueError
        Naming ``name`` and the known classes when the string is no known class.
    """
    if isinstance(value, ObjectClass):
        return value
    if not isinstance(value, str):
        raise TypeError(f"{name} must be an ObjectClass or a class name, "
                        f"got {type(value).__name__}")
    found = CLASSES.get(value)
    if found is None:
        raise ValueError(f"{name} {value!r} is not a known object class; "
                         f"known: {sorted(CLASSES)}")
    return found
