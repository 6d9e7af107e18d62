"""Fuzzed detections: singular, near-singular, huge and non-symmetric covariances give the
right overlap (against closed forms and a peer library) or a ValueError naming ``cov``."""

import numpy as np
import pytest
import shapely
from hypothesis import HealthCheck, Phase, assume, example, given, settings
from hypothesis import strategies as st
from scipy.stats import multivariate_normal, norm
from shapely.geometry import box

from perception import Detection, Perception
from perception.gaussian import COV_FLOOR, MAX_VARIANCE

REGION = box(1.0, -2.0, 6.0, 3.0)
SETTINGS = settings(max_examples=60, deadline=None, phases=[Phase.explicit, Phase.generate],
                    suppress_health_check=[HealthCheck.too_slow])


def overlap(d):
    return Perception.from_detections([[d]], footprint_radius=0.0).query(REGION).overlap[0, 0]


def line_mass(mean, v, sd):
    """Exact mass of mean + sd * u * v, u ~ N(0, 1), in REGION (v a unit vector)."""
    line = shapely.LineString([mean - 50 * sd * v, mean + 50 * sd * v]).intersection(REGION)
    if line.is_empty or line.length == 0:
        return 0.0
    s = (np.asarray(line.coords) - mean) @ v / sd
    return norm.cdf(s.max()) - norm.cdf(s.min())


angle = st.floats(0, np.pi)
log_var = st.floats(-8, 8)
centre = st.tuples(st.floats(-5, 10), st.floats(-6, 6))


def along_an_edge(mean, v, sd, thickness) -> bool:
    """Whether the line mean + u v (|u| <= 50 sd) runs within 8 thicknesses of an edge of
    REGION it is (nearly) parallel to: there the floored Gaussian's width decides the mass."""
    lo, hi = (1.0, -2.0), (6.0, 3.0)
    for axis in (0, 1):  # edges x = const (axis 0) and y = const (axis 1)
        drift = 50 * sd * abs(v[axis])  # how far the line moves across such an edge
        if abs(v[axis]) < 1e-3 and min(abs(mean[axis] - lo[axis]),
                                       abs(mean[axis] - hi[axis])) < 8 * thickness + drift:
            return True
    return False


@SETTINGS
@given(centre, angle, log_var, st.sampled_from([0.0, 1e-30, 1e-16]))
def test_singular_covariances_give_the_line_mass(mean, theta, lv, leak):
    mean, v = np.array(mean), np.array([np.cos(theta), np.sin(theta)])
    var = 10.0**lv
    sd = np.sqrt(var)
    # A singular covariance is floored to a Gaussian COV_FLOOR relative thick (the module
    # notes of perception.gaussian); a line lying along an edge is then half inside, which the
    # degenerate closed form cannot tell: decided in the test below instead.
    thickness = max(np.sqrt(COV_FLOOR) * max(1.0, sd), np.sqrt(leak * var))
    assume(not along_an_edge(mean, v, sd, thickness))
    w = np.array([-v[1], v[0]])
    d = Detection(mean, var * (np.outer(v, v) + leak * np.outer(w, w)), 1.0)
    assert overlap(d) == pytest.approx(line_mass(mean, v, sd), abs=1e-6)


@pytest.mark.parametrize("mean, theta, ends", [((3.0, 3.0), 0.0, (-2.0, 3.0)),
                                               ((1.0, 0.5), np.pi / 2, (-2.5, 2.5)),
                                               ((4.0, -2.0), np.pi, (-2.0, 3.0))])
def test_a_line_along_an_edge_is_half_inside(mean, theta, ends):
    # Found by the fuzz test above: on an edge (unit variance along it), the floored Gaussian
    # straddles the edge, so half of the line's mass between the edge's ends (in sd along the
    # line) is inside.
    v = np.array([np.cos(theta), np.sin(theta)])
    d = Detection(np.array(mean), np.outer(v, v), 1.0)
    assert overlap(d) == pytest.approx(0.5 * (norm.cdf(ends[1]) - norm.cdf(ends[0])), abs=1e-9)


@SETTINGS
@given(centre, angle, st.floats(-3, 1), st.floats(-6, 0))
def test_regular_and_near_singular_covariances_match_scipy(mean, theta, lv, log_ratio):
    mean, v = np.array(mean), np.array([np.cos(theta), np.sin(theta)])
    w = np.array([-v[1], v[0]])
    var = 10.0**lv
    cov = var * (np.outer(v, v) + 10.0**log_ratio * np.outer(w, w))
    d = Detection(mean, cov, 1.0)
    lo, hi = np.array([1.0, -2.0]), np.array([6.0, 3.0])
    ref = multivariate_normal(mean, cov, allow_singular=True)
    # Rectangle probability by inclusion-exclusion of scipy's (Genz) CDF, good to ~1e-6.
    p = (ref.cdf(hi) - ref.cdf([lo[0], hi[1]]) - ref.cdf([hi[0], lo[1]]) + ref.cdf(lo))
    assert overlap(d) == pytest.approx(p, abs=2e-5)


@SETTINGS
@given(st.floats(0, 300), st.floats(-1, 1), st.floats(-1e-6, 1e-6))
def test_huge_covariances_are_right_or_refused(log_var, rho, skew):
    var = 10.0**log_var
    cov = var * np.array([[1.0, rho], [rho + skew, 1.0]])
    try:
        d = Detection([3.0, 0.0], cov, 1.0)
    except ValueError as exc:
        assert "cov" in str(exc)
        assert abs(skew) > 1e-9 or var * max(1, abs(rho)) > MAX_VARIANCE
        return
    assert var <= MAX_VARIANCE
    p = overlap(d)
    assert 0.0 <= p <= 1.0
    if var > 1e8:  # sd > 1e4 m: a 5 m box holds at most area / (2 pi sd_min^2) of it
        assert p < 25 / (2 * np.pi * var * max(1 - abs(rho), 1e-12)) + 1e-12
    if abs(rho) < 0.999 and var < 1e4:
        ref = multivariate_normal([3.0, 0.0], 0.5 * (cov + cov.T))
        lo, hi = np.array([1.0, -2.0]), np.array([6.0, 3.0])
        q = ref.cdf(hi) - ref.cdf([lo[0], hi[1]]) - ref.cdf([hi[0], lo[1]]) + ref.cdf(lo)
        assert p == pytest.approx(q, abs=2e-5)


@SETTINGS
@given(st.floats(-10, 10), st.floats(-10, 10), st.floats(-10, 10), st.floats(-10, 10))
@example(2.2e-309, 0.0, 0.0, 0.0)  # subnormal: the floor's 1 / scale overflowed to NaN
@example(5e-324, 0.0, 0.0, 1e-310)
def test_any_matrix_is_a_valid_covariance_or_refused_naming_cov(a, b, b2, c):
    cov = np.array([[a, b], [b2, c]])
    try:
        d = Detection([3.0, 0.0], cov, 0.5)
    except ValueError as exc:
        assert "cov must be" in str(exc)
        scale = np.abs(cov).max()
        sym = 0.5 * (b + b2)
        eig = np.linalg.eigvalsh([[a, sym], [sym, c]])
        assert abs(b - b2) > 1e-9 * scale or eig[0] < -1e-10 * scale
        return
    assert np.array_equal(d.cov, d.cov.T) and np.all(np.isfinite(d.cov))
    np.linalg.cholesky(d.cov)  # the floor makes every accepted covariance factorable
    # The floor itself: smallest eigenvalue >= COV_FLOOR * max(1 m², largest), to the
    # eigensolver's rounding (a small eigenvalue is known to ~1e-16 of the largest).
    low, high = np.linalg.eigvalsh(d.cov)
    assert low >= COV_FLOOR * max(1.0, high) * (1 - 1e-6) - 1e-14 * high
    assert 0.0 <= overlap(d) <= 1.0


@pytest.mark.parametrize("cov", [[[1.0, 2.0], [0.0, 1.0]], [[-1.0, 0.0], [0.0, 1.0]],
                                 [[1.0, 0.0], [0.0, np.inf]], [[1e31, 0.0], [0.0, 1.0]]])
def test_bad_covariances_name_cov(cov):
    with pytest.raises(ValueError, match="cov"):
        Detection([0.0, 0.0], cov, 0.5)
