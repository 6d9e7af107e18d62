"""Fuzzing calibration files and degenerate calibration fits.

Edited files: every field of a saved PerceptionCalibrator is removed, or set to NaN, an
infinity, a string or a list of the wrong length, and the version is changed; each edit must
either load to a working calibrator (informational fields, a shorter region family) or be a
``ValueError`` naming the field. Degenerate fits (one class, one sample, constant scores) must
give their closed-form answer or a ``ValueError``.
"""

import copy
import json
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from shapely.geometry import box

from perception.calibration import (
    BetaCalibrator,
    PerceptionCalibrator,
    PixelCalibrator,
    QuantileCalibrator,
)

FUZZ = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
N_T = 3


def _fitted() -> PerceptionCalibrator:
    """A fitted calibrator assembled from maps fitted on synthetic data (no simulation)."""
    rng = np.random.default_rng(0)
    cal = PerceptionCalibrator([box(0, -5, 20, 5), box(20, -5, 40, 5)], progress=False)
    p = rng.uniform(size=400)
    cal.pixel_ = PixelCalibrator().fit(np.round(p, 2), rng.uniform(size=400) < p)
    cal.presence_ = [BetaCalibrator().fit(p, rng.uniform(size=400) < p**2) for _ in range(N_T)]
    cal.undetected_ = [BetaCalibrator().fit(p, rng.uniform(size=400) < p / 2)
                       for _ in range(N_T)]
    cal.location_ = [{a: QuantileCalibrator(max_knots=20).fit(rng.uniform(size=50))
                      for a in ("distance", "direction")} for _ in range(N_T)]
    cal.n_timesteps_ = N_T
    cal.footprint_radius_ = 0.25
    cal.fit_summary_ = {"n_frames": 1, "pooled_fallbacks": []}
    return cal


STATE = json.loads(json.dumps(_fitted().to_dict()))
GRID = np.zeros((N_T, 100, 100))
GRID[:, 40:43, 50:52] = 0.9


def _paths(node, prefix=()):
    """Every field path of a JSON document (dict keys and list positions)."""
    items = node.items() if isinstance(node, dict) else enumerate(node)
    for key, value in items:
        path = (*prefix, key)
        yield path
        if isinstance(value, dict | list):
            yield from _paths(value, path)


PATHS = list(_paths(STATE))
EDITS = ("remove", "nan", "inf", "-inf", "string", "shorter", "longer", "bool", "null")


def _edit(state, path, edit):
    """Apply one edit in place; False when it does not apply to that field."""
    parent = state
    for key in path[:-1]:
        parent = parent[key]
    key, value = path[-1], parent[path[-1]]
    if edit == "remove":
        if isinstance(parent, list):
            return False
        del parent[key]
    elif edit in ("shorter", "longer"):
        if not isinstance(value, list) or not value:
            return False
        parent[key] = value[:-1] if edit == "shorter" else [*value, value[-1]]
    else:
        parent[key] = {"nan": math.nan, "inf": math.inf, "-inf": -math.inf,
                       "string": "0.5", "bool": True, "null": None}[edit]
    return True


def _harmless(path, edit, before):
    """Edits that leave a valid calibration (the rest must be refused)."""
    if path[0] == "fit_summary" and len(path) > 1:
        return True  # informational, free-form
    if path[:2] == ("settings", "undetected_regions"):
        # A shorter (non-empty) family of regions, or a vertex list edited into another
        # valid polygon, is still a calibration.
        return None
    if path == ("settings", "footprint_radius") and edit == "null":
        return True  # None means "learn it", a valid setting
    if path[0] == "pixel" and path[-1] == "ceiling" and edit == "null":
        return True  # None means "no ceiling"
    if path == ("settings", "roq") and edit == "bool":
        return True  # also fit the roq-cal maps: a valid setting
    if path in (("roq",), ("box_extent",)) and edit == "null":
        return True  # no roq-cal maps / no box-extent maps, as the unedited state
    return before == "same"


def _expected_name(path):
    """The part of the path the error message must name."""
    if path[:2] == ("settings", "undetected_regions"):
        return "undetected_regions"
    keys = [k for k in path if isinstance(k, str)]
    return keys[-1]


def _check(state, path, edit):
    harmless = _harmless(path, edit, None)
    try:
        cal = PerceptionCalibrator.from_dict(state)
    except ValueError as exc:
        assert harmless is not True, f"{path} {edit}: refused a valid edit: {exc}"
        name = _expected_name(path)
        assert f"'{name}'" in str(exc) or name in str(exc), (path, edit, str(exc))
        return
    assert harmless is not False, f"{path} {edit}: accepted"
    # Whatever loads must work end to end.
    per = cal.perceive(GRID)
    for t in range(N_T):
        occ = per.occupancy(box(-5, -5, 5, 5), t)
        assert 0.0 <= occ <= 1.0


@FUZZ
@given(st.sampled_from(PATHS), st.sampled_from(EDITS))
def test_every_edited_field_loads_or_is_refused_by_name(path, edit):
    state = copy.deepcopy(STATE)
    if not _edit(state, path, edit):
        return
    _check(state, path, edit)


# The fields a hand edit is most likely to touch, each with every edit (deterministic).
KEY_PATHS = [p for p in PATHS if (len(p) <= 2 or p[-1] in ("shift", "scale", "a", "b", "c"))
             and (len(p) < 2 or p[0] != "location" or p[1] == 0)]


@pytest.mark.parametrize("path", KEY_PATHS)
def test_key_fields_with_every_edit(path):
    for edit in EDITS:
        state = copy.deepcopy(STATE)
        if _edit(state, path, edit):
            _check(state, path, edit)


@pytest.mark.parametrize("version", [0, 4, "1", 1.5, True, None, math.nan])
def test_unknown_versions_are_refused(version):
    state = copy.deepcopy(STATE)
    state["format_version"] = version
    with pytest.raises(ValueError, match="format_version"):
        PerceptionCalibrator.from_dict(state)


def test_the_unedited_state_round_trips():
    back = PerceptionCalibrator.from_dict(copy.deepcopy(STATE))
    assert json.loads(json.dumps(back.to_dict())) == STATE


# ------------------------------------------------------------------------------- fits
probs = st.lists(st.floats(0.0, 1.0), min_size=1, max_size=60)


@FUZZ
@given(probs, st.sampled_from([0.0, 1.0]))
def test_beta_on_one_class_is_a_clear_error(p, label):
    with pytest.raises(ValueError, match="both classes"):
        BetaCalibrator().fit(p, np.full(len(p), label))


@FUZZ
@given(st.floats(0.0, 1.0), st.lists(st.booleans(), min_size=2, max_size=60)
       .filter(lambda y: 0 < sum(y) < len(y)))
def test_beta_on_a_constant_score_is_the_base_rate(p, y):
    cal = BetaCalibrator().fit(np.full(len(y), p), y)
    assert cal.a_ == 0.0 and cal.b_ == 0.0
    np.testing.assert_allclose(cal.predict([0.0, p, 1.0]), np.mean(y), rtol=1e-9)


@FUZZ
@given(probs, st.sampled_from([0.0, 1.0]))
def test_pixel_on_one_class_is_the_floor_or_the_ceiling(p, label):
    if len(p) < 2:
        with pytest.raises(ValueError, match="at least two"):
            PixelCalibrator().fit(p, np.full(len(p), label))
        return
    cal = PixelCalibrator().fit(p, np.full(len(p), label))
    want = 1 / len(p) if label == 0 else 1 - 1 / len(p)
    np.testing.assert_allclose(cal.predict(np.linspace(0, 1, 11)), want, rtol=1e-12)


@FUZZ
@given(st.floats(0.0, 1.0), st.lists(st.booleans(), min_size=2, max_size=60))
def test_pixel_on_a_constant_score_is_the_bounded_base_rate(p, y):
    cal = PixelCalibrator().fit(np.full(len(y), p), y)
    want = np.clip(np.mean(y), 1 / len(y), 1 - 1 / len(y))
    np.testing.assert_allclose(cal.predict([0.0, p, 1.0]), want, rtol=1e-12)


def test_pixel_on_a_single_cell():
    with pytest.raises(ValueError, match="at least two"):
        PixelCalibrator().fit([0.3], [1])
    with pytest.raises(ValueError, match="at least two"):
        PixelCalibrator().fit([0.3, 0.6], [1, 0], sample_weight=[0.5, 0.5])
    # Without the 1/n floor one cell is a valid fit: its label everywhere.
    cal = PixelCalibrator(floor=0.0, ceiling=None).fit([0.3], [1])
    np.testing.assert_array_equal(cal.predict([0.0, 0.3, 1.0]), [1.0, 1.0, 1.0])
    with pytest.raises(ValueError, match="p holds no cell"):
        PixelCalibrator().fit(np.array([]), np.array([]))


@FUZZ
@given(st.lists(st.sampled_from([0.0, 1.0, 0.37]), min_size=2, max_size=40))
def test_quantile_on_degenerate_cdf_values_is_a_clear_error(q):
    distinct_inside = {v for v in q if 0 < v < 1}
    if len(distinct_inside) >= 2:
        return
    with pytest.raises(ValueError, match="q must hold at least two distinct values"):
        QuantileCalibrator().fit(q)


@FUZZ
@given(st.lists(st.floats(0.0, 1.0), min_size=2, max_size=80)
       .filter(lambda q: len({v for v in q if 0 < v < 1}) >= 2))
def test_quantile_on_any_spread_is_a_monotone_map_with_a_finite_summary(q):
    cal = QuantileCalibrator().fit(q)
    u = np.linspace(0, 1, 101)
    r = cal.predict(u)
    assert r[0] >= 0 and r[-1] == 1.0 and np.all(np.diff(r) >= 0)
    # The map is the empirical CDF of q at each knot strictly inside (0, 1).
    inside = (cal.x_knots_ > 0) & (cal.x_knots_ < 1)
    ecdf = np.searchsorted(np.sort(q), cal.x_knots_[inside], side="right") / len(q)
    np.testing.assert_allclose(cal.y_knots_[inside], ecdf)
    assert np.isfinite(cal.shift_) and 0 < cal.scale_ < np.inf
