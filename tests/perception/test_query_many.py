"""Batched queries (perception.interface.query_many, regions.batch_masses) against the
one-at-a-time path they replace, and the batched Gaussian mass against Monte Carlo."""

import numpy as np
import pytest
from shapely import contains_xy
from shapely.geometry import Polygon, box

from perception import BEVGrid, Detection, Extent, Perception, RegionSet, perceive
from perception.boxes import BoxExtent
from perception.gaussian import GaussianBatch
from perception.interface import query_many
from perception.regions import batch_mass, batch_masses
from perception.scenes.render import render_gaussian_blobs

CORRIDORS = [box(0.0, -1.0, 20.0, 1.0), box(2.0, 0.0, 12.0, 6.0),
             Polygon([(4, -3), (12, -3), (12, 3), (10, 3), (10, -1), (6, -1), (6, 3), (4, 3)])]


def _gaussians(rng, k):
    means = rng.uniform([-2, -5], [22, 5], (k, 2))
    a = rng.uniform(0.2, 1.5, (k, 2, 2))
    covs = a @ a.transpose(0, 2, 1) + 0.05 * np.eye(2)
    return means, covs


def test_batch_masses_equal_each_pair_alone_bit_for_bit():
    rng = np.random.default_rng(3)
    regions = RegionSet(CORRIDORS)
    pairs = []
    for k in (0, 1, 4, 9):
        means, covs = _gaussians(rng, k)
        batch = GaussianBatch(means, covs)
        pairs += [(batch, regions), (batch, regions.prepared[2]),
                  (batch, RegionSet([CORRIDORS[1]]))]
    far = GaussianBatch(np.array([[200.0, 200.0]]), np.eye(2)[None] * 0.1)
    pairs.append((far, regions))  # no near edge at all
    together = batch_masses(pairs)
    for (batch, regs), mass in zip(pairs, together):
        np.testing.assert_array_equal(mass, batch_mass(batch, regs))
    assert together[-1].shape == (1, 3) and not together[-1].any()


def test_batch_masses_match_monte_carlo():
    rng = np.random.default_rng(4)
    means, covs = _gaussians(rng, 3)
    regions = RegionSet(CORRIDORS)
    mass = batch_masses([(GaussianBatch(means, covs), regions),
                         (GaussianBatch(means[:1], covs[:1]), regions.prepared[0])])
    n = 200_000
    for k in range(3):
        x = rng.multivariate_normal(means[k], covs[k], n)
        for m, poly in enumerate(CORRIDORS):
            mc = contains_xy(poly, x[:, 0], x[:, 1]).mean()
            # 5 binomial standard errors (at most 0.0011 for n = 2e5).
            assert abs(mass[0][k, m] - mc) <= 5 * np.sqrt(0.25 / n) + 1e-9
    assert mass[1][0, 0] == mass[0][0, 0]


def _mixed_perception():
    """Detections of every footprint kind: plain discs, radius mixtures and boxes."""
    c = [[0.3, 0.05], [0.05, 0.2]]
    per_t = [
        [Detection([5.0, 0.5], c, 0.9, t=0), Detection([9.0, -1.0], c, 0.6, t=0,
                                                        extent=Extent((0.2, 0.6), (0.5, 0.5))),
         Detection([14.0, 2.0], c, 0.7, t=0, extent=BoxExtent(4.5, 1.9, 0.3, 0.1))],
        [Detection([6.0, 0.0], c, 0.8, t=1)],
        [],
    ]
    return Perception(per_t, lambda region, t: 0.01 * (t + 1), dt=0.5)


def _grid_perception(seed):
    rng = np.random.default_rng(seed)
    means = np.column_stack([rng.uniform(2, 25, 6), rng.uniform(-6, 6, 6)])
    covs = np.array([np.diag(rng.uniform(0.2, 0.6, 2)) for _ in range(6)])
    probs = np.stack([render_gaussian_blobs(means + 0.4 * t, covs, np.full(6, 2.0))
                      for t in range(3)]) + 1e-4
    return perceive(BEVGrid(np.clip(probs, 0, 1)))


def test_query_many_equals_each_query():
    regions = RegionSet(CORRIDORS)
    pers = [_mixed_perception(), _grid_perception(0), _grid_perception(1)]
    requests = [(p, r, t) for p in pers for t in range(3)
                for r in (regions, CORRIDORS[0], list(CORRIDORS[1:]))]
    got = query_many(requests)
    for (p, r, t), q in zip(requests, got):
        ref = p.query(r, t)
        for name in ("undetected", "presence", "overlap", "occupancy"):
            np.testing.assert_array_equal(getattr(q, name), getattr(ref, name), err_msg=name)


def test_query_many_asks_other_perceptions_through_their_query():
    class Stub:
        dt, n_timesteps = 0.5, 1

        def query(self, region, t):
            return ("asked", t)

    out = query_many([(Stub(), CORRIDORS[0], 0), (_mixed_perception(), CORRIDORS[0], 0)])
    assert out[0] == ("asked", 0)
    assert out[1].occupancy.shape == (1,)


def test_query_many_names_a_bad_timestep():
    with pytest.raises(ValueError, match=r"^t must be in \[0, 2\]"):
        query_many([(_mixed_perception(), CORRIDORS[0], 5)])


def test_row_band_prefix_sums_give_the_whole_grid_numbers():
    from perception.interface import GridUndetected
    from perception.regions import cell_masks, cell_sums, prefix_sums

    per = _grid_perception(2)
    grid, dets = per.grid, [per.objects(t) for t in range(per.n_timesteps)]
    near, ahead, every = (RegionSet([box(-3, -3, 3, 3)]), RegionSet(CORRIDORS),
                          RegionSet([box(-60, -60, 60, 60), box(30, -2, 45, 2)]))
    banded = GridUndetected(grid, dets, 5.0)
    banded._prefix = {}
    banded.raw(near, 0)
    assert 0 < banded._prefix[0].done.sum() < 20  # a few rows, not the grid's 200
    for regions in (near, ahead, every, near):  # bands filled one after another
        for t in range(per.n_timesteps):
            fresh = GridUndetected(grid, dets, 5.0)
            fresh._prefix = {}  # its own prefix sums, not shared with ``banded``
            np.testing.assert_array_equal(banded.raw(regions, t), fresh.raw(regions, t))
            free = np.array(grid.probs[t], dtype=float)
            for d in dets[t]:
                free[d.mask] = 0.0
            expected = (cell_masks(grid, regions) * free).sum(axis=(1, 2)) / 5.0
            np.testing.assert_allclose(banded.raw(regions, t), expected, rtol=1e-12,
                                       atol=1e-12)
            # cell_sums of bare values (its own row band) against whole-grid prefix sums.
            np.testing.assert_array_equal(
                cell_sums(grid, free, regions),
                cell_sums(grid, None, regions, prefix=prefix_sums(free)))


def test_a_calibrated_perception_shares_the_raw_prefix_sums():
    from perception.interface import GridUndetected

    per = _grid_perception(3)
    dets = [per.objects(t) for t in range(per.n_timesteps)]
    raw = GridUndetected(per.grid, dets, 5.0)
    _grid_perception(4)  # another perception made in between
    copy = GridUndetected(per.grid, [list(d) for d in dets], 5.0)
    assert copy._prefix is not raw._prefix
    assert copy.share_prefix(raw) and copy._prefix is raw._prefix
    other = GridUndetected(per.grid, [d[:1] for d in dets], 5.0)
    assert not other.share_prefix(raw) and other._prefix is not raw._prefix


def test_single_polygon_queries_agree_with_the_batched_query():
    """The lean one-polygon path (fresh polygons equal to prepared ones) against query() of
    the same polygons, for a plain grid p_uo, a transformed one and a callable one."""
    from perception.interface import GridUndetected

    base = _grid_perception(5)
    dets = [base.objects(t) for t in range(base.n_timesteps)]
    halve = GridUndetected(base.grid, dets, 5.0, transform=lambda raw: 0.5 * np.minimum(raw, 1))
    pers = [base, Perception(dets, halve, grid=base.grid), _mixed_perception()]
    polys = [*CORRIDORS, box(-30, -30, -20, -25)]  # the last far from every object
    for per in pers:
        for t in range(per.n_timesteps):
            batched = per.query(polys, t)
            fresh = [Polygon(p.exterior.coords) for p in polys]
            single = np.array([per.occupancy(p, t) for p in fresh])
            np.testing.assert_allclose(single, batched.occupancy, rtol=0, atol=1e-12)
            p_uo = np.array([per.undetected(p, t) for p in fresh])
            np.testing.assert_allclose(p_uo, batched.undetected, rtol=0, atol=1e-12)
    # The transform is applied on the single path too: half the plain p_uo, here > 0.
    plain = np.array([base.undetected(p, 0) for p in polys])
    np.testing.assert_allclose([pers[1].undetected(p, 0) for p in polys], 0.5 * plain,
                               rtol=1e-12, atol=1e-15)
    assert plain[:3].max() > 0
