"""A tiny nuScenes-format release written by the tests, with its world truth in closed form.

Two scenes of 12 keyframes (2 Hz). Scene "scene-turn": the ego drives a circular arc (5 m/s, yaw
rate 0.1 rad/s) with a little pitch and roll; scene "scene-straight": it drives straight along
world +y at 8 m/s. Each scene has a standing pedestrian, a walking pedestrian, one the model
misses, a car, a barrier (no class) and one pedestrian of visibility "1" (dropped by default).
Every sample also has a CAM_FRONT sample data whose ego pose is 3 m off, so reading the wrong
channel shows.

Model outputs are written in FIERY's layout by :func:`write_predictions`, rasterised here with
shapely in FIERY's own coordinates (cell [i, j] centred at x = (i - 99.5) / 2, y = (j - 99.5) / 2),
independently of the package's rasteriser and layout conversion.
"""

from __future__ import annotations

import json
import math

import numpy as np
import shapely
from shapely import affinity

N_KEYFRAMES = 12
DT = 0.5
T0_US = 1_533_151_603_547_590
RES = 0.5
N_CELLS = 200
CENTRE = 99.5
SIZE_PED = (0.6, 0.9, 1.7)    # nuScenes size: width, length, height (length != width on purpose)
SIZE_CAR = (1.9, 4.5, 1.6)


def _ego_turn(t):
    """Scene "scene-turn": ego (x, y, yaw, pitch, roll) at t seconds."""
    v, w, yaw0, x0, y0 = 5.0, 0.1, 0.3, 100.0, 200.0
    r = v / w
    yaw = yaw0 + w * t
    return (x0 + r * (math.sin(yaw) - math.sin(yaw0)), y0 - r * (math.cos(yaw) - math.cos(yaw0)),
            yaw, 0.02, -0.01)


def _ego_straight(t):
    return 500.0, 500.0 + 8.0 * t, math.pi / 2, 0.0, 0.0


SCENES = {
    "scene-turn": {
        "ego": _ego_turn, "speed": 5.0, "yaw_rate": 0.1,
        # name: (category, visibility, size, world position (t), world heading (t))
        "objects": {
            "ped-stand": ("human.pedestrian.adult", "4", SIZE_PED,
                          lambda t: (110.0, 206.0), lambda t: 1.0),
            "ped-walk": ("human.pedestrian.child", "3", SIZE_PED,
                         lambda t: (120.0 - 1.0 * t, 203.0 + 0.5 * t),
                         lambda t: math.atan2(0.5, -1.0)),
            "ped-hidden": ("human.pedestrian.adult", "1", SIZE_PED,
                           lambda t: (105.0, 198.0), lambda t: 0.0),
            "ped-missed": ("human.pedestrian.adult", "2", SIZE_PED,
                           lambda t: (95.0 + 0.8 * t, 215.0), lambda t: 0.0),
            "car": ("vehicle.car", "3", SIZE_CAR,
                    lambda t: (90.0 + 6.0 * t, 195.0 + 2.0 * t),
                    lambda t: math.atan2(2.0, 6.0) + 0.05 * t),
            "barrier": ("movable_object.barrier", "4", (2.0, 0.5, 1.0),
                        lambda t: (108.0, 202.0), lambda t: 0.0),
        },
    },
    "scene-straight": {
        "ego": _ego_straight, "speed": 8.0, "yaw_rate": 0.0,
        "objects": {
            "ped-stand": ("human.pedestrian.adult", "2", SIZE_PED,
                          lambda t: (495.0, 520.0), lambda t: -0.7),
            "ped-walk": ("human.pedestrian.adult", "4", SIZE_PED,
                         lambda t: (505.0, 510.0 - 1.0 * t), lambda t: -math.pi / 2),
            "ped-hidden": ("human.pedestrian.adult", "1", SIZE_PED,
                           lambda t: (498.0, 530.0), lambda t: 0.0),
            "ped-missed": ("human.pedestrian.adult", "2", SIZE_PED,
                           lambda t: (512.0, 515.0 + 0.5 * t), lambda t: 0.5),
            "car": ("vehicle.car", "4", SIZE_CAR,
                    lambda t: (503.0, 530.0), lambda t: 0.0),
            "barrier": ("movable_object.barrier", "4", (2.0, 0.5, 1.0),
                        lambda t: (497.0, 505.0), lambda t: 0.0),
        },
    },
}


def quat_wxyz(yaw, pitch=0.0, roll=0.0):
    """Scalar-first quaternion of intrinsic z-y-x rotations (yaw, pitch, roll), by hand."""
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    return [cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy]


def sample_token(scene, k):
    return f"sample-{scene}-{k:02d}"


def instance_token(scene, name):
    return f"inst-{scene}-{name}"


def write_release(root, version="v1.0-tiny"):
    """Write the tables of the tiny release under ``root/version``; returns that folder."""
    folder = root / version
    folder.mkdir(parents=True)
    tables = {name: [] for name in ("scene", "sample", "sample_data", "ego_pose",
                                    "calibrated_sensor", "sensor", "sample_annotation",
                                    "instance", "category", "attribute", "visibility", "log",
                                    "map")}
    tables["sensor"] = [{"token": "sensor-lidar", "channel": "LIDAR_TOP", "modality": "lidar"},
                        {"token": "sensor-cam", "channel": "CAM_FRONT", "modality": "camera"}]
    tables["calibrated_sensor"] = [
        {"token": "cs-lidar", "sensor_token": "sensor-lidar", "translation": [0.9, 0.0, 1.8],
         "rotation": [0.7, 0.0, 0.0, 0.7], "camera_intrinsic": []},
        {"token": "cs-cam", "sensor_token": "sensor-cam", "translation": [1.7, 0.0, 1.5],
         "rotation": [0.5, -0.5, 0.5, -0.5], "camera_intrinsic": [[1266, 0, 816],
                                                                  [0, 1266, 491], [0, 0, 1]]},
    ]
    tables["visibility"] = [{"token": str(i), "level": lvl, "description": lvl}
                            for i, lvl in enumerate(("v0-40", "v40-60", "v60-80", "v80-100"),
                                                    start=1)]
    tables["attribute"] = [{"token": "attr-standing", "name": "pedestrian.standing",
                            "description": ""}]
    categories = sorted({o[0] for s in SCENES.values() for o in s["objects"].values()})
    tables["category"] = [{"token": f"cat-{c}", "name": c, "description": ""}
                          for c in categories]
    for si, (scene, spec) in enumerate(SCENES.items()):
        log = f"log-{si}"
        tables["log"].append({"token": log, "logfile": f"n{si}", "vehicle": "n015",
                              "date_captured": "2018-08-01", "location": "singapore-onenorth"})
        tables["map"].append({"token": f"map-{si}", "log_tokens": [log], "category": "semantic",
                              "filename": f"maps/{si}.png"})
        samples = [sample_token(scene, k) for k in range(N_KEYFRAMES)]
        tables["scene"].append({"token": f"scene-token-{si}", "name": scene, "description": "",
                                "log_token": log, "nbr_samples": N_KEYFRAMES,
                                "first_sample_token": samples[0],
                                "last_sample_token": samples[-1]})
        for name, (cat, *_rest) in spec["objects"].items():
            tables["instance"].append({
                "token": instance_token(scene, name), "category_token": f"cat-{cat}",
                "nbr_annotations": N_KEYFRAMES,
                "first_annotation_token": f"ann-{scene}-{name}-00",
                "last_annotation_token": f"ann-{scene}-{name}-{N_KEYFRAMES - 1:02d}"})
        for k in range(N_KEYFRAMES):
            t = k * DT
            ts = T0_US + k * 500_000 + si * 100_000_000
            tables["sample"].append({"token": samples[k], "timestamp": ts,
                                     "scene_token": f"scene-token-{si}",
                                     "prev": samples[k - 1] if k else "",
                                     "next": samples[k + 1] if k + 1 < N_KEYFRAMES else ""})
            x, y, yaw, pitch, roll = spec["ego"](t)
            lid, cam = f"sd-lidar-{scene}-{k:02d}", f"sd-cam-{scene}-{k:02d}"
            tables["ego_pose"].append({"token": f"ep-{lid}", "timestamp": ts,
                                       "translation": [x, y, 1.0],
                                       "rotation": quat_wxyz(yaw, pitch, roll)})
            tables["ego_pose"].append({"token": f"ep-{cam}", "timestamp": ts + 10_000,
                                       "translation": [x + 3.0, y - 3.0, 1.0],
                                       "rotation": quat_wxyz(yaw + 0.4)})
            for sd, cs, fmt in ((lid, "cs-lidar", "pcd"), (cam, "cs-cam", "jpg")):
                kind = "lidar" if cs == "cs-lidar" else "cam"
                tables["sample_data"].append({
                    "token": sd, "sample_token": samples[k], "ego_pose_token": f"ep-{sd}",
                    "calibrated_sensor_token": cs, "timestamp": ts, "fileformat": fmt,
                    "is_key_frame": True, "height": 0, "width": 0,
                    "filename": f"samples/{sd}.{fmt}",
                    "prev": f"sd-{kind}-{scene}-{k - 1:02d}" if k else "",
                    "next": f"sd-{kind}-{scene}-{k + 1:02d}" if k + 1 < N_KEYFRAMES else ""})
            for name, (_cat, vis, size, pos, head) in spec["objects"].items():
                bx, by = pos(t)
                tables["sample_annotation"].append({
                    "token": f"ann-{scene}-{name}-{k:02d}", "sample_token": samples[k],
                    "instance_token": instance_token(scene, name),
                    "visibility_token": vis, "attribute_tokens": [],
                    "translation": [bx, by, 0.9], "size": list(size),
                    "rotation": quat_wxyz(head(t)),
                    "prev": f"ann-{scene}-{name}-{k - 1:02d}" if k else "",
                    "next": (f"ann-{scene}-{name}-{k + 1:02d}" if k + 1 < N_KEYFRAMES else ""),
                    "num_lidar_pts": 5, "num_radar_pts": 0})
    for name, records in tables.items():
        (folder / f"{name}.json").write_text(json.dumps(records))
    return folder


# ------------------------------------------------------------------------------------------------
def ego_truth(scene, k, t):
    """(x, y, yaw) of keyframe k + t's ego in keyframe k's ego frame (closed form)."""
    spec = SCENES[scene]
    tau = t * DT
    w = spec["yaw_rate"]
    if w == 0:
        return spec["speed"] * tau, 0.0, 0.0
    r = spec["speed"] / w
    return r * math.sin(w * tau), r * (1 - math.cos(w * tau)), w * tau


def object_truth(scene, name, k, t):
    """(x, y, heading) of an object at keyframe k + t in keyframe k's ego frame, by hand."""
    spec = SCENES[scene]
    ex, ey, eyaw, _, _ = spec["ego"](k * DT)
    _cat, _vis, _size, pos, head = spec["objects"][name]
    px, py = pos((k + t) * DT)
    c, s = math.cos(eyaw), math.sin(eyaw)
    dx, dy = px - ex, py - ey
    return c * dx + s * dy, -s * dx + c * dy, head((k + t) * DT) - eyaw


def footprint(x, y, heading, length, width):
    """The box's footprint polygon built with shapely's own transforms."""
    rect = shapely.box(-length / 2, -width / 2, length / 2, width / 2)
    return affinity.translate(affinity.rotate(rect, heading, origin=(0, 0), use_radians=True),
                              x, y)


def shapely_raster(polygons, rule="overlap", layout="calperun", shape=(N_CELLS, N_CELLS)):
    """Cells of the polygons, each cell tested against shapely (window around each polygon)."""
    h, w = shape
    out = np.zeros(shape, dtype=bool)
    sign = -1.0 if layout == "calperun" else 1.0  # calperun: x = (99.5 - i) res
    for poly in polygons:
        minx, miny, maxx, maxy = poly.bounds
        ii = np.arange(h)
        jj = np.arange(w)
        xs = sign * (ii - CENTRE) * RES
        ys = sign * (jj - CENTRE) * RES
        ii = ii[(xs > minx - RES) & (xs < maxx + RES)]
        jj = jj[(ys > miny - RES) & (ys < maxy + RES)]
        if not len(ii) or not len(jj):
            continue
        gi, gj = np.meshgrid(ii, jj, indexing="ij")
        cx, cy = sign * (gi - CENTRE) * RES, sign * (gj - CENTRE) * RES
        if rule == "overlap":
            cells = shapely.box(cx - RES / 2, cy - RES / 2, cx + RES / 2, cy + RES / 2)
            hit = shapely.area(shapely.intersection(poly, cells)) > 1e-12
        else:
            hit = shapely.covers(poly, shapely.points(cx, cy))
        out[gi[hit], gj[hit]] = True
    return out


def class_polygons(scene, k, t, cls="pedestrian", visible_only=True, missed=True):
    """Footprints (present-frame) of one class's objects at keyframe k + t (with the one the
    model misses unless ``missed`` is False)."""
    polys = []
    for name, (cat, vis, size, _pos, _head) in SCENES[scene]["objects"].items():
        if name == "ped-missed" and not missed:
            continue
        is_cls = cat.startswith("human.pedestrian.") if cls == "pedestrian" \
            else cat.startswith("vehicle.")
        if not is_cls or (visible_only and vis == "1"):
            continue
        x, y, h = object_truth(scene, name, k, t)
        polys.append(footprint(x, y, h, size[1], size[0]))
    return polys


def write_predictions(folder, n_future=4, *, kinds=("probs", "logits", "pt"), tokens=None,
                      seed=0):
    """One FIERY-layout file per frame's t = 0 sample, cycling through ``kinds``.

    The probabilities are 0.7 on the shapely raster (overlap rule) of the visible pedestrians
    of each timestep, in FIERY's coordinates, except "ped-missed" (0.05: below detection), plus
    a faint background and one false blob.
    Returns {token: probabilities (S, H, W) in FIERY layout}.
    """
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    written = {}
    n = 0
    for scene in SCENES:
        for k in range(N_KEYFRAMES - n_future):
            token = sample_token(scene, k)
            if tokens is not None and token not in tokens:
                continue
            probs = np.empty((n_future + 1, N_CELLS, N_CELLS))
            for t in range(n_future + 1):
                occ = shapely_raster(class_polygons(scene, k, t, missed=False), layout="fiery")
                faint = shapely_raster(class_polygons(scene, k, t), layout="fiery") & ~occ
                p = 0.001 + 0.002 * rng.random((N_CELLS, N_CELLS)) + 0.7 * occ + 0.05 * faint
                p[120:122, 60:62] = 0.3 + 0.1 * t   # a false positive blob
                probs[t] = p
            kind = kinds[n % len(kinds)]
            n += 1
            centre = probs[:, None].astype(np.float32)
            if kind == "probs":
                np.savez(folder / f"{token}.npz", segmentation=probs.astype(np.float32),
                         instance_center=centre)
            elif kind == "logits":
                # logits whose softmax channel 1 is probs: l1 - l0 = logit(p)
                l0 = rng.normal(0.0, 1.0, probs.shape)
                l1 = l0 + np.log(probs) - np.log1p(-probs)
                np.savez(folder / f"{token}.npz",
                         segmentation=np.stack([l0, l1], axis=1).astype(np.float64),
                         instance_center=centre)
            else:
                import torch

                torch.save({"segmentation": torch.from_numpy(probs.astype(np.float32)),
                            "instance_center": torch.from_numpy(centre)},
                           folder / f"{token}.pt")
            written[token] = probs
    return written
