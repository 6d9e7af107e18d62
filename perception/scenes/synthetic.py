"""Synthetic pedestrian scenes: random walkers, for tests that must not depend on real data."""

from __future__ import annotations

import numpy as np

from perception.scenes.eth_ucy import SceneTracks
from perception.validation import positive


def random_walker_scene(rng: np.random.Generator, n_steps: int, dt: float = 0.5, *,
                        size: float = 15.0, arrival_rate: float = 0.5,
                        speed_range=(0.9, 1.7), turn_sd: float = 0.12,
                        warmup: float = 30.0, name: str = "synthetic") -> SceneTracks:
    """Pedestrians entering a square tile from its edges and walking until they leave it.

    Arrivals are a Poisson process over ``[-warmup, n_steps * dt)`` seconds, so the tile is in
    its steady state from row 0. Each walker enters at a uniform point of the boundary, heads
    inwards (within ±60° of the inward normal), walks at a constant speed with a Gaussian
    random walk on its heading, and is removed once outside the tile.

    Parameters
    ----------
    rng : numpy.random.Generator
    n_steps : int
        Rows of the returned scene.
    dt : float, default=0.5
        Seconds per row.
    size : float, default=15.0
        Side of the tile, metres (the ETH/UCY scenes are about 15 m across).
    arrival_rate : float, default=0.5
        Walkers entering per second.
    speed_range : (float, float), default=(0.9, 1.7)
        Walking speed, drawn uniformly, m/s.
    turn_sd : float, default=0.12
        Standard deviation of the heading change per row, radians.
    warmup : float, default=30.0
        Seconds simulated before row 0.
    name : str, default="synthetic"

    Returns
    -------
    SceneTracks
        Positions in the tile frame, ``[0, size]²``; ``start`` is 0.
    """
    if not isinstance(rng, np.random.Generator):
        raise TypeError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    if isinstance(n_steps, bool) or int(n_steps) != n_steps or n_steps < 1:
        raise ValueError(f"n_steps must be a positive integer, got {n_steps!r}")
    n_steps = int(n_steps)
    dt = positive(dt, "dt")
    size = positive(size, "size")
    arrival_rate = positive(arrival_rate, "arrival_rate", allow_zero=True)
    warm_steps = int(np.ceil(positive(warmup, "warmup", allow_zero=True) / dt))
    total = warm_steps + n_steps
    n = rng.poisson(arrival_rate * total * dt)
    if n == 0:
        return SceneTracks(name, dt, 0, np.full((n_steps, 0, 2), np.nan), np.zeros(0, int))
    arrive = rng.integers(0, total, size=n)
    side = rng.integers(0, 4, size=n)
    u = rng.uniform(0, size, size=n)
    # Entry point and inward normal of each of the four edges.
    start = np.empty((n, 2))
    start[:, 0] = np.choose(side, [u, np.full(n, size), u, np.zeros(n)])
    start[:, 1] = np.choose(side, [np.zeros(n), u, np.full(n, size), u])
    inward = np.array([np.pi / 2, np.pi, -np.pi / 2, 0.0])[side]
    heading0 = inward + rng.uniform(-np.pi / 3, np.pi / 3, size=n)
    speed = rng.uniform(*speed_range, size=n)
    # Longest possible stay: the tile diagonal at the slowest speed, twice over for the turning.
    max_steps = int(np.ceil(2 * np.sqrt(2) * size / (speed_range[0] * dt))) + 1
    turns = rng.normal(0.0, turn_sd, size=(n, max_steps))
    turns[:, 0] = 0.0
    heading = heading0[:, None] + np.cumsum(turns, axis=1)
    step = speed[:, None] * dt
    path = np.empty((n, max_steps, 2))
    path[:, :, 0] = start[:, None, 0] + np.cumsum(step * np.cos(heading), axis=1) \
        - step * np.cos(heading[:, :1])
    path[:, :, 1] = start[:, None, 1] + np.cumsum(step * np.sin(heading), axis=1) \
        - step * np.sin(heading[:, :1])
    inside = np.all((path >= 0) & (path <= size), axis=2)
    inside[:, 0] = True
    # A walker leaves for good at its first step outside.
    alive = np.cumprod(inside, axis=1).astype(bool)
    xy = np.full((total, n, 2), np.nan)
    for j in range(n):
        k = np.arange(arrive[j], min(arrive[j] + max_steps, total))
        steps = np.flatnonzero(alive[j, : len(k)])
        xy[k[steps], j] = path[j, steps]
    xy = xy[warm_steps:]
    seen = ~np.all(np.isnan(xy[..., 0]), axis=0)
    return SceneTracks(name, dt, 0, xy[:, seen], np.flatnonzero(seen))
