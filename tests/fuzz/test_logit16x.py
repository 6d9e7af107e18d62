"""Property tests of the logit16x encoding: exact from the threshold on, bounded below it."""

from __future__ import annotations

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from perception.store.encoding import consistent, decode, encode, relative_error_bound

FUZZ = settings(max_examples=60, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.too_slow])

# float32 probabilities: anything in [0, 1], with the edges and values near a threshold drawn
# often (hypothesis favours boundaries), subnormals included.
PROBS = hnp.arrays(np.float32, hnp.array_shapes(min_dims=1, max_dims=3, max_side=9),
                   elements=st.floats(0, 1, width=32))
THRESHOLDS = st.one_of(st.sampled_from([0.002, 0.004, 0.5, 1.0]),
                       st.floats(2.0 ** -20, 1, width=32).map(float))


@FUZZ
@given(p=PROBS, tau=THRESHOLDS)
def test_round_trip_is_exact_from_the_threshold_on_and_bounded_below(p, tau):
    stored = encode(p, "logit16x", tau)
    q = decode(stored, "logit16x")
    assert q.dtype == np.float32 and q.shape == p.shape
    high = p >= np.float32(tau)
    np.testing.assert_array_equal(q[high], p[high])
    # Below: the logit16 value, bit for bit, within the documented bound of p and of 1 - p.
    np.testing.assert_array_equal(q[~high], decode(encode(p, "logit16"), "logit16")[~high])
    p64, q64 = p.astype(np.float64), q.astype(np.float64)
    bound = relative_error_bound(p, "logit16x", tau)
    err = np.abs(q64 - p64)
    with np.errstate(invalid="ignore"):  # inf * 0 at p = 0 (exact)
        ok = (err <= bound * p64) & (err <= bound * (1 - p64) + 2.0 ** -25)
    assert np.all(ok | (q64 == p64))
    assert np.all((q >= 0) & (q <= 1))
    # What was written passes the reader's agreement check.
    assert consistent(*stored, tau) is None


@FUZZ
@given(p=PROBS, tau=THRESHOLDS, data=st.data())
def test_a_lost_exact_value_is_caught(p, tau, data):
    logits, exact = encode(p, "logit16x", tau)
    stored = np.flatnonzero(exact)
    if stored.size == 0:
        return
    k = data.draw(st.sampled_from(list(stored)), label="cell")
    lost = exact.copy()
    lost.flat[k] = 0
    assert "without an exact value" in consistent(logits, lost, tau)
