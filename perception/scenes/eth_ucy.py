"""Real pedestrian tracks of the ETH and UCY scenes, resampled to a regular time step.

The files are tab-separated ``frame_id ped_id x y`` rows, metres in each scene's world frame, one
row every 0.4 s (frame ids step by 10). A track is split wherever a pedestrian's frame ids jump by
more than one step, and resampling interpolates linearly inside each piece only, never across such
a gap.

Where the files live: ``data_dir`` arguments win; otherwise the full data set next to a source
checkout (``<checkout>/../shared/data/eth_ucy``), if present; otherwise the small sample packaged
with this library (``perception/data/``, see its ``ETH_UCY_README.md``).
"""

from __future__ import annotations

import functools
import gzip
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from perception.validation import positive

#: Seconds between rows of the original files.
FRAME_PERIOD = 0.4
#: Step of the frame ids between consecutive rows.
FRAME_STEP = 10

_PACKAGED = Path(__file__).resolve().parents[1] / "data"
# The full data set beside a source checkout: <checkout>/../shared/data/eth_ucy.
_SHARED = Path(__file__).resolve().parents[3] / "shared" / "data" / "eth_ucy"
_PACKAGED_PREFIX = "eth_ucy_"


@dataclass(frozen=True, eq=False)
class Track:
    """One pedestrian's positions over an uninterrupted stretch of time.

    Attributes
    ----------
    ped_id : int
        The pedestrian's id in its scene file (a pedestrian split at a gap gives several tracks
        with the same ``ped_id``).
    times : ndarray of shape (n,)
        Seconds, increasing.
    xy : ndarray of shape (n, 2)
        Positions in metres, scene frame.
    """

    ped_id: int
    times: np.ndarray
    xy: np.ndarray

    def __len__(self) -> int:
        return len(self.times)


@dataclass(frozen=True, eq=False)
class SceneTracks:
    """All tracks of one scene on a regular time grid, as a dense array.

    Attributes
    ----------
    name : str
    dt : float
        Seconds between time indices.
    start : int
        Time index of row 0: row k is time ``(start + k) * dt``.
    xy : ndarray of shape (K, J, 2)
        Position of track j at row k, NaN where the track is absent.
    ped_ids : ndarray of int, shape (J,)
        ``ped_id`` of each track column.
    """

    name: str
    dt: float
    start: int
    xy: np.ndarray
    ped_ids: np.ndarray

    @property
    def n_steps(self) -> int:
        """Number of time rows K."""
        return self.xy.shape[0]

    @property
    def centre(self) -> np.ndarray:
        """Midpoint of the bounding box of all positions, metres."""
        valid = self.xy[~np.isnan(self.xy[..., 0])]
        return 0.5 * (valid.min(axis=0) + valid.max(axis=0))

    def counts(self) -> np.ndarray:
        """Number of pedestrians present at each row, shape (K,)."""
        return (~np.isnan(self.xy[..., 0])).sum(axis=1)


def packaged_data_dir() -> Path:
    """The small ETH/UCY sample shipped with the package (works without a source checkout)."""
    return _PACKAGED


def default_data_dir() -> Path:
    """The full ETH/UCY folder next to a source checkout if present, else the packaged sample."""
    if _SHARED.is_dir() and any(_SHARED.glob("*.txt")):
        return _SHARED
    return _PACKAGED


def _scene_files(data_dir: Path) -> dict[str, Path]:
    files = {}
    for path in sorted(data_dir.iterdir()):
        name = path.name
        if name.startswith("LICENSE") or name.startswith("ETH_UCY"):
            continue
        if name.endswith(".txt.gz"):
            stem = name[: -len(".txt.gz")]
        elif name.endswith(".txt"):
            stem = name[: -len(".txt")]
        else:
            continue
        if data_dir == _PACKAGED:
            if not stem.startswith(_PACKAGED_PREFIX):
                continue
            stem = stem[len(_PACKAGED_PREFIX):]
        files[stem] = path
    return files


def scene_names(data_dir=None) -> list[str]:
    """Names of the scenes available in ``data_dir`` (default: :func:`default_data_dir`)."""
    return list(_scene_files(_data_dir(data_dir)))


def _data_dir(data_dir) -> Path:
    d = default_data_dir() if data_dir is None else Path(data_dir)
    if not d.is_dir():
        raise ValueError(f"data_dir {str(d)!r} is not a directory")
    return d


def read_rows(path) -> np.ndarray:
    """The ``frame_id ped_id x y`` rows of a track file (plain or gzipped), shape (n, 4).

    Raises
    ------
    ValueError
        If the file is missing, has a row without four numeric columns, or non-finite values.
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"path {str(path)!r} is not a file")
    opener = gzip.open if path.suffix == ".gz" else open
    try:
        with opener(path, "rt") as fh:
            rows = np.loadtxt(fh, dtype=float, ndmin=2)
    except ValueError as exc:
        raise ValueError(f"path {str(path)!r}: not a table of 'frame_id ped_id x y' rows "
                         f"({exc})") from exc
    if rows.size == 0:
        return np.empty((0, 4))
    if rows.shape[1] != 4:
        raise ValueError(f"path {str(path)!r}: expected 4 columns, got {rows.shape[1]}")
    if not np.all(np.isfinite(rows)):
        raise ValueError(f"path {str(path)!r} contains NaN or infinite values")
    return rows


def tracks_from_rows(rows, frame_period: float = FRAME_PERIOD,
                     frame_step: int = FRAME_STEP) -> list[Track]:
    """Split ``frame_id ped_id x y`` rows into gap-free tracks.

    Parameters
    ----------
    rows : array_like of shape (n, 4)
    frame_period : float, default=0.4
        Seconds between consecutive frame ids ``frame_step`` apart.
    frame_step : int, default=10
        Difference of consecutive frame ids of one uninterrupted track.

    Returns
    -------
    list of Track
        Ordered by pedestrian id then time. A pedestrian whose frame ids jump by more than
        ``frame_step`` gives one track per uninterrupted piece.

    Raises
    ------
    ValueError
        If a pedestrian has two rows with the same frame id.
    """
    rows = np.asarray(rows, dtype=float).reshape(-1, 4)
    frame_period = positive(frame_period, "frame_period")
    frame_step = positive(frame_step, "frame_step")
    order = np.lexsort((rows[:, 0], rows[:, 1]))
    rows = rows[order]
    tracks = []
    for pid in np.unique(rows[:, 1]):
        r = rows[rows[:, 1] == pid]
        steps = np.diff(r[:, 0])
        if np.any(steps <= 0):
            raise ValueError(f"rows: pedestrian {pid:g} has duplicate frame ids")
        # A jump longer than one step (with slack for float ids) starts a new piece.
        cuts = np.flatnonzero(steps > 1.5 * frame_step) + 1
        for piece in np.split(r, cuts):
            times = piece[:, 0] * (frame_period / frame_step)
            tracks.append(Track(int(pid), times, piece[:, 2:4].copy()))
    return tracks


def resample(track: Track, dt: float = 0.5) -> Track | None:
    """Linear interpolation of a gap-free track at the multiples of ``dt`` it spans.

    Returns
    -------
    Track or None
        Times ``k * dt`` for every integer k with ``times[0] <= k * dt <= times[-1]``; None
        when the track spans no such instant.
    """
    dt = positive(dt, "dt")
    eps = 1e-9 * max(1.0, abs(track.times[-1]))
    k0 = int(np.ceil((track.times[0] - eps) / dt))
    k1 = int(np.floor((track.times[-1] + eps) / dt))
    if k1 < k0:
        return None
    grid = np.arange(k0, k1 + 1) * dt
    grid = np.clip(grid, track.times[0], track.times[-1])  # only absorbs rounding at the ends
    xy = np.column_stack([np.interp(grid, track.times, track.xy[:, 0]),
                          np.interp(grid, track.times, track.xy[:, 1])])
    return Track(track.ped_id, np.arange(k0, k1 + 1) * dt, xy)


def dense_scene(name: str, tracks, dt: float) -> SceneTracks:
    """Stack resampled tracks (times on the ``dt`` grid) into a :class:`SceneTracks`."""
    tracks = [t for t in tracks if t is not None and len(t)]
    if not tracks:
        raise ValueError(f"scene {name!r} has no track spanning a multiple of dt={dt}")
    idx = [np.rint(t.times / dt).astype(np.int64) for t in tracks]
    start = min(int(i[0]) for i in idx)
    stop = max(int(i[-1]) for i in idx) + 1
    xy = np.full((stop - start, len(tracks), 2), np.nan)
    for j, (t, i) in enumerate(zip(tracks, idx)):
        xy[i - start, j] = t.xy
    return SceneTracks(name, float(dt), start, xy, np.array([t.ped_id for t in tracks]))


@functools.lru_cache(maxsize=64)
def _load_scene_cached(path: str, dt: float) -> SceneTracks:
    tracks = tracks_from_rows(read_rows(path))
    name = Path(path).name.split(".")[0].removeprefix(_PACKAGED_PREFIX)
    return dense_scene(name, [resample(t, dt) for t in tracks], dt)


def load_scene(name: str, dt: float = 0.5, data_dir=None) -> SceneTracks:
    """One ETH/UCY scene resampled to ``dt`` (cached per file and ``dt``).

    Parameters
    ----------
    name : str
        Scene name, one of :func:`scene_names` (e.g. ``"biwi_eth"``).
    dt : float, default=0.5
        Seconds between time rows.
    data_dir : path-like, optional
        Folder of the track files (default: :func:`default_data_dir`).

    Returns
    -------
    SceneTracks
    """
    dt = positive(dt, "dt")
    files = _scene_files(_data_dir(data_dir))
    if name not in files:
        raise ValueError(f"name {name!r} is not a scene in {sorted(files)}")
    scene = _load_scene_cached(str(files[name]), dt)
    return scene


def load_scenes(dt: float = 0.5, data_dir=None) -> list[SceneTracks]:
    """Every scene of ``data_dir`` resampled to ``dt``."""
    return [load_scene(n, dt, data_dir) for n in scene_names(data_dir)]


def write_sample(source_dir, out_dir, max_seconds: dict[str, float] | None = None) -> list[Path]:
    """Write the packaged sample: track files rounded to 1 cm, gzipped, optionally cut short.

    This is how ``perception/data/eth_ucy_*.txt.gz`` were made from the full data.

    Parameters
    ----------
    source_dir : path-like
        Folder of the original ``*.txt`` files.
    out_dir : path-like
        Destination folder.
    max_seconds : dict, optional
        Per scene, keep only rows within this many seconds of the scene's first row.

    Returns
    -------
    list of Path
        The files written.
    """
    source_dir, out_dir = Path(source_dir), Path(out_dir)
    written = []
    for name, path in _scene_files(source_dir).items():
        rows = read_rows(path)
        limit = (max_seconds or {}).get(name)
        if limit is not None:
            t = rows[:, 0] * (FRAME_PERIOD / FRAME_STEP)
            rows = rows[t <= t.min() + limit]
        text = "".join(f"{int(f)}\t{int(p)}\t{x:.2f}\t{y:.2f}\n" for f, p, x, y in rows)
        out = out_dir / f"{_PACKAGED_PREFIX}{name}.txt.gz"
        tmp = out.with_name(out.name + ".tmp")
        with gzip.GzipFile(tmp, "wb", compresslevel=9, mtime=0) as fh:
            fh.write(text.encode())
        tmp.replace(out)
        written.append(out)
    return written
