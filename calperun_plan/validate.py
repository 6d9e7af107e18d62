"""Plans against ground truth: sampled worlds and logged scenes.

Two kinds of ground truth:

* **Sampled** (:func:`simulate_collisions`): worlds drawn from a Perception's own generative
  model (:mod:`perception.sampling`), for checking a claimed risk by simulation.
* **Logged**: ground-truth pedestrian centres per timestep of a recorded scene (see
  :func:`collision_labels`).

An object collides with a region when its disc footprint meets it:
``distance(region, centre) <= radius``.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

import numpy as np
import shapely
from scipy import stats

from calperun_plan.risk import CorridorSet, check_bound


def clopper_pearson(k, n, confidence: float = 0.99) -> tuple[np.ndarray, np.ndarray]:
    """Exact (Clopper-Pearson) two-sided confidence interval for a binomial rate.

    Parameters
    ----------
    k : int or array_like
        Number of events.
    n : int or array_like
        Number of trials (> 0).
    confidence : float, default=0.99

    Returns
    -------
    lower, upper : ndarray
        ``lower = Beta(alpha/2; k, n-k+1)`` (0 when k = 0), ``upper = Beta(1-alpha/2; k+1, n-k)``
        (1 when k = n).
    """
    k = np.asarray(k, dtype=float)
    n = np.asarray(n, dtype=float)
    if np.any(n <= 0) or np.any(k < 0) or np.any(k > n) or np.any(k != np.round(k)):
        raise ValueError(f"k must be integers in [0, n] and n > 0, got k={k}, n={n}")
    if not 0 < confidence < 1:
        raise ValueError(f"confidence must lie in (0, 1), got {confidence}")
    alpha = 1.0 - confidence
    with np.errstate(invalid="ignore"):
        lower = np.where(k > 0, stats.beta.ppf(alpha / 2, k, n - k + 1), 0.0)
        upper = np.where(k < n, stats.beta.ppf(1 - alpha / 2, k + 1, n - k), 1.0)
    return lower, upper


def disc_hits(region, centres: np.ndarray, radii) -> np.ndarray:
    """Whether discs (centres (n, 2), radii scalar or (n,)) meet ``region``."""
    centres = np.asarray(centres, dtype=float).reshape(-1, 2)
    if len(centres) == 0:
        return np.zeros(0, dtype=bool)
    d = shapely.distance(region, shapely.points(centres))
    return d <= np.asarray(radii, dtype=float)


def _world_hits(region, centres, radii, world, n_worlds) -> np.ndarray:
    hit = disc_hits(region, centres, radii)
    out = np.zeros(n_worlds, dtype=bool)
    out[world[hit]] = True
    return out


def simulate_collisions(perception, corridors: CorridorSet, n_worlds: int,
                        rng: np.random.Generator, bound: str = "union",
                        undetected=None) -> np.ndarray:
    """Sample worlds from the perception's generative model and record which corridors are hit.

    Detected objects are drawn with :func:`perception.sampling.sample_detected` (presence,
    Gaussian centre, footprint radius; coupled across timesteps along ``track_id``); undetected
    objects with ``undetected.sample`` (e.g. a :class:`perception.sampling.PoissonUndetected`,
    static over the horizon).

    Parameters
    ----------
    perception : Perception
    corridors : CorridorSet
    n_worlds : int
    rng : numpy.random.Generator
    bound : {"union", "boole"}
        "union": the worlds' objects at t = 0 against each union corridor (the event the union
        risk measures). "boole": objects at timestep k against step k's corridor, k = 1..N.
    undetected : object with ``sample(n_worlds, rng)`` and ``radius``, optional
        Sampler of undetected objects; None samples none.

    Returns
    -------
    ndarray of bool
        (n_worlds, M) for "union"; (n_worlds, M, N) per step for "boole" (a world collides along
        candidate m when any step is hit).
    """
    from perception.sampling import sample_detected

    bound = check_bound(bound)
    if not isinstance(corridors, CorridorSet):
        raise ValueError(f"corridors must be a CorridorSet, got {type(corridors).__name__}")
    n_steps = corridors.n_steps
    if bound == "boole" and perception.n_timesteps < n_steps + 1:
        raise ValueError(f"perception.n_timesteps must be >= {n_steps + 1} for bound='boole'")
    detected = sample_detected(perception, n_worlds, rng)
    if undetected is not None:
        u_centres, u_world = undetected.sample(n_worlds, rng)
        u_radius = undetected.radius
    else:
        u_centres, u_world, u_radius = np.zeros((0, 2)), np.zeros(0, dtype=int), 0.0

    def hits(region, t):
        s = detected[t]
        world, obj = np.nonzero(s.present)
        out = _world_hits(region, s.centres[world, obj], s.radii[world, obj], world, n_worlds)
        return out | _world_hits(region, u_centres, u_radius, u_world, n_worlds)

    m = len(corridors)
    if bound == "union":
        out = np.zeros((n_worlds, m), dtype=bool)
        for i, region in enumerate(corridors.union.geometries):
            out[:, i] = hits(region, 0)
        return out
    out = np.zeros((n_worlds, m, n_steps), dtype=bool)
    for k, regions in enumerate(corridors.steps, start=1):
        for i, region in enumerate(regions.geometries):
            out[:, i, k - 1] = hits(region, k)
    return out


# ---------------------------------------------------------------------------------------------
# Saving results: atomically (temp file in the target folder, then rename).
def _atomic_write(path, write) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        write(tmp)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def save_figure(fig, path, dpi: int = 130) -> Path:
    """Save a matplotlib figure atomically; the format follows the suffix (e.g. .png)."""
    suffix = Path(path).suffix.lstrip(".") or "png"
    return _atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=dpi, format=suffix))


def write_json(path, obj) -> Path:
    """Write ``obj`` as JSON atomically."""
    def write(tmp):
        with open(tmp, "w", encoding="utf-8") as fh:
            json.dump(obj, fh, indent=2, allow_nan=False)
            fh.write("\n")
    return _atomic_write(path, write)
