"""Generated frames (perception.scenes.generators): probabilities without clipping, one
detection per pedestrian, reproducible, bad arguments named."""

import numpy as np
import pytest

import perception
from perception.scenes.generators import walking_frame


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_walking_frame_is_a_reproducible_probability_grid(seed):
    a = walking_frame(np.random.default_rng(seed), 12)
    b = walking_frame(np.random.default_rng(seed), 12)
    assert a.shape == (5, 200, 200) and np.array_equal(a, b)
    assert np.all(np.isfinite(a)) and a.min() >= 1e-6 and a.max() <= 1.0


def test_sources_combine_as_independent_events(monkeypatch):
    """Every source (2 pedestrians, 3 false positives) drawn as 0.6 everywhere: a sum would be
    3 + background; independent events give 1 - 0.4**5 (1 - background), below 1."""
    from perception.scenes import generators

    monkeypatch.setattr(generators, "render_gaussian_blobs",
                        lambda means, covs, masses: np.full((200, 200), 0.6))
    frame = generators.walking_frame(np.random.default_rng(0), 2, n_timesteps=2)
    lo, hi = 1 - 0.4**5, 1 - 0.4**5 * (1 - 1e-3)
    assert np.all((frame >= lo - 1e-12) & (frame <= hi + 1e-12))
    assert frame.max() < 1.0


@pytest.mark.parametrize("n_objects", [0, 3, 8])
def test_every_pedestrian_is_detected_ahead_of_the_ego(n_objects):
    rng = np.random.default_rng(11)
    frame = walking_frame(rng, n_objects)
    for t in (0, 4):
        detections = perception.perceive(frame).objects(t)
        ahead = [d for d in detections if 4 < d.mean[0] < 40 and abs(d.mean[1]) < 14
                 and d.presence_probability > 0.3]
        # The three faint false positives per step may land ahead too, but are dim.
        assert len(ahead) >= n_objects, (t, [d.presence_probability for d in detections])
        assert len(ahead) <= n_objects + 3


@pytest.mark.parametrize(("args", "error", "name"), [
    ((np.random.default_rng(0), -1), ValueError, "n_objects"),
    ((np.random.default_rng(0), 2.5), TypeError, "n_objects"),
    ((0, 2), TypeError, "rng"),
    ((np.random.default_rng(0), 2, 0), ValueError, "n_timesteps"),
    ((np.random.default_rng(0), 2, 5, -0.5), ValueError, "dt"),
])
def test_bad_arguments_are_named(args, error, name):
    with pytest.raises(error, match=name):
        walking_frame(*args)
