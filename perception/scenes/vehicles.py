"""Vehicles for the BEV simulator: lanes around the ego, vehicle motion, box rasterising.

The road follows the ego's path (a straight line or a circle arc from the origin along x). A
lane is the path offset sideways by a fixed distance: the ego drives at offset 0, lanes in its
direction lie to its right (negative offsets, one lane width apart), oncoming lanes to its left,
and parked cars stand along the kerb beyond the outermost lane. Crossing streets meet the road
at right angles now and then, and a short platoon of cars crosses each one, timed to pass ahead
of the ego. Vehicles do not interact (no car-following, no yielding): every moving car keeps its
lane speed, and all cars of one lane share it, so cars of a lane never run into each other.

A vehicle's footprint is an oriented ``length`` x ``width`` box centred on its position, its
long axis along the direction of travel. Ground-truth occupancy is the set of cells the box
overlaps with positive area (:func:`rasterise_boxes`), as discs do for pedestrians.

The model's output for vehicles (one frame's vehicle layer) is built in :func:`vehicle_layer`:
each detected car a blurred box at a displaced centre (the displacement larger along the car's
heading than across it), missed cars faint and wide, false positives anywhere.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.special import expit, logit, ndtr

from perception.scenes.render import box_patches, gaussian_patches
from perception.store.frame import Frame

#: Kinds of vehicle, indexed by :attr:`VehicleWorld.kind`.
KINDS = ("same-direction", "oncoming", "parked", "crossing")


def path_point(s, curvature):
    """Point at arc length ``s`` of the path of constant ``curvature`` from the origin along x."""
    s = np.asarray(s, dtype=float)
    k = curvature
    if abs(k) < 1e-9:
        return np.stack([s, np.zeros_like(s)], axis=-1)
    return np.stack([np.sin(k * s) / k, (1.0 - np.cos(k * s)) / k], axis=-1)


def path_normal(s, curvature):
    """Unit normal (to the left of the direction of travel) at arc length ``s``."""
    heading = curvature * np.asarray(s, dtype=float)
    return np.stack([-np.sin(heading), np.cos(heading)], axis=-1)


@dataclass
class VehicleWorld:
    """The vehicles of one drive in world coordinates, row ``r`` at time ``(r - 1) * dt``.

    Attributes
    ----------
    xy : ndarray (S, V, 2)
        Centres; NaN where the vehicle is farther along the road from the ego than the
        simulated stretch reaches.
    heading : ndarray (S, V)
        Direction of travel (of the box's long axis), radians.
    length, width : ndarray (V,)
        Box sides, metres.
    speed : ndarray (V,)
        Speed along the lane (or crossing street), m/s; 0 for parked cars.
    kind : ndarray of int (V,)
        Index into :data:`KINDS`.
    ids : ndarray of int64 (V,)
        Identity, unique among the drive's vehicles.
    detect_latent : ndarray (V,)
        Standard normal, the persistent part of each vehicle's detection.
    """

    xy: np.ndarray
    heading: np.ndarray
    length: np.ndarray
    width: np.ndarray
    speed: np.ndarray
    kind: np.ndarray
    ids: np.ndarray
    detect_latent: np.ndarray


def _gaps(rng, lo, hi, spacing):
    """Positions from about ``lo`` to ``hi``, consecutive gaps uniform in ``spacing``."""
    out = []
    s = lo + rng.uniform(0.0, spacing[1])
    while s < hi:
        out.append(s)
        s += rng.uniform(*spacing)
    return np.array(out, dtype=float)


def build_vehicle_world(rng, n_rows: int, ego_speed: float, curvature: float, dt: float,
                        reach: float, vs) -> VehicleWorld:
    """Lanes, parked cars and crossing platoons of one drive (see the module docstring).

    Parameters
    ----------
    rng : numpy.random.Generator
    n_rows : int
        Rows of the world; row ``r`` is time ``(r - 1) * dt``.
    ego_speed, curvature : float
        The ego's speed (m/s) and its path's curvature (1/m).
    dt : float
        Seconds per row.
    reach : float
        Vehicles farther than this along the road (or along a crossing street) from the ego
        are left out (NaN), so that a curved road never shows one car twice.
    vs : VehicleSettings

    Returns
    -------
    VehicleWorld
    """
    k = curvature
    time = (np.arange(n_rows) - 1.0) * dt
    ego_s = ego_speed * time
    duration = time[-1] - time[0]
    s_lo, s_hi = -reach, ego_s[-1] + reach
    groups = []  # (xy (S, n, 2), heading (S, n), speed (n,), kind)

    # moving lanes: same direction to the right, oncoming to the left
    lanes = [(-j * vs.lane_width, 1.0, 0) for j in range(1, vs.same_direction_lanes + 1)]
    lanes += [(j * vs.lane_width, -1.0, 1) for j in range(1, vs.oncoming_lanes + 1)]
    for offset, sign, kind in lanes:
        v = float(rng.uniform(*vs.moving_speed))
        travel = v * duration / (1.0 - abs(k) * (abs(offset) + 1.0))
        lo, hi = (s_lo - travel, s_hi) if sign > 0 else (s_lo, s_hi + travel)
        s0 = _gaps(rng, lo, hi, vs.moving_spacing)
        lateral = offset + vs.lane_jitter * rng.standard_normal(len(s0))
        # Path arc per second that makes the speed along the offset curve exactly v.
        rate = v / (1.0 - k * lateral)
        s = s0[None, :] + sign * rate[None, :] * time[:, None]
        xy = path_point(s, k) + lateral[None, :, None] * path_normal(s, k)
        heading = k * s + (0.0 if sign > 0 else math.pi)
        xy[np.abs(s - ego_s[:, None]) > reach] = np.nan
        groups.append((xy, heading, np.full(len(s0), v), kind))

    # crossing streets, each with a platoon passing ahead of the ego
    streets = _gaps(rng, s_lo, s_hi, vs.crossing_spacing)
    for s_c in streets:
        n = int(rng.integers(1, vs.crossing_vehicles + 1))
        v = float(rng.uniform(*vs.crossing_speed))
        direction = float(rng.choice([-1.0, 1.0]))
        arrive = s_c / ego_speed if ego_speed > 0.5 else rng.uniform(time[0], time[-1])
        t_cross = arrive - rng.uniform(*vs.crossing_lead)
        behind = np.concatenate([[0.0], np.cumsum(rng.uniform(*vs.moving_spacing, size=n - 1))])
        past = v * (time[:, None] - t_cross) - behind[None, :]  # (S, n) metres past the road
        normal = path_normal(s_c, k)
        xy = path_point(s_c, k) + direction * past[..., None] * normal
        xy[np.abs(past) > reach] = np.nan
        heading = np.full(past.shape, k * s_c + direction * math.pi / 2)
        groups.append((xy, heading, np.full(n, v), 3))

    # parked cars along the kerbs, none in front of a crossing street
    kerbs = [(-(vs.same_direction_lanes + 0.5) * vs.lane_width - vs.parked_offset, 0.0)]
    if vs.parked_sides == 2:
        kerbs.append(((vs.oncoming_lanes + 0.5) * vs.lane_width + vs.parked_offset, math.pi))
    for offset, turn in kerbs[:vs.parked_sides]:
        s = _gaps(rng, s_lo, s_hi, vs.parked_spacing)
        if len(streets):
            s = s[np.min(np.abs(s[:, None] - streets[None, :]), axis=1) > vs.crossing_clearance]
        lateral = offset + vs.lane_jitter * rng.standard_normal(len(s))
        heading = k * s + turn + vs.parked_heading_sd * rng.standard_normal(len(s))
        xy = np.broadcast_to(path_point(s, k) + lateral[:, None] * path_normal(s, k),
                             (n_rows, len(s), 2)).copy()
        xy[np.abs(s[None, :] - ego_s[:, None]) > reach] = np.nan
        groups.append((xy, np.broadcast_to(heading, (n_rows, len(s))), np.zeros(len(s)), 2))

    if groups:
        xy = np.concatenate([g[0] for g in groups], axis=1)
        heading = np.concatenate([g[1] for g in groups], axis=1)
        speed = np.concatenate([g[2] for g in groups])
        kind = np.concatenate([np.full(len(g[2]), g[3], dtype=np.int64) for g in groups])
    else:
        xy, heading = np.full((n_rows, 0, 2), np.nan), np.zeros((n_rows, 0))
        speed, kind = np.zeros(0), np.zeros(0, dtype=np.int64)
    n = len(speed)
    heading = np.angle(np.exp(1j * heading))  # wrapped to (-pi, pi]
    return VehicleWorld(xy=xy, heading=heading, length=rng.uniform(*vs.length, size=n),
                        width=rng.uniform(*vs.width, size=n), speed=speed, kind=kind,
                        ids=np.arange(n, dtype=np.int64), detect_latent=rng.standard_normal(n))


# ------------------------------------------------------------------------------------------------
def rasterise_boxes(out: np.ndarray, grid, centres, headings, lengths, widths) -> None:
    """Set the cells of ``out`` (H, W) that an oriented box overlaps with positive area.

    Separating-axis test of each cell square against each box: the two overlap with positive
    area exactly when their projections on all four edge normals (the grid's two axes and the
    box's two) overlap in open intervals.

    Parameters
    ----------
    out : ndarray of bool (H, W)
        Set in place.
    grid : perception.BEVGrid
        Geometry of ``out``.
    centres : ndarray (n, 2)
        Box centres in ego metres.
    headings, lengths, widths : ndarray (n,)
        Long-axis direction (radians) and sides (metres) of each box.
    """
    centres = np.asarray(centres, dtype=float).reshape(-1, 2)
    if len(centres) == 0:
        return
    res = grid.resolution
    rc = grid.to_cell(centres)
    hl = np.asarray(lengths, dtype=float) / (2 * res)
    hw = np.asarray(widths, dtype=float) / (2 * res)
    # Rows run against x and columns against y: a rotation by pi, so the box's axes in cell
    # coordinates are its metre axes negated, which the absolute values below ignore.
    c, s = np.abs(np.cos(headings)), np.abs(np.sin(headings))
    cs, sn = np.cos(headings), np.sin(headings)
    half = int(math.ceil(np.max(np.hypot(hl, hw)) + 1.0))
    off = np.arange(-half, half + 1)
    base = np.rint(rc).astype(np.int64)
    rows = base[:, 0, None] + off
    cols = base[:, 1, None] + off
    dr = (rows - rc[:, 0, None])[:, :, None]
    dc = (cols - rc[:, 1, None])[:, None, :]
    e = lambda a: a[:, None, None]  # noqa: E731 - broadcast per box
    hit = (np.abs(dr) < 0.5 + e(hl * c + hw * s)) & (np.abs(dc) < 0.5 + e(hl * s + hw * c))
    hit &= np.abs(dr * e(cs) + dc * e(sn)) < e(hl + 0.5 * (c + s))
    hit &= np.abs(-dr * e(sn) + dc * e(cs)) < e(hw + 0.5 * (c + s))
    h, w = out.shape
    rr = np.broadcast_to(rows[:, :, None], hit.shape)
    cc = np.broadcast_to(cols[:, None, :], hit.shape)
    ok = hit & (rr >= 0) & (rr < h) & (cc >= 0) & (cc < w)
    out[rr[ok], cc[ok]] = True


def box_overlaps_grid(centres, lengths, widths, extent) -> np.ndarray:
    """Whether each box's circumscribed disc reaches into the grid's ``extent`` (bool (n,))."""
    x_min, x_max, y_min, y_max = extent
    r = 0.5 * np.hypot(lengths, widths)
    with np.errstate(invalid="ignore"):
        keep = ~np.isnan(centres[:, 0])
        keep &= (centres[:, 0] > x_min - r) & (centres[:, 0] < x_max + r)
        keep &= (centres[:, 1] > y_min - r) & (centres[:, 1] < y_max + r)
    return keep


def occluders(points, dist, radii) -> np.ndarray:
    """Number of nearer objects whose angular shadow covers each point.

    Object j casts a shadow of half-width ``asin(radii[j] / dist[j])`` seen from the ego (a
    car's shadow is as wide as the car, so the radius is per object).
    """
    n = len(points)
    if n < 2:
        return np.zeros(n)
    bearing = np.arctan2(points[:, 1], points[:, 0])
    half = np.arcsin(np.minimum(1.0, radii / np.maximum(dist, 1e-6)))
    diff = np.abs((bearing[:, None] - bearing[None, :] + np.pi) % (2 * np.pi) - np.pi)
    nearer = dist[None, :] < dist[:, None]
    return ((diff < half[None, :]) & nearer).sum(axis=1)


def detection_probability(dist, vs) -> np.ndarray:
    """Probability of detecting an unoccluded vehicle at distance ``dist`` (metres)."""
    dist = np.asarray(dist, dtype=float)
    return vs.detect_probability / (1.0 + np.exp((dist - vs.detect_range) / vs.detect_falloff))


# ------------------------------------------------------------------------------------------------
def vehicle_layer(world: VehicleWorld, i: int, rng, st, renderer, name: str, ego_pos,
                  ego_yaw: float, poses, ego_speed: float) -> Frame:
    """The vehicle :class:`~perception.io.Frame` of frame ``i`` (rows ``i .. i + T``).

    Parameters
    ----------
    world : VehicleWorld
    i : int
        Frame index in the sequence.
    rng : numpy.random.Generator
        This frame's vehicle stream.
    st : SimulatorSettings
        With ``st.vehicles`` set.
    renderer : simulator renderer
        Supplies the grid, the background field and the scatter of blob intensities.
    name : str
        Sequence name.
    ego_pos, ego_yaw :
        Ego world pose at frame ``i``; the frame's coordinates are relative to it.
    poses : ndarray (T, 3)
        The ego poses of the frame (shared with the pedestrian layer).
    ego_speed : float

    Returns
    -------
    Frame
    """
    vs = st.vehicles
    n_t = st.n_timesteps
    grid = renderer.grid
    c, s = math.cos(ego_yaw), math.sin(ego_yaw)
    rot = np.array([[c, s], [-s, c]])  # world -> ego
    rows = world.xy[i: i + n_t + 1]
    local = (rows - ego_pos) @ rot.T
    heading = np.angle(np.exp(1j * (world.heading[i: i + n_t + 1] - ego_yaw)))
    past, traj, head = local[0], local[1:], heading[1:]

    # ---- ground truth per timestep
    gt_objects, gt_boxes, gt_ids = [], [], []
    occupancy = np.zeros((n_t, *st.grid_shape), dtype=bool)
    for t in range(n_t):
        keep = box_overlaps_grid(traj[t], world.length, world.width, grid.extent)
        gt_objects.append(traj[t][keep])
        gt_boxes.append(np.column_stack([head[t][keep], world.length[keep],
                                         world.width[keep]]))
        gt_ids.append(world.ids[keep])
        rasterise_boxes(occupancy[t], grid, traj[t][keep], head[t][keep], world.length[keep],
                        world.width[keep])

    # ---- which vehicles the model sees at t = 0
    x_min, x_max, y_min, y_max = grid.extent
    now = traj[0]
    with np.errstate(invalid="ignore"):
        inside = ~np.isnan(now[:, 0]) & (now[:, 0] > x_min) & (now[:, 0] < x_max) & (
            now[:, 1] > y_min) & (now[:, 1] < y_max)
    idx = np.flatnonzero(inside)
    g, hd = now[idx], head[0][idx]
    length, width = world.length[idx], world.width[idx]
    dist = np.hypot(g[:, 0], g[:, 1])
    p_det = detection_probability(dist, vs)
    p_det = p_det * (1.0 - vs.occlusion_factor) ** occluders(g, dist, 0.5 * width)
    rho = math.sqrt(vs.detection_persistence)
    z = rho * world.detect_latent[idx] + math.sqrt(1 - rho * rho) * rng.standard_normal(len(idx))
    detected = ndtr(z) < p_det

    # velocity the model extrapolates with: the true recent one plus noise
    vel = np.zeros_like(g)
    have_prev = ~np.isnan(past[idx, 0])
    vel[have_prev] = (g[have_prev] - past[idx][have_prev]) / st.dt
    vel += rng.normal(0.0, vs.velocity_error_sd, size=vel.shape)

    # location error along / across the car's heading, heading and size errors
    along = np.column_stack([np.cos(hd), np.sin(hd)])
    across = np.column_stack([-along[:, 1], along[:, 0]])
    scale = np.where(rng.random(len(idx)) < vs.outlier_probability, vs.outlier_scale, 1.0)
    e_a = scale * (vs.along_error_sd + vs.along_error_growth * dist) * rng.standard_normal(
        len(idx))
    e_c = scale * (vs.across_error_sd + vs.across_error_growth * dist) * rng.standard_normal(
        len(idx))
    centre0 = g + e_a[:, None] * along + e_c[:, None] * across
    hd_model = hd + (vs.heading_error_sd + vs.heading_error_growth * dist) * rng.standard_normal(
        len(idx))
    size_err = vs.size_error_sd * rng.standard_normal((len(idx), 2))
    len_model = np.maximum(length + size_err[:, 0], 0.5 * length)
    wid_model = np.maximum(width + size_err[:, 1], 0.5 * width)
    median = vs.confidence_near + (vs.confidence_far - vs.confidence_near) * dist / 50.0
    peak = expit(logit(np.clip(median, 0.01, 0.99)) + vs.confidence_spread
                 * rng.standard_normal(len(idx)))

    boxes = []  # (centre0, vel, heading, length, width, peak, blur scale, heatmap?)
    det, miss = np.flatnonzero(detected), np.flatnonzero(~detected)
    boxes.append((centre0[det], vel[det], hd_model[det], len_model[det], wid_model[det],
                  peak[det], 1.0, True))
    faint = np.exp(rng.uniform(*np.log(vs.missed_peak), size=len(miss)))
    boxes.append((centre0[miss], vel[miss], hd_model[miss], len_model[miss], wid_model[miss],
                  faint, vs.missed_spread_scale, False))

    # false positives: boxes of car size anywhere within 50 m, standing still
    n_fp = int(rng.poisson(vs.false_positive_rate))
    if n_fp:
        rr = 50.0 * np.sqrt(rng.random(n_fp))
        aa = rng.uniform(0, 2 * np.pi, n_fp)
        fp = np.column_stack([rr * np.cos(aa), rr * np.sin(aa)])
        fp_peak = expit(logit(vs.fp_confidence) + vs.confidence_spread
                        * rng.standard_normal(n_fp))
        boxes.append((fp, np.zeros((n_fp, 2)), rng.uniform(-np.pi, np.pi, n_fp),
                      rng.uniform(*vs.length, size=n_fp), rng.uniform(*vs.width, size=n_fp),
                      fp_peak, 1.0, True))

    probs, centres = _render(renderer, st, boxes, rng)
    return Frame(probs=probs, gt_occupancy=occupancy, gt_objects=gt_objects, sequence=name,
                 ego_speed=ego_speed, centres=centres, gt_ids=gt_ids, gt_boxes=gt_boxes,
                 ego_poses=poses, resolution=st.resolution, origin=st.origin, dt=st.dt,
                 object_class="vehicle")


def _render(renderer, st, boxes, rng):
    """Probabilities ``1 - (1 - b) exp(-lambda)`` and the centre heatmap of the boxes.

    Every box at every timestep goes through one :func:`box_patches` call (and one
    :func:`gaussian_patches` call for the heatmap), grouped there by patch size.
    """

    vs = st.vehicles
    n_t = st.n_timesteps
    h, w = renderer.shape
    res = st.resolution
    background = renderer.background(rng)
    cols = {key: [] for key in ("mean", "heading", "length", "width", "blur", "level", "t",
                                "heat")}
    for centre0, vel, hd, length, width, peak, blur_scale, heat in boxes:
        if len(centre0) == 0:
            continue
        for t in range(n_t):
            mean = centre0 + t * st.dt * vel
            d = np.hypot(mean[:, 0], mean[:, 1])
            blur = blur_scale * np.sqrt((vs.blur_sd + vs.blur_growth * d) ** 2
                                        + (vs.spread_growth * t) ** 2)
            for key, value in (("mean", mean), ("heading", hd), ("length", length),
                               ("width", width), ("blur", blur),
                               ("level", peak * vs.confidence_decay ** t),
                               ("t", np.full(len(mean), t)),
                               ("heat", np.full(len(mean), heat))):
                cols[key].append(value)
    size = n_t * h * w
    lam_idx, lam_val, heat_idx, heat_val = [], [], [], []
    if cols["mean"]:
        a = {key: np.concatenate(v) for key, v in cols.items()}
        rc = renderer.grid.to_cell(a["mean"])
        # The blur plus the cell's own width (a box filter of variance res^2 / 12), so the
        # blob's second moments are those detect.box_from_blob inverts.
        blur_cells = np.sqrt(a["blur"] ** 2 + res ** 2 / 12) / res
        for sel, idx, cover in box_patches(rc, a["heading"], a["length"] / res,
                                           a["width"] / res, blur_cells, (h, w), a["t"]):
            ok = idx >= 0
            lam_idx.append(idx[ok])
            lam_val.append(-np.log1p(-(cover * a["level"][sel, None, None])[ok]))
        hot = np.flatnonzero(a["heat"])
        if st.centre_heatmap and len(hot):
            covs = np.broadcast_to(np.eye(2) * (st.centre_sd / res) ** 2, (len(hot), 2, 2))
            level = 0.95 * a["level"][hot]
            for sel, idx, _, shape in gaussian_patches(rc[hot], covs, (h, w), a["t"][hot]):
                ok = idx >= 0
                heat_idx.append(idx[ok])
                heat_val.append(np.log1p(-(shape * level[sel, None, None])[ok]))
    lam = renderer.scatter(lam_idx, lam_val, size).reshape(n_t, h, w)
    probs = (1.0 - (1.0 - background) * np.exp(-lam)).astype(np.float32)
    centres = None
    if st.centre_heatmap:
        centres = (-np.expm1(renderer.scatter(heat_idx, heat_val, size).reshape(n_t, h, w))
                   ).astype(np.float32)
    return probs, centres
