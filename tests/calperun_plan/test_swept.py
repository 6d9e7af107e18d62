"""The batched construction of swept areas against the one-region-at-a-time construction."""

import numpy as np
import pytest
import shapely

from calperun_plan import swept
from calperun_plan.trajectories import Footprint, constant_turn_poses

FP = Footprint(4.5, 1.9)


def grow_one(region, gap):
    """The construction element by element: simplify, grow back, check, else plain grown."""
    tol = swept.SWEEP_MARGIN / 4
    target = region if gap <= 0 else shapely.buffer(region, gap, join_style="mitre")
    simple = shapely.simplify(region, tol, preserve_topology=True)
    for grow in (gap + 1e-9, gap + tol):
        grown = shapely.buffer(simple, grow, join_style="mitre")
        if shapely.covers(grown, target):
            return grown
    return shapely.buffer(region, gap + 1e-9, join_style="mitre")


def prefixes_one(poses):
    hulls = swept.step_hulls(poses, FP)
    out, region = [FP.polygon(poses[0])], None
    for row in hulls:
        step = shapely.union_all(row)
        region = step if region is None else shapely.union(region, step)
        out.append(region)
    gap = swept.departure(poses, FP)
    return [out[0]] + [grow_one(r, gap) for r in out[1:]]


def random_poses(rng):
    poses = constant_turn_poses(rng.uniform(0.0, 15.0), rng.uniform(-0.3, 0.3),
                                int(rng.integers(1, 25)), 0.5)
    poses[:, :2] += rng.normal(0.0, 0.05, poses[:, :2].shape)
    return poses


@pytest.mark.parametrize("seed", range(6))
def test_batched_areas_equal_element_wise(seed):
    rng = np.random.default_rng(seed)
    for _ in range(5):
        poses = random_poses(rng)
        gap = swept.departure(poses, FP)
        got = swept.swept_prefixes(poses, FP)
        want = prefixes_one(poses)
        assert len(got) == len(want) == len(poses)
        assert all(a.equals_exact(b, 0.0) for a, b in zip(got, want))
        steps = [shapely.union_all(row) for row in swept.step_hulls(poses, FP)]
        got = swept.swept_steps(poses, FP)
        assert all(a.equals_exact(grow_one(b, gap), 0.0) for a, b in zip(got, steps))


def test_covers_shortcut_agrees_with_shapely():
    rng = np.random.default_rng(7)
    outer, inner = [], []
    for _ in range(200):
        c = rng.uniform(-50, 50, 2)
        a = shapely.Point(*c).buffer(rng.uniform(0.5, 3.0), quad_segs=int(rng.integers(2, 16)))
        b = shapely.Point(*(c + rng.normal(0, 0.5, 2))).buffer(rng.uniform(0.5, 3.0))
        outer.append(a)
        inner.append(b)
    # pairs that cover exactly (a region and itself) must never be skipped
    outer += outer[:20]
    inner += outer[:20]
    outer, inner = np.array(outer, dtype=object), np.array(inner, dtype=object)
    want = shapely.covers(outer, inner)
    assert want.sum() >= 20 and (~want).sum() > 0
    np.testing.assert_array_equal(swept._covers(outer, inner), want)
