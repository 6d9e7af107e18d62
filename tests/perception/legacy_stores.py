"""Tiny stores as the single-class writer of format versions 1 and 2 wrote them.

``data/store_v1`` (``encoding="float32"``) and ``data/store_v2`` (``encoding="logit16"``) were
written by :func:`write_legacy` with the library as it was before multi-class stores (format
version 3) existed, and are kept in the repository: reading them checks that old stores open
unchanged, and writing :func:`legacy_frames` again checks that single-class writing still
produces the same files byte for byte. The frames are closed-form (no random generator), so
they stay the same whatever numpy version rebuilds them.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from perception.io import Frame

DATA = Path(__file__).resolve().parent / "data"
#: Fixture folder of each encoding (the version it writes: float32 1, logit16 2).
LEGACY = {"float32": DATA / "store_v1", "logit16": DATA / "store_v2"}
LEGACY_METADATA = {"note": "fixture", "seed": 3}
T, H, W = 2, 4, 5


def legacy_frames() -> list[Frame]:
    """Three frames of two sequences with every optional array, some timesteps empty."""
    k = np.arange(T * H * W, dtype=np.float64).reshape(T, H, W)
    frames = []
    for i in range(3):
        probs = ((k * 37 + 11 * i) % 41) / 40.0  # 0, 1 and values between
        probs[0, 0, 0] = 1e-6 * (i + 1)  # a small probability (kept relative by logit16)
        centres = ((k * 13 + 5 * i) % 17) / 16.0
        occ = ((k + i) % 3) == 0
        counts = [(i + t) % 3 for t in range(T)]
        objects = [np.array([[0.5 * j - i, 0.25 * t + j] for j in range(n)]).reshape(n, 2)
                   for t, n in enumerate(counts)]
        radii = [0.3 + 0.1 * np.arange(n) for n in counts]
        ids = [np.arange(n, dtype=np.int64) + 10 * i for n in counts]
        poses = np.array([[0.0, 0.0, 0.0], [1.5 + i, 0.1, 0.05 * i]])
        frames.append(Frame(probs=probs.astype(np.float32), gt_occupancy=occ,
                            gt_objects=objects, sequence="ab"[i // 2],
                            ego_speed=2.0 + i, centres=centres.astype(np.float32),
                            gt_radii=radii, gt_ids=ids, ego_poses=poses, resolution=0.5,
                            origin=(1.5, 2.0), dt=0.5))
    return frames


def write_legacy(path, encoding: str) -> Path:
    """Write :func:`legacy_frames` as the fixture of ``encoding`` is written."""
    from perception.io import write_dataset

    return write_dataset(path, legacy_frames(), LEGACY_METADATA, encoding=encoding)


def store_files(path) -> dict[str, bytes]:
    """Every file of a store, by its path inside the store."""
    path = Path(path)
    return {str(f.relative_to(path)): f.read_bytes() for f in sorted(path.rglob("*"))
            if f.is_file()}
