"""A probabilistic BEV segmentation simulator over real (or synthetic) pedestrian tracks.

One *sequence* is one drive: an ego follows a straight or gently curved path at a constant speed
through a world made of pedestrian scene tiles (ETH/UCY scenes with random time offsets,
rotations and mirroring) placed beside the road and, now and then, across it. Every ``dt`` the ego
logs a *frame*: for t = 0..T the ground-truth pedestrians (centres, disc footprints, ids stable
over the sequence, occupancy rasters), all in the ego frame at t = 0 like FIERY's future
predictions, and a simulated model output with the failure modes of a real one (see
:class:`~perception.scenes.settings.SimulatorSettings`):

* detection probability falling with distance and occlusion, correlated over frames;
* each detected pedestrian a blob (core plus a textured halo wider than the object) of too much
  mass (overconfident presence), displaced by an error larger along the distance axis than across
  it and growing with distance faster than the blob's own spread;
* false positives (depth ghosts and strays), faint blobs where pedestrians were missed, and a
  spatially correlated background;
* future timesteps extrapolated with a noisy velocity, with growing spread and fading mass.

With ``settings.vehicles`` set, the drive also has cars (:mod:`perception.scenes.vehicles`:
lanes each way, parked cars, crossing streets), and every frame is a
:class:`~perception.io.MultiClassFrame` of the pedestrian frame above and a vehicle frame
(blurred boxes, location errors larger along a car's heading than across it, missed far
cars, false positives; ground-truth boxes), sharing the ego poses.

Blob intensities ``lambda`` add up and become probabilities as ``p = 1 - (1 - b) exp(-lambda)``
(b the background), so overlapping blobs saturate below 1 instead of being clipped. Blobs are
rendered on local patches and scattered with one ``bincount`` per frame; correlated fields are
low-resolution noise upsampled bilinearly.

Randomness: frame i of sequence k depends only on ``(seed, k, i)``; the vehicles draw from
streams of their own, so turning them on leaves the pedestrian layer as it was.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.special import ndtr

from perception.grid import BEVGrid
from perception.io import Frame, MultiClassFrame, write_dataset
from perception.scenes.eth_ucy import SceneTracks, load_scenes
from perception.scenes.render import gaussian_patches
from perception.scenes.settings import KNOWN_SCENES, SimulatorSettings
from perception.scenes.synthetic import random_walker_scene
from perception.scenes.vehicles import build_vehicle_world, path_point, vehicle_layer
from perception.validation import integer

#: Scene sources :func:`simulate_frames` accepts.
SOURCES = ("eth-ucy", "synthetic")

_VIEW_MARGIN = 20.0  # metres of tiles beyond the grid's corner distance
_N_SYNTHETIC_SCENES = 4


# ------------------------------------------------------------------------------------------------
def simulate_frames(n_frames: int, source: str = "eth-ucy", seed: int = 0,
                    settings: SimulatorSettings | None = None, data_dir=None
                    ) -> Iterator[Frame | MultiClassFrame]:
    """Simulated frames with ground truth, sequence after sequence.

    Parameters
    ----------
    n_frames : int
        Number of frames; sequences of ``settings.sequence_length`` frames, the last one cut.
    source : {"eth-ucy", "synthetic"}, default="eth-ucy"
        Real ETH/UCY pedestrian tracks, or random walkers (no data files needed).
    seed : int, default=0
        Non-negative seed; the same seed and settings give identical frames.
    settings : SimulatorSettings, optional
        Defaults to ``SimulatorSettings()``.
    data_dir : path-like, optional
        Folder of the ETH/UCY files (see :func:`perception.scenes.eth_ucy.default_data_dir`).

    Returns
    -------
    iterator of perception.io.Frame or perception.io.MultiClassFrame
        Frames of pedestrians; with ``settings.vehicles`` set, multi-class frames of a
        pedestrian and a vehicle layer (``frame.for_class("vehicle")``), sharing the ego.

    Raises
    ------
    ValueError
        On a bad argument (raised by this call, before any frame is made).
    """
    # Validate and load now, not at the first next() of a generator.
    n_frames, seed, settings = _check_args(n_frames, source, seed, settings)
    scenes = _scene_library(source, settings, data_dir)
    return _frames(n_frames, source, seed, settings, scenes)


def _frames(n_frames, source, seed, settings, scenes) -> Iterator[Frame | MultiClassFrame]:
    length = settings.sequence_length
    for k in range(math.ceil(n_frames / length)):
        n = min(length, n_frames - k * length)
        yield from _sequence_frames(k, n, source, seed, settings, scenes)


def simulate_dataset(path, n_frames: int, source: str = "eth-ucy", seed: int = 0,
                     settings: SimulatorSettings | None = None, data_dir=None, *,
                     progress: bool = False, overwrite: bool = False,
                     encoding: str = "logit16") -> Path:
    """Simulate frames and write them as a logged dataset (see :mod:`perception.io`).

    The metadata holds the source, seed and ``settings.to_dict()``, so
    ``SimulatorSettings.from_dict(open_dataset(path).metadata["simulator"])`` recovers them.
    With ``settings.vehicles`` set the frames are multi-class (pedestrian and vehicle layers),
    which needs a store that holds several classes.

    Parameters
    ----------
    path : path-like
        Store to create.
    n_frames, source, seed, settings, data_dir :
        As in :func:`simulate_frames`.
    progress : bool, default=False
        Show a progress bar.
    overwrite : bool, default=False
        Replace an existing store.
    encoding : {"logit16x", "logit16", "float32"}, default="logit16x"
        How probabilities are stored (see :func:`perception.io.write_dataset`).

    Returns
    -------
    pathlib.Path
    """
    n_frames, seed, settings = _check_args(n_frames, source, seed, settings)
    frames = simulate_frames(n_frames, source, seed, settings, data_dir)
    meta = {"source": source, "seed": seed, "simulator": settings.to_dict()}
    return write_dataset(path, frames, meta, overwrite=overwrite, progress=progress,
                         total=n_frames, encoding=encoding)


def _check_args(n_frames, source, seed, settings):
    n_frames = integer(n_frames, "n_frames", minimum=1)
    if source not in SOURCES:
        raise ValueError(f"source must be one of {SOURCES}, got {source!r}")
    seed = integer(seed, "seed", minimum=0)
    settings = SimulatorSettings() if settings is None else settings
    if not isinstance(settings, SimulatorSettings):
        raise TypeError(f"settings must be a SimulatorSettings, got {type(settings).__name__}")
    return n_frames, seed, settings


def _scene_library(source, settings, data_dir) -> list[SceneTracks] | None:
    if source == "synthetic":
        return None  # generated per sequence
    scenes = load_scenes(settings.dt, data_dir)
    if settings.scene_weights is not None:
        missing = sorted(set(settings.scene_weights) - {s.name for s in scenes}
                         - set(KNOWN_SCENES))
        if missing:
            raise ValueError(f"settings.scene_weights names unknown scenes {missing}")
    return scenes


# ------------------------------------------------------------------------------------------------
@dataclass
class _World:
    """One drive: pedestrians in world coordinates over the sequence, and the ego path."""

    xy: np.ndarray       # (S, P, 2), row r is sequence time index r - 1 (row 0: before frame 0)
    ids: np.ndarray      # (P,)
    radii: np.ndarray    # (P,)
    speed: float         # m/s
    curvature: float     # 1/m
    detect_latent: np.ndarray  # (P,) standard normal, persistent part of detection
    dt: float            # seconds per time index

    def ego_pose(self, tau) -> tuple[np.ndarray, np.ndarray]:
        """World position (..., 2) and heading (...) of the ego at sequence time index ``tau``."""
        s = self.speed * np.asarray(tau, dtype=float) * self.dt
        return _path_point(s, self.curvature), self.curvature * s


_path_point = path_point  # the road geometry lives with the vehicles' lanes


def _rotation(theta):
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s], [s, c]])


def _build_world(rng, n_rows, source, settings, scenes) -> _World:
    st = settings
    speed = float(rng.uniform(*st.ego_speed_range))
    curvature = 0.0
    if rng.random() >= st.straight_fraction:
        curvature = float(rng.uniform(-st.max_curvature, st.max_curvature))
    half_diag = _reach(st)
    s_lo, s_hi = -half_diag, speed * st.dt * n_rows + half_diag

    placements = []  # (s, lateral)
    for side in (1.0, -1.0):
        s = s_lo + rng.uniform(0, st.sidewalk_spacing[1])
        while s < s_hi:
            placements.append((s, side * rng.uniform(*st.sidewalk_offset)))
            s += rng.uniform(*st.sidewalk_spacing)
    s = s_lo + rng.uniform(0, st.crossing_spacing[1])
    while s < s_hi:
        placements.append((s, rng.uniform(-st.crossing_offset, st.crossing_offset)))
        s += rng.uniform(*st.crossing_spacing)

    if source == "synthetic":
        library = [random_walker_scene(rng, n_rows, st.dt, name=f"synthetic{i}")
                   for i in range(_N_SYNTHETIC_SCENES)]
        weights = np.ones(len(library))
    else:
        library = scenes
        if st.scene_weights is None:
            weights = np.ones(len(library))
        else:
            weights = np.array([st.scene_weights.get(sc.name, 1.0) for sc in library])
    weights = weights / weights.sum()

    blocks, ids = [], []
    next_id = 0
    for s, lateral in placements:
        scene = library[rng.choice(len(library), p=weights)]
        offset = int(rng.integers(0, max(scene.n_steps - n_rows, 0) + 1))
        rows = scene.xy[offset: offset + n_rows]
        present = ~np.all(np.isnan(rows[..., 0]), axis=0)
        theta = rng.uniform(0, 2 * np.pi)
        mirror = rng.random() < 0.5
        if not present.any():
            continue
        local = rows[:, present] - scene.centre
        if mirror:
            local = local * np.array([1.0, -1.0])
        pos = _path_point(s, curvature)
        heading = curvature * s
        anchor = pos + lateral * np.array([-np.sin(heading), np.cos(heading)])
        world = local @ _rotation(theta).T + anchor
        if len(rows) < n_rows:  # scene shorter than the drive: absent afterwards
            world = np.concatenate([world, np.full((n_rows - len(rows), *world.shape[1:]),
                                                   np.nan)])
        blocks.append(world)
        ids.append(np.arange(next_id, next_id + world.shape[1]))
        next_id += world.shape[1]
    if blocks:
        xy = np.concatenate(blocks, axis=1)
        ids = np.concatenate(ids)
    else:
        xy, ids = np.full((n_rows, 0, 2), np.nan), np.zeros(0, dtype=np.int64)
    radii = rng.uniform(*st.pedestrian_radius, size=len(ids))
    latent = rng.standard_normal(len(ids))
    return _World(xy, ids.astype(np.int64), radii, speed, curvature, latent, st.dt)


# ------------------------------------------------------------------------------------------------
def simulate_sequence(index: int, n_frames: int, source: str = "eth-ucy", seed: int = 0,
                      settings: SimulatorSettings | None = None,
                      scenes: list[SceneTracks] | None = None, data_dir=None
                      ) -> Iterator[Frame | MultiClassFrame]:
    """The first ``n_frames`` frames of sequence ``index`` (see :func:`simulate_frames`).

    Parameters
    ----------
    index : int
        Sequence number; sequence ``index`` of a seed is the same whatever else is simulated.
    n_frames : int
        Frames to yield, at most ``settings.sequence_length``.
    source, seed, settings, data_dir :
        As in :func:`simulate_frames`.
    scenes : list of SceneTracks, optional
        Preloaded ETH/UCY scenes (loaded from ``data_dir`` when omitted).

    Yields
    ------
    perception.io.Frame or perception.io.MultiClassFrame
    """
    n_frames, seed, settings = _check_args(n_frames, source, seed, settings)
    index = integer(index, "index", minimum=0)
    if n_frames > settings.sequence_length:
        raise ValueError(f"n_frames must be <= settings.sequence_length "
                         f"({settings.sequence_length}), got {n_frames}")
    if source == "eth-ucy" and scenes is None:
        scenes = _scene_library(source, settings, data_dir)
    return _sequence_frames(index, n_frames, source, seed, settings, scenes)


def _sequence_frames(index, n_frames, source, seed, settings, scenes
                     ) -> Iterator[Frame | MultiClassFrame]:
    n_t = settings.n_timesteps
    # One row before frame 0 (for velocities), then frames and their future timesteps.
    n_rows = settings.sequence_length + n_t
    world = _build_world(np.random.default_rng([seed, index, 0]), n_rows, source, settings,
                         scenes)
    name = f"{source}-s{seed}-{index:04d}"
    renderer = _Renderer.get(settings)
    vehicles = None
    if settings.vehicles is not None:
        # Streams of their own, so that the pedestrian layer is the frame without vehicles.
        vehicles = build_vehicle_world(np.random.default_rng([seed, index, 2]), n_rows,
                                       world.speed, world.curvature, settings.dt,
                                       _reach(settings), settings.vehicles)
    for i in range(n_frames):
        rng = np.random.default_rng([seed, index, 1, i])
        frame = _simulate_frame(world, i, rng, settings, renderer, name)
        if vehicles is not None:
            pos, yaw = world.ego_pose(i)
            layer = vehicle_layer(vehicles, i, np.random.default_rng([seed, index, 3, i]),
                                  settings, renderer, name, pos, float(yaw), frame.ego_poses,
                                  world.speed)
            frame = MultiClassFrame([frame, layer])
        yield frame


def _reach(st: SimulatorSettings) -> float:
    """Metres around the ego that a drive's world is simulated for."""
    h, w = st.grid_shape
    return 0.5 * math.hypot(h, w) * st.resolution + _VIEW_MARGIN


# ------------------------------------------------------------------------------------------------
def _to_ego(world: _World, i: int, st: SimulatorSettings):
    """World pedestrians at rows i .. i + T + 1 in the ego frame of frame i (row i + 1)."""
    pos, yaw = world.ego_pose(i)
    rot = _rotation(-yaw)
    rows = world.xy[i: i + st.n_timesteps + 1]  # row i is one step before frame i
    local = (rows - pos) @ rot.T
    taus = np.arange(i, i + st.n_timesteps)
    epos, eyaw = world.ego_pose(taus)
    poses = np.column_stack([(epos - pos) @ rot.T, eyaw - yaw])
    return local, poses


def _simulate_frame(world, i, rng, st: SimulatorSettings, renderer, name) -> Frame:
    local, poses = _to_ego(world, i, st)
    past, traj = local[0], local[1:]  # traj[t] = positions at timestep t of this frame
    grid = renderer.grid
    x_min, x_max, y_min, y_max = grid.extent

    # ---- ground truth per timestep
    gt_objects, gt_radii, gt_ids, occupancy = [], [], [], np.zeros(
        (st.n_timesteps, *st.grid_shape), dtype=bool)
    for t in range(st.n_timesteps):
        p = traj[t]
        r = world.radii
        keep = ~np.isnan(p[:, 0])
        keep &= (p[:, 0] > x_min - r) & (p[:, 0] < x_max + r)
        keep &= (p[:, 1] > y_min - r) & (p[:, 1] < y_max + r)
        gt_objects.append(p[keep])
        gt_radii.append(r[keep])
        gt_ids.append(world.ids[keep])
        renderer.rasterise_discs(occupancy[t], p[keep], r[keep])

    # ---- which pedestrians the model sees at t = 0
    now = traj[0]
    inside = ~np.isnan(now[:, 0])
    inside &= (now[:, 0] > x_min) & (now[:, 0] < x_max) & (now[:, 1] > y_min) & (
        now[:, 1] < y_max)
    idx = np.flatnonzero(inside)
    g = now[idx]
    dist = np.hypot(g[:, 0], g[:, 1])
    p_det = st.detect_probability / (1.0 + np.exp((dist - st.detect_range) / st.detect_falloff))
    p_det *= (1.0 - st.occlusion_factor) ** _occluders(g, dist, st.occlusion_radius)
    rho = math.sqrt(st.detection_persistence)
    z = rho * world.detect_latent[idx] + math.sqrt(1 - rho * rho) * rng.standard_normal(len(idx))
    detected = ndtr(z) < p_det

    # velocity the model extrapolates with: true recent velocity plus noise
    vel = np.zeros_like(g)
    prev = past[idx]
    nxt = traj[1][idx] if st.n_timesteps > 1 else np.full_like(g, np.nan)
    have_prev = ~np.isnan(prev[:, 0])
    vel[have_prev] = (g[have_prev] - prev[have_prev]) / st.dt
    use_next = ~have_prev & ~np.isnan(nxt[:, 0])
    vel[use_next] = (nxt[use_next] - g[use_next]) / st.dt
    vel += rng.normal(0.0, st.velocity_error_sd, size=vel.shape)

    # location error, radial / tangential
    radial, tangent = _axes(g, dist)
    sd_r = st.radial_error_sd + st.radial_error_growth * dist
    sd_t = st.tangential_error_sd + st.tangential_error_growth * dist
    scale = np.where(rng.random(len(idx)) < st.outlier_probability, st.outlier_scale, 1.0)
    e_r = st.radial_bias_growth * dist + scale * sd_r * rng.standard_normal(len(idx))
    e_t = scale * sd_t * rng.standard_normal(len(idx))
    centre0 = g + e_r[:, None] * radial + e_t[:, None] * tangent

    conf_median = st.confidence_near + (st.confidence_far - st.confidence_near) * dist / 50.0
    conf = np.maximum(conf_median, 0.05) * np.exp(st.confidence_spread
                                                  * rng.standard_normal(len(idx)))

    blobs = _Blobs()
    det = np.flatnonzero(detected)
    miss = np.flatnonzero(~detected)
    blobs.add_objects(centre0[det], vel[det], conf[det], st, kind="detected")
    peaks = np.exp(rng.uniform(*np.log(st.missed_peak), size=len(miss)))
    blobs.add_objects(centre0[miss], vel[miss], peaks, st, kind="missed")

    # false positives: depth ghosts of detected pedestrians and strays anywhere
    n_fp = rng.poisson(st.false_positive_rate)
    if n_fp:
        ghost = rng.random(n_fp) < st.ghost_fraction if len(det) else np.zeros(n_fp, bool)
        fp_pos = np.empty((n_fp, 2))
        fp_vel = np.zeros((n_fp, 2))
        n_ghost = int(ghost.sum())
        if n_ghost:
            src = det[rng.integers(0, len(det), size=n_ghost)]
            shift = rng.uniform(*st.ghost_offset, size=n_ghost) * rng.choice([-1.0, 1.0],
                                                                           size=n_ghost)
            base = centre0[src]
            fp_pos[ghost] = base + shift[:, None] * _axes(base, np.hypot(*base.T))[0]
            fp_vel[ghost] = vel[src]
        n_stray = n_fp - n_ghost
        if n_stray:
            rr = 50.0 * np.sqrt(rng.random(n_stray))
            aa = rng.uniform(0, 2 * np.pi, n_stray)
            fp_pos[~ghost] = np.column_stack([rr * np.cos(aa), rr * np.sin(aa)])
        fp_conf = st.fp_confidence * np.exp(st.fp_confidence_spread * rng.standard_normal(n_fp))
        blobs.add_objects(fp_pos, fp_vel, fp_conf, st, kind="detected")

    probs, centres = renderer.render(blobs, rng)
    return Frame(probs=probs, gt_occupancy=occupancy, gt_objects=gt_objects, sequence=name,
                 ego_speed=world.speed, centres=centres, gt_radii=gt_radii, gt_ids=gt_ids,
                 ego_poses=poses, resolution=st.resolution, origin=st.origin, dt=st.dt)


def _axes(points, dist):
    """Unit radial (away from the ego) and tangential (to its left) vectors, (n, 2) each."""
    safe = np.maximum(dist, 1e-6)[:, None]
    radial = np.where(dist[:, None] > 1e-6, points / safe, np.array([1.0, 0.0]))
    tangent = np.column_stack([-radial[:, 1], radial[:, 0]])
    return radial, tangent


def _occluders(points, dist, radius) -> np.ndarray:
    """Number of nearer pedestrians whose angular shadow (half-width asin(r/d)) covers each."""
    n = len(points)
    if n < 2:
        return np.zeros(n)
    bearing = np.arctan2(points[:, 1], points[:, 0])
    half = np.arcsin(np.minimum(1.0, radius / np.maximum(dist, 1e-6)))
    diff = np.abs((bearing[:, None] - bearing[None, :] + np.pi) % (2 * np.pi) - np.pi)
    nearer = dist[None, :] < dist[:, None]
    return ((diff < half[None, :]) & nearer).sum(axis=1)


# ------------------------------------------------------------------------------------------------
class _Blobs:
    """Gaussian blobs to render, collected over timesteps (metres, ego frame of t = 0)."""

    def __init__(self):
        self.parts = []  # (t, means (n,2), covs (n,2,2), amount (n,), kind, texture, heat)

    def add_objects(self, centre0, vel, level, st: SimulatorSettings, kind: str):
        """Blobs of objects at all timesteps. ``level`` is mass / S_exp, or peak for missed."""
        if len(centre0) == 0:
            return
        for t in range(st.n_timesteps):
            mean = centre0 + t * st.dt * vel
            d = np.hypot(mean[:, 0], mean[:, 1])
            radial, tangent = _axes(mean, d)
            grow = (st.spread_growth * t) ** 2
            var_r = (st.blob_radial_sd + st.blob_radial_growth * d) ** 2 + grow
            var_t = (st.blob_tangential_sd + st.blob_tangential_growth * d) ** 2 + grow
            cov = (var_r[:, None, None] * radial[:, :, None] * radial[:, None, :]
                   + var_t[:, None, None] * tangent[:, :, None] * tangent[:, None, :])
            fade = st.confidence_decay ** t
            if kind == "missed":
                scale2 = st.missed_spread_scale ** 2
                self.parts.append((t, mean, cov * scale2, level * fade, "peak", False, None))
                continue
            mass = st.expected_size * level * fade
            self.parts.append((t, mean, cov, (1 - st.halo_fraction) * mass, "mass", False,
                               0.95 * (1.0 - np.exp(-2.0 * level * fade))))
            if st.halo_fraction > 0:
                self.parts.append((t, mean, cov * st.halo_scale ** 2, st.halo_fraction * mass,
                                   "mass", True, None))


class _Renderer:
    """Grid geometry, interpolation matrices and patch rendering for one settings object."""

    _cache: dict = {}

    def __init__(self, st: SimulatorSettings):
        self.st = st
        h, w = st.grid_shape
        self.shape = (h, w)
        self.grid = BEVGrid(np.zeros((1, h, w), dtype=np.float32), st.resolution, st.origin)
        self.bg_rows = _Interp(h, st.background_correlation_length / st.resolution)
        self.bg_cols = _Interp(w, st.background_correlation_length / st.resolution)
        self.tx_rows = _Interp(h, st.halo_correlation_length / st.resolution)
        self.tx_cols = _Interp(w, st.halo_correlation_length / st.resolution)
        # Bilinear interpolation of unit-variance nodes has variance sum(w^2) per cell.
        self.tx_norm = 1.0 / np.sqrt(np.outer(self.tx_rows.sum_sq, self.tx_cols.sum_sq))

    @classmethod
    def get(cls, st: SimulatorSettings) -> _Renderer:
        key = repr(st)
        if key not in cls._cache:
            if len(cls._cache) > 8:
                cls._cache.clear()
            cls._cache[key] = cls(st)
        return cls._cache[key]

    # ---- ground truth
    def rasterise_discs(self, out: np.ndarray, centres: np.ndarray, radii: np.ndarray) -> None:
        """Set the cells of ``out`` (H, W) that a disc overlaps with positive area."""
        if len(centres) == 0:
            return
        res = self.st.resolution
        rc = self.grid.to_cell(centres)
        rad = radii / res
        half = int(math.ceil(rad.max() + 0.5))
        off = np.arange(-half, half + 1)
        base = np.rint(rc).astype(np.int64)
        rows = base[:, 0, None] + off  # (n, P)
        cols = base[:, 1, None] + off
        # distance from the centre to each cell's square (cells span +-0.5 around integers)
        dr = np.maximum(np.abs(rows - rc[:, 0, None]) - 0.5, 0.0)
        dc = np.maximum(np.abs(cols - rc[:, 1, None]) - 0.5, 0.0)
        hit = dr[:, :, None] ** 2 + dc[:, None, :] ** 2 < rad[:, None, None] ** 2
        h, w = self.shape
        rr = np.broadcast_to(rows[:, :, None], hit.shape)
        cc = np.broadcast_to(cols[:, None, :], hit.shape)
        ok = hit & (rr >= 0) & (rr < h) & (cc >= 0) & (cc < w)
        out[rr[ok], cc[ok]] = True

    # ---- model output
    def _field(self, rng, rows, cols, n_t, time_corr):
        """Standard normal node fields (n_t, nr, nc), correlated over t by ``time_corr``."""
        shape = (rows.n_nodes, cols.n_nodes)
        base = rng.standard_normal(shape)
        a = math.sqrt(time_corr)
        return a * base + math.sqrt(1 - a * a) * rng.standard_normal((n_t, *shape))

    def background(self, rng) -> np.ndarray:
        """Background probabilities (T, H, W): log-uniform between their bounds, smooth."""
        st = self.st
        nodes = ndtr(self._field(rng, self.bg_rows, self.bg_cols, st.n_timesteps,
                                 st.background_time_correlation))
        u = self.bg_cols(self.bg_rows(nodes, axis=1), axis=2)  # convex: u stays in (0, 1)
        lo, hi = np.log(st.background_range)
        return np.exp(lo + (hi - lo) * u)

    @staticmethod
    def scatter(indices, values, size) -> np.ndarray:
        """Sum ``values`` into a flat array of ``size`` at ``indices`` (lists of 1-D arrays)."""
        return _scatter(indices, values, size)

    def render(self, blobs: _Blobs, rng):
        st = self.st
        n_t = st.n_timesteps
        h, w = self.shape
        background = self.background(rng)

        texture = None
        if st.halo_fraction > 0 and st.halo_texture > 0:
            tnodes = rng.standard_normal((n_t, self.tx_rows.n_nodes, self.tx_cols.n_nodes))
            texture = self.tx_cols(self.tx_rows(tnodes, axis=1), axis=2) * self.tx_norm
        size = n_t * h * w
        lam_idx, lam_val, heat_idx, heat_val = [], [], [], []
        hsd = st.centre_sd / st.resolution
        heat_cov = np.eye(2) * (st.centre_sd ** 2)
        for t, means, covs, amount, unit, textured, heat in blobs.parts:
            for sel, idx, dens, shape in self._patches(t, means, covs):
                valid = idx >= 0
                idx = idx[valid]
                if unit == "mass":
                    vals = (dens * amount[sel, None, None])[valid]
                else:  # amount is the peak value
                    vals = (shape * amount[sel, None, None])[valid]
                if textured and texture is not None:
                    sig = st.halo_texture
                    vals = vals * np.exp(sig * texture.reshape(-1)[idx] - 0.5 * sig * sig)
                lam_idx.append(idx)
                lam_val.append(vals)
            if heat is not None and st.centre_heatmap:
                covs_h = np.broadcast_to(heat_cov, covs.shape)
                for sel, idx, _, shape in self._patches(t, means, covs_h,
                                                        max_half=int(math.ceil(3.5 * hsd))):
                    valid = idx >= 0
                    heat_idx.append(idx[valid])
                    heat_val.append(np.log1p(-(shape * heat[sel, None, None])[valid]))
        lam = _scatter(lam_idx, lam_val, size).reshape(n_t, h, w)
        probs = (1.0 - (1.0 - background) * np.exp(-lam)).astype(np.float32)
        centres = None
        if st.centre_heatmap:
            heat_log = _scatter(heat_idx, heat_val, size).reshape(n_t, h, w)
            centres = (-np.expm1(heat_log)).astype(np.float32)
        return probs, centres

    def _patches(self, t, means, covs, max_half: int = 40):
        res = self.st.resolution
        return gaussian_patches(self.grid.to_cell(means), np.asarray(covs) / res ** 2,
                                self.shape, t, max_half=max_half)


def _scatter(indices, values, size) -> np.ndarray:
    """Sum ``values`` into a flat array of ``size`` at ``indices`` (lists of 1-D arrays)."""
    if not indices:
        return np.zeros(size)
    return np.bincount(np.concatenate(indices), weights=np.concatenate(values), minlength=size)


class _Interp:
    """Bilinear (along one axis) interpolation from nodes ``spacing`` cells apart to n cells.

    Applied by indexing (two nodes per cell) rather than a dense matrix product, which keeps
    it cheap and off the BLAS thread pool.
    """

    def __init__(self, n: int, spacing: float):
        spacing = max(float(spacing), 1.0)
        self.n_nodes = int(math.ceil((n - 1) / spacing)) + 2
        pos = np.arange(n) / spacing
        self.lo = np.floor(pos).astype(np.int64)
        self.frac = pos - self.lo
        self.sum_sq = (1.0 - self.frac) ** 2 + self.frac ** 2

    def __call__(self, nodes: np.ndarray, axis: int) -> np.ndarray:
        lo = np.take(nodes, self.lo, axis=axis)
        hi = np.take(nodes, self.lo + 1, axis=axis)
        shape = [1] * nodes.ndim
        shape[axis] = -1
        f = self.frac.reshape(shape)
        return lo + f * (hi - lo)
