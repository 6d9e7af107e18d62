"""nuScenes-format ground truth and FIERY-style model outputs -> logged datasets.

Reads the JSON tables of a nuScenes release directly (no devkit), builds each keyframe's ground
truth in its ego frame with FIERY's conventions, reads one model-output file per sample token and
writes a :mod:`perception.io` store. See :func:`ingest_nuscenes` (``calperun ingest nuscenes``).
"""

from perception.nuscenes.ground_truth import (
    DEFAULT_CLASSES,
    DEFAULT_DROP_VISIBILITY,
    Boxes,
    KeyframeGroundTruth,
    boxes_on_grid,
    class_of,
    keyframe_ground_truth,
    rasterise_boxes,
    to_ego,
)
from perception.nuscenes.ingest import IngestSummary, ingest_nuscenes, nuscenes_ground_truth
from perception.nuscenes.predictions import (
    convert_layout,
    load_prediction,
    prediction_path,
    to_fiery_layout,
)
from perception.nuscenes.tables import NuScenesTables, quaternion_yaw

__all__ = [
    "DEFAULT_CLASSES", "DEFAULT_DROP_VISIBILITY", "Boxes", "IngestSummary",
    "KeyframeGroundTruth", "NuScenesTables", "boxes_on_grid", "class_of", "convert_layout",
    "ingest_nuscenes", "keyframe_ground_truth", "load_prediction", "nuscenes_ground_truth",
    "prediction_path", "quaternion_yaw", "rasterise_boxes", "to_ego", "to_fiery_layout",
]
