"""The validation statistics of :meth:`PerceptionCalibrator.fit`, gathered serially or on Dask.

A fit reads every validation frame once and keeps, per frame, only what the maps are fitted on:
the cells' probabilities and labels (into a :class:`~perception.calibration.pixel.PixelCounts`
histogram), the per-timestep presence / location / undetected samples of its detections and
regions, the radii of its ground-truth objects and, for a class with box footprints, the
matched box-extent samples. :class:`FitStatistics` holds them as per-frame lists in frame order.

Without a client the frames are read here, one after the other (no Dask import). With a
``distributed.Client`` the frames are split into chunks; each chunk is one task that opens the
store by its path (as :func:`perception.parallel.map_frames` does), gathers the chunk's
statistics and returns them with the chunk's cells reduced to one histogram (distinct values,
counts and positives: never the frames' arrays). The client merges the chunks in frame order:
the per-frame lists concatenate to exactly the serial lists, and the histogram counts are
integers, summed exactly, so the fitted maps are the serial fit's, number for number, for any
number of workers and chunk size.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from perception.calibration.extent import box_samples
from perception.calibration.labels import label_timestep
from perception.calibration.pixel import PixelCounts
from perception.interface import perceive
from perception.io import Dataset
from perception.parallel import (
    FrameTaskError,
    chunk_frames,
    chunk_results,
    open_store,
    store_path,
    submit_chunks,
)
from perception.progress import progress_bar
from perception.regions import RegionSet, cell_masks, cell_masks_on
from perception.validation import integer

#: Keys of the per-timestep samples: raw presence (clipped) and its label, the location CDF
#: values of true positives on both axes, raw p_uo of the fitted regions (clipped) and its label.
SAMPLE_KEYS = ("p", "y", "qr", "qt", "u", "uy")
#: Frames whose cells a serial fit reduces to one histogram at a time (see
#: :func:`gather_fit_statistics`).
SERIAL_CHUNK = 8


@dataclass(frozen=True)
class FitJob:
    """What every validation frame is processed with; small and picklable (sent with tasks).

    ``cells_key`` is the grid geometry (shape, resolution, origin) of the first validation
    frame: the region masks are computed on it, as the serial loop always did.
    """

    settings: dict
    class_name: str
    expected_size: float
    undetected_fit: str
    boxes: bool
    regions: RegionSet
    cells_key: tuple
    n_timesteps: int


@dataclass
class FitStatistics:
    """The statistics of some validation frames, per-frame lists in frame order.

    Attributes
    ----------
    counts : PixelCounts
        Cells of every frame and timestep.
    samples : list of dict
        Per timestep, key of :data:`SAMPLE_KEYS` -> list of 1-D arrays, one per frame.
    gt_radii : list of float
        Radii of every ground-truth object, frame by frame.
    box_parts : list of list
        Per timestep, the ``BoxSamples`` of each frame that holds ``gt_boxes``.
    n_frames : int
    """

    counts: PixelCounts
    samples: list
    gt_radii: list = field(default_factory=list)
    box_parts: list = field(default_factory=list)
    n_frames: int = 0

    @classmethod
    def empty(cls, n_timesteps: int) -> FitStatistics:
        return cls(PixelCounts(), [{k: [] for k in SAMPLE_KEYS} for _ in range(n_timesteps)],
                   [], [[] for _ in range(n_timesteps)], 0)

    def merge(self, other: FitStatistics) -> None:
        """Append ``other`` (the statistics of the frames that follow these)."""
        self.counts.merge(other.counts)
        for mine, theirs in zip(self.samples, other.samples):
            for k in SAMPLE_KEYS:
                mine[k].extend(theirs[k])
        self.gt_radii.extend(other.gt_radii)
        for mine, theirs in zip(self.box_parts, other.box_parts):
            mine.extend(theirs)
        self.n_frames += other.n_frames


def own_frame(frame, class_name: str, name: str):
    """``frame`` if it is a frame of class ``class_name`` (ValueError naming ``name`` for
    another class's frame, or for a frame of several classes)."""
    if hasattr(frame, "for_class"):
        raise ValueError(f"{name} holds several classes {list(frame.classes)}; pass its "
                         f"layer frame.for_class({class_name!r}) or use a "
                         "MultiClassCalibrator")
    found = getattr(frame, "object_class", class_name)
    if found != class_name:
        raise ValueError(f"{name} is a frame of class {found!r}; this calibrator "
                         f"calibrates {class_name!r}")
    return frame


def add_frame(job: FitJob, stats: FitStatistics, frame, i: int, region_cells) -> None:
    """Add the statistics of frame ``i`` to ``stats`` (the body of the fit's loop)."""
    frame = own_frame(frame, job.class_name, f"dataset[{i}]")
    n_t = job.n_timesteps
    if frame.n_timesteps != n_t:
        raise ValueError(f"frame {i} has {frame.n_timesteps} timesteps, the first had {n_t}")
    stats.counts.add(frame.probs, frame.gt_occupancy)
    if frame.gt_radii is not None:
        stats.gt_radii.extend(np.concatenate([np.ravel(r) for r in frame.gt_radii]).tolist())
    grid = frame.grid()
    perc = perceive(grid, frame.centres, dt=frame.dt, **job.settings)
    for t in range(n_t):
        if job.boxes and getattr(frame, "gt_boxes", None) is not None:
            stats.box_parts[t].append(box_samples(grid, perc.objects(t), frame.gt_occupancy[t],
                                                  frame.gt_objects[t], frame.gt_boxes[t]))
        lab = label_timestep(grid, t, perc.objects(t), frame.gt_occupancy[t],
                             frame.gt_objects[t], job.regions, job.expected_size, region_cells)
        acc = stats.samples[t]
        acc["p"].append(np.minimum(lab.presence_raw, 1.0))
        acc["y"].append(lab.present)
        acc["qr"].append(lab.q_distance[lab.present])
        acc["qt"].append(lab.q_direction[lab.present])
        use = lab.region_free if job.undetected_fit == "free" else slice(None)
        acc["u"].append(np.minimum(lab.undetected_raw[use], 1.0))
        acc["uy"].append(lab.undetected[use])
    stats.n_frames += 1


def fit_job(calibrator, first) -> tuple[FitJob, np.ndarray]:
    """The job of a fit whose first validation frame is ``first``, and its region masks."""
    grid = first.grid()
    regions = calibrator._resolve_regions(grid.extent)
    job = FitJob(calibrator.detect_settings(), calibrator.object_class.name,
                 calibrator.expected_size, calibrator.undetected_fit,
                 calibrator.object_class.footprint == "box", regions,
                 (tuple(grid.shape), float(grid.resolution),
                  tuple(np.asarray(grid.origin, dtype=float).tolist())),
                 first.n_timesteps)
    return job, cell_masks(grid, regions)


def gather_fit_statistics(calibrator, dataset, indices, *, client=None,
                          chunk_size: int | None = None) -> tuple[FitStatistics, FitJob]:
    """The statistics of the validation frames ``indices`` (positions in ``dataset``).

    Parameters
    ----------
    calibrator : PerceptionCalibrator
        Its settings (detection, class, undetected regions and fit) are used.
    dataset : Dataset or sequence of Frame
        With a ``client``, a :class:`perception.io.Dataset` (opened by path on the workers).
    indices : ndarray of int
        Validation frame positions, non-empty and in range.
    client : distributed.Client, optional
        Gather on this cluster; None: serially in this process.
    chunk_size : int, optional
        Frames per task with a client (default: about four tasks per worker).

    Returns
    -------
    (FitStatistics, FitJob)

    Raises
    ------
    TypeError
        Naming ``dataset`` when a client is given with frames in memory.
    perception.parallel.FrameTaskError
        With a client, when a frame fails; it names the frame's index in the store.
    """

    if client is not None:
        if not isinstance(dataset, Dataset):
            raise TypeError("dataset must be a Dataset (perception.io.open_dataset) to fit on "
                            f"a Dask client, got {type(dataset).__name__}; without a client "
                            "the frames are read in this process")
    if chunk_size is not None:
        chunk_size = integer(chunk_size, "chunk_size", minimum=1)
    # The first validation frame fixes the timesteps and the regions (as the loop always did).
    first = own_frame(dataset[int(indices[0])], calibrator.object_class.name,
                      f"dataset[{int(indices[0])}]")
    job, region_cells = fit_job(calibrator, first)
    if client is not None:
        stats = _gather_on_client(client, job, dataset, indices, chunk_size,
                                  calibrator.progress)
        return stats, job
    stats = FitStatistics.empty(job.n_timesteps)
    part = FitStatistics.empty(job.n_timesteps)
    for k, i in enumerate(progress_bar(indices, desc="calibration frames",
                                       enabled=calibrator.progress, leave=False)):
        frame = first if k == 0 else dataset[int(i)]
        add_frame(job, part, frame, int(i), region_cells)
        if part.n_frames == SERIAL_CHUNK or k == len(indices) - 1:
            # As a Dask chunk does: the chunk's cells reduced to one histogram (exact integer
            # counts, so the fit is the same), which keeps every array of the final merge
            # a chunk's size instead of one key per cell of all frames.
            part.counts.compact()
            stats.merge(part)
            part = FitStatistics.empty(job.n_timesteps)
    return stats, job


def _fit_chunk(job: FitJob, path: str, object_class: str | None, chunk) -> FitStatistics:
    """The statistics of the frames ``chunk`` (indices in the store): one Dask task's work."""
    dataset = open_store(path, object_class)
    cells = cell_masks_on(job.cells_key, job.regions)
    stats = FitStatistics.empty(job.n_timesteps)
    for i in chunk:
        try:
            add_frame(job, stats, dataset[int(i)], int(i), cells)
        except Exception as exc:  # re-raised with the frame that failed
            raise FrameTaskError(int(i), f"{type(exc).__name__}: {exc}") from exc
    stats.counts.compact()  # the chunk's cells as one histogram, not one key per cell
    return stats


def _fit_body(shared: tuple, chunk) -> FitStatistics:
    job, path, object_class = shared
    return _fit_chunk(job, path, object_class, chunk)


def _gather_on_client(client, job, dataset, indices, chunk_size, progress) -> FitStatistics:
    path = store_path(dataset)
    object_class = getattr(dataset, "object_class", None)
    frames = np.asarray(dataset.indices)[indices]
    if chunk_size is None:
        n_workers = max(len(client.scheduler_info().get("workers", {})), 1)
        chunk_size = max(1, -(-frames.size // (4 * n_workers)))
    chunks = chunk_frames(frames, chunk_size)
    # The job travels once per worker, not once per task (see submit_chunks).
    futures = submit_chunks(client, _fit_body, (job, path, object_class), chunks)
    results = chunk_results(futures, chunks, progress_bar(
        total=frames.size, desc="calibration frames", enabled=progress, leave=False))
    stats = FitStatistics.empty(job.n_timesteps)
    for part in results:  # in frame order, whatever order the tasks finished in
        stats.merge(part)
    return stats
