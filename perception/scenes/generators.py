"""Generated BEV frames without ground-truth logs: scenes for a quick look and for benchmarks.

    walking_frame   pedestrians walking ahead of the ego, faint false positives, background
"""

from __future__ import annotations

import numpy as np

from perception.scenes.render import render_gaussian_blobs
from perception.validation import integer, positive


def _union(probabilities) -> np.ndarray:
    """Probability that at least one of independent sources occupies each cell:
    ``1 - prod(1 - p_k)``, so overlapping blobs stay in [0, 1] without clipping."""
    free = np.ones_like(probabilities[0])
    for p in probabilities:
        free *= 1.0 - p
    return 1.0 - free


def walking_frame(rng: np.random.Generator, n_objects: int, n_timesteps: int = 5,
                  dt: float = 0.5) -> np.ndarray:
    """A BEV frame of pedestrian blobs walking ahead of the ego, with false positives and noise.

    Pedestrians start in the 6-32 m fan ahead of the ego (beyond its front bumper), |y| <= 10 m,
    and walk at 0-1.7 m/s in random directions; their blobs spread by 10% per timestep. Every
    timestep also has three compact false positives anywhere on the grid and a background of
    1e-6..1e-3. Sources are combined as independent events (``1 - prod(1 - p)``), so the values
    are probabilities without any clipping.

    Parameters
    ----------
    rng : numpy.random.Generator
    n_objects : int
        Pedestrians, >= 0.
    n_timesteps : int, default=5
        Timesteps t = 0 .. n_timesteps - 1.
    dt : float, default=0.5
        Seconds between timesteps.

    Returns
    -------
    ndarray of shape (n_timesteps, 200, 200)
        Probabilities on the default grid (0.5 m cells, ego at the centre).
    """
    if not isinstance(rng, np.random.Generator):
        raise TypeError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    n_objects = integer(n_objects, "n_objects", minimum=0)
    n_timesteps = integer(n_timesteps, "n_timesteps", minimum=1)
    dt = positive(dt, "dt")
    means = np.column_stack([rng.uniform(6, 32, n_objects), rng.uniform(-10, 10, n_objects)])
    heading = rng.uniform(0, 2 * np.pi, n_objects)
    speed = rng.uniform(0, 1.7, n_objects)
    velocity = speed[:, None] * np.column_stack([np.cos(heading), np.sin(heading)])
    # Peaks of about 0.1 or more at every t, so every pedestrian gets a detection centre
    # (orphan cells without a centre of their own would be absorbed into some other mixture
    # component and blow it up).
    sds = rng.uniform(0.5, 0.7, (n_objects, 2))
    masses = rng.uniform(2.5, 4.5, n_objects)
    frames = []
    for t in range(n_timesteps):
        grow = 1 + 0.1 * t
        sources = [render_gaussian_blobs(mean + v * t * dt, np.diag((s * grow) ** 2), [m])
                   for mean, v, s, m in zip(means, velocity, sds, masses)]
        # Compact false positives, bright enough to become low-presence detections.
        specks = rng.uniform(-45, 45, (3, 2))
        sources += [render_gaussian_blobs(xy, np.eye(2) * 0.08, [m])
                    for xy, m in zip(specks, rng.uniform(0.5, 0.9, 3))]
        sources.append(rng.uniform(1e-6, 1e-3, (200, 200)))
        frames.append(_union(sources))
    return np.array(frames)
