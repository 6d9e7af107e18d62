"""The shared argument checks: type errors vs value errors, ranges, frame lists, fitted state."""

import numpy as np
import pytest

from perception.calibration import BetaCalibrator, PerceptionCalibrator
from perception.calibration.pixel import PixelCalibrator
from perception.calibration.quantile import QuantileCalibrator
from perception.validation import (
    NotFittedError,
    frame_indices,
    integer,
    positive,
    real_number,
)


@pytest.mark.parametrize("value", ["3", 3.0, None, True, np.float64(2.0)])
def test_integer_refuses_non_integers_with_a_type_error(value):
    with pytest.raises(TypeError, match="steps must be an integer"):
        integer(value, "steps", minimum=1)


@pytest.mark.parametrize("value, kwargs, match", [
    (0, {"minimum": 1}, "positive integer"),
    (-1, {"minimum": 0}, "non-negative integer"),
    (4, {"minimum": 5}, ">= 5"),
    (11, {"maximum": 10}, "<= 10"),
])
def test_integer_range(value, kwargs, match):
    with pytest.raises(ValueError, match=match):
        integer(value, "n", **kwargs)


def test_integer_accepts_numpy_integers_and_returns_python_ints():
    out = integer(np.int32(7), "n", minimum=0, maximum=7)
    assert out == 7 and type(out) is int


def test_real_number_type_and_value_errors():
    with pytest.raises(TypeError, match="x must be a real number"):
        real_number("1.0", "x")
    with pytest.raises(ValueError, match="x must be finite"):
        real_number(float("nan"), "x")
    with pytest.raises(ValueError, match="x must be > 0"):
        positive(0.0, "x")


def test_frame_indices():
    assert frame_indices(None, 3).tolist() == [0, 1, 2]
    assert frame_indices(np.int64(2), 3).tolist() == [2]
    assert frame_indices([2, 0], 3).tolist() == [2, 0]
    with pytest.raises(ValueError, match=r"frames must lie in \[0, 2\]"):
        frame_indices([0, 3], 3)
    with pytest.raises(ValueError, match=r"frames must lie in \[0, 2\]"):
        frame_indices([-1], 3)
    with pytest.raises(TypeError, match="integer frame indices"):
        frame_indices([0.5], 3)
    with pytest.raises(ValueError, match="1-D"):
        frame_indices([[0]], 3)


@pytest.mark.parametrize("estimator, call", [
    (BetaCalibrator(), lambda e: e.predict([0.5])),
    (PixelCalibrator(), lambda e: e.predict([0.5])),
    (QuantileCalibrator(), lambda e: e.predict([0.5])),
    (PerceptionCalibrator(), lambda e: e.calibrate_probs(np.zeros((1, 200, 200)))),
])
def test_unfitted_estimators_raise_not_fitted_error(estimator, call):
    with pytest.raises(NotFittedError, match="not fitted"):
        call(estimator)
    assert issubclass(NotFittedError, ValueError) and issubclass(NotFittedError, AttributeError)
