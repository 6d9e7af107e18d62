"""Region-level samples of logged frames: ROQ terms per method, with their ground-truth labels.

For every frame, timestep t and region of each :class:`~perception.calibration.families.
RegionFamily`, this gathers what the region-level maps of :mod:`perception.calibration.roq` are
fitted on and judged by:

* the raw p_uo (clipped to 1) and the region's covariates (:func:`~perception.calibration.roq.
  region_covariates`, masks of the raw detections);
* the scene covariates of the frame at t (:func:`~perception.calibration.roq.
  frame_covariates` of the obj-cal detections), one row per region;
* the probability that some detected object occupies the region under uncal and under obj-cal
  detections (``1 - prod_k (1 - p_k o_k)``), and the obj-cal (paper) p_uo;
* the drive (``frame.sequence``, numbered in order of appearance) and the frame (its position
  in the dataset) of each sample;
* optionally (``pwcal=True``) the ROQ of the pw-cal Perception (detections on the pixel-wise
  calibrated grid), field ``roq_pwcal``;
* the shape of each region (ln area, ln(perimeter² / area): :func:`~perception.calibration.
  families.shape_features`);
* two labels: ``occupied`` — some ground-truth object disc meets the region; ``undetected`` —
  some ground-truth object touched by no detection mask (the rule of
  :func:`~perception.calibration.labels.label_timestep`) has its disc meeting the region.
  Discs have the frame's ``gt_radii`` unless ``label_radius`` is given.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial

import numpy as np

from perception.calibration.families import check_families, shape_features
from perception.calibration.labels import discs_meet, touched_objects
from perception.calibration.roq import frame_covariates, region_covariates
from perception.interface import perceive
from perception.io import Dataset
from perception.parallel import map_frames
from perception.progress import progress_bar
from perception.validation import check_fitted, frame_indices, positive

#: Arrays of a RegionSamples entry, one value (row) per region and frame.
FIELDS = ("raw_uo", "covariates", "frame_covariates", "detected_uncal", "detected_objcal",
          "uo_objcal", "occupied", "undetected", "log_area", "log_shape", "group", "frame")
#: The field ``pwcal=True`` adds.
PWCAL_FIELD = "roq_pwcal"


@dataclass
class RegionSamples:
    """Samples keyed by (family name, t): a dict field name -> ndarray (see :data:`FIELDS`).

    Attributes
    ----------
    entries : dict
    n_frames : int
    n_timesteps : int
    """

    entries: dict
    n_frames: int
    n_timesteps: int

    def get(self, family: str, t: int, name: str) -> np.ndarray:
        """One field of one (family, t)."""
        return self.entries[(family, t)][name]

    def keys(self):
        """The (family, t) keys."""
        return self.entries.keys()


def collect_region_samples(calibrator, dataset, frames, families, *,
                           label_radius: float | None = None, pwcal: bool = False,
                           progress: bool = False, client=None,
                           chunk_size: int | None = None) -> RegionSamples:
    """Gather region-level samples (module docstring) of frames of a logged dataset.

    Parameters
    ----------
    calibrator : PerceptionCalibrator
        Fitted (its obj-cal maps and detection settings are used).
    dataset : Dataset or sequence of Frame
        With a ``client``, a Dataset (its store is opened by path on the workers).
    frames : array_like of int, optional
        Frame positions; None for every frame.
    families : sequence of RegionFamily
    label_radius : float, optional
        Disc radius of every ground-truth object in the labels (metres); default: the frame's
        own ``gt_radii``.
    pwcal : bool, default=False
        Also record the pw-cal ROQ of every region (one more detection pass per frame).
    progress : bool, default=False
    client : distributed.Client, optional
        Gather the frames as tasks on this cluster (:func:`perception.parallel.map_frames`),
        merged in frame order: the samples equal the serial run's exactly. None: serially.
    chunk_size : int, optional
        Frames per task with a client.

    Returns
    -------
    RegionSamples

    Raises
    ------
    TypeError
        Naming ``dataset`` when a client is given with frames in memory.
    perception.parallel.FrameTaskError
        With a client, when a frame fails (it names the frame's index in the store).
    """
    check_fitted(calibrator, "pixel_")
    families = check_families(families)
    if label_radius is not None:
        label_radius = positive(label_radius, "label_radius")
    indices = frame_indices(frames, len(dataset))
    if indices.size == 0:
        raise ValueError("frames must hold at least one frame index")
    job = _SampleJob(calibrator, calibrator.detect_settings(), families, label_radius, pwcal)
    if client is None:
        per_frame = (_frame_rows(job, dataset[int(i)])
                     for i in progress_bar(indices, desc="region samples", enabled=progress,
                                           leave=False))
    else:
        if not isinstance(dataset, Dataset):
            raise TypeError("dataset must be a Dataset (perception.io.open_dataset) to run on "
                            f"a Dask client, got {type(dataset).__name__}")
        per_frame = map_frames(partial(_frame_task, job), dataset, indices, client=client,
                               chunk_size=chunk_size, progress=progress, desc="region samples")
    store: dict = {}
    fields = FIELDS + ((PWCAL_FIELD,) if pwcal else ())
    sequences: dict[str, int] = {}
    n_t = None
    for i, (n_frame, sequence, rows) in zip(indices, per_frame):
        n_t = n_frame if n_t is None else n_t
        if n_frame != n_t:
            raise ValueError(f"frame {int(i)} has {n_frame} timesteps, the first had {n_t}")
        # Drives are numbered in order of appearance, frames by their position in dataset.
        group = sequences.setdefault(sequence, len(sequences))
        for key, size, row in rows:
            row["group"] = np.full(size, group)
            row["frame"] = np.full(size, int(i))
            acc = store.setdefault(key, {k: [] for k in fields})
            for k in fields:
                acc[k].append(row[k])
    stacked = ("covariates", "frame_covariates")
    entries = {key: {k: (np.vstack(v) if k in stacked else np.concatenate(v))
                     for k, v in acc.items()} for key, acc in store.items()}
    return RegionSamples(entries, len(indices), int(n_t))


@dataclass(frozen=True)
class _SampleJob:
    """What every frame's samples are gathered with (picklable: sent with each task)."""

    calibrator: object
    settings: dict
    families: list
    label_radius: float | None
    pwcal: bool


def _frame_task(job: _SampleJob, dataset, i: int):
    return _frame_rows(job, dataset[i])


def _frame_rows(job: _SampleJob, frame):
    """(timesteps, sequence, [((family, t), number of regions, row), ...]) of one frame; the
    rows lack the group and frame fields, which depend on the frame's place among the others."""
    calibrator = job.calibrator
    n_t = frame.n_timesteps
    grid = frame.grid()
    raw = perceive(grid, frame.centres, dt=frame.dt, **job.settings)
    cal = calibrator.calibrate_perception(raw)
    pw = calibrator.perceive(frame, "pw-cal") if job.pwcal else None
    rows = []
    for t in range(min(n_t, calibrator.n_timesteps_)):
        dets = raw.objects(t)
        centres = frame.gt_objects[t]
        radii = frame.gt_radii[t] if job.label_radius is None else job.label_radius
        touched = touched_objects(grid, dets, frame.gt_occupancy[t], centres)
        r_missed = radii if np.ndim(radii) == 0 else np.asarray(radii)[~touched]
        scene = frame_covariates(grid, cal.objects(t))
        for fam in job.families:
            rs = fam.at(t)
            q_raw, q_cal = raw.query(rs, t), cal.query(rs, t)
            cov = region_covariates(grid, dets, rs)
            shape = shape_features(rs)
            row = {"raw_uo": q_raw.undetected, "covariates": cov,
                   "frame_covariates": np.tile(scene, (len(rs), 1)),
                   "detected_uncal": q_raw.detected, "detected_objcal": q_cal.detected,
                   "uo_objcal": q_cal.undetected,
                   "occupied": discs_meet(rs, centres, radii),
                   "undetected": discs_meet(rs, centres[~touched], r_missed),
                   "log_area": shape[:, 0], "log_shape": shape[:, 1]}
            if pw is not None:
                row[PWCAL_FIELD] = pw.query(rs, t).occupancy
            rows.append(((fam.name, t), len(rs), row))
    return n_t, frame.sequence, rows


def compose(p_undetected, detected) -> np.ndarray:
    """The ROQ from its two terms: ``1 - (1 - p_uo)(1 - P(detected object occupies))``."""
    return 1.0 - (1.0 - np.asarray(p_undetected)) * (1.0 - np.asarray(detected))
