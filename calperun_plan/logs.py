"""Logged frames of one class or several, as the log validation reads them.

A logged frame is a :class:`~perception.io.Frame` (one class; a single-class store) or a
:class:`~perception.io.MultiClassFrame` (a layer per class; a multi-class store, e.g. the
simulator's "mixed-traffic" drives). What the validation needs of either:

* :func:`frame_labels`: which candidates collide, per step, against every logged object of
  every class (box-box against objects with ``gt_boxes``, such as vehicles; disc against the
  others, such as pedestrians); a step collides when it meets an object of any class.
* :func:`perceive_methods`: each perception method's Perception of the frame. A
  :class:`~perception.calibration.MultiClassCalibrator` perceives and calibrates every class on
  its own layer and merges them (:meth:`perception.Perception.merge`, classes independent); a
  :class:`~perception.calibration.PerceptionCalibrator` (or none) reads a single-class frame as
  before, so single-class results are unchanged.
* :func:`cost_map_risk`: the method paper's cost-map baseline of such a Perception (the
  segmentation probabilities of every class summed over a corridor, clipped to 1).
* :func:`method_perceiver`: one method's perceive function, for the distribution-free budget.
"""

from __future__ import annotations

import numpy as np

# logs and validate use each other: each imports the other as a module and reads its names
# on call, so either may be imported first.
import calperun_plan.validate as validate
import perception
from perception.calibration import MultiClassCalibrator
from perception.io import Frame, MultiClassFrame

#: The methods that detect on the raw probabilities (obj-cal and roq-cal calibrate the uncal
#: detections instead of detecting again).
_RAW_METHODS = ("uncal", "obj-cal", "roq-cal")


def is_multi_class(frame) -> bool:
    """Whether ``frame`` is a :class:`~perception.io.MultiClassFrame` (several layers)."""

    return isinstance(frame, MultiClassFrame)


def check_log_frame(frame, name: str = "dataset"):
    """``frame`` if it is a Frame or a MultiClassFrame, else a ``TypeError`` naming ``name``."""

    if not isinstance(frame, Frame | MultiClassFrame):
        raise TypeError(f"{name} must be a Dataset or a sequence of Frame or MultiClassFrame, "
                        f"got an item of type {type(frame).__name__}")
    return frame


def is_multi_calibrator(calibrator) -> bool:
    """Whether ``calibrator`` is a :class:`~perception.calibration.MultiClassCalibrator`."""

    return isinstance(calibrator, MultiClassCalibrator)


def has_roq(calibrator) -> bool:
    """Whether ``calibrator`` has the region-level ROQ maps "roq-cal" needs (every class's, for a
    :class:`~perception.calibration.MultiClassCalibrator`)."""
    if calibrator is None:
        return False
    if is_multi_calibrator(calibrator):
        return all(getattr(c, "roq_", None) is not None for c in calibrator.calibrators)
    return getattr(calibrator, "roq_", None) is not None


def frame_labels(candidates, frame, footprint=None) -> np.ndarray:
    """Collision labels of every candidate against every logged object of ``frame``, per step.

    :func:`calperun_plan.validate.collision_labels` on each layer (its ``gt_boxes`` where it has
    them, box-box; else discs of its ``gt_radii``), OR-ed over the layers.

    Parameters
    ----------
    candidates : sequence of Trajectory or CorridorSet
    frame : Frame or MultiClassFrame
    footprint : Footprint, optional
        Default: the CorridorSet's, or 4.5 × 2.0 m.

    Returns
    -------
    ndarray of bool, shape (M, N)
    """

    return validate.frame_collision_labels(candidates, check_log_frame(frame, "frame"), footprint)


def _single_class_frame(frame, calibrator):
    """The Frame a single-class calibrator (or none) reads: ``frame`` itself, or the one layer of
    a one-layer MultiClassFrame. A frame of several classes is refused: planning on one class
    alone would leave the others out of the risk while the labels count them."""
    if not is_multi_class(frame):
        return frame
    own = getattr(getattr(calibrator, "object_class", None), "name", None)
    if len(frame.classes) == 1 and own in (None, frame.classes[0]):
        return frame.layers[0]
    raise ValueError(f"frame holds the classes {list(frame.classes)}; perceiving it needs a "
                     "MultiClassCalibrator of those classes (perception.calibration), or a "
                     "single-class view of the store (Dataset.for_class)")


def _perceive_one(frame, methods, calibrator) -> dict:
    """Each method's Perception of a single-class Frame (the validation's rule before classes:
    obj-cal and roq-cal calibrate the uncal detections)."""

    if calibrator is None:
        return {"uncal": perception.perceive(frame.grid(), frame.centres, dt=frame.dt,
                                             object_class=frame.object_class)}
    out = {}
    raw = None
    for method in methods:
        if method in _RAW_METHODS:
            if raw is None:
                raw = calibrator.perceive(frame, "uncal")
            if method == "uncal":
                out[method] = raw
            elif method == "obj-cal":
                out[method] = calibrator.calibrate_perception(raw)
            else:
                out[method] = calibrator.calibrate_perception(raw, method)
        else:
            out[method] = calibrator.perceive(frame, method)
    return out


def perceive_methods(frame, methods, calibrator=None) -> dict:
    """Each method's Perception of one logged frame.

    Parameters
    ----------
    frame : Frame or MultiClassFrame
    methods : sequence of str
        Perception methods ("uncal", "pw-cal", "obj-cal", "roq-cal"); without a calibrator only
        "uncal" is made.
    calibrator : PerceptionCalibrator or MultiClassCalibrator, optional
        Fitted. A :class:`~perception.calibration.MultiClassCalibrator` perceives each of its
        classes on that class's layer and merges the per-class Perceptions
        (:meth:`perception.Perception.merge`, in the calibrator's class order; a one-class
        calibrator's Perception is returned unmerged, so it equals the single-class result).
        Without a calibrator every layer is perceived uncalibrated, as its own class.

    Returns
    -------
    dict of str to Perception

    Raises
    ------
    ValueError
        When a frame of several classes meets a single-class calibrator, or lacks a class of
        the MultiClassCalibrator (naming the class).
    """

    frame = check_log_frame(frame, "frame")
    methods = tuple(methods)
    if is_multi_calibrator(calibrator):
        per_class = [_perceive_one(_class_layer(frame, name), methods, cal)
                     for name, cal in zip(calibrator.classes, calibrator.calibrators)]
    elif calibrator is None and is_multi_class(frame):
        per_class = [_perceive_one(layer, methods, None) for layer in frame.layers]
    else:
        return _perceive_one(_single_class_frame(frame, calibrator), methods, calibrator)
    if len(per_class) == 1:
        return per_class[0]
    return {m: perception.Perception.merge([p[m] for p in per_class]) for m in per_class[0]}


def _class_layer(frame, name: str):
    """The layer of class ``name`` (a one-class Frame must be of that class)."""
    if is_multi_class(frame):
        if name not in frame.classes:
            raise ValueError(f"frame holds no layer of class {name!r} (it holds "
                             f"{list(frame.classes)}); the calibrator needs every class it "
                             "calibrates")
        return frame.for_class(name)
    if frame.object_class != name:
        raise ValueError(f"frame is of class {frame.object_class!r}; the calibrator needs a "
                         f"layer of class {name!r}")
    return frame


def cost_map_risk(perception, corridors, t: int = 0) -> np.ndarray:
    """The paper's cost-map baseline of a Perception, over every class.

    For a Perception made from one grid, :func:`calperun_plan.validate.cost_map_risk` of it;
    for a merged one (grid None), the per-class cost-map sums
    (:func:`calperun_plan.validate.cost_map_sums` of each part's grid) added, then clipped to
    [0, 1] like the single-class baseline.

    Raises
    ------
    ValueError
        When a Perception (or a part) has no grid.
    """

    if perception.grid is not None:
        return validate.cost_map_risk(perception.grid, corridors, t)
    parts = perception.parts
    if not parts or any(p.grid is None for p in parts):
        raise ValueError("perception must come from a grid (or merge Perceptions that do) for "
                         "a cost map")
    total = sum(validate.cost_map_sums(p.grid, corridors, t) for p in parts)
    return np.minimum(total, 1.0)


def method_perceiver(method: str, calibrator=None):
    """A function ``frame -> Perception`` for one method, as the validation perceives.

    Parameters
    ----------
    method : str
    calibrator : PerceptionCalibrator or MultiClassCalibrator, optional
        Needed for every method but "uncal".

    Raises
    ------
    ValueError
        Naming the method when it needs a calibrator, or ROQ maps, that are not there.
    """
    if method != "uncal" and calibrator is None:
        raise ValueError(f"method {method!r} needs a fitted calibrator")
    if method == "roq-cal" and not has_roq(calibrator):
        raise ValueError("method 'roq-cal' needs a calibrator with the ROQ maps (fit them with "
                         "PerceptionCalibrator.fit_roq, or fit with roq=True)")
    return lambda frame: perceive_methods(frame, (method,), calibrator)[method]


def frame_extent(frame) -> tuple[float, float, float, float]:
    """Metric bounds of a logged frame's grid (its first layer's for a MultiClassFrame)."""
    frame = check_log_frame(frame, "frame")
    return (frame.layers[0] if is_multi_class(frame) else frame).grid().extent


def log_calibrator(dataset, candidates=None, **settings):
    """An unfitted calibrator for planning on ``dataset``'s frames.

    :func:`calperun_plan.validate.planning_calibrator` for a single-class dataset; for frames of
    several classes, a :class:`~perception.calibration.MultiClassCalibrator` of one such
    calibrator per class (in the frames' class order), each of its own class.

    Parameters
    ----------
    dataset : Dataset or sequence of Frame or MultiClassFrame
        Its first frame decides the classes and the grid.
    candidates : CorridorSet, optional
    **settings
        Passed to every :func:`~calperun_plan.validate.planning_calibrator`.
    """

    first = check_log_frame(dataset[0], "dataset")
    extent = frame_extent(first)
    if not is_multi_class(first):
        return validate.planning_calibrator(candidates, extent, **settings)
    return MultiClassCalibrator([validate.planning_calibrator(candidates, extent, object_class=c,
                                                     **settings) for c in first.classes])
