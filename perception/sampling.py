"""Sampling worlds from a Perception's own generative model (for Monte Carlo checks).

The ROQ treats every detected object as an independent Bernoulli(presence) event with a Gaussian
centre and a disc footprint, and undetected objects as independent of them. Sampling that model
lets a planner's claimed risk be checked by simulation: draw many worlds, count collisions.

Across timesteps, detections that share a ``track_id`` are coupled: one uniform draw decides
presence at every timestep (present at t when u < p_t) and one standard normal vector moves the
centre (x_t = mean_t + L_t z), so a track is one object moving along its predicted trajectory.
Detections without a track id are sampled independently per timestep.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np
import shapely

from perception.boxes import BoxExtent, boxes_meet
from perception.detection import PEDESTRIAN_RADIUS
from perception.interface import Perception
from perception.regions import RegionSet, as_region
from perception.validation import integer, positive


@dataclass(frozen=True)
class SampledObjects:
    """Detected objects of ``n_worlds`` sampled worlds at one timestep.

    Attributes
    ----------
    present : ndarray of bool, shape (n_worlds, K)
    centres : ndarray of shape (n_worlds, K, 2)
    radii : ndarray of shape (n_worlds, K)
        Footprint radius of each object (drawn from its extent distribution); for a box its
        circumscribed radius (half the diagonal).
    headings : ndarray of shape (n_worlds, K), optional
        Sampled heading of each box object, NaN for disc objects (None: no boxes).
    lengths, widths : ndarray of shape (K,), optional
        Box sides, NaN for disc objects (None: no boxes).
    """

    present: np.ndarray
    centres: np.ndarray
    radii: np.ndarray
    headings: np.ndarray | None = None
    lengths: np.ndarray | None = None
    widths: np.ndarray | None = None

    @property
    def is_box(self) -> np.ndarray:
        """(K,) bool: which objects have box footprints."""
        if self.lengths is None:
            return np.zeros(self.present.shape[1], dtype=bool)
        return ~np.isnan(self.lengths)

    def meets(self, region) -> np.ndarray:
        """(n_worlds, K) bool: present objects whose footprint meets ``region`` (a shapely
        geometry): discs by ``distance <= radius``, boxes by exact polygon intersection
        (:func:`perception.boxes.boxes_meet`); touching counts for both."""
        out = np.zeros(self.present.shape, dtype=bool)
        world, obj = np.nonzero(self.present)
        if len(world) == 0:
            return out
        box = self.is_box[obj]
        disc = ~box
        if disc.any():
            d = shapely.distance(region, shapely.points(self.centres[world[disc], obj[disc]]))
            out[world[disc], obj[disc]] = d <= self.radii[world[disc], obj[disc]]
        if box.any():
            w, o = world[box], obj[box]
            out[w, o] = boxes_meet(region, self.centres[w, o], self.lengths[o], self.widths[o],
                                   self.headings[w, o])
        return out

    def hits(self, region) -> np.ndarray:
        """(n_worlds,) bool: whether any present object of each world meets ``region``."""
        return self.meets(region).any(axis=1)


def sample_detected(perception, n_worlds: int, rng: np.random.Generator) -> list[SampledObjects]:
    """Sample the detected objects of ``n_worlds`` worlds, one entry per timestep.

    Box objects (:class:`perception.BoxExtent`) are sampled as boxes: the centre from the
    Gaussian, the heading from N(heading, heading_sd²). A track draws its heading deviation
    once, ``heading_t = heading_t + heading_sd_t w`` with one standard normal ``w`` for all
    its timesteps, as it draws its centre's ``z``. Scenes without boxes draw exactly what they
    drew before boxes existed (the same random stream).

    Parameters
    ----------
    perception : Perception
    n_worlds : int
    rng : numpy.random.Generator

    Returns
    -------
    list of SampledObjects, one per timestep of ``perception``.
    """

    if not isinstance(perception, Perception):
        raise TypeError(f"perception must be a Perception, got {type(perception).__name__}")
    n_worlds = integer(n_worlds, "n_worlds", minimum=1)
    if not isinstance(rng, np.random.Generator):
        raise TypeError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    shared: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    shared_heading: dict[int, np.ndarray] = {}

    def draws(track_id):
        if track_id is None:
            return rng.random(n_worlds), rng.standard_normal((n_worlds, 2))
        if track_id not in shared:
            shared[track_id] = (rng.random(n_worlds), rng.standard_normal((n_worlds, 2)))
        return shared[track_id]

    def heading_draw(track_id):
        if track_id is None:
            return rng.standard_normal(n_worlds)
        if track_id not in shared_heading:
            shared_heading[track_id] = rng.standard_normal(n_worlds)
        return shared_heading[track_id]

    out = []
    for t in range(perception.n_timesteps):
        dets = perception.objects(t)
        k = len(dets)
        present = np.zeros((n_worlds, k), dtype=bool)
        centres = np.zeros((n_worlds, k, 2))
        radii = np.full((n_worlds, k), perception.footprint_radius)
        boxes = any(isinstance(d.extent, BoxExtent) for d in dets)
        headings = np.full((n_worlds, k), np.nan) if boxes else None
        lengths = np.full(k, np.nan) if boxes else None
        widths = np.full(k, np.nan) if boxes else None
        for i, d in enumerate(dets):
            u, z = draws(d.track_id)
            present[:, i] = u < d.presence_probability
            # Detection.cov carries the eigenvalue floor: the Gaussian the ROQ integrates.
            chol = np.linalg.cholesky(d.cov)
            centres[:, i] = d.mean + z @ chol.T
            if isinstance(d.extent, BoxExtent):
                e = d.extent
                radii[:, i] = e.circumscribed_radius
                lengths[i], widths[i] = e.length, e.width
                headings[:, i] = (e.heading + e.heading_sd * heading_draw(d.track_id)
                                  if e.heading_sd > 0 else e.heading)
            elif d.extent is not None:
                radii[:, i] = rng.choice(d.extent.radii, size=n_worlds, p=d.extent.weights)
        out.append(SampledObjects(present, centres, radii, headings, lengths, widths))
    return out


class PoissonUndetected:
    """Undetected objects as a Poisson process of constant intensity over a support polygon.

    The probability of an undetected object occupying region R is
    ``1 - exp(-intensity * area((R grown by radius) ∩ support))``: the chance that at least one
    centre falls where its disc footprint would meet R. Usable as the ``undetected`` argument of
    :class:`~perception.interface.Perception` (static over timesteps), and sampled by
    :meth:`sample` with exactly that law.

    Parameters
    ----------
    support : shapely Polygon
        Where undetected objects can be, ego metres.
    intensity : float
        Expected number of undetected objects per square metre of the support.
    radius : float, default=0.25
        Footprint radius of an undetected object, metres.
    """

    #: Regions whose support areas one instance keeps (least recently used dropped first).
    CACHE_SIZE = 4096

    def __init__(self, support, intensity: float, radius: float = PEDESTRIAN_RADIUS):
        self.support = as_region(support, "support")
        self.intensity = positive(intensity, "intensity", allow_zero=True)
        self.radius = positive(radius, "radius", allow_zero=True)
        self._areas: OrderedDict = OrderedDict()
        self._areas_of = (self.support, self.radius)
        self._lock = threading.Lock()

    def __getstate__(self):  # the cache and its lock stay behind
        return {"support": self.support, "intensity": self.intensity, "radius": self.radius}

    def __setstate__(self, state):
        self.__init__(state["support"], state["intensity"], state["radius"])

    def many(self, regions: RegionSet, t: int = 0) -> np.ndarray:
        """p_uo for each region of a RegionSet."""
        return -np.expm1(-self.intensity * self.areas(regions))

    def areas(self, regions: RegionSet) -> np.ndarray:
        """Area of each region grown by ``radius`` within the support, square metres.

        Buffering and intersecting are most of a query's cost, and planners ask about the same
        corridor polygons again and again (rebuilt with the same coordinates), so the area is
        kept per geometry (shapely geometries hash and compare by value) in a bounded LRU.
        """
        geoms = regions.geometries
        out = np.empty(len(geoms))
        with self._lock:
            if self._areas_of[0] is not self.support or self._areas_of[1] != self.radius:
                self._areas.clear()  # support or radius reassigned: start afresh
                self._areas_of = (self.support, self.radius)
            missing = []
            for i, g in enumerate(geoms):
                area = self._areas.get(g)
                if area is None:
                    missing.append(i)
                else:
                    self._areas.move_to_end(g)
                    out[i] = area
        if missing:
            # A fine inscribed buffer: its area is within 1e-4 (relative) of the exact
            # Minkowski sum, far below what sampling can resolve, and much cheaper than
            # RegionSet.dilated.
            grown = shapely.buffer(np.array([geoms[i] for i in missing], dtype=object),
                                   self.radius, quad_segs=32)
            found = np.asarray(shapely.area(shapely.intersection(grown, self.support)),
                               dtype=float)
            out[missing] = found
            with self._lock:
                for i, area in zip(missing, found.tolist()):
                    self._areas[geoms[i]] = area
                while len(self._areas) > self.CACHE_SIZE:
                    self._areas.popitem(last=False)
        return out

    def __call__(self, region, t: int = 0) -> float:
        return float(self.many(RegionSet(region), t)[0])

    def sample(self, n_worlds: int, rng: np.random.Generator):
        """Centres of the undetected objects of ``n_worlds`` worlds.

        Returns
        -------
        centres : ndarray of shape (n, 2)
            All sampled centres, concatenated over worlds.
        world : ndarray of int, shape (n,)
            The world each centre belongs to.
        """
        counts = rng.poisson(self.intensity * self.support.area, size=int(n_worlds))
        total = int(counts.sum())
        minx, miny, maxx, maxy = self.support.bounds
        points = np.empty((0, 2))
        # Rejection sampling from the bounding box: uniform over the support.
        while len(points) < total:
            need = total - len(points)
            cand = rng.uniform((minx, miny), (maxx, maxy), size=(2 * need + 16, 2))
            inside = shapely.contains_xy(self.support, cand[:, 0], cand[:, 1])
            points = np.vstack([points, cand[inside][:need]])
        return points, np.repeat(np.arange(int(n_worlds)), counts)
