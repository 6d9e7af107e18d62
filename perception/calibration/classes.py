"""`MultiClassCalibrator`: one :class:`PerceptionCalibrator` per object class.

Each class is detected on its own segmentation layer and calibrated on its own validation
ground truth (:meth:`perception.io.Dataset.for_class`, or the layers of a sequence of
:class:`perception.io.MultiClassFrame`); a frame's Perception is the
:meth:`perception.Perception.merge` of the per-class calibrated Perceptions, the classes
independent: ``occupancy = 1 − Π_c (1 − occupancy_c)``. Saved as one JSON document recording
the classes; a single-class calibration file reads as a one-class calibrator.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from perception.calibration import files
from perception.calibration import state as st
from perception.calibration.bundle import (
    ALL_METHODS,
    FORMAT_NAME,
    MULTI_FORMAT_NAME,
    PerceptionCalibrator,
)
from perception.classes import ObjectClass
from perception.classes import object_class as as_object_class
from perception.interface import Perception
from perception.validation import frame_indices

#: Version written into saved multi-class calibrations, checked when loading.
MULTI_FORMAT_VERSION = 1


class _ClassView:
    """The frames of one class of a sequence of MultiClassFrame (or single-class Frames)."""

    def __init__(self, frames, name: str):
        self.frames, self.name = frames, name

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, i):
        return _layer(self.frames[i], self.name, f"dataset[{i}]")


def _layer(frame, name: str, what: str):
    """The Frame of class ``name`` in ``frame`` (a MultiClassFrame or a one-class Frame)."""
    if hasattr(frame, "for_class") and callable(frame.for_class):
        if name not in frame.classes:
            raise ValueError(f"{what} holds no layer of class {name!r}; it holds "
                             f"{list(frame.classes)}")
        return frame.for_class(name)
    found = getattr(frame, "object_class", None)
    if found != name:
        raise ValueError(f"{what} is a frame of class {found!r}, not {name!r}")
    return frame


class MultiClassCalibrator:
    """Calibration of several object classes, one :class:`PerceptionCalibrator` each.

    Parameters
    ----------
    calibrators : sequence of PerceptionCalibrator, ObjectClass or str
        One entry per class, classes distinct. A class (or its name) becomes
        ``PerceptionCalibrator(object_class=it, **settings)``; a calibrator is used as given
        (its own ``object_class``).
    **settings
        :class:`PerceptionCalibrator` settings for the entries given as classes (e.g.
        ``progress=False``, ``undetected_regions="tiles"``).

    Raises
    ------
    TypeError
        When ``calibrators`` is not a sequence, or an entry is neither a calibrator nor a class.
    ValueError
        When it is empty, names a class twice, or names an unknown class.

    Examples
    --------
    >>> cal = MultiClassCalibrator(["pedestrian", "vehicle"], progress=False)  # doctest: +SKIP
    >>> cal.fit(dataset, validation_frames)                                   # doctest: +SKIP
    >>> perception = cal.perceive(dataset[i], "obj-cal")                      # doctest: +SKIP
    """

    def __init__(self, calibrators, **settings):
        if (not isinstance(calibrators, Sequence) or isinstance(calibrators, str)
                or isinstance(calibrators, ObjectClass)):
            raise TypeError("calibrators must be a sequence of PerceptionCalibrator or object "
                            f"classes, got {type(calibrators).__name__}")
        if not calibrators:
            raise ValueError("calibrators must hold at least one class")
        built = []
        for i, entry in enumerate(calibrators):
            if isinstance(entry, PerceptionCalibrator):
                built.append(entry)
            elif isinstance(entry, ObjectClass | str):
                cls = as_object_class(entry, f"calibrators[{i}]")
                built.append(PerceptionCalibrator(object_class=cls, **settings))
            else:
                raise TypeError(f"calibrators[{i}] must be a PerceptionCalibrator or an object "
                                f"class, got {type(entry).__name__}")
        names = [c.object_class.name for c in built]
        if len(set(names)) != len(names):
            raise ValueError(f"calibrators must name each class once, got {names}")
        self._calibrators = {c.object_class.name: c for c in built}

    @property
    def classes(self) -> tuple[str, ...]:
        """Class names, in the order given."""
        return tuple(self._calibrators)

    @property
    def calibrators(self) -> tuple[PerceptionCalibrator, ...]:
        """The per-class calibrators, in the order of :attr:`classes`."""
        return tuple(self._calibrators.values())

    def for_class(self, name) -> PerceptionCalibrator:
        """The calibrator of one class.

        Raises
        ------
        ValueError
            Naming ``name`` (and the classes held) for a class this calibrator does not hold.
        """
        key = as_object_class(name, "name").name
        if key not in self._calibrators:
            raise ValueError(f"name {key!r} is not a class of this calibrator; it holds "
                             f"{list(self._calibrators)}")
        return self._calibrators[key]

    def class_dataset(self, dataset, name: str):
        """The frames of class ``name`` of ``dataset``, as a single-class dataset.

        ``dataset.for_class(name)`` for a store (:class:`perception.io.Dataset`); for a
        sequence of :class:`~perception.io.MultiClassFrame` (or of one-class Frames), a view
        whose items are the frames' layers of that class.

        Raises
        ------
        ValueError
            Naming the class when ``dataset`` holds no such class.
        """
        classes = getattr(dataset, "classes", None)
        if hasattr(dataset, "for_class") and callable(dataset.for_class):
            if classes is not None and name not in tuple(classes):
                raise ValueError(f"dataset holds no class {name!r}; it holds {list(classes)}")
            return dataset.for_class(name)
        if not hasattr(dataset, "__len__") or not hasattr(dataset, "__getitem__"):
            raise TypeError("dataset must be a Dataset or a sequence of MultiClassFrame, got "
                            f"{type(dataset).__name__}")
        return _ClassView(dataset, name)

    def fit(self, dataset, frames=None, *, client=None,
            chunk_size: int | None = None) -> MultiClassCalibrator:
        """Fit every class's calibrator on the same validation frames, each on its own layer.

        Parameters
        ----------
        dataset : Dataset or sequence of MultiClassFrame
            Logged frames holding every class of this calibrator.
        frames : array_like of int, optional
            Validation frame positions (default every frame). Never pass test frames.
        client : distributed.Client, optional
            Gather each class's statistics on this cluster
            (:meth:`PerceptionCalibrator.fit`); the fit equals the serial one exactly.
        chunk_size : int, optional
            Frames per task with a client.

        Returns
        -------
        self

        Raises
        ------
        ValueError
            Naming the class when the dataset (checked on the first validation frame) lacks
            one, before anything is fitted; naming ``frames`` when it holds no index.
        """
        views = {name: self.class_dataset(dataset, name) for name in self._calibrators}
        indices = frame_indices(frames, len(dataset))
        if indices.size == 0:
            raise ValueError("frames must hold at least one frame index")
        for view in views.values():
            view[int(indices[0])]  # a missing class fails here, not after the others' fits
        for name, cal in self._calibrators.items():
            cal.fit(views[name], indices, client=client, chunk_size=chunk_size)
        return self

    def perceive(self, frame, method: str = "obj-cal") -> Perception:
        """The merged Perception of one frame's classes under ``method``.

        Parameters
        ----------
        frame : MultiClassFrame, or a Frame for a one-class calibrator
            Holds a layer of every class of this calibrator (others are ignored).
        method : {"uncal", "pw-cal", "obj-cal", "roq-cal"}, default="obj-cal"

        Returns
        -------
        Perception
            :meth:`perception.Perception.merge` of the per-class Perceptions (its ``parts``,
            in the order of :attr:`classes`).
        """
        if method not in ALL_METHODS:
            raise ValueError(f"method must be one of {ALL_METHODS}, got {method!r}")
        parts = [cal.perceive(_layer(frame, name, "frame"), method)
                 for name, cal in self._calibrators.items()]
        return Perception.merge(parts)

    def evaluate(self, dataset, frames, **settings) -> dict:
        """Per-class calibration metrics on held-out frames: presence ECE, location
        miscalibration area and undetected ECE for uncal, pw-cal and obj-cal.

        Parameters
        ----------
        dataset : Dataset or sequence of MultiClassFrame
        frames : array_like of int
            Test frame positions (never the validation frames).
        **settings
            Passed to :func:`perception.evaluation.collect_statistics` (e.g. ``tiles``,
            ``max_pixel_frames``, ``progress``).

        Returns
        -------
        dict
            Class name -> :func:`perception.evaluation.summarise` metrics of that class.
        """
        from perception.evaluation import collect_statistics, summarise

        out = {}
        for name, cal in self._calibrators.items():
            stats = collect_statistics(self.class_dataset(dataset, name), frames, cal,
                                       **settings)
            out[name] = summarise(stats, cal)
        return out

    # ----------------------------------------------------------------------------------------
    def to_dict(self) -> dict:
        """Every class's state as plain JSON types (each calibrator must be fitted)."""
        return {"format": MULTI_FORMAT_NAME, "format_version": MULTI_FORMAT_VERSION,
                "classes": list(self.classes),
                "calibrators": [c.to_dict() for c in self.calibrators]}

    @classmethod
    def from_dict(cls, state) -> MultiClassCalibrator:
        """Rebuild from :meth:`to_dict` output, or from one :class:`PerceptionCalibrator`'s
        (a one-class calibrator); every field checked, errors naming the field's path."""
        if isinstance(state, dict) and state.get("format") == FORMAT_NAME:
            return cls([PerceptionCalibrator.from_dict(state)])
        name = "state"
        if not isinstance(state, dict) or state.get("format") != MULTI_FORMAT_NAME:
            raise ValueError(f"state is not a {MULTI_FORMAT_NAME} or {FORMAT_NAME} document "
                             "(its 'format' field)")
        version = state.get("format_version")
        if isinstance(version, bool) or version != MULTI_FORMAT_VERSION:
            raise ValueError(f"unknown format_version {version!r} (this library reads "
                             f"{MULTI_FORMAT_VERSION})")
        path = st.where(name, "classes")
        classes = st.seq(st.field(state, "classes", name), path)
        if not classes:
            raise ValueError(f"{path} must hold at least one class")
        for i, c in enumerate(classes):
            if not isinstance(c, str):
                raise ValueError(f"{path}[{i}] must be a class name, got {c!r}")
        cpath = st.where(name, "calibrators")
        states = st.seq(st.field(state, "calibrators", name), cpath)
        if len(states) != len(classes):
            raise ValueError(f"{cpath} holds {len(states)} calibrations, {path} names "
                             f"{len(classes)} classes")
        cals = []
        for i, (c, s) in enumerate(zip(classes, states)):
            try:
                cal = PerceptionCalibrator.from_dict(s)
            except ValueError as exc:
                raise ValueError(f"{cpath}[{i}]: {exc}") from exc
            if cal.object_class.name != c:
                raise ValueError(f"{cpath}[{i}] calibrates class {cal.object_class.name!r}, "
                                 f"{path}[{i}] says {c!r}")
            cals.append(cal)
        try:
            return cls(cals)
        except ValueError as exc:
            raise ValueError(f"{path}: {exc}") from exc

    def save(self, path) -> Path:
        """Write every class's calibration as one versioned JSON file, atomically (checked as
        :meth:`load` will check it first). Errors as :meth:`PerceptionCalibrator.save`."""
        state = self.to_dict()
        self.from_dict(state)
        return files.write_document(path, state)

    @classmethod
    def load(cls, path) -> MultiClassCalibrator:
        """Read a file written by :meth:`save`, or by :meth:`PerceptionCalibrator.save` (a
        one-class calibrator). Errors as :meth:`PerceptionCalibrator.load`."""
        return cls.from_dict(files.read_document(path))

    def __repr__(self) -> str:
        return f"MultiClassCalibrator(classes={list(self.classes)})"


#: Columns of :func:`class_table`.
CLASS_TABLE_HEADER = ("class", "t", "presence ECE uncal", "presence ECE obj-cal",
                      "location area uncal (dist/dir)", "location area obj-cal (dist/dir)",
                      "TP / detections")


def class_table(metrics: dict) -> tuple[tuple[str, ...], list[list]]:
    """Per-class rows of presence ECE (equal-width bins) and location miscalibration area,
    uncal vs obj-cal, per evaluated timestep, from :meth:`MultiClassCalibrator.evaluate`.

    Returns
    -------
    (header, rows)
        Rows ``[class, t, ece_uncal, ece_objcal, "a_dist / a_dir" uncal, ... obj-cal,
        "tp / n"]``.
    """
    rows = []
    for name, m in metrics.items():
        for t in m["timesteps"]:
            key = str(t)
            pres = {k: m["presence"][k][key] for k in ("uncal", "obj-cal")}

            def area(method, m=m, key=key):
                loc = m["location"][method][key]
                return " / ".join(f"{loc[a]['area']:.3f}" if loc[a]["n"] else "-"
                                  for a in ("distance", "direction"))

            rows.append([name, t, pres["uncal"].get("ece_width", float("nan")),
                         pres["obj-cal"].get("ece_width", float("nan")), area("uncal"),
                         area("obj-cal"),
                         f"{pres['uncal']['positives']} / {pres['uncal']['n']}"])
    return CLASS_TABLE_HEADER, rows
