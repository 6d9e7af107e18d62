"""The object-based view: one detected object at one timestep.

A :class:`Detection` carries the four kinds of object uncertainty of the method paper (§3):
presence (``presence``), location (``mean``/``cov``, a Gaussian over the object's centre), shape
(``extent``, a distribution over disc footprints, or an oriented box with an uncertain heading,
:class:`~perception.boxes.BoxExtent`) and trajectory (a detection at ``t > 0`` is the
object's predicted location at that future timestep, so one object's trajectory is the sequence of
its detections over ``t``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from perception.boxes import BoxExtent
from perception.gaussian import regularise_covariance
from perception.validation import finite_array, positive, real_number

#: Default footprint radius of a pedestrian in metres (about half an adult's shoulder width).
#: Such a disc touches four 0.5 m cells in most placements; pass the radius of your data where
#: it differs (the simulator's pedestrians, 0.29-0.37 m, touch five, the S_exp of
#: docs/design.md §4.4).
PEDESTRIAN_RADIUS = 0.25


@dataclass(frozen=True)
class Extent:
    """Shape uncertainty as a discrete distribution over disc footprints.

    Parameters
    ----------
    radii : tuple of float
        Candidate footprint radii in metres (>= 0).
    weights : tuple of float, optional
        Their probabilities (non-negative, summing to 1). Defaults to uniform.
    """

    radii: tuple[float, ...] = (PEDESTRIAN_RADIUS,)
    weights: tuple[float, ...] | None = None

    def __post_init__(self):
        radii = finite_array(self.radii, "radii", ndim=1)
        if radii.size == 0:
            raise ValueError("radii must hold at least one radius")
        if np.any(radii < 0):
            raise ValueError(f"radii must be >= 0, got {radii.tolist()}")
        if self.weights is None:
            weights = np.full(radii.size, 1.0 / radii.size)
        else:
            weights = finite_array(self.weights, "weights", shape=(radii.size,))
            if np.any(weights < 0) or not np.isclose(weights.sum(), 1.0, atol=1e-9):
                raise ValueError(f"weights must be >= 0 and sum to 1, got {weights.tolist()}")
        object.__setattr__(self, "radii", tuple(float(r) for r in radii))
        object.__setattr__(self, "weights", tuple(float(w) for w in weights))

    @classmethod
    def disc(cls, radius: float = PEDESTRIAN_RADIUS) -> Extent:
        """A certain disc footprint of the given radius."""
        return cls((positive(radius, "radius", allow_zero=True),))


@dataclass(frozen=True, eq=False)
class Detection:
    """A detected object at one timestep, in ego-frame metres.

    Parameters
    ----------
    mean : array_like of shape (2,)
        Mean (x, y) of the object's centre location Gaussian.
    cov : array_like of shape (2, 2)
        Covariance of the centre location, square metres; symmetric (to a relative 1e-9) and
        positive semi-definite. Stored symmetrised and with its smallest eigenvalue raised to
        at least ``1e-12 * max(1, largest eigenvalue)`` (:mod:`perception.gaussian`), so a
        singular covariance (point mass, line segment) is a Gaussian one micron (relative)
        thick and ``numpy.linalg.cholesky(cov)`` always succeeds.
    presence : float
        Raw presence score p_obj (mass inside the mask / S_exp). Unclipped, so it may exceed 1;
        use :attr:`presence_probability` where a probability is needed.
    mask : ndarray of bool, shape (H, W), optional
        Grid cells inside the detection's 99% iso-contour (None for synthetic detections).
    t : int, default=0
        Timestep the detection belongs to (0 = now, t > 0 = predicted location).
    extent : Extent or BoxExtent, optional
        Footprint: a distribution over discs, or an oriented box (vehicles); None means "use
        the footprint radius given to the query".
    track_id : int, optional
        Identity of the object across timesteps: detections of one object at different t share
        it (a trajectory). None when the detector gives no association.
    object_class : str, default="pedestrian"
        Name of the object's class (:mod:`perception.classes`).
    """

    mean: np.ndarray
    cov: np.ndarray
    presence: float
    mask: np.ndarray | None = field(default=None, repr=False)
    t: int = 0
    extent: Extent | BoxExtent | None = None
    track_id: int | None = None
    object_class: str = "pedestrian"

    def __post_init__(self):
        mean = finite_array(self.mean, "mean", shape=(2,))
        cov = regularise_covariance(finite_array(self.cov, "cov", shape=(2, 2)), "cov")
        presence = real_number(self.presence, "presence")
        if presence < 0:
            raise ValueError(f"presence must be >= 0, got {presence}")
        if self.mask is not None:
            mask = np.asarray(self.mask)
            if mask.dtype != bool or mask.ndim != 2:
                raise ValueError(f"mask must be a 2-D bool array, got {mask.dtype} {mask.shape}")
            object.__setattr__(self, "mask", mask)
        if isinstance(self.t, bool) or int(self.t) != self.t or self.t < 0:
            raise ValueError(f"t must be a non-negative integer, got {self.t!r}")
        if self.extent is not None and not isinstance(self.extent, Extent | BoxExtent):
            raise ValueError(f"extent must be an Extent or a BoxExtent, "
                             f"got {type(self.extent).__name__}")
        if not isinstance(self.object_class, str) or not self.object_class:
            raise ValueError(f"object_class must be a non-empty class name, "
                             f"got {self.object_class!r}")
        object.__setattr__(self, "mean", mean)
        object.__setattr__(self, "cov", cov)
        object.__setattr__(self, "presence", presence)
        object.__setattr__(self, "t", int(self.t))

    @classmethod
    def _from_fit(cls, mean, cov, presence, mask, t, extent=None,
                  object_class: str = "pedestrian") -> Detection:
        """Construct without re-validating what the detector computed itself (hot path).

        Only the covariance goes through the floor (a scalar check, nearly free), so that the
        invariant of ``cov`` holds for every Detection; one that overflowed (a huge grid
        resolution) is refused.
        """
        try:
            if not (math.isfinite(mean[0]) and math.isfinite(mean[1])):
                raise ValueError(f"mean contains NaN or infinite values, got {mean}")
            cov = regularise_covariance(np.asarray(cov, dtype=float), "cov")
        except ValueError as exc:
            raise ValueError(f"the fitted location is unusable ({exc}); does the grid "
                             "resolution overflow float64 when squared?") from exc
        d = object.__new__(cls)
        for name, value in (("mean", mean), ("cov", cov), ("presence", float(presence)),
                            ("mask", mask), ("t", int(t)), ("extent", extent), ("track_id", None),
                            ("object_class", object_class)):
            object.__setattr__(d, name, value)
        return d

    @property
    def presence_probability(self) -> float:
        """Presence clipped to [0, 1], as the ROQ uses it (docs/design.md §4.4)."""
        return min(max(self.presence, 0.0), 1.0)

    def __repr__(self) -> str:
        sd = np.sqrt(np.diag(self.cov))
        return (
            f"Detection(t={self.t}, mean=({self.mean[0]:.2f}, {self.mean[1]:.2f}) m, "
            f"sd=({sd[0]:.2f}, {sd[1]:.2f}) m, presence={self.presence:.3f}"
            + ("" if self.object_class == "pedestrian" else f", {self.object_class}") + ")"
        )
