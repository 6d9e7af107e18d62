"""Properties of the region-level maps of "roq-cal": the final ROQ map never reorders the
regions of one family at one timestep, and the region-aware undetected map is monotone in the
raw p_uo for any fixed region, whatever the data they were fitted on; the split of the mapped
ROQ that planners read combines into it and grows with it; the covariate guard keeps the
final map monotone."""

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from shapely.geometry import box

from perception.calibration import RegionUndetectedCalibrator, ROQMap
from perception.calibration.roq_guard import CovariateGuard
from perception.calibration.roq_perception import split_mapped
from perception.regions import RegionSet

FUZZ = settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
unit = st.floats(0.0, 1.0, allow_nan=False)


def _random_map(rng, power) -> ROQMap:
    """A corridor map at t = 0 fitted on 300 random regions, any relation between ROQ and
    label (decreasing ones included), both labels present."""
    fit_q = rng.uniform(size=300) ** rng.uniform(0.3, 3.0)
    y = rng.uniform(size=300) < np.clip(fit_q ** power * rng.uniform(-1, 2), 0, 1)
    y[:3], y[3:6] = True, False
    return ROQMap().fit({("corridors", 0): (fit_q, y, np.zeros(300))}, n_timesteps=1,
                        min_class_samples=1)


@FUZZ
@given(seed=st.integers(0, 2**32 - 1), power=st.floats(0.2, 5.0),
       q=arrays(np.float64, st.integers(2, 60), elements=unit))
def test_roq_map_never_reorders(seed, power, q):
    rng = np.random.default_rng(seed)
    m = _random_map(rng, power)
    out = m.predict(q, 0, "corridors")
    assert np.all((out >= 0) & (out <= 1))
    order = np.argsort(q, kind="stable")
    assert np.all(np.diff(out[order]) >= 0)
    # The same through the assignment by area (every region is a corridor here).
    regions = RegionSet([box(0, 0, 1 + i % 3, 2) for i in range(q.size)])
    np.testing.assert_array_equal(m.predict(q, 0, regions=regions), out)


@FUZZ
@given(seed=st.integers(0, 2**32 - 1), p=arrays(np.float64, st.integers(2, 40), elements=unit),
       t=st.integers(0, 2))
def test_region_undetected_is_monotone_in_p(seed, p, t):
    rng = np.random.default_rng(seed)
    n = 400
    cov = np.column_stack([rng.normal(3, 1, n), rng.uniform(0, 5, n), rng.uniform(0, 1, n)])
    fit_p = rng.uniform(size=n)
    z = rng.normal(0, 2, 4) @ np.vstack([np.log(fit_p + 1e-3), cov.T]) / 4
    y = rng.uniform(size=n) < 1 / (1 + np.exp(-z))
    y[:2], y[2:4] = True, False
    cal = RegionUndetectedCalibrator().fit(fit_p, cov, rng.integers(0, 3, n), y, n_timesteps=3)
    assert cal.a_ >= 0 and cal.b_ >= 0
    region = np.tile(cov[int(rng.integers(n))], (p.size, 1))
    out = cal.predict(p, region, t)
    order = np.argsort(p, kind="stable")
    assert np.all(np.diff(out[order]) >= 0)
    assert np.all((out >= 0) & (out <= 1))


edge = st.one_of(unit, st.sampled_from([0.0, 1.0, 1e-300, 2.5e-308, 1 - 1e-16, 5e-324]))


@FUZZ
@given(u=edge, d=edge, m1=edge, m2=edge)
def test_split_of_the_mapped_roq_combines_into_it_and_grows_with_it(u, d, m1, m2):
    lo, hi = sorted((m1, m2))
    (u1, d1), (u2, d2) = (split_mapped([u], [d], [m]) for m in (lo, hi))
    for a, b, m in ((u1, d1, lo), (u2, d2, hi)):
        assert 0 <= a[0] <= 1 and 0 <= b[0] <= 1
        assert abs((1 - (1 - a[0]) * (1 - b[0])) - m) <= 1e-12
    # A larger mapped ROQ never lowers either term (the planner's split is monotone too).
    assert u2[0] >= u1[0] - 1e-15 and d2[0] >= d1[0] - 1e-15


@FUZZ
@given(seed=st.integers(0, 2**32 - 1), power=st.floats(0.2, 5.0),
       q=arrays(np.float64, st.integers(2, 60), elements=unit),
       shift=st.floats(-5.0, 5.0))
def test_guarded_roq_map_never_reorders_the_regions_of_a_frame(seed, power, q, shift):
    # The covariate guard weighs the map by the frame's scene covariates: one weight for
    # every region of a frame, so the guarded ROQ stays monotone in the composed one.
    rng = np.random.default_rng(seed)
    m = _random_map(rng, power)
    guard = CovariateGuard(rng.uniform(0.5, 0.99), rng.uniform(1.1, 4.0)).fit(
        [rng.normal(size=(40, 4)) * rng.uniform(0.1, 3.0, 4)])
    scene = rng.normal(size=(1, 4)) + shift
    w = guard.weight(scene, 0)[0]
    assert 0.0 <= w <= 1.0
    out = guard.blend(q, m.predict(q, 0, "corridors"), w)
    assert np.all((out >= 0) & (out <= 1))
    order = np.argsort(q, kind="stable")
    assert np.all(np.diff(out[order]) >= 0)
