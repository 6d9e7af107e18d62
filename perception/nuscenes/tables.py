"""The nuScenes JSON tables of ``dataroot/version/``, read directly with :mod:`json`.

The official devkit is not a dependency (it pins old numpy); this module reads the documented
schema (nuscenes-devkit ``docs/schema_nuscenes.md``) itself. Every table is a JSON list of
records keyed by ``token``. The tables the ingester needs must be present; ``attribute``, ``log``
and ``map`` are read when present (they carry no geometry the ingester uses).

Poses: ``translation`` is (x, y, z) in metres in the log's global frame; ``rotation`` is a unit
quaternion stored scalar-first (w, x, y, z).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

#: Tables the ingester reads; a missing one is an error.
REQUIRED_TABLES = ("scene", "sample", "sample_data", "ego_pose", "calibrated_sensor", "sensor",
                   "sample_annotation", "instance", "category", "visibility")
#: Tables read when present.
OPTIONAL_TABLES = ("attribute", "log", "map")
#: Sensor channel whose keyframe sample data defines the ego pose of a sample (as in FIERY).
EGO_CHANNEL = "LIDAR_TOP"


def quaternion_yaw(q):
    """Yaw (rotation about z, radians in [-pi, pi]) of scalar-first (w, x, y, z) quaternions.

    The yaw is the heading of the rotated x axis projected onto the ground plane, i.e. the first
    angle of the intrinsic z-y-x Euler decomposition (what pyquaternion calls ``yaw``).

    Parameters
    ----------
    q : array_like of shape (4,) or (n, 4)
        Quaternions (w, x, y, z); they need not be exactly unit length.

    Returns
    -------
    float or ndarray of shape (n,)
    """
    arr = np.asarray(q, dtype=float)
    if arr.shape[-1:] != (4,) or arr.ndim > 2:
        raise ValueError(f"q must have shape (4,) or (n, 4), got {arr.shape}")
    quats = arr.reshape(-1, 4)
    if len(quats) == 0:
        return np.zeros(0)
    try:
        rot = Rotation.from_quat(quats, scalar_first=True)
    except TypeError:  # scipy < 1.14 has no scalar_first: reorder to (x, y, z, w)
        rot = Rotation.from_quat(quats[:, [1, 2, 3, 0]])
    m = rot.as_matrix()
    yaw = np.arctan2(m[:, 1, 0], m[:, 0, 0])
    return float(yaw[0]) if arr.ndim == 1 else yaw


class NuScenesTables:
    """The JSON tables of one nuScenes release, indexed by token.

    Parameters
    ----------
    dataroot : str or path-like
        Folder holding the release folder (e.g. ``/data/nuscenes``).
    version : str
        Release folder inside ``dataroot`` (e.g. ``"v1.0-mini"``, ``"v1.0-trainval"``).

    Attributes
    ----------
    tables : dict of str to list of dict
        The records of every table read, in file order.
    by_token : dict of str to dict of str to dict
        For each table, its records keyed by token.

    Raises
    ------
    ValueError
        If the version folder does not exist, a required table is missing or is not a JSON list
        of records with tokens, or a reference between tables is dangling.
    """

    def __init__(self, dataroot, version: str):
        if not isinstance(version, str) or not version:
            raise TypeError(f"version must be a non-empty str, got {version!r}")
        self.dataroot = Path(dataroot)
        self.version = version
        self.folder = self.dataroot / version
        if not self.folder.is_dir():
            raise ValueError(f"version folder {str(self.folder)!r} does not exist (check "
                             "--dataroot and --version)")
        self.tables: dict[str, list[dict]] = {}
        for name in REQUIRED_TABLES + OPTIONAL_TABLES:
            path = self.folder / f"{name}.json"
            if not path.is_file():
                if name in REQUIRED_TABLES:
                    raise ValueError(f"table {name!r} is missing: no {name}.json in "
                                     f"{str(self.folder)!r}")
                continue
            self.tables[name] = _read_table(path, name)
        self.by_token = {name: {r["token"]: r for r in records}
                         for name, records in self.tables.items()}
        self._yaws: dict[str, dict[str, float]] = {}
        self._index()

    # ----------------------------------------------------------------------------------------
    def _index(self) -> None:
        """Per-sample annotations and ego sample data; the channel of every calibrated sensor."""
        channel_of = {}
        for cs in self.tables["calibrated_sensor"]:
            sensor = self._get("sensor", cs.get("sensor_token"), "calibrated_sensor", cs)
            channel_of[cs["token"]] = sensor.get("channel")
        self.annotations_of: dict[str, list[dict]] = {s: [] for s in self.by_token["sample"]}
        for ann in self.tables["sample_annotation"]:
            self._get("sample", ann.get("sample_token"), "sample_annotation", ann)
            self.annotations_of[ann["sample_token"]].append(ann)
        self.ego_data_of: dict[str, dict] = {}
        for sd in self.tables["sample_data"]:
            if not sd.get("is_key_frame", False):
                continue
            channel = channel_of.get(sd.get("calibrated_sensor_token"))
            if channel is None:
                self._get("calibrated_sensor", sd.get("calibrated_sensor_token"),
                          "sample_data", sd)
            if channel == EGO_CHANNEL:
                self.ego_data_of[sd["sample_token"]] = sd

    def _get(self, table: str, token, referrer: str, record: dict) -> dict:
        try:
            return self.by_token[table][token]
        except (KeyError, TypeError):
            raise ValueError(f"{referrer} record {record.get('token')!r} refers to {table} "
                             f"token {token!r}, which is not in {table}.json") from None

    def yaw(self, table: str, record: dict) -> float:
        """Yaw of a record's ``rotation`` (``ego_pose`` or ``sample_annotation``).

        The yaws of a whole table are computed in one vectorised call on first use.
        """
        if table not in self._yaws:
            records = self.tables[table]
            try:
                quats = np.array([r["rotation"] for r in records], dtype=float).reshape(-1, 4)
            except (KeyError, TypeError, ValueError) as exc:
                raise ValueError(f"table {table!r}: every record needs a 'rotation' of four "
                                 f"numbers ({exc!r})") from exc
            yaws = quaternion_yaw(quats) if len(quats) else np.zeros(0)
            self._yaws[table] = dict(zip((r["token"] for r in records), yaws.tolist()))
        return self._yaws[table][record["token"]]

    def get(self, table: str, token: str) -> dict:
        """The record of ``table`` with ``token`` (``ValueError`` naming both if absent)."""
        if table not in self.by_token:
            raise ValueError(f"table {table!r} was not read")
        try:
            return self.by_token[table][token]
        except KeyError:
            raise ValueError(f"token {token!r} is not in table {table!r}") from None

    # ----------------------------------------------------------------------------------------
    def scene_samples(self, scene: dict) -> list[dict]:
        """The samples (keyframes) of ``scene`` in time order, following the ``next`` links."""
        out, token, seen = [], scene.get("first_sample_token"), set()
        while token:
            if token in seen:
                raise ValueError(f"scene {scene.get('name')!r}: the sample chain loops at "
                                 f"{token!r}")
            seen.add(token)
            sample = self._get("sample", token, "scene", scene)
            out.append(sample)
            token = sample.get("next")
        return out

    def ego_sample_data(self, sample: dict) -> dict:
        """The keyframe ``LIDAR_TOP`` sample data of ``sample``."""
        try:
            return self.ego_data_of[sample["token"]]
        except KeyError:
            raise ValueError(f"sample {sample['token']!r} has no key-frame {EGO_CHANNEL} "
                             "sample_data") from None

    def ego_pose(self, sample_data: dict) -> dict:
        """The ego pose record of a sample data record."""
        return self._get("ego_pose", sample_data.get("ego_pose_token"), "sample_data",
                         sample_data)

    def category_name(self, annotation: dict) -> str:
        """Category name (e.g. ``"human.pedestrian.adult"``) of an annotation."""
        inst = self._get("instance", annotation.get("instance_token"), "sample_annotation",
                         annotation)
        return self._get("category", inst.get("category_token"), "instance", inst)["name"]

    def __repr__(self) -> str:
        return (f"NuScenesTables({str(self.folder)!r}, scenes={len(self.tables['scene'])}, "
                f"samples={len(self.tables['sample'])})")


def _read_table(path: Path, name: str) -> list[dict]:
    try:
        records = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"table {name!r} ({str(path)!r}) could not be read as JSON: "
                         f"{exc}") from exc
    if not isinstance(records, list) or not all(isinstance(r, dict) and "token" in r
                                                 for r in records):
        raise ValueError(f"table {name!r} ({str(path)!r}) must be a JSON list of records "
                         "with a 'token'")
    return records
