"""Every knob of the BEV perception simulator, with the failure mode it controls.

The defaults aim at the *direction* of the method paper's findings on FIERY pedestrians
(overconfident presence, overestimated pixel probabilities, location Gaussians miscalibrated on
the distance axis), not at its exact numbers.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field, fields

from perception.validation import integer, positive

Pair = tuple[float, float]

#: The ETH/UCY scenes the simulator knows by name (those of the full data set).
KNOWN_SCENES = ("biwi_eth", "biwi_hotel", "crowds_zara01", "crowds_zara02", "students001",
                "uni_examples")
#: students001 is a campus crowd (about 50 people at once, ten times the other scenes); drawn
#: less often so that it does not dominate every frame.
DEFAULT_SCENE_WEIGHTS = {"students001": 0.2}

#: Integer fields of :class:`VehicleSettings` and their largest values.
_VEHICLE_INTS = {"same_direction_lanes": 8, "oncoming_lanes": 8, "parked_sides": 2,
                 "crossing_vehicles": 10}


@dataclass(frozen=True)
class VehicleSettings:
    """Vehicles of :mod:`perception.scenes.vehicles`: lanes, motion and the model's errors.

    Distances in metres, speeds in m/s, angles in radians; ``q(d) = base + growth * d`` with
    ``d`` the distance from the ego, as in :class:`SimulatorSettings`.

    **Road layout** (the ego drives in its own lane at lateral offset 0)

    lane_width : float
        Distance between lane centres.
    same_direction_lanes : int
        Lanes of traffic in the ego's direction, to its right (offsets -1, -2, ... lane widths).
    oncoming_lanes : int
        Lanes of oncoming traffic, to its left (offsets +1, +2, ... lane widths).
    moving_speed : (float, float)
        Speed of each moving lane (every car of a lane drives at it), drawn uniformly; also
        ``crossing_speed`` for the crossing streets.
    moving_spacing : (float, float)
        Centre-to-centre gap between consecutive cars of a lane (and of a crossing platoon).
    lane_jitter : float
        Standard deviation of a car's constant sideways offset from its lane centre (and a
        parked car's from its kerb line).
    parked_sides : int
        0: no parked cars; 1: along the right kerb (beyond the same-direction lanes); 2: along
        both kerbs (the left one beyond the oncoming lanes, cars facing the oncoming way).
    parked_spacing : (float, float)
        Centre-to-centre gap between parked cars (at least the longest car).
    parked_offset : float
        Parked car centre beyond the outer edge of the outermost lane.
    parked_heading_sd : float
        Standard deviation of a parked car's heading about the kerb's direction.
    crossing_spacing : (float, float)
        Gap along the road between crossing streets.
    crossing_vehicles : int
        Largest platoon per crossing street (1 to this many cars, uniformly).
    crossing_speed : (float, float)
        Speed of a crossing platoon.
    crossing_lead : (float, float)
        Seconds before the ego reaches a crossing street that its first car crosses the ego's
        path (so it passes ahead of the ego).
    crossing_clearance : float
        No parked car within this distance along the road of a crossing street.
    length, width : (float, float)
        Box sides of each car, drawn uniformly (4.2-4.8 m by 1.8-2.0 m).

    **Detection**

    detect_probability, detect_range, detect_falloff : float
        ``p_det(d) = detect_probability / (1 + exp((d - detect_range) / detect_falloff))``
        for an unoccluded car at distance d (cars are seen farther than pedestrians).
    occlusion_factor : float
        Detection probability is multiplied by ``1 - occlusion_factor`` per nearer car whose
        angular shadow (as wide as the car) covers this one.
    detection_persistence : float
        Correlation (0..1) of a car's detection between frames of one sequence.

    **The rendered box** (a detected car: its box, blurred, at a displaced centre)

    confidence_near, confidence_far : float
        Median probability deep inside a detected car's box at 0 m and at 50 m (linear in
        between), in (0, 1).
    confidence_spread : float
        Standard deviation of that probability on the logit scale.
    blur_sd, blur_growth : float
        Standard deviation of the isotropic blur of the box (the model's own spread).
    heading_error_sd, heading_error_growth : float
        Standard deviation of the rendered box's heading error.
    size_error_sd : float
        Standard deviation of the rendered box's length and width errors.

    **Location error** (larger along the car's heading than across it)

    along_error_sd, along_error_growth : float
        Standard deviation of the centre error along the car's heading.
    across_error_sd, across_error_growth : float
        Standard deviation of the centre error across it.
    outlier_probability, outlier_scale : float
        Share of cars whose error is ``outlier_scale`` times larger.

    **False positives, missed cars**

    false_positive_rate : float
        Expected number of false-positive car boxes per frame (anywhere within 50 m, random
        heading, standing still).
    fp_confidence : float
        Median probability inside a false positive's box, in (0, 1).
    missed_peak : (float, float)
        Peak of the faint box left by a missed car, log-uniform in this range.
    missed_spread_scale : float
        A missed car's faint box is blurred this much more than a detected one.

    **Future timesteps**

    velocity_error_sd : float
        Error of the velocity the model extrapolates a car with, per axis.
    spread_growth : float
        Added blur per future timestep (in quadrature).
    confidence_decay : float
        Box probability factor per future timestep.
    """

    # road layout
    lane_width: float = 3.5
    same_direction_lanes: int = 1
    oncoming_lanes: int = 1
    moving_speed: Pair = (5.0, 15.0)
    moving_spacing: Pair = (25.0, 70.0)
    lane_jitter: float = 0.15
    parked_sides: int = 1
    parked_spacing: Pair = (5.5, 20.0)
    parked_offset: float = 1.2
    parked_heading_sd: float = 0.04
    crossing_spacing: Pair = (120.0, 300.0)
    crossing_vehicles: int = 2
    crossing_speed: Pair = (5.0, 12.0)
    crossing_lead: Pair = (1.0, 5.0)
    crossing_clearance: float = 8.0
    length: Pair = (4.2, 4.8)
    width: Pair = (1.8, 2.0)
    # detection
    detect_probability: float = 0.98
    detect_range: float = 45.0
    detect_falloff: float = 6.0
    occlusion_factor: float = 0.4
    detection_persistence: float = 0.7
    # rendered box
    confidence_near: float = 0.97
    confidence_far: float = 0.85
    confidence_spread: float = 0.6
    blur_sd: float = 0.35
    blur_growth: float = 0.006
    heading_error_sd: float = 0.03
    heading_error_growth: float = 0.001
    size_error_sd: float = 0.12
    # location error
    along_error_sd: float = 0.25
    along_error_growth: float = 0.015
    across_error_sd: float = 0.08
    across_error_growth: float = 0.004
    outlier_probability: float = 0.03
    outlier_scale: float = 3.0
    # false positives, missed cars
    false_positive_rate: float = 0.3
    fp_confidence: float = 0.5
    missed_peak: Pair = (1e-3, 0.05)
    missed_spread_scale: float = 1.5
    # future
    velocity_error_sd: float = 0.6
    spread_growth: float = 0.3
    confidence_decay: float = 0.92

    def __post_init__(self):
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name in _VEHICLE_INTS:
                minimum = 1 if f.name == "crossing_vehicles" else 0
                object.__setattr__(self, f.name, integer(value, f.name, minimum=minimum,
                                                         maximum=_VEHICLE_INTS[f.name]))
            elif isinstance(f.default, tuple):
                object.__setattr__(self, f.name, SimulatorSettings._check_pair(f.name, value))
            else:
                object.__setattr__(self, f.name, positive(value, f.name, allow_zero=True))
        for name in ("detect_probability", "occlusion_factor", "detection_persistence",
                     "outlier_probability"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must lie in [0, 1], got {getattr(self, name)}")
        for name in ("confidence_near", "confidence_far", "fp_confidence"):
            if not 0.0 < getattr(self, name) < 1.0:
                raise ValueError(f"{name} must lie in (0, 1), got {getattr(self, name)}")
        if not 0.0 < self.confidence_decay <= 1.0:
            raise ValueError(f"confidence_decay must lie in (0, 1], got {self.confidence_decay}")
        lo, hi = self.missed_peak
        if not 0.0 < lo <= hi < 1.0:
            raise ValueError(f"missed_peak must satisfy 0 < low <= high < 1, got {(lo, hi)}")
        for name in ("lane_width", "detect_range", "detect_falloff", "blur_sd",
                     "missed_spread_scale", "outlier_scale"):
            positive(getattr(self, name), name)
        for name in ("moving_spacing", "crossing_spacing", "length", "width"):
            if getattr(self, name)[0] <= 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if self.parked_spacing[0] < self.length[1]:
            raise ValueError(f"parked_spacing must start at or above the longest car "
                             f"({self.length[1]} m), got {self.parked_spacing}")

    def replace(self, **changes) -> VehicleSettings:
        """A copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        """Plain JSON-compatible dict of every field (tuples become lists)."""
        return json.loads(json.dumps({f.name: list(v) if isinstance(v, tuple) else v
                                      for f in fields(self) for v in [getattr(self, f.name)]}))

    @classmethod
    def from_dict(cls, data: dict) -> VehicleSettings:
        """Settings from :meth:`to_dict` output.

        Raises
        ------
        TypeError
            If ``data`` is not a dict.
        ValueError
            On an unknown key or an invalid value.
        """
        if not isinstance(data, dict):
            raise TypeError(f"vehicles must be a dict, got {type(data).__name__}")
        known = {f.name: f for f in fields(cls)}
        unknown = sorted(set(data) - set(known))
        if unknown:
            raise ValueError(f"vehicles has unknown settings {unknown}")
        return cls(**{k: tuple(v) if isinstance(known[k].default, tuple)
                      and isinstance(v, list) else v for k, v in data.items()})


@dataclass(frozen=True)
class SimulatorSettings:
    """Settings of :mod:`perception.scenes.simulator`. Distances in metres, times in seconds.

    A distance-dependent quantity ``q(d)`` is written as a base value and a growth per metre of
    distance from the ego, ``q(d) = base + growth * d``.

    **Grid and time**

    grid_shape, resolution, origin
        BEV grid geometry (FIERY: 200×200 cells of 0.5 m, ego at (99.5, 99.5)).
    n_future : int
        Future timesteps T; each frame holds T + 1 timesteps.
    dt : float
        Seconds between timesteps (and between consecutive frames of a sequence).
    sequence_length : int
        Frames per sequence (one drive); 40 frames of 0.5 s is a 20 s nuScenes-like scene.

    **Ego and scene layout**

    ego_speed_range : (float, float)
        Ego speed drawn uniformly per sequence, m/s.
    straight_fraction : float
        Share of sequences driven straight; the others follow a constant curvature.
    max_curvature : float
        Largest |curvature| of a curved drive, 1/m (0.01: radius 100 m).
    sidewalk_spacing : (float, float)
        Gap along the path between consecutive scene tiles on each side, drawn uniformly.
    sidewalk_offset : (float, float)
        Lateral distance of a side tile's centre from the path, drawn uniformly.
    crossing_spacing : (float, float)
        Gap along the path between tiles placed over the road (pedestrians crossing ahead).
    crossing_offset : float
        Largest lateral offset of a crossing tile's centre.
    scene_weights : dict or None
        Relative frequency with which each scene is drawn as a tile; scenes not listed weigh 1,
        None means uniform. Default: ``students001`` (a dense crowd) at 0.2.
    pedestrian_radius : (float, float)
        Footprint disc radius of each pedestrian, drawn uniformly (median footprint: 5 cells).

    **Detection (which objects the model sees)**

    detect_probability : float
        Probability of detecting an unoccluded pedestrian next to the ego.
    detect_range : float
        Distance at which the detection probability has fallen to half of ``detect_probability``.
    detect_falloff : float
        Width of that logistic fall-off.
    occlusion_radius : float
        Radius of the shadow a pedestrian casts on those behind it, seen from the ego.
    occlusion_factor : float
        Detection probability is multiplied by ``1 - occlusion_factor`` per occluder.
    detection_persistence : float
        Correlation (0..1) of a pedestrian's detection between frames of one sequence.

    **Confidence (mass of a detected blob, in units of the expected size S_exp)**

    expected_size : float
        S_exp, cells per pedestrian the downstream presence divides by.
    confidence_near, confidence_far : float
        Median blob mass / S_exp at 0 m and at 50 m (linear in between): above 1 near the ego,
        so presence saturates even where detections are sometimes wrong (overconfidence).
    confidence_spread : float
        Log-normal spread of the blob mass.

    **Blob shape (the model's own stated uncertainty)**

    blob_radial_sd, blob_radial_growth : float
        Radial (distance-axis) standard deviation of a blob's core.
    blob_tangential_sd, blob_tangential_growth : float
        Tangential (direction-axis) standard deviation of the core.
    halo_fraction : float
        Share of a blob's mass in a wide halo around the core (blur wider than the object).
    halo_scale : float
        Halo standard deviation as a multiple of the core's.
    halo_texture : float
        Log-normal amplitude of the spatially correlated texture on the halo.
    halo_correlation_length : float
        Correlation length of that texture, metres (1-3 m, compare the paper's Figure 1).

    **Location error (where the blob is, against the truth)**

    radial_error_sd, radial_error_growth : float
        Standard deviation of the distance-axis error; grows faster with distance than the
        blob's radial spread, so far blobs are overconfident and near ones underconfident.
    radial_bias_growth : float
        Systematic distance overestimate per metre of distance.
    tangential_error_sd, tangential_error_growth : float
        Standard deviation of the direction-axis error (smaller than radial).
    outlier_probability, outlier_scale : float
        Share of detections whose error is ``outlier_scale`` times larger (heavy tails).

    **False positives**

    false_positive_rate : float
        Expected number of false-positive blobs per frame.
    ghost_fraction : float
        Share of false positives that are depth ghosts of a detected pedestrian (same bearing,
        another distance); the rest fall anywhere on the grid.
    ghost_offset : (float, float)
        Range of the ghost's distance offset from its pedestrian.
    fp_confidence : float
        Median mass / S_exp of a false positive.
    fp_confidence_spread : float
        Its log-normal spread.

    **Missed objects and background**

    missed_peak : (float, float)
        Peak probability of the faint blob left by a missed pedestrian, log-uniform in this
        range (1e-3..0.05), so undetected-object probabilities carry signal.
    missed_spread_scale : float
        A missed object's faint blob is this much wider than a detected one's core.
    background_range : (float, float)
        Range of the background probabilities (1e-6..1e-3), spread over it on a log scale.
    background_correlation_length : float
        Correlation length of the background, metres.
    background_time_correlation : float
        Correlation of the background field between timesteps of a frame.

    **Future timesteps**

    velocity_error_sd : float
        Error of the velocity the model extrapolates with, per axis, m/s (drift).
    spread_growth : float
        Added standard deviation per future timestep, metres (in quadrature).
    confidence_decay : float
        Blob mass factor per future timestep.

    **Centre heatmap**

    centre_heatmap : bool
        Also produce a centre heatmap (FIERY's centerness).
    centre_sd : float
        Standard deviation of a heatmap peak, metres.

    **Vehicles**

    vehicles : VehicleSettings or None
        None (the default): pedestrians only, and every frame is a
        :class:`~perception.io.Frame`. Given: lanes of cars around the ego as well (see
        :mod:`perception.scenes.vehicles`), and every frame a
        :class:`~perception.io.MultiClassFrame` of a pedestrian and a vehicle layer; the
        pedestrian layer is the same frame the settings without vehicles give. A dict (the
        :meth:`VehicleSettings.to_dict` form) is accepted too.
    """

    # grid and time
    grid_shape: tuple[int, int] = (200, 200)
    resolution: float = 0.5
    origin: Pair = (99.5, 99.5)
    n_future: int = 4
    dt: float = 0.5
    sequence_length: int = 40
    # ego and scene layout
    ego_speed_range: Pair = (3.0, 12.0)
    straight_fraction: float = 0.4
    max_curvature: float = 0.01
    sidewalk_spacing: Pair = (30.0, 80.0)
    sidewalk_offset: Pair = (10.0, 20.0)
    crossing_spacing: Pair = (150.0, 400.0)
    crossing_offset: float = 3.0
    pedestrian_radius: Pair = (0.29, 0.37)
    # detection
    detect_probability: float = 0.97
    detect_range: float = 35.0
    detect_falloff: float = 5.0
    occlusion_radius: float = 0.4
    occlusion_factor: float = 0.5
    detection_persistence: float = 0.7
    # confidence
    expected_size: float = 5.0
    confidence_near: float = 1.3
    confidence_far: float = 0.75
    confidence_spread: float = 0.25
    # blob shape
    blob_radial_sd: float = 0.3
    blob_radial_growth: float = 0.012
    blob_tangential_sd: float = 0.3
    blob_tangential_growth: float = 0.004
    halo_fraction: float = 0.15
    halo_scale: float = 2.0
    halo_texture: float = 0.5
    halo_correlation_length: float = 1.5
    # location error
    radial_error_sd: float = 0.25
    radial_error_growth: float = 0.05
    radial_bias_growth: float = 0.02
    tangential_error_sd: float = 0.1
    tangential_error_growth: float = 0.01
    outlier_probability: float = 0.05
    outlier_scale: float = 3.0
    # false positives
    false_positive_rate: float = 3.0
    ghost_fraction: float = 0.5
    ghost_offset: Pair = (3.0, 8.0)
    fp_confidence: float = 1.0
    fp_confidence_spread: float = 0.35
    # missed objects and background
    missed_peak: Pair = (1e-3, 0.05)
    missed_spread_scale: float = 1.5
    background_range: Pair = (1e-6, 1e-3)
    background_correlation_length: float = 2.0
    background_time_correlation: float = 0.8
    # future
    velocity_error_sd: float = 0.35
    spread_growth: float = 0.25
    confidence_decay: float = 0.9
    # centre heatmap
    centre_heatmap: bool = True
    centre_sd: float = 0.5
    # relative frequency of each scene as a tile (unlisted scenes: 1)
    scene_weights: dict[str, float] | None = field(
        default_factory=lambda: dict(DEFAULT_SCENE_WEIGHTS))
    # vehicles (None: pedestrians only)
    vehicles: VehicleSettings | None = None

    def __post_init__(self):
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name == "scene_weights":
                self._check_weights(value)
            elif f.name == "vehicles":
                if isinstance(value, dict):
                    object.__setattr__(self, "vehicles", VehicleSettings.from_dict(value))
                elif value is not None and not isinstance(value, VehicleSettings):
                    raise TypeError(f"vehicles must be a VehicleSettings, a dict or None, "
                                    f"got {type(value).__name__}")
            elif f.name == "centre_heatmap":
                if not isinstance(value, bool):
                    raise TypeError(f"centre_heatmap must be a bool, got {value!r}")
            elif f.name in ("grid_shape", "n_future", "sequence_length"):
                self._check_ints(f.name, value)
            elif isinstance(f.default, tuple):
                object.__setattr__(self, f.name, self._check_pair(f.name, value))
            else:
                object.__setattr__(self, f.name, positive(value, f.name, allow_zero=True))
        unit = ("straight_fraction", "detect_probability", "occlusion_factor",
                "detection_persistence", "halo_fraction", "outlier_probability",
                "ghost_fraction", "background_time_correlation")
        for name in unit:
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must lie in [0, 1], got {getattr(self, name)}")
        if self.halo_fraction >= 1.0:
            raise ValueError("halo_fraction must be < 1")
        for name in ("missed_peak", "background_range"):
            lo, hi = getattr(self, name)
            if not 0.0 < lo <= hi < 1.0:
                raise ValueError(f"{name} must satisfy 0 < low <= high < 1, got {(lo, hi)}")
        if not 0.0 < self.confidence_decay <= 1.0:
            raise ValueError(f"confidence_decay must lie in (0, 1], got {self.confidence_decay}")
        positive_names = ("resolution", "dt", "detect_range", "detect_falloff", "expected_size",
                          "confidence_near", "confidence_far", "blob_radial_sd",
                          "blob_tangential_sd", "halo_scale", "halo_correlation_length",
                          "missed_spread_scale", "background_correlation_length", "centre_sd",
                          "fp_confidence", "outlier_scale")
        for name in positive_names:
            positive(getattr(self, name), name)
        if self.pedestrian_radius[0] <= 0:
            raise ValueError(f"pedestrian_radius must be > 0, got {self.pedestrian_radius}")
        if self.ego_speed_range[0] < 0:
            raise ValueError(f"ego_speed_range must be >= 0, got {self.ego_speed_range}")
        if self.sidewalk_spacing[0] <= 0 or self.crossing_spacing[0] <= 0:
            raise ValueError("sidewalk_spacing and crossing_spacing must be > 0")

    @classmethod
    def _check_pair(cls, name, value) -> Pair:
        if not isinstance(value, tuple | list) or len(value) != 2:
            raise ValueError(f"{name} must be a pair of numbers, got {value!r}")
        lo, hi = (positive(v, name, allow_zero=True) for v in value)
        if lo > hi and name != "origin":
            raise ValueError(f"{name} must be (low, high) with low <= high, got {(lo, hi)}")
        return (lo, hi)

    def _check_ints(self, name, value) -> None:
        items = value if name == "grid_shape" else (value,)
        if name == "grid_shape":
            if not isinstance(value, tuple | list) or len(value) != 2:
                raise ValueError(f"grid_shape must be a pair of integers, got {value!r}")
        for v in items:
            if isinstance(v, bool) or not isinstance(v, int) or v < (0 if name == "n_future"
                                                                      else 1):
                raise ValueError(f"{name} must hold positive integers, got {value!r}")
        if name == "grid_shape":
            object.__setattr__(self, name, (int(value[0]), int(value[1])))

    @staticmethod
    def _check_weights(value) -> None:
        if value is None:
            return
        if not isinstance(value, dict) or not value:
            raise ValueError(f"scene_weights must be a non-empty dict or None, got {value!r}")
        for k, w in value.items():
            if not isinstance(k, str) or isinstance(w, bool) or not isinstance(w, int | float) \
                    or not math.isfinite(w) or w < 0:
                raise ValueError(f"scene_weights[{k!r}] must be a finite number >= 0")
        if sum(value.values()) <= 0:
            raise ValueError("scene_weights must not all be zero")

    # --------------------------------------------------------------------------------------------
    @property
    def n_timesteps(self) -> int:
        """Timesteps per frame, T + 1."""
        return self.n_future + 1

    @classmethod
    def preset(cls, name: str, **changes) -> SimulatorSettings:
        """Named settings for harder traffic (see :data:`PRESETS`), optionally changed further.

        ``"default"``
            The defaults: sidewalk scenes 10-20 m beside the road, a crossing every 150-400 m.
        ``"dense-crowd"``
            A shared space at urban speeds (5-10 m/s): the campus crowd (``students001``)
            drawn most often, scene tiles every 8-25 m only 3-9 m from the path, and a group
            crossing every 40-120 m.
        ``"crossing-traffic"``
            A city street at 8-14 m/s (30-50 km/h): pedestrians crossing ahead every 20-60 m,
            up to 6 m either side of the path, sidewalks 5-12 m out.

        ``"mixed-traffic"``
            Pedestrians and cars on a two-lane city street at 8-14 m/s: the pedestrians of
            ``"crossing-traffic"`` (crossing ahead every 30-80 m), an oncoming lane at +3.5 m
            (cars every 20-50 m at 5-15 m/s), cars parked along both kerbs (every 5.5-15 m,
            the right kerb's 2.95 m right of the ego's path) and a crossing street every
            60-150 m whose one or two cars pass 1-5 s ahead of the ego. Frames are
            :class:`~perception.io.MultiClassFrame` s. Measured on 80 frames (seed 5, drives
            of 4 frames): 75% of the paper's 25 candidates run into a car's ground-truth box
            within 2 s in an average frame, every frame has such a candidate, the straight
            candidate never hits a car on a straight road (the ego's lane is free) and does
            in 19% of frames on a curved one (it leaves the lane), and 99% of frames leave
            at least one free candidate.

        Measured on 200 frames (seed 0, sequences of 10 frames, the paper's candidates and
        the select planner on uncalibrated perception): in the defaults the fallback share
        falls from 0.72 at budget 0.001 to 0.015 at 0.01 and then stays, and no ok plan
        collides at any budget from 0.001 to 0.2; with "dense-crowd" the fallback share goes
        from 0.85 to 0.21 and the ok plans' collision rate from 0 to 0.07 over that range,
        with "crossing-traffic" from 0.78 to 0.30 and from 0 to 0.12.

        Parameters
        ----------
        name : str
            One of :data:`PRESETS`.
        **changes
            Fields to change on top of the preset (e.g. ``sequence_length=10``).

        Raises
        ------
        TypeError
            When ``name`` is not a string.
        ValueError
            For an unknown name or an invalid change.
        """
        if not isinstance(name, str):
            raise TypeError(f"name must be a preset name (str), got {type(name).__name__}")
        if name not in PRESETS:
            raise ValueError(f"name must be one of {sorted(PRESETS)}, got {name!r}")
        fields_ = dict(PRESETS[name])
        if "scene_weights" in fields_:
            fields_["scene_weights"] = dict(fields_["scene_weights"])
        fields_.update(changes)
        return cls(**fields_)

    def replace(self, **changes) -> SimulatorSettings:
        """A copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        """Plain JSON-compatible dict of every field (tuples become lists)."""
        out = {}
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name == "vehicles":
                # Left out when None, so that pedestrian-only settings write the same dict
                # (and the same store metadata) as before vehicles existed.
                if v is not None:
                    out[f.name] = v.to_dict()
                continue
            out[f.name] = list(v) if isinstance(v, tuple) else (dict(v) if isinstance(v, dict)
                                                                  else v)
        return json.loads(json.dumps(out))

    @classmethod
    def from_dict(cls, data: dict) -> SimulatorSettings:
        """Settings from :meth:`to_dict` output.

        Raises
        ------
        ValueError
            On an unknown key or an invalid value.
        """
        if not isinstance(data, dict):
            raise TypeError(f"data must be a dict, got {type(data).__name__}")
        known = {f.name: f for f in fields(cls)}
        unknown = sorted(set(data) - set(known))
        if unknown:
            raise ValueError(f"data has unknown settings {unknown}")
        kwargs = {}
        for k, v in data.items():
            if isinstance(known[k].default, tuple) and isinstance(v, list):
                v = tuple(v)
            kwargs[k] = v
        return cls(**kwargs)


#: Named simulator settings (fields that differ from the defaults); see
#: :meth:`SimulatorSettings.preset`.
PRESETS: dict[str, dict] = {
    "default": {},
    "dense-crowd": {
        "ego_speed_range": (5.0, 10.0),
        "sidewalk_spacing": (20.0, 50.0),
        "sidewalk_offset": (5.0, 12.0),
        "crossing_spacing": (60.0, 150.0),
        "scene_weights": {"students001": 0.5},
    },
    "crossing-traffic": {
        "ego_speed_range": (8.0, 14.0),
        "sidewalk_offset": (5.0, 12.0),
        "crossing_spacing": (20.0, 60.0),
        "crossing_offset": 6.0,
    },
    "mixed-traffic": {
        "ego_speed_range": (8.0, 14.0),
        "sidewalk_offset": (5.0, 12.0),
        "crossing_spacing": (30.0, 80.0),
        "crossing_offset": 6.0,
        "vehicles": VehicleSettings(same_direction_lanes=0, oncoming_lanes=1, parked_sides=2,
                                    moving_spacing=(20.0, 50.0), parked_spacing=(5.5, 15.0),
                                    crossing_spacing=(60.0, 150.0)),
    },
}
