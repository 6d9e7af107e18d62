"""`PerceptionCalibrator`: every calibration map of the method paper, fitted on logged frames.

Three ways to turn a BEV segmentation into a :class:`~perception.Perception` (paper §5):

* ``"uncal"`` — detect on the raw probabilities;
* ``"pw-cal"`` — detect on pixel-wise calibrated probabilities (isotonic map);
* ``"obj-cal"`` — detect on the raw probabilities, then calibrate each output: presence by beta
  calibration, location by quantile remapping on the radial (distance) and tangential
  (direction) axes, and the undetected-object probability of any region by beta calibration.
* ``"roq-cal"`` (beyond the paper) — obj-cal detections, the undetected-object probability
  calibrated with region covariates, and a final monotone map of the composed ROQ per region
  family and timestep (:mod:`perception.calibration.roq`); fitted by :meth:`PerceptionCalibrator.
  fit_roq` (or by ``fit`` with ``roq=True``).

Decisions (documented because the paper leaves them open):

* **Per timestep.** Presence, location and undetected maps are fitted separately for each
  timestep t (the current frame and each prediction horizon), because prediction blur and drift
  grow with t. A timestep whose validation data cannot support a fit (one class only, or fewer
  than ``min_samples`` samples) uses the map pooled over all timesteps; this is recorded in
  :attr:`PerceptionCalibrator.fit_summary_` and warned about.
* **Presence input.** Beta calibration needs inputs in [0, 1], so it maps the clipped presence
  ``min(p_obj, 1)`` (the value the ROQ would otherwise use), as in the paper's algorithm.
* **Undetected input.** Likewise ``min(p_uo, 1)``. The map is fitted on the regions of
  ``undetected_regions`` (default: the paper's 10×20 m box ahead of the ego) in validation
  frames where the region meets no detection mask (``undetected_fit="free"``, the paper's
  choice; "all" fits on every region), and applied to any queried region; fit it on the region
  family you will query (e.g. the planner's corridors) for the map to be calibrated there.
  :func:`region_tiles` gives copies of the paper's box tiling the grid: missed objects in one
  box ahead are rare (about one frame in a hundred), the tiles hold many more.
* **Calibrated location Gaussians.** The remapped CDF of each axis is summarised by the closest
  Gaussian in standardised units (shift m, scale s; see
  :class:`~perception.calibration.QuantileCalibrator`), so a detection with mean μ and radial /
  tangential standard deviations σ_r, σ_t becomes the Gaussian with mean
  ``μ + m_r σ_r u + m_t σ_t v`` and covariance ``B S Bᵀ Σ B S Bᵀ`` (B = [u v], S = diag(s_r,
  s_t)): each axis variance scaled by s², the correlation kept. The ROQ integrates that
  Gaussian; the exact remapped CDF stays available through :meth:`location_cdf` for
  evaluation.
* Masks, the undetected mass and the objects' track ids and classes are those of the raw
  detections.
* **Object class.** A calibrator is about one :class:`~perception.ObjectClass` (default
  pedestrians): the class supplies S_exp and the centre threshold unless they are given
  explicitly (an explicit value wins, as in :func:`perception.perceive`), and its footprint
  model and centre smoothing drive detection. A class with box footprints also gets its box
  extents (length, width, heading spread) calibrated from the validation frames' ``gt_boxes``
  (:mod:`perception.calibration.extent`). Several classes: :class:`~perception.calibration.
  MultiClassCalibrator`, one calibrator per class.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
from scipy.stats import norm
from shapely.geometry import mapping

from perception.boxes import BoxExtent
from perception.calibration import files
from perception.calibration import state as st
from perception.calibration.apply import CalibratedUndetected, calibrate_detections
from perception.calibration.beta import BetaCalibrator
from perception.calibration.extent import BoxExtentCalibrator, BoxSamples
from perception.calibration.families import default_families
from perception.calibration.gather import gather_fit_statistics, own_frame
from perception.calibration.labels import axis_frame, axis_sds
from perception.calibration.pixel import PixelCalibrator
from perception.calibration.quantile import QuantileCalibrator, remappable
from perception.calibration.region_sets import (  # noqa: F401  (re-exported from here)
    REGION_NAMES,
    default_region,
    region_set,
    region_tiles,
)
from perception.calibration.roq_perception import UNDETECTED_MODES, ROQCalibration
from perception.calibration.roq_samples import collect_region_samples
from perception.classes import CLASSES, PEDESTRIAN, ObjectClass
from perception.classes import object_class as as_object_class
from perception.detection import PEDESTRIAN_RADIUS, Detection
from perception.grid import BEVGrid
from perception.interface import Perception, perceive
from perception.regions import RegionSet
from perception.validation import NotFittedError, check_fitted, frame_indices, index, positive

#: Name and version written into every saved calibration, checked when loading.
FORMAT_NAME = "calperun-perception-calibration"
#: Format name of a calibration of several classes (:class:`MultiClassCalibrator`).
MULTI_FORMAT_NAME = "calperun-multiclass-calibration"
FORMAT_VERSION = 3
#: Versions :meth:`PerceptionCalibrator.load` reads (1: before the ROQ calibration existed;
#: 2: before object classes, read as pedestrians without box extents).
READABLE_VERSIONS = (1, 2, 3)
#: The method paper's three methods (those :mod:`perception.evaluation` compares).
METHODS = ("uncal", "pw-cal", "obj-cal")
#: Every method of :meth:`PerceptionCalibrator.perceive`, with the region-level "roq-cal".
ALL_METHODS = METHODS + ("roq-cal",)
AXES = ("distance", "direction")


class PerceptionCalibrator:
    """Pixel, presence, location and undetected-object calibration of a BEV perception.

    Parameters
    ----------
    undetected_regions : shapely geometry, sequence of them, or str, optional
        Region family the undetected-object map is fitted on, or its name: "box" (the paper's
        :func:`default_region`), "tiles" (:func:`region_tiles` of the first validation frame's
        grid; before a fit, of the 100 × 100 m default grid) or "corridors" (the paper's swept
        corridors, :func:`~perception.calibration.corridor_family`). Default None: "box" for
        pedestrians (the paper's choice, as before classes existed, so their calibrations are
        unchanged), the class's ``region_family`` for any other class (vehicles: "tiles").
    object_class : ObjectClass or str, default=PEDESTRIAN
        The class calibrated (:mod:`perception.classes`): its footprint model (discs, or
        oriented boxes whose extents are calibrated too) and centre smoothing drive detection,
        and it supplies the defaults below. Unknown names: ``ValueError`` naming the argument.
    expected_size : float, optional
        S_exp in cells (presence and p_uo). Default None: the class's (pedestrians 5,
        vehicles 34). An explicit value wins over the class's, as in
        :func:`perception.perceive`; it is what :attr:`expected_size` holds after
        construction.
    centre_threshold : float, optional
        Peak threshold of detection. Default None: the class's (0.1); an explicit value wins.
    samples_per_unit, mask_mass :
        Detection settings, as in :func:`perception.perceive`.
    footprint_radius : float, optional
        Disc footprint (metres) of detected objects in the returned Perceptions, a shape prior
        used by every method's ROQ. Default None: learned in :meth:`fit` as the mean radius of
        the ground-truth objects of the validation frames (0.25 m if they hold none), so the
        ROQ's footprint matches the footprint the collision labels use.
    min_samples : int, default=20
        Fewest samples (detections, true positives or free regions) for a per-timestep fit;
        below it the pooled map is used.
    undetected_fit : {"free", "all"}, default="free"
        Regions the undetected map is fitted on: those meeting no detection mask (the
        paper's choice), or all of them. Near detections, blur outside the 99% masks raises
        the raw p_uo without any missed object, so a map fitted on free regions overstates
        p_uo in regions that touch detections; "all" calibrates it over every region of the
        family instead.
    min_class_samples : int, default=10
        Fewest samples of the rarer class (e.g. undetected-object positives) for a
        per-timestep beta fit; below it the pooled map is used. A pooled fit needs both
        classes.
    progress : bool, default=True
        Show a progress bar over the validation frames.
    roq : bool, default=False
        Also fit the "roq-cal" maps in :meth:`fit` (:meth:`fit_roq` with default families).
    roq_undetected : {"region", "paper"}, default="region"
        p_uo map of the roq-cal composition: region-aware, or the paper's map.

    Attributes
    ----------
    object_class : ObjectClass
        The class (a name given is resolved at construction).
    pixel_ : PixelCalibrator
    presence_ : list of BetaCalibrator, one per timestep
    location_ : list of dict, one per timestep, axis name -> QuantileCalibrator
    undetected_ : list of BetaCalibrator, one per timestep
    n_timesteps_ : int
    fit_summary_ : dict
        Sample counts per timestep and which timesteps fell back to pooled maps.
    roq_ : ROQCalibration or None
        The roq-cal maps, after :meth:`fit_roq` (None until then).
    extent_ : BoxExtentCalibrator or None
        Box length, width and heading-spread maps, for a class with box footprints whose
        validation frames hold ``gt_boxes`` (None otherwise: extents are left as detected).
    undetected_regions_ : RegionSet
        The regions the undetected map was fitted on (names resolved).
    """

    def __init__(self, undetected_regions=None, *, object_class: ObjectClass | str = PEDESTRIAN,
                 expected_size: float | None = None, centre_threshold: float | None = None,
                 samples_per_unit: float = 100,
                 mask_mass: float = 0.99, footprint_radius: float | None = None,
                 undetected_fit: str = "free", min_samples: int = 20,
                 min_class_samples: int = 10, progress: bool = True, roq: bool = False,
                 roq_undetected: str = "region"):
        self.undetected_regions = undetected_regions
        self.object_class = as_object_class(object_class)
        # The class supplies what is not given; an explicit value wins (as in perceive).
        self.expected_size = (self.object_class.expected_size if expected_size is None
                              else expected_size)
        self.centre_threshold = (self.object_class.centre_threshold if centre_threshold is None
                                 else centre_threshold)
        self.samples_per_unit = samples_per_unit
        self.mask_mass = mask_mass
        self.footprint_radius = footprint_radius
        self.undetected_fit = undetected_fit
        self.min_samples = min_samples
        self.min_class_samples = min_class_samples
        self.progress = progress
        self.roq = roq
        self.roq_undetected = roq_undetected

    # ----------------------------------------------------------------------------------------
    def undetected_region_set(self, extent=None) -> RegionSet:
        """The regions the undetected-object map is fitted on, as a RegionSet.

        After :meth:`fit`, those it was fitted on. Before, ``undetected_regions`` resolved:
        a name of :data:`REGION_NAMES` with the grid bounds ``extent`` for "tiles" (default
        the 100 × 100 m grid).
        """
        if hasattr(self, "undetected_regions_"):
            return self.undetected_regions_
        return self._resolve_regions(extent)

    def _resolve_regions(self, extent) -> RegionSet:
        regions = self.undetected_regions
        if regions is None:
            regions = ("box" if self.object_class.name == PEDESTRIAN.name
                       else self.object_class.region_family)
        return region_set(regions, extent, "undetected_regions")

    def detect_settings(self) -> dict:
        """The detection settings every method perceives with (and the footprint radius)."""
        return {"object_class": self.object_class, "centre_threshold": self.centre_threshold,
                "samples_per_unit": self.samples_per_unit,
                "expected_size": self.expected_size, "mask_mass": self.mask_mass,
                "footprint_radius": self._footprint()}

    def _footprint(self) -> float:
        """The footprint radius in use: learned after fit, else the setting or the default."""
        if hasattr(self, "footprint_radius_"):
            return self.footprint_radius_
        return PEDESTRIAN_RADIUS if self.footprint_radius is None else self.footprint_radius

    def _check_settings(self):
        as_object_class(self.object_class)
        positive(self.expected_size, "expected_size")
        positive(self.centre_threshold, "centre_threshold")
        if self.footprint_radius is not None:
            positive(self.footprint_radius, "footprint_radius", allow_zero=True)
        if self.undetected_fit not in ("free", "all"):
            raise ValueError(f"undetected_fit must be 'free' or 'all', "
                             f"got {self.undetected_fit!r}")
        if (isinstance(self.min_samples, bool) or int(self.min_samples) != self.min_samples
                or self.min_samples < 2):
            raise ValueError(f"min_samples must be an integer >= 2, got {self.min_samples!r}")
        if (isinstance(self.min_class_samples, bool)
                or int(self.min_class_samples) != self.min_class_samples
                or self.min_class_samples < 1):
            raise ValueError("min_class_samples must be an integer >= 1, "
                             f"got {self.min_class_samples!r}")
        if not isinstance(self.roq, bool):
            raise TypeError(f"roq must be a bool, got {type(self.roq).__name__}")
        if self.roq_undetected not in UNDETECTED_MODES:
            raise ValueError(f"roq_undetected must be one of {UNDETECTED_MODES}, "
                             f"got {self.roq_undetected!r}")

    def fit(self, dataset, frames=None, *, client=None,
            chunk_size: int | None = None) -> PerceptionCalibrator:
        """Fit every map on validation frames.

        Parameters
        ----------
        dataset : Dataset or sequence of Frame
            Logged frames (:func:`perception.io.open_dataset`, or a list of
            :class:`perception.io.Frame`; with a ``client``, a Dataset).
        frames : array_like of int, optional
            Positions of the validation frames in ``dataset`` (e.g. from
            :func:`perception.io.split_by_sequence`). Default: every frame. Never pass test
            frames here.
        client : distributed.Client, optional
            Gather the frames' statistics as tasks on this cluster, each opening the store by
            its path and returning a chunk's compact statistics (its cells as one histogram,
            its detections' and regions' samples), merged in frame order and fitted once here
            (:mod:`perception.calibration.gather`): every fitted number equals the serial
            fit's, for any number of workers and chunk size. With ``roq=True`` the roq-cal
            samples are gathered there too. None (default): serially in this process.
        chunk_size : int, optional
            Frames per task with a client (default: about four tasks per worker).

        Returns
        -------
        self

        Raises
        ------
        ValueError
            Naming ``frames`` when empty or out of range; naming the frame when it is of
            another class than :attr:`object_class` or holds several classes (fit a
            :class:`~perception.calibration.MultiClassCalibrator`, or pass
            ``dataset.for_class(name)``).
        TypeError
            Naming ``dataset`` when a client is given with frames in memory (a list).
        perception.parallel.FrameTaskError
            With a client, when a frame fails (it names the frame's index in the store).
        """
        self._check_settings()
        self._resolve_regions(None)  # a bad setting fails before any frame is read
        indices = np.arange(len(dataset)) if frames is None else np.asarray(frames)
        if indices.ndim != 1 or indices.size == 0 or not np.issubdtype(indices.dtype, np.integer):
            raise ValueError("frames must be a non-empty 1-D array of frame indices")
        if indices.min() < 0 or indices.max() >= len(dataset):
            raise ValueError(f"frames holds indices outside [0, {len(dataset) - 1}]")

        stats, job = gather_fit_statistics(self, dataset, indices, client=client,
                                           chunk_size=chunk_size)
        counts, gt_radii, regions = stats.counts, stats.gt_radii, job.regions
        per_t, box_parts, boxes = stats.samples, stats.box_parts, job.boxes
        self.pixel_ = PixelCalibrator().fit_counts(counts)
        if self.footprint_radius is not None:
            self.footprint_radius_ = float(self.footprint_radius)
        else:
            self.footprint_radius_ = float(np.mean(gt_radii)) if gt_radii else PEDESTRIAN_RADIUS
        data = [{k: np.concatenate(v) for k, v in acc.items()} for acc in per_t]
        pooled = {k: np.concatenate([d[k] for d in data]) for k in data[0]}
        summary = {"n_frames": int(indices.size), "n_cells": counts.n_cells, "timesteps": []}
        fallbacks = []

        def fit_binary(p, y, what, t):
            minority = min(y.sum(), y.size - y.sum())
            usable = p.size >= self.min_samples and minority >= self.min_class_samples
            if usable:
                return BetaCalibrator().fit(p, y), False
            fallbacks.append(f"{what} at t={t}")
            return None, True

        self.presence_, self.location_, self.undetected_ = [], [], []
        pooled_maps = {}
        for t, d in enumerate(data):
            entry = {"t": t, "detections": int(d["p"].size),
                     "true_positives": int(d["y"].sum()), "undetected_regions": int(d["u"].size),
                     "undetected_positives": int(d["uy"].sum())}
            for what, (pk, yk) in {"presence": ("p", "y"), "undetected": ("u", "uy")}.items():
                cal, fell = fit_binary(d[pk], d[yk].astype(float), what, t)
                if fell:
                    if what not in pooled_maps:
                        pooled_maps[what] = _pooled_beta(pooled[pk], pooled[yk], what)
                    cal = pooled_maps[what]
                entry[f"{what}_pooled"] = fell
                getattr(self, f"{what}_").append(cal)
            loc = {}
            for axis, key in zip(AXES, ("qr", "qt")):
                # Too few or degenerate (e.g. all equal) CDF values: use the pooled map.
                if d[key].size >= self.min_samples and remappable(d[key]):
                    loc[axis] = QuantileCalibrator().fit(d[key])
                    entry[f"location_{axis}_pooled"] = False
                else:
                    fallbacks.append(f"location {axis} at t={t}")
                    if pooled[key].size < 2 or not remappable(pooled[key]):
                        raise ValueError("the validation frames hold fewer than two true "
                                         "positive detections with distinct location CDF "
                                         f"values on the {axis} axis; cannot calibrate "
                                         "locations")
                    loc[axis] = QuantileCalibrator().fit(pooled[key])
                    entry[f"location_{axis}_pooled"] = True
            self.location_.append(loc)
            summary["timesteps"].append(entry)
        self.extent_ = None
        if boxes:
            summary["box_extent"] = self._fit_extent(box_parts, fallbacks)
        if fallbacks:
            warnings.warn("too little validation data for per-timestep maps, pooled maps used "
                          f"for: {', '.join(fallbacks)}", stacklevel=2)
        summary["pooled_fallbacks"] = fallbacks
        self.undetected_regions_ = regions
        self.n_timesteps_ = len(data)
        self.fit_summary_ = summary
        self.roq_ = None
        if self.roq:
            self.fit_roq(dataset, indices, client=client, chunk_size=chunk_size)
        return self

    def _own_frame(self, frame, name: str):
        """``frame`` if it is a frame of this calibrator's class (ValueError naming ``name``
        for another class's frame, or for a frame of several classes)."""
        return own_frame(frame, self.object_class.name, name)

    def _fit_extent(self, box_parts, fallbacks) -> dict:
        """Fit :attr:`extent_` on the matched box samples of each timestep; a summary."""
        samples = [BoxSamples.concatenate(parts) for parts in box_parts]
        if not any(box_parts):
            warnings.warn(f"the validation frames of class {self.object_class.name!r} hold no "
                          "gt_boxes: box extents are left as detected", stacklevel=3)
            return {"fitted": False, "matched": [0] * len(samples)}
        self.extent_ = BoxExtentCalibrator(self.min_samples).fit(samples)
        fallbacks.extend(f"box extent at t={t}" for t, p in enumerate(self.extent_.pooled_)
                         if p)
        return {"fitted": True, "matched": [len(s) for s in samples]}

    def fit_roq(self, dataset, frames=None, families=None, *,
                label_radius: float | None = None, client=None,
                chunk_size: int | None = None) -> PerceptionCalibrator:
        """Fit the "roq-cal" maps (region-aware p_uo, final ROQ map) on validation frames.

        Needs the object-wise maps (:meth:`fit` first). Use the same validation frames.

        Parameters
        ----------
        dataset : Dataset or sequence of Frame
        frames : array_like of int, optional
            Validation frame positions; default every frame. Never pass test frames.
        families : sequence of RegionFamily, optional
            Region families to fit on; default
            :func:`~perception.calibration.families.default_families` (the paper's swept
            corridors, step boxes, tiles) for the grid of the first frame.
        label_radius : float, optional
            Disc radius of ground-truth objects in the labels; default the frames' own.
        client : distributed.Client, optional
            Gather the region samples on this cluster (identical to the serial samples).
        chunk_size : int, optional
            Frames per task with a client.

        Returns
        -------
        self
        """
        check_fitted(self, "pixel_")
        self._check_settings()
        indices = frame_indices(frames, len(dataset))
        if indices.size == 0:
            raise ValueError("frames must hold at least one frame index")
        if families is None:
            families = default_families(dataset[int(indices[0])].grid().extent,
                                        self.n_timesteps_)
        samples = collect_region_samples(self, dataset, indices, families,
                                         label_radius=label_radius, progress=self.progress,
                                         client=client, chunk_size=chunk_size)
        self.roq_ = ROQCalibration(self.roq_undetected, self.min_class_samples).fit(samples)
        return self

    # ----------------------------------------------------------------------------------------
    def calibrate_probs(self, probs) -> np.ndarray:
        """Pixel-wise calibrated probabilities (same shape); ``probs`` may be a torch tensor."""
        check_fitted(self, "pixel_")
        return self.pixel_.predict(probs)

    def calibrate_presence(self, presence, t: int = 0) -> np.ndarray:
        """Calibrated presence probabilities of raw presence values at timestep ``t``."""
        check_fitted(self, "pixel_")
        p = _clipped_raw(presence, "presence")
        return self.presence_[self._t(t)].predict(p)

    def calibrate_undetected(self, raw, t: int = 0) -> np.ndarray:
        """Calibrated p_uo of raw (unclipped) p_uo values at timestep ``t``."""
        check_fitted(self, "pixel_")
        r = _clipped_raw(raw, "raw")
        return self.undetected_[self._t(t)].predict(r)

    def _t(self, t) -> int:
        """A timestep index: TypeError for a non-integer, ValueError outside the calibration."""
        return index(t, "t", self.n_timesteps_)

    def calibrate_detection(self, detection: Detection) -> Detection:
        """The obj-cal version of a raw detection: calibrated presence, rescaled Gaussian, and
        (with :attr:`extent_`) a calibrated box extent; mask, track id and class kept.

        :meth:`calibrate_perception` computes the same numbers for a whole timestep at once.
        """
        check_fitted(self, "pixel_")
        if not isinstance(detection, Detection):
            raise TypeError(f"detection must be a Detection, got {type(detection).__name__}")
        t = self._t(detection.t)
        u, v = axis_frame(detection.mean)
        sd_r, sd_t = axis_sds(detection)
        loc = self.location_[t]
        m_r, s_r = loc["distance"].shift_, loc["distance"].scale_
        m_t, s_t = loc["direction"].shift_, loc["direction"].scale_
        basis = np.column_stack([u, v])
        scale = basis @ np.diag([s_r, s_t]) @ basis.T
        cov = scale @ detection.cov @ scale.T
        mean = detection.mean + m_r * sd_r * u + m_t * sd_t * v
        presence = float(self.calibrate_presence(detection.presence, t))
        extent = detection.extent
        if isinstance(extent, BoxExtent) and getattr(self, "extent_", None) is not None:
            extent = self.extent_.calibrate([extent], t)[0]
        return Detection(mean=mean, cov=cov, presence=presence, mask=detection.mask, t=t,
                         extent=extent, track_id=detection.track_id,
                         object_class=detection.object_class)

    def location_cdf(self, detection: Detection, point, calibrated: bool = True) -> np.ndarray:
        """CDF values of ``point`` under a raw detection's location, per axis.

        Parameters
        ----------
        detection : Detection
            A raw (uncalibrated) detection.
        point : array_like (2,)
            Ego-frame metres, e.g. the matched ground-truth centre.
        calibrated : bool, default=True
            Apply the full quantile remapping (else return the raw Gaussian CDF values).

        Returns
        -------
        ndarray (2,)
            (distance, direction) CDF values in [0, 1].
        """
        check_fitted(self, "pixel_")
        t = self._t(detection.t)
        u, v = axis_frame(detection.mean)
        sd_r, sd_t = axis_sds(detection)
        g = np.asarray(point, dtype=float) - detection.mean
        q = norm.cdf([g @ u / sd_r, g @ v / sd_t])
        if not calibrated:
            return q
        loc = self.location_[t]
        return np.array([float(loc["distance"].predict(q[0])),
                         float(loc["direction"].predict(q[1]))])

    def perceive(self, frame_or_grid, method: str = "obj-cal", centres=None) -> Perception:
        """Perception of one frame under the chosen method.

        Parameters
        ----------
        frame_or_grid : Frame, BEVGrid or array_like (T, H, W)
            A logged frame (its centre heatmap is used when present) or bare probabilities.
        method : {"uncal", "pw-cal", "obj-cal", "roq-cal"}, default="obj-cal"
            "roq-cal" needs :meth:`fit_roq`.
        centres : array_like, optional
            Centre heatmap for a bare grid.

        Returns
        -------
        Perception
            Detections keep their 99% masks; under "obj-cal" they carry calibrated presence and
            rescaled Gaussians, and ``undetected(region, t)`` is the calibrated p_uo; under
            "roq-cal" it is a :class:`~perception.calibration.roq_perception.ROQPerception`
            (the same detections, region-aware p_uo, mapped ROQ). Its ``object_class`` and
            every detection's class are the calibrator's.

        Raises
        ------
        ValueError
            Naming ``frame_or_grid`` for a frame of another class or of several classes.
        """
        check_fitted(self, "pixel_")
        if method not in ALL_METHODS:
            raise ValueError(f"method must be one of {ALL_METHODS}, got {method!r}")
        if method == "roq-cal" and getattr(self, "roq_", None) is None:
            raise NotFittedError("method 'roq-cal' needs the ROQ maps; call fit_roq first")
        dt = 0.5
        if hasattr(frame_or_grid, "for_class"):
            self._own_frame(frame_or_grid, "frame_or_grid")  # refused: several classes
        if hasattr(frame_or_grid, "grid") and callable(frame_or_grid.grid):
            frame_or_grid = self._own_frame(frame_or_grid, "frame_or_grid")
            grid = frame_or_grid.grid()
            centres = frame_or_grid.centres if centres is None else centres
            dt = frame_or_grid.dt
        elif isinstance(frame_or_grid, BEVGrid):
            grid = frame_or_grid
        else:
            grid = BEVGrid(frame_or_grid)
        if grid.n_timesteps > self.n_timesteps_:
            raise ValueError(f"frame_or_grid has {grid.n_timesteps} timesteps, the calibration "
                             f"covers {self.n_timesteps_}")
        settings = self.detect_settings()
        if method == "pw-cal":
            grid = BEVGrid(self.pixel_.predict(grid.probs), grid.resolution, grid.origin)
        raw = perceive(grid, centres, dt=dt, **settings)
        if method in ("uncal", "pw-cal"):
            return raw
        return self.calibrate_perception(raw, method)

    def calibrate_perception(self, raw: Perception, method: str = "obj-cal") -> Perception:
        """The obj-cal Perception of an uncalibrated one (as :func:`perception.perceive` gives).

        Parameters
        ----------
        raw : Perception
            Detections on raw probabilities, with masks, and the grid they came from.
        method : {"obj-cal", "roq-cal"}, default="obj-cal"
            "roq-cal" also applies the region-level maps (needs :meth:`fit_roq`).

        Returns
        -------
        Perception
            Calibrated detections (same masks and track ids) and calibrated undetected-object
            probabilities.
        """
        check_fitted(self, "pixel_")
        if method not in ("obj-cal", "roq-cal"):
            raise ValueError(f"method must be 'obj-cal' or 'roq-cal', got {method!r}")
        if method == "roq-cal" and getattr(self, "roq_", None) is None:
            raise NotFittedError("method 'roq-cal' needs the ROQ maps; call fit_roq first")
        if not isinstance(raw, Perception) or raw.grid is None:
            raise ValueError("raw must be a Perception made from a grid (perception.perceive)")
        if raw.n_timesteps > self.n_timesteps_:
            raise ValueError(f"raw has {raw.n_timesteps} timesteps, the calibration covers "
                             f"{self.n_timesteps_}")
        per_t = [raw.objects(t) for t in range(raw.n_timesteps)]
        extent = getattr(self, "extent_", None)
        calibrated = [calibrate_detections(dets, t, self.presence_[t], self.location_[t], extent)
                      for t, dets in enumerate(per_t)]
        undetected = CalibratedUndetected(raw.grid, per_t, self.expected_size, self.undetected_)
        # The same grid and masks: the raw perception's prefix sums of the undetected mass
        # serve both (whichever Perception was made in between).
        undetected.share_prefix(raw._undetected)
        objcal = Perception(calibrated, undetected, dt=raw.dt,
                            footprint_radius=self.footprint_radius_, grid=raw.grid,
                            object_class=raw.object_class)
        if method == "obj-cal":
            return objcal
        roq = self.roq_.perception(objcal, self.expected_size)
        roq.object_class = objcal.object_class  # ROQPerception is built without a class
        return roq

    # ----------------------------------------------------------------------------------------
    def to_dict(self) -> dict:
        """Settings and learned state as plain JSON types."""
        check_fitted(self, "pixel_")
        regions = self.undetected_region_set()
        name = self.object_class.name
        if CLASSES.get(name) != self.object_class:
            raise ValueError(f"object_class {name!r} is not one of the known classes "
                             f"{sorted(CLASSES)} (with their settings); only those are saved")
        extent = getattr(self, "extent_", None)
        return {
            "format": FORMAT_NAME,
            "format_version": FORMAT_VERSION,
            "settings": {
                "undetected_regions": [mapping(g) for g in regions.geometries],
                "object_class": name,
                "expected_size": float(self.expected_size),
                "centre_threshold": float(self.centre_threshold),
                "samples_per_unit": float(self.samples_per_unit),
                "mask_mass": float(self.mask_mass),
                "footprint_radius": (None if self.footprint_radius is None
                                     else float(self.footprint_radius)),
                "undetected_fit": self.undetected_fit,
                "min_samples": int(self.min_samples),
                "min_class_samples": int(self.min_class_samples),
                "roq": self.roq,
                "roq_undetected": self.roq_undetected,
            },
            "n_timesteps": self.n_timesteps_,
            "footprint_radius": self.footprint_radius_,
            "pixel": self.pixel_.to_dict(),
            "presence": [c.to_dict() for c in self.presence_],
            "location": [{a: loc[a].to_dict() for a in AXES} for loc in self.location_],
            "undetected": [c.to_dict() for c in self.undetected_],
            "fit_summary": self.fit_summary_,
            "roq": None if getattr(self, "roq_", None) is None else self.roq_.to_dict(),
            "box_extent": None if extent is None else extent.to_dict(),
        }

    @classmethod
    def from_dict(cls, state: dict) -> PerceptionCalibrator:
        """Rebuild from :meth:`to_dict` output, checking the format, the version and every field.

        Raises
        ------
        ValueError
            For an unknown format or version, or a missing, non-finite, out-of-range or
            wrongly typed field, or per-timestep lists of the wrong length; the message names
            the field as a path, e.g. ``state['location'][1]['distance']['shift']``.
        """
        name = "state"
        if not isinstance(state, dict) or state.get("format") != FORMAT_NAME:
            raise ValueError(f"state is not a {FORMAT_NAME} document (its 'format' field "
                             f"must be {FORMAT_NAME!r})")
        version = state.get("format_version")
        if isinstance(version, bool) or version not in READABLE_VERSIONS:
            raise ValueError(f"unknown format_version {version!r} (this library reads "
                             f"{READABLE_VERSIONS})")
        sname = st.where(name, "settings")
        s = st.obj(st.field(state, "settings", name), sname)
        rname = st.where(sname, "undetected_regions")
        geoms = [files.geometry(g, f"{rname}[{i}]")
                 for i, g in enumerate(st.seq(st.field(s, "undetected_regions", sname), rname))]
        if not geoms:
            raise ValueError(f"{rname} must hold at least one region")
        # Files written before object classes are pedestrians.
        klass = (st.choice(s, "object_class", sname, tuple(CLASSES)) if version >= 3
                 else PEDESTRIAN.name)
        cal = cls(geoms, object_class=klass,
                  expected_size=st.real(s, "expected_size", sname, minimum=0.0, strict=True),
                  centre_threshold=st.real(s, "centre_threshold", sname, minimum=0.0,
                                           strict=True),
                  samples_per_unit=st.real(s, "samples_per_unit", sname, minimum=0.0,
                                           strict=True),
                  mask_mass=st.real(s, "mask_mass", sname, minimum=0.0, strict=True,
                                    maximum=np.nextafter(1.0, 0.0)),
                  footprint_radius=st.real(s, "footprint_radius", sname, minimum=0.0,
                                           optional=True),
                  undetected_fit=st.choice(s, "undetected_fit", sname, ("free", "all")),
                  min_samples=st.whole(s, "min_samples", sname, minimum=2),
                  min_class_samples=st.whole(s, "min_class_samples", sname, minimum=1),
                  # Version 1 files predate the ROQ calibration: its settings take defaults.
                  roq=_flag(s, "roq", sname) if version >= 2 else False,
                  roq_undetected=(st.choice(s, "roq_undetected", sname, UNDETECTED_MODES)
                                  if version >= 2 else "region"))
        n = cal.n_timesteps_ = st.whole(state, "n_timesteps", name, minimum=1)
        cal.footprint_radius_ = st.real(state, "footprint_radius", name, minimum=0.0)
        cal.pixel_ = PixelCalibrator.from_dict(st.field(state, "pixel", name),
                                               st.where(name, "pixel"))
        for what in ("presence", "undetected"):
            path = st.where(name, what)
            maps = st.seq(st.field(state, what, name), path, n)
            setattr(cal, f"{what}_", [BetaCalibrator.from_dict(c, f"{path}[{t}]")
                                      for t, c in enumerate(maps)])
        path = st.where(name, "location")
        cal.location_ = []
        for t, loc in enumerate(st.seq(st.field(state, "location", name), path, n)):
            cal.location_.append({a: QuantileCalibrator.from_dict(
                st.field(loc, a, f"{path}[{t}]"), st.where(f"{path}[{t}]", a)) for a in AXES})
        cal.fit_summary_ = st.obj(st.field(state, "fit_summary", name),
                                  st.where(name, "fit_summary"))
        roq = st.field(state, "roq", name) if version >= 2 else None
        cal.roq_ = None if roq is None else ROQCalibration.from_dict(roq, st.where(name, "roq"))
        if cal.roq_ is not None and cal.roq_.map_.n_timesteps_ != n:
            raise ValueError(f"{st.where(name, 'roq')} covers {cal.roq_.map_.n_timesteps_} "
                             f"timesteps, the calibration {n}")
        extent = st.field(state, "box_extent", name) if version >= 3 else None
        cal.extent_ = (None if extent is None else BoxExtentCalibrator.from_dict(
            extent, st.where(name, "box_extent"), n))
        cal._check_settings()
        return cal

    def save(self, path) -> Path:
        """Write the calibration as versioned JSON, atomically (temporary file + rename).

        The state is checked as :meth:`load` will check it, so a file that cannot be read back
        is never written.

        Raises
        ------
        ValueError
            Naming ``path`` when it is a folder, a special file (a device, a FIFO), lies under
            a regular file, or cannot be written (permissions, full disk); the ``OSError`` is
            chained as the cause.
        """
        state = self.to_dict()
        self.from_dict(state)
        return files.write_document(path, state)

    @classmethod
    def load(cls, path) -> PerceptionCalibrator:
        """Read a calibration written by :meth:`save`, checking every field.

        Raises
        ------
        ValueError
            Naming ``path`` when it does not exist, is not a regular file (a folder, a device,
            a FIFO), cannot be read, or is not UTF-8 JSON; naming the field for bad content
            (see :meth:`from_dict`).
        """
        state = files.read_document(path)
        if isinstance(state, dict) and state.get("format") == MULTI_FORMAT_NAME:
            raise ValueError(f"path {str(path)!r} holds a calibration of several classes; "
                             "read it with MultiClassCalibrator.load")
        return cls.from_dict(state)

    def __repr__(self) -> str:
        cls = "" if self.object_class.name == PEDESTRIAN.name else f"{self.object_class.name}, "
        if hasattr(self, "pixel_"):
            return f"PerceptionCalibrator({cls}fitted, T={self.n_timesteps_})"
        return f"PerceptionCalibrator({cls.rstrip(', ')})"


def _clipped_raw(values, name: str) -> np.ndarray:
    """Raw presence or p_uo values (finite, >= 0, possibly above 1: docs/design.md §3.8)
    clipped to 1, as the beta maps take them."""
    r = np.asarray(values, dtype=float)
    if np.any(~np.isfinite(r)) or np.any(r < 0):
        raise ValueError(f"{name} must be finite and >= 0")
    return np.minimum(r, 1.0)


def _flag(state, key, name) -> bool:
    value = st.field(state, key, name)
    if not isinstance(value, bool):
        raise ValueError(f"{st.where(name, key)} must be true or false, got {value!r}")
    return value


def _pooled_beta(p, y, what) -> BetaCalibrator:
    y = np.asarray(y, dtype=float)
    if p.size < 2 or not 0 < y.sum() < y.size:
        raise ValueError(f"the validation frames hold no {what} samples of both classes "
                         f"({int(y.sum())} positives of {y.size}); cannot calibrate {what} "
                         "(use more validation frames or a larger region family)")
    return BetaCalibrator().fit(p, y)
