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

from perception.validation import positive

Pair = tuple[float, float]

#: The ETH/UCY scenes the simulator knows by name (those of the full data set).
KNOWN_SCENES = ("biwi_eth", "biwi_hotel", "crowds_zara01", "crowds_zara02", "students001",
                "uni_examples")
#: students001 is a campus crowd (about 50 people at once, ten times the other scenes); drawn
#: less often so that it does not dominate every frame.
DEFAULT_SCENE_WEIGHTS = {"students001": 0.2}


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

    def __post_init__(self):
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name == "scene_weights":
                self._check_weights(value)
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
}
