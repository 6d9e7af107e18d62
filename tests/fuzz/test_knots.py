"""Property test: the pixel map's lookup table is np.interp on any knots and float32 values."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from perception.calibration.knots import KnotTable

probs = st.floats(0.0, 1.0, allow_subnormal=True, width=32)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(0.0, 1.0, allow_subnormal=True), min_size=1, max_size=40,
                unique=True),
       st.lists(st.floats(0.0, 1.0), min_size=40, max_size=40),
       st.lists(probs, min_size=1, max_size=200))
def test_table_is_np_interp(knots, values, queries):
    xp = np.unique(np.abs(np.asarray(knots, dtype=np.float64)))
    fp = np.sort(np.asarray(values[:xp.size]))
    q = np.asarray(queries, dtype=np.float32)
    q = np.concatenate([q, xp.astype(np.float32)])
    got = KnotTable(xp, fp)(q)
    np.testing.assert_array_equal(got, np.interp(q.astype(np.float64), xp, fp))
