"""Keyframe ground truth in the present ego frame, and box rasterisation.

Conventions (FIERY's, ``fiery/data.py``):

- The ego frame of a keyframe is the ego pose of its key-frame ``LIDAR_TOP`` sample data,
  rotated by its yaw only (pitch and roll dropped): x forward, y left, metres.
- Future keyframes (2 Hz in nuScenes, so ``dt = 0.5`` s) are expressed in the PRESENT keyframe's
  ego frame: a pedestrian standing still in the world stays put in these coordinates while the
  ego drives away from it.
- A box's footprint is the rectangle of its ``size`` = (width, length, height): ``length`` along
  its heading (the yaw of its ``rotation``), ``width`` across.
- Annotations of visibility token ``"1"`` (0-40 % visible in the cameras) are dropped by default,
  as FIERY does.
- Classes come from category-name prefixes: ``human.pedestrian.*`` -> pedestrian and
  ``vehicle.*`` -> vehicle (:data:`DEFAULT_CLASSES`, configurable).

Rasterisation (:func:`rasterise_boxes`) is exact, with one of two rules: ``"overlap"`` (default)
marks every cell whose square the box overlaps with positive area, the rule the library's
simulator uses for its disc footprints; ``"centre"`` marks the cells whose centre lies inside or
on the box. FIERY itself fills the polygon of the box's corners rounded to cell indices
(``cv2.fillPoly``), which lies between the two: it marks the centre-rule cells plus most cells
along the box's edges.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from perception.nuscenes.tables import NuScenesTables

#: Category-name prefixes of each class (a category belongs to the first class it matches).
DEFAULT_CLASSES: dict[str, tuple[str, ...]] = {
    "pedestrian": ("human.pedestrian.",),
    "vehicle": ("vehicle.",),
}
#: Visibility tokens dropped by default: "1" is 0-40 % visible (FIERY's filter).
DEFAULT_DROP_VISIBILITY = ("1",)
RASTER_RULES = ("overlap", "centre")
RADIUS_RULES = ("equal_area", "inscribed", "circumscribed")


def wrap_angle(a):
    """Angles wrapped to [-pi, pi)."""
    return (np.asarray(a, dtype=float) + np.pi) % (2 * np.pi) - np.pi


# ------------------------------------------------------------------------------------------------
@dataclass(eq=False)
class Boxes:
    """Ground-truth boxes of one timestep: ground-plane footprints in an ego frame.

    Parameters
    ----------
    centres : array_like of shape (n, 2)
        Box centres (x, y), metres.
    headings : array_like of shape (n,)
        Yaw of each box's length axis, radians, in the same frame.
    lengths, widths : array_like of shape (n,)
        Footprint side along and across the heading, metres (> 0).
    tokens : sequence of str
        Instance token of each box (the same object keeps its token over time).
    classes : sequence of str
        Class of each box (e.g. ``"pedestrian"``).
    categories : sequence of str
        nuScenes category name of each box.
    visibility : sequence of str
        Visibility token of each box ("1" to "4").
    """

    centres: np.ndarray
    headings: np.ndarray
    lengths: np.ndarray
    widths: np.ndarray
    tokens: tuple[str, ...] = ()
    classes: tuple[str, ...] = ()
    categories: tuple[str, ...] = ()
    visibility: tuple[str, ...] = ()

    def __post_init__(self):
        self.centres = np.asarray(self.centres, dtype=float).reshape(-1, 2)
        n = len(self.centres)
        self.headings = np.asarray(self.headings, dtype=float).reshape(-1)
        self.lengths = np.asarray(self.lengths, dtype=float).reshape(-1)
        self.widths = np.asarray(self.widths, dtype=float).reshape(-1)
        for name in ("headings", "lengths", "widths"):
            if getattr(self, name).shape != (n,):
                raise ValueError(f"{name} must have {n} entries like centres")
        if not (np.isfinite(self.centres).all() and np.isfinite(self.headings).all()):
            raise ValueError("box centres and headings must be finite")
        if not (np.all(self.lengths > 0) and np.all(self.widths > 0)):
            raise ValueError("box lengths and widths must be finite and > 0")
        for name in ("tokens", "classes", "categories", "visibility"):
            values = tuple(getattr(self, name)) or ("",) * n
            if len(values) != n:
                raise ValueError(f"{name} must have {n} entries like centres")
            setattr(self, name, values)

    def __len__(self) -> int:
        return len(self.centres)

    def select(self, mask) -> Boxes:
        """The boxes where ``mask`` (bool, shape (n,)) is true."""
        m = np.asarray(mask, dtype=bool).reshape(-1)
        idx = np.flatnonzero(m)
        return Boxes(self.centres[m], self.headings[m], self.lengths[m], self.widths[m],
                     *(tuple(seq[i] for i in idx) for seq in (self.tokens, self.classes,
                                                             self.categories, self.visibility)))

    def corners(self) -> np.ndarray:
        """Footprint corners, shape (n, 4, 2), counter-clockwise from front-left."""
        c, s = np.cos(self.headings), np.sin(self.headings)
        u = np.stack([c, s], axis=-1)            # along the length
        v = np.stack([-s, c], axis=-1)           # across, to the left
        a = (self.lengths / 2)[:, None]
        b = (self.widths / 2)[:, None]
        signs = ((1, 1), (-1, 1), (-1, -1), (1, -1))
        return np.stack([self.centres + sa * a * u + sb * b * v for sa, sb in signs], axis=1)

    def radii(self, rule: str = "equal_area") -> np.ndarray:
        """Radius of a disc standing for each box, metres.

        Parameters
        ----------
        rule : {"equal_area", "inscribed", "circumscribed"}
            ``"equal_area"``: sqrt(length * width / pi), the disc of the box's area, so the
            footprint area (what occupancy counts) is kept; ``"inscribed"``: half the short side;
            ``"circumscribed"``: half the diagonal.
        """
        if rule == "equal_area":
            return np.sqrt(self.lengths * self.widths / np.pi)
        if rule == "inscribed":
            return np.minimum(self.lengths, self.widths) / 2
        if rule == "circumscribed":
            return np.hypot(self.lengths, self.widths) / 2
        raise ValueError(f"rule must be one of {RADIUS_RULES}, got {rule!r}")


@dataclass(eq=False)
class KeyframeGroundTruth:
    """Ground truth of one keyframe and its future keyframes, in the keyframe's ego frame.

    Attributes
    ----------
    scene : str
        Scene name (the frame's sequence).
    sample_tokens : list of str
        Sample token of t = 0 and of each future keyframe.
    boxes : list of Boxes
        Boxes of the configured classes that passed the visibility filter, per timestep.
    ego_poses : ndarray of shape (T, 3)
        Ego (x, y, yaw) at each keyframe in the t = 0 ego frame (row 0 is zeros).
    ego_speed : float
        Ground-plane ego speed at t = 0, m/s.
    times : ndarray of shape (T,)
        Seconds since t = 0 of each keyframe (about 0.5 s apart).
    dropped_visibility : dict of str to int
        Annotations dropped by the visibility filter, per class (over all timesteps).
    """

    scene: str
    sample_tokens: list[str]
    boxes: list[Boxes]
    ego_poses: np.ndarray
    ego_speed: float
    times: np.ndarray
    dropped_visibility: dict = field(default_factory=dict)


# ------------------------------------------------------------------------------------------------
def class_of(category: str, classes: Mapping[str, tuple[str, ...]] = DEFAULT_CLASSES
             ) -> str | None:
    """The class whose category prefixes match ``category`` first, or None."""
    for name, prefixes in classes.items():
        if any(category.startswith(p) for p in prefixes):
            return name
    return None


def pose_xy_yaw(tables: NuScenesTables, table: str, pose: dict) -> tuple[np.ndarray, float]:
    """Ground-plane position (x, y) and yaw of a record of ``table`` (ego pose or box)."""
    t = np.asarray(pose["translation"], dtype=float).reshape(3)
    return t[:2].copy(), tables.yaw(table, pose)


def to_ego(points, ego_xy, ego_yaw: float) -> np.ndarray:
    """Global ground-plane points (..., 2) in the ego frame at ``ego_xy`` with ``ego_yaw``."""
    d = np.asarray(points, dtype=float) - np.asarray(ego_xy, dtype=float)
    c, s = np.cos(ego_yaw), np.sin(ego_yaw)
    # rotate by -yaw: R(yaw)^T d
    return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], axis=-1)


def ego_speed(tables: NuScenesTables, sample_data: dict) -> float:
    """Ground-plane ego speed at a sample data record, m/s.

    A central difference over the neighbouring records of the same sensor (``prev`` and
    ``next``: the 20 Hz lidar sweeps in a full release), a one-sided one at either end.
    """
    chain = [sample_data]
    if sample_data.get("prev"):
        chain.insert(0, tables.get("sample_data", sample_data["prev"]))
    if sample_data.get("next"):
        chain.append(tables.get("sample_data", sample_data["next"]))
    if len(chain) < 2:
        raise ValueError(f"sample_data {sample_data['token']!r} has no neighbour to measure "
                         "the ego speed from")
    a, b = tables.ego_pose(chain[0]), tables.ego_pose(chain[-1])
    seconds = (float(b["timestamp"]) - float(a["timestamp"])) * 1e-6
    if not seconds > 0:
        raise ValueError(f"ego poses around sample_data {sample_data['token']!r} do not "
                         "increase in time")
    dist = np.hypot(*(np.asarray(b["translation"][:2], float)
                      - np.asarray(a["translation"][:2], float)))
    return float(dist / seconds)


def keyframe_ground_truth(tables: NuScenesTables, scene: dict, samples: list[dict], k: int,
                          n_future: int, *,
                          classes: Mapping[str, tuple[str, ...]] = DEFAULT_CLASSES,
                          drop_visibility=DEFAULT_DROP_VISIBILITY) -> KeyframeGroundTruth:
    """Ground truth of keyframe ``k`` of a scene and its ``n_future`` successors.

    Parameters
    ----------
    tables : NuScenesTables
    scene : dict
        The scene record.
    samples : list of dict
        The scene's samples in time order (:meth:`NuScenesTables.scene_samples`).
    k : int
        Position of the present keyframe in ``samples``; ``k + n_future`` must be inside.
    n_future : int
        Number of future keyframes.
    classes : mapping of str to tuple of str, default=DEFAULT_CLASSES
        Category-name prefixes per class; annotations of no class are left out.
    drop_visibility : sequence of str, default=("1",)
        Visibility tokens whose annotations are dropped (counted per class in
        ``dropped_visibility``).

    Returns
    -------
    KeyframeGroundTruth
    """
    if not 0 <= k or k + n_future >= len(samples):
        raise ValueError(f"keyframe {k} of scene {scene.get('name')!r} does not have "
                         f"{n_future} future keyframes ({len(samples)} keyframes)")
    drop = {str(v) for v in drop_visibility}   # tokens are strings: 1 means "1"
    window = samples[k: k + n_future + 1]
    ego_data = [tables.ego_sample_data(s) for s in window]
    poses = [tables.ego_pose(sd) for sd in ego_data]
    xy0, yaw0 = pose_xy_yaw(tables, "ego_pose", poses[0])
    t0 = float(poses[0]["timestamp"])
    ego_poses = np.zeros((len(window), 3))
    boxes, dropped = [], Counter()
    for t, (sample, pose) in enumerate(zip(window, poses)):
        xy, yaw = pose_xy_yaw(tables, "ego_pose", pose)
        ego_poses[t, :2] = to_ego(xy, xy0, yaw0)
        ego_poses[t, 2] = wrap_angle(yaw - yaw0)
        rows = []
        for ann in tables.annotations_of[sample["token"]]:
            category = tables.category_name(ann)
            cls = class_of(category, classes)
            if cls is None:
                continue
            vis = str(ann.get("visibility_token", ""))
            if vis in drop:
                dropped[cls] += 1
                continue
            bxy, byaw = pose_xy_yaw(tables, "sample_annotation", ann)
            width, length = float(ann["size"][0]), float(ann["size"][1])
            rows.append((to_ego(bxy, xy0, yaw0), wrap_angle(byaw - yaw0), length, width,
                         ann["instance_token"], cls, category, vis))
        if rows:
            c, h, ln, w, tok, cl, cat, vi = zip(*rows)
            boxes.append(Boxes(np.array(c), np.array(h), np.array(ln), np.array(w),
                               tok, cl, cat, vi))
        else:
            boxes.append(Boxes(np.zeros((0, 2)), [], [], []))
    ego_poses[0] = 0.0
    times = np.array([(float(p["timestamp"]) - t0) * 1e-6 for p in poses])
    return KeyframeGroundTruth(
        scene=str(scene["name"]), sample_tokens=[s["token"] for s in window], boxes=boxes,
        ego_poses=ego_poses, ego_speed=ego_speed(tables, ego_data[0]), times=times,
        dropped_visibility=dict(dropped))


# ------------------------------------------------------------------------------------------------
def rasterise_boxes(boxes: Boxes, shape, resolution: float = 0.5, origin=(99.5, 99.5),
                    rule: str = "overlap") -> np.ndarray:
    """Cells of a BEV grid covered by box footprints.

    Parameters
    ----------
    boxes : Boxes
        Footprints in the grid's ego frame.
    shape : tuple of int
        Grid shape (H, W).
    resolution : float, default=0.5
        Cell side, metres.
    origin : tuple of float, default=(99.5, 99.5)
        Fractional (row, col) of the ego (see :class:`perception.BEVGrid`: the centre of cell
        (i, j) is x = (origin_row - i) * resolution, y = (origin_col - j) * resolution).
    rule : {"overlap", "centre"}
        ``"overlap"``: cells whose square meets a box with positive area (a separating-axis
        test, exact); ``"centre"``: cells whose centre lies inside or on a box.

    Returns
    -------
    ndarray of bool, shape (H, W)
    """
    if rule not in RASTER_RULES:
        raise ValueError(f"rule must be one of {RASTER_RULES}, got {rule!r}")
    h, w = (int(v) for v in shape)
    out = np.zeros((h, w), dtype=bool)
    r0, c0 = float(origin[0]), float(origin[1])
    res = float(resolution)
    half = res / 2
    for centre, heading, length, width in zip(boxes.centres, boxes.headings, boxes.lengths,
                                              boxes.widths):
        cs, sn = abs(np.cos(heading)), abs(np.sin(heading))
        a, b = length / 2, width / 2
        ex, ey = a * cs + b * sn, a * sn + b * cs      # half extents of the bounding box
        # candidate rows/cols: cells whose centre is within half a cell of the bounding box
        i_lo = max(int(np.floor(r0 - (centre[0] + ex) / res)) - 1, 0)
        i_hi = min(int(np.ceil(r0 - (centre[0] - ex) / res)) + 1, h - 1)
        j_lo = max(int(np.floor(c0 - (centre[1] + ey) / res)) - 1, 0)
        j_hi = min(int(np.ceil(c0 - (centre[1] - ey) / res)) + 1, w - 1)
        if i_lo > i_hi or j_lo > j_hi:
            continue
        ii = np.arange(i_lo, i_hi + 1)
        jj = np.arange(j_lo, j_hi + 1)
        dx = ((r0 - ii) * res - centre[0])[:, None]
        dy = ((c0 - jj) * res - centre[1])[None, :]
        c, s = np.cos(heading), np.sin(heading)
        du = dx * c + dy * s          # cell centre along the box's length axis
        dv = -dx * s + dy * c         # and across it
        if rule == "centre":
            hit = (np.abs(du) <= a) & (np.abs(dv) <= b)
        else:
            # positive-area overlap of two rectangles: no separating axis among the four edge
            # normals (strict inequalities: touching edges give zero area)
            proj = half * (cs + sn)   # half projection of a cell onto either box axis
            hit = ((np.abs(dx) < half + ex) & (np.abs(dy) < half + ey)
                   & (np.abs(du) < a + proj) & (np.abs(dv) < b + proj))
        out[i_lo:i_hi + 1, j_lo:j_hi + 1] |= hit
    return out


def boxes_on_grid(boxes: Boxes, shape, resolution: float = 0.5, origin=(99.5, 99.5)
                  ) -> np.ndarray:
    """Which boxes overlap the grid's area with positive area, bool of shape (n,)."""
    h, w = (int(v) for v in shape)
    r0, c0 = float(origin[0]), float(origin[1])
    res = float(resolution)
    # grid rectangle: x in [(r0 - h + 0.5) res, (r0 + 0.5) res], likewise y
    gx, gy = (r0 - (h - 1) / 2) * res, (c0 - (w - 1) / 2) * res
    hx, hy = h * res / 2, w * res / 2
    cs, sn = np.abs(np.cos(boxes.headings)), np.abs(np.sin(boxes.headings))
    a, b = boxes.lengths / 2, boxes.widths / 2
    dx, dy = boxes.centres[:, 0] - gx, boxes.centres[:, 1] - gy
    c, s = np.cos(boxes.headings), np.sin(boxes.headings)
    du, dv = dx * c + dy * s, -dx * s + dy * c
    return ((np.abs(dx) < hx + a * cs + b * sn) & (np.abs(dy) < hy + a * sn + b * cs)
            & (np.abs(du) < a + hx * cs + hy * sn) & (np.abs(dv) < b + hx * sn + hy * cs))
