"""nuScenes keyframes + model-output files -> a logged dataset (:mod:`perception.io` store).

One store holds ONE class (the store format has a single class with disc footprints; a
multi-class store will take the full boxes of :class:`~perception.nuscenes.Boxes` later):

- ``probs`` / ``centres``: the model's files, converted to this library's layout.
- ``gt_occupancy``: the exact rasterised boxes of the class (:func:`rasterise_boxes`).
- ``gt_objects``: centres of the class's boxes that overlap the grid, with disc radii by
  ``radius`` (default ``"equal_area"``: sqrt(length * width / pi), the disc with the box's area,
  about 0.39 m for a 0.7 x 0.7 m pedestrian) and integer ids.
- ids: instance tokens numbered 0, 1, ... in order of first appearance (scenes in table order,
  keyframes in time order); the store's metadata ``instance_tokens`` lists the token of each id
  (``instance_tokens[id]``), and ``sample_tokens`` the t = 0 sample token of each frame.
- ``ego_poses``: (x, y, yaw) of each keyframe in the t = 0 ego frame; ``ego_speed`` from the
  ego poses of the neighbouring lidar sweeps; ``sequence``: the scene name.

A frame is made for every keyframe with ``n_future`` future keyframes in its scene; the others are
skipped and counted in the summary, as are keyframes without a prediction file when
``missing="skip"``.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from perception.io import Frame, write_dataset
from perception.nuscenes.ground_truth import (
    DEFAULT_CLASSES,
    DEFAULT_DROP_VISIBILITY,
    RADIUS_RULES,
    RASTER_RULES,
    KeyframeGroundTruth,
    boxes_on_grid,
    keyframe_ground_truth,
    rasterise_boxes,
)
from perception.nuscenes.predictions import LAYOUTS, load_prediction, prediction_path
from perception.nuscenes.tables import NuScenesTables
from perception.progress import progress_bar
from perception.validation import integer, positive

SKIP_TOO_FEW_FUTURE = "fewer future keyframes in the scene than --future"
SKIP_NO_PREDICTION = "no prediction file"


@dataclass
class IngestSummary:
    """What :func:`ingest_nuscenes` read and wrote.

    Attributes
    ----------
    path : pathlib.Path or None
        The store written (None when nothing was written).
    scenes : int
        Scenes read.
    keyframes : int
        Keyframes of those scenes.
    frames : int
        Frames written.
    skipped : dict of str to int
        Keyframes not made into frames, per reason.
    dropped_visibility : int
        Annotations of the class dropped by the visibility filter (over all timesteps).
    objects : int
        Ground-truth object rows written (over all timesteps).
    instances : int
        Distinct instance tokens (ids) in the store.
    keyframe_gaps : tuple of float or None
        (min, median, max) seconds between consecutive keyframes of the frames written; the
        store's ``dt`` is the nominal 0.5 s.
    """

    path: Path | None
    scenes: int = 0
    keyframes: int = 0
    frames: int = 0
    skipped: dict = field(default_factory=dict)
    dropped_visibility: int = 0
    objects: int = 0
    instances: int = 0
    keyframe_gaps: tuple | None = None

    def lines(self) -> list[str]:
        """The summary as printable lines."""
        out = [f"scenes: {self.scenes}, keyframes: {self.keyframes}, frames made: {self.frames}"]
        n_skip = sum(self.skipped.values())
        out.append(f"keyframes skipped: {n_skip}"
                   + "".join(f"\n  {n} {reason}" for reason, n in sorted(self.skipped.items())))
        out.append(f"ground-truth objects: {self.objects} rows, {self.instances} instances; "
                   f"{self.dropped_visibility} annotations dropped by the visibility filter")
        if self.keyframe_gaps is not None:
            lo, mid, hi = self.keyframe_gaps
            out.append(f"keyframe spacing: median {mid:.3f} s, range [{lo:.3f}, {hi:.3f}] s")
        if self.path is not None:
            out.append(f"wrote {self.path}")
        return out


# ------------------------------------------------------------------------------------------------
def nuscenes_ground_truth(tables: NuScenesTables, n_future: int = 4, *,
                          classes: Mapping[str, tuple[str, ...]] = DEFAULT_CLASSES,
                          drop_visibility=DEFAULT_DROP_VISIBILITY, scenes=None,
                          skipped: Counter | None = None
                          ) -> Iterator[tuple[KeyframeGroundTruth, int]]:
    """Ground truth of every keyframe that has ``n_future`` future keyframes in its scene.

    Parameters
    ----------
    tables : NuScenesTables
    n_future : int, default=4
        Future keyframes per frame (FIERY: 4, i.e. 2 s at 2 Hz).
    classes, drop_visibility
        As in :func:`keyframe_ground_truth`.
    scenes : sequence of str, optional
        Names of the scenes to read (default: all, in table order).
    skipped : collections.Counter, optional
        Counts the keyframes left out, per reason.

    Yields
    ------
    ground_truth : KeyframeGroundTruth
    n_keyframes : int
        Keyframes of the scene (repeated for each of its frames).
    """
    for scene in select_scenes(tables, scenes):
        samples = tables.scene_samples(scene)
        n_frames = max(len(samples) - n_future, 0)
        if skipped is not None and len(samples) > n_frames:
            skipped[SKIP_TOO_FEW_FUTURE] += len(samples) - n_frames
        for k in range(n_frames):
            yield keyframe_ground_truth(tables, scene, samples, k, n_future, classes=classes,
                                        drop_visibility=drop_visibility), len(samples)


def select_scenes(tables: NuScenesTables, names=None) -> list[dict]:
    """Scene records by name (all, in table order, when ``names`` is None)."""
    all_scenes = tables.tables["scene"]
    if names is None:
        return list(all_scenes)
    by_name = {s["name"]: s for s in all_scenes}
    unknown = [n for n in names if n not in by_name]
    if unknown:
        raise ValueError(f"scenes {unknown} are not in scene.json")
    return [by_name[n] for n in names]


# ------------------------------------------------------------------------------------------------
def ingest_nuscenes(dataroot, version: str, predictions, out, *,
                    classes=("pedestrian",), n_future: int = 4,
                    class_prefixes: Mapping[str, tuple[str, ...]] | None = None,
                    drop_visibility=DEFAULT_DROP_VISIBILITY, layout: str = "fiery",
                    raster: str = "overlap", radius: str = "equal_area", scenes=None,
                    missing: str = "error", shape=(200, 200), resolution: float = 0.5,
                    dt: float = 0.5, centres: bool | None = None, overwrite: bool = False,
                    progress: bool = False) -> IngestSummary:
    """Write a logged dataset from a nuScenes release and a folder of model-output files.

    Parameters
    ----------
    dataroot : str or path-like
        Folder holding the release folder.
    version : str
        Release folder (e.g. ``"v1.0-mini"``).
    predictions : str or path-like
        Folder of ``<sample_token>.npz`` / ``.pt`` files (see :mod:`perception.nuscenes.
        predictions`), one per keyframe (t = 0).
    out : str or path-like
        Store to create.
    classes : sequence of str, default=("pedestrian",)
        The ONE class to write (a multi-class store comes later).
    n_future : int, default=4
        Future keyframes per frame; the files must hold S = 1 + n_future timesteps.
    class_prefixes : mapping of str to tuple of str, optional
        Category-name prefixes per class (default :data:`DEFAULT_CLASSES`).
    drop_visibility : sequence of str, default=("1",)
        Visibility tokens whose annotations are dropped (FIERY: "1", 0-40 % visible).
    layout : {"fiery", "calperun"}, default="fiery"
        Layout of the arrays in the files (see :func:`convert_layout`).
    raster : {"overlap", "centre"}, default="overlap"
        Rasterisation rule of the ground-truth boxes (see :func:`rasterise_boxes`).
    radius : {"equal_area", "inscribed", "circumscribed"}, default="equal_area"
        Disc radius standing for each box in the store (see :meth:`Boxes.radii`).
    scenes : sequence of str, optional
        Scene names to ingest (default all).
    missing : {"error", "skip"}, default="error"
        What a keyframe without a prediction file does: stop with an error, or be skipped
        (counted in the summary).
    shape : tuple of int, default=(200, 200)
        Grid shape of the files; the ego sits at its centre, origin ((H - 1) / 2, (W - 1) / 2).
    resolution : float, default=0.5
        Cell side, metres.
    dt : float, default=0.5
        Seconds between keyframes stored in the dataset (nuScenes keyframes: 2 Hz).
    centres : bool, optional
        Store the files' ``instance_center`` heatmaps (True: every file must have one), or
        not (False). Default: as the first file does; then a file that disagrees is an error
        (nothing is dropped silently).
    overwrite, progress : bool
        As in :func:`perception.io.write_dataset`.

    Returns
    -------
    IngestSummary

    Raises
    ------
    ValueError
        For a missing version folder or table, a missing (with ``missing="error"``) or
        malformed prediction file (naming the sample token and the expected shapes), an unknown
        class, scene or visibility token, no frame to write, or an existing ``out`` without
        ``overwrite`` (checked first).
    TypeError
        If ``classes`` or ``drop_visibility`` is a str instead of a sequence of them.
    """
    prefixes = dict(DEFAULT_CLASSES if class_prefixes is None else class_prefixes)
    if isinstance(classes, str) or not all(isinstance(c, str) for c in classes):
        raise TypeError(f"classes must be a sequence of str, got {classes!r}")
    classes = tuple(classes)
    if len(classes) != 1:
        raise ValueError(f"classes must name exactly one class for now (the store holds one "
                         f"class), got {list(classes)}")
    cls = classes[0]
    if cls not in prefixes:
        raise ValueError(f"classes: unknown class {cls!r}; known: {sorted(prefixes)}")
    n_future = integer(n_future, "n_future", minimum=0)
    for name, value, allowed in (("layout", layout, LAYOUTS), ("raster", raster, RASTER_RULES),
                                 ("radius", radius, RADIUS_RULES),
                                 ("missing", missing, ("error", "skip"))):
        if value not in allowed:
            raise ValueError(f"{name} must be one of {allowed}, got {value!r}")
    h, w = (integer(v, "shape", minimum=1) for v in shape)
    resolution = positive(resolution, "resolution")
    origin = ((h - 1) / 2, (w - 1) / 2)
    pred_dir = Path(predictions)
    if not pred_dir.is_dir():
        raise ValueError(f"predictions folder {str(pred_dir)!r} does not exist")
    if Path(out).exists() and not overwrite:   # before the JSON pass, not after it
        raise ValueError(f"path {str(out)!r} already exists (replace it with overwrite=True, "
                         "or --overwrite on the command line)")

    tables = NuScenesTables(dataroot, version)
    if isinstance(drop_visibility, str):
        raise TypeError(f"drop_visibility must be a sequence of visibility tokens, got "
                        f"{drop_visibility!r}")
    drop_visibility = tuple(str(v) for v in drop_visibility)
    unknown = sorted(set(drop_visibility) - set(tables.by_token["visibility"]))
    if unknown:
        raise ValueError(f"drop_visibility: tokens {unknown} are not in visibility.json "
                         f"(tokens: {sorted(tables.by_token['visibility'])})")
    chosen = select_scenes(tables, scenes)
    summary = IngestSummary(path=None, scenes=len(chosen))
    skipped: Counter = Counter()

    # pass 1 (JSON only, cheap): ground truth, prediction files and instance ids, so that the
    # store's metadata is complete before any frame is written
    todo: list[tuple[KeyframeGroundTruth, Path]] = []
    lengths = [len(tables.scene_samples(s)) for s in chosen]
    summary.keyframes = sum(lengths)
    truth = nuscenes_ground_truth(tables, n_future, classes=prefixes,
                                  drop_visibility=drop_visibility,
                                  scenes=[s["name"] for s in chosen], skipped=skipped)
    bar = progress_bar(truth, total=sum(max(n - n_future, 0) for n in lengths), unit="keyframe",
                       desc="ground truth", enabled=progress)
    for gt, _ in bar:
        token = gt.sample_tokens[0]
        try:
            path = prediction_path(pred_dir, token)
        except FileNotFoundError as exc:
            if missing == "skip":
                skipped[SKIP_NO_PREDICTION] += 1
                continue
            raise ValueError(f"{exc} (or pass missing='skip' / --skip-missing)") from None
        todo.append((gt, path))
    summary.skipped = dict(skipped)
    if not todo:
        raise ValueError(f"no frame to write: {summary.keyframes} keyframes, skipped "
                         f"{dict(skipped)}")

    ids: dict[str, int] = {}
    per_frame = []
    for gt, _ in todo:
        rows = []
        for boxes in gt.boxes:
            mine = boxes.select(np.asarray(boxes.classes, dtype=object) == cls)
            kept = mine.select(boxes_on_grid(mine, (h, w), resolution, origin))
            for tok in kept.tokens:
                ids.setdefault(tok, len(ids))
            rows.append((mine, kept))
            summary.objects += len(kept)
        per_frame.append(rows)
    summary.dropped_visibility = sum(gt.dropped_visibility.get(cls, 0) for gt, _ in todo)
    gaps = np.concatenate([np.diff(gt.times) for gt, _ in todo])
    if gaps.size:
        summary.keyframe_gaps = (float(gaps.min()), float(np.median(gaps)), float(gaps.max()))
    summary.instances = len(ids)

    metadata = {
        "source": "nuscenes", "version": version, "class": cls,
        "class_prefixes": {k: list(v) for k, v in prefixes.items()},
        "drop_visibility": list(drop_visibility), "layout": layout, "raster": raster,
        "radius": radius, "n_future": n_future,
        "instance_tokens": list(ids), "sample_tokens": [gt.sample_tokens[0] for gt, _ in todo],
    }

    want_centres = centres

    def frames() -> Iterator[Frame]:
        nonlocal want_centres
        inferred = centres is None
        for (gt, path), rows in zip(todo, per_frame):
            token = gt.sample_tokens[0]
            try:
                probs, heat = load_prediction(path, n_future + 1, (h, w), layout)
            except ValueError as exc:
                raise ValueError(f"sample {token!r}: {exc}") from None
            if want_centres is None:
                want_centres = heat is not None
            if (want_centres and heat is None) or (inferred and heat is not None
                                                   and not want_centres):
                has = "has no" if heat is None else "has an"
                why = "unlike the files before it" if inferred else "but centres=True"
                raise ValueError(f"sample {token!r}: {str(path)!r} {has} 'instance_center' "
                                 f"{why}; give every file one or none, or pass centres=False "
                                 "/ --no-centres to ignore them")
            occupancy = np.stack([rasterise_boxes(mine, (h, w), resolution, origin, raster)
                                  for mine, _ in rows])
            yield Frame(
                probs=probs, gt_occupancy=occupancy,
                gt_objects=[kept.centres for _, kept in rows], sequence=gt.scene,
                ego_speed=gt.ego_speed, centres=heat if want_centres else None,
                gt_radii=[kept.radii(radius) for _, kept in rows],
                gt_ids=[np.array([ids[t] for t in kept.tokens], dtype=np.int64)
                        for _, kept in rows],
                ego_poses=gt.ego_poses, resolution=resolution, origin=origin, dt=dt)

    summary.path = write_dataset(out, frames(), metadata, overwrite=overwrite,
                                 progress=progress, total=len(todo))
    summary.frames = len(todo)
    return summary

