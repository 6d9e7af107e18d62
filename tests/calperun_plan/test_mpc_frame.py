"""Keys of identical clear events: equal exactly when the rounded detection values are."""

from types import SimpleNamespace

import numpy as np

from calperun_plan.mpc_frame import event_key, event_keys


def pair(unit, mean, cov):
    return SimpleNamespace(obj=SimpleNamespace(unit=unit, mean=np.asarray(mean, dtype=float),
                                               cov=np.asarray(cov, dtype=float)))


def tuple_key(p):
    """The grouping by value: the unit and the rounded values, compared as numbers."""
    return (p.obj.unit, tuple(np.round(p.obj.mean, 9).tolist()),
            tuple(np.round(p.obj.cov.ravel(), 12).tolist()))


def test_event_keys_group_as_the_rounded_values_do():
    rng = np.random.default_rng(0)
    cov = np.diag([0.3, 0.2])
    pairs = [pair(0, [1.0, 0.0], cov), pair(0, [1.0, -0.0], cov),  # -0.0 == 0.0
             pair(0, [1.0 + 1e-11, 0.0], cov),  # rounds to the same mean
             pair(0, [1.0 + 1e-8, 0.0], cov), pair(1, [1.0, 0.0], cov),
             pair(0, [1.0, 0.0], cov + 1e-9)]
    pairs += [pair(int(rng.integers(3)), rng.integers(-2, 3, 2) * 0.5, cov) for _ in range(40)]
    keys = event_keys(pairs)
    assert keys == [event_key(p) for p in pairs]
    for i, a in enumerate(pairs):
        for j, b in enumerate(pairs):
            assert (keys[i] == keys[j]) == (tuple_key(a) == tuple_key(b)), (i, j)
    assert keys[0] == keys[1] == keys[2] and len({keys[0], keys[3], keys[4], keys[5]}) == 4
