"""Property and bad-input tests of the validation statistics: Clopper-Pearson intervals, sweep
verdicts, the oracle and the histogram metrics.

Every generated case either gives the right answer (checked against scipy, a brute-force
recomputation or the metric functions on every event) or raises ValueError / TypeError naming
the argument.
"""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.stats import binomtest

from calperun_plan.sweep import clopper_pearson, oracle_choice, verdict
from perception.metrics import BinaryHistogram, brier, ece, histogram_metrics, nll

SETTINGS = settings(max_examples=60, deadline=None)
counts = st.integers(min_value=0, max_value=400)
confidences = st.floats(min_value=0.5, max_value=0.999)


@SETTINGS
@given(k=counts, extra=counts, confidence=confidences)
def test_clopper_pearson_matches_scipy(k, extra, confidence):
    n = k + extra
    if n == 0:
        with pytest.raises(ValueError, match="n"):
            clopper_pearson(k, n, confidence)
        return
    lo, hi = clopper_pearson(k, n, confidence)
    ref = binomtest(k, n).proportion_ci(confidence_level=confidence, method="exact")
    assert lo == pytest.approx(ref.low, abs=1e-10)
    assert hi == pytest.approx(ref.high, abs=1e-10)
    assert 0 <= lo <= k / n <= hi <= 1


bad_numbers = st.sampled_from([np.nan, np.inf, -np.inf, 0.5, 2.25, -1.0, -7.0])


@SETTINGS
@given(value=bad_numbers, which=st.sampled_from(["k", "n"]), n=st.integers(1, 50))
def test_clopper_pearson_bad_counts_name_the_argument(value, which, n):
    k = value if which == "k" else 0
    n_arg = value if which == "n" else n
    with pytest.raises(ValueError, match=which):
        clopper_pearson(k, n_arg)


@SETTINGS
@given(n=st.integers(1, 50), over=st.integers(1, 20))
def test_clopper_pearson_more_events_than_trials(n, over):
    with pytest.raises(ValueError, match="k must be <= n"):
        clopper_pearson(n + over, n)


@SETTINGS
@given(value=st.sampled_from(["3", b"3", None, object(), {"k": 1}]),
       which=st.sampled_from(["k", "n"]))
def test_clopper_pearson_wrong_types(value, which):
    with pytest.raises(TypeError, match=which):
        clopper_pearson(value, 5) if which == "k" else clopper_pearson(1, value)


@SETTINGS
@given(k=counts, extra=counts, budget=st.floats(0.0, 1.0), confidence=confidences)
def test_verdict_is_the_interval_against_the_budget(k, extra, budget, confidence):
    n = k + extra
    got = verdict(k, n, budget, confidence)
    if n == 0:
        assert got == "no plans"
        return
    ref = binomtest(k, n).proportion_ci(confidence_level=confidence, method="exact")
    # Away from the cut points the verdict follows the exact interval.
    if abs(ref.high - budget) > 1e-9 and abs(ref.low - budget) > 1e-9:
        want = ("held" if ref.high <= budget else "violated" if ref.low > budget
                else "not refuted")
        assert got == want
    # A larger budget never turns a kept promise into a broken one.
    order = {"violated": 0, "not refuted": 1, "held": 2}
    assert order[verdict(k, n, min(1.0, budget + 0.1), confidence)] >= order[got]


@SETTINGS
@given(collides=st.lists(st.booleans(), min_size=1, max_size=30), data=st.data())
def test_oracle_is_the_fastest_free_candidate(collides, data):
    m = len(collides)
    progress = np.array(data.draw(st.lists(st.sampled_from([0.0, 5.0, 10.0, 12.5, 20.0]),
                                           min_size=m, max_size=m)))
    braking = data.draw(st.integers(0, m - 1))
    j, fell_back = oracle_choice(np.array(collides), progress, braking)
    free = [i for i in range(m) if not collides[i]]
    if not free:
        assert (j, fell_back) == (braking, True)
        return
    best = max(progress[i] for i in free)
    assert not fell_back and not collides[j] and progress[j] == best
    assert j == min(i for i in free if progress[i] == best)  # the first of equals


probabilities = st.sampled_from([0.0, 1e-6, 1e-3, 0.1, 0.1, 0.25, 0.5, 0.5, 0.9, 1.0])


@SETTINGS
@given(cells=st.lists(st.tuples(probabilities, st.booleans()), min_size=1, max_size=60),
       n_bins=st.integers(1, 12), as_float32=st.booleans())
def test_histogram_metrics_equal_the_per_event_metrics(cells, n_bins, as_float32):
    p = np.array([c[0] for c in cells], dtype=np.float32 if as_float32 else np.float64)
    y = np.array([c[1] for c in cells])
    h = BinaryHistogram()
    h.add(p, y)
    v, n, pos = h.values, h.counts, h.positives
    got = histogram_metrics(v, n, pos, n_bins)
    cells_p = p.astype(np.float64)
    freq = pos / n
    assert got["ece_width"] == pytest.approx(ece(cells_p, y, n_bins, "width"), abs=1e-12)
    assert got["ece_size"] == pytest.approx(ece(v, freq, n_bins, "size", n), abs=1e-12)
    assert got["mean_predicted"] == pytest.approx(cells_p.mean(), abs=1e-12)
    assert got["brier"] == pytest.approx(np.mean((cells_p - y) ** 2), abs=1e-12)
    want_nll = nll(cells_p, y)
    assert got["nll"] == pytest.approx(want_nll, abs=1e-12) or (np.isinf(got["nll"])
                                                                 and np.isinf(want_nll))
    assert got["brier"] >= brier(v, freq, n) - 1e-12  # ties' label spread only adds


@SETTINGS
@given(p=st.lists(st.floats(allow_nan=True, allow_infinity=True), min_size=1, max_size=5))
def test_histogram_rejects_what_is_no_probability(p):
    arr = np.array(p)
    good = np.all(np.isfinite(arr)) and np.all((arr >= 0) & (arr <= 1))
    h = BinaryHistogram()
    if good:
        h.add(arr, np.zeros(arr.size, dtype=bool))
        assert h.counts.sum() == arr.size
    else:
        with pytest.raises(ValueError, match="p"):
            h.add(arr, np.zeros(arr.size, dtype=bool))


# ---------------------------------------------------------------------------------------------
# evaluate_logs / collect_statistics arguments
def _frame():
    from perception.io import Frame

    n_t = 5
    return Frame(probs=np.zeros((n_t, 40, 40), dtype=np.float32),
                 gt_occupancy=np.zeros((n_t, 40, 40), dtype=bool),
                 gt_objects=[np.zeros((0, 2))] * n_t, sequence="s", ego_speed=5.0,
                 origin=(19.5, 19.5))


garbage = st.one_of(st.none(), st.integers(), st.text(max_size=5), st.floats(),
                    st.lists(st.integers(), min_size=1, max_size=4),
                    st.dictionaries(st.text(max_size=3), st.integers(), max_size=2),
                    st.just(np.arange(3)))


@settings(max_examples=25, deadline=None)
@given(value=garbage)
def test_evaluate_logs_rejects_what_is_no_dataset(value):
    from calperun_plan.validate import evaluate_logs

    with pytest.raises(TypeError, match="dataset"):
        evaluate_logs(value, None, None, methods=("uncal",), progress=False)


@settings(max_examples=25, deadline=None)
@given(value=garbage.filter(lambda v: v is not None))
def test_evaluate_logs_rejects_what_is_no_calibrator(value):
    from calperun_plan.validate import evaluate_logs

    with pytest.raises(TypeError, match="calibrator"):
        evaluate_logs([_frame()], None, value, methods=("uncal",), progress=False)


@settings(max_examples=25, deadline=None)
@given(frames=st.one_of(st.lists(st.floats(allow_nan=False), min_size=1, max_size=3),
                        st.lists(st.integers(1, 10**6), min_size=1, max_size=3),
                        st.lists(st.integers(-10**6, -1), min_size=1, max_size=3)))
def test_evaluate_logs_frame_lists(frames):
    from calperun_plan.validate import evaluate_logs

    error = TypeError if isinstance(frames[0], float) else ValueError
    with pytest.raises(error, match="frames"):
        evaluate_logs([_frame()], frames, None, methods=("uncal",), progress=False)


@settings(max_examples=25, deadline=None)
@given(value=garbage)
def test_collect_statistics_rejects_what_is_no_calibrator(value):
    from perception.evaluation import collect_statistics

    with pytest.raises(TypeError, match="calibrator"):
        collect_statistics([_frame()], [0], value, progress=False)
