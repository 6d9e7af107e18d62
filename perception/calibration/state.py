"""Checks for calibration state read back from JSON, each error naming the field by its path.

A saved calibration is plain JSON and may be edited by hand, so every field is checked when it
is read: present, of the right JSON type, finite and in range. Errors are ``ValueError`` (the
file's content is a value, whatever went wrong in it) and name the field as a path such as
``state['location'][2]['distance']['shift']``, so a bad file is refused at ``load`` rather than
failing later, far from its cause, at ``perceive``.
"""

from __future__ import annotations

import math

import numpy as np


def where(name: str, key) -> str:
    """The path of ``key`` inside the object at path ``name``."""
    return f"{name}[{key!r}]"


def obj(value, name: str) -> dict:
    """``value`` as a JSON object (dict)."""
    if not isinstance(value, dict):
        raise ValueError(f"{name} must be a JSON object, got {type(value).__name__}")
    return value


def seq(value, name: str, length: int | None = None) -> list:
    """``value`` as a JSON array, of ``length`` items when given."""
    if not isinstance(value, list | tuple):
        raise ValueError(f"{name} must be a JSON array, got {type(value).__name__}")
    if length is not None and len(value) != length:
        raise ValueError(f"{name} must hold {length} items (one per timestep), got {len(value)}")
    return list(value)


def field(state, key: str, name: str):
    """The value of ``key`` in the object at ``name``."""
    state = obj(state, name)
    if key not in state:
        raise ValueError(f"{name} is missing the field {key!r}")
    return state[key]


def _number(value, path: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise ValueError(f"{path} must be a number, got {value!r}")
    try:
        x = float(value)
    except OverflowError:  # a JSON integer beyond the float range
        x = math.inf
    if not math.isfinite(x):
        raise ValueError(f"{path} must be finite, got {value!r}")
    return x


def real(state, key: str, name: str, *, minimum: float | None = None,
         maximum: float | None = None, strict: bool = False, optional: bool = False):
    """A finite number in ``[minimum, maximum]`` (open at ``minimum`` with ``strict``); ``None``
    is allowed with ``optional``."""
    value = field(state, key, name)
    path = where(name, key)
    if value is None and optional:
        return None
    x = _number(value, path)
    if minimum is not None and (x < minimum or (strict and x == minimum)):
        raise ValueError(f"{path} must be {'>' if strict else '>='} {minimum}, got {x}")
    if maximum is not None and x > maximum:
        raise ValueError(f"{path} must be <= {maximum}, got {x}")
    return x


def whole(state, key: str, name: str, *, minimum: int) -> int:
    """An integer (a JSON integer, or a float with an integer value) >= ``minimum``."""
    value = field(state, key, name)
    path = where(name, key)
    x = _number(value, path)
    if not x.is_integer():
        raise ValueError(f"{path} must be an integer, got {value!r}")
    if x < minimum:
        raise ValueError(f"{path} must be an integer >= {minimum}, got {int(x)}")
    return int(x)


def choice(state, key: str, name: str, options: tuple):
    """One of ``options`` (strings or ``None``)."""
    value = field(state, key, name)
    if not (value is None or isinstance(value, str)) or value not in options:
        raise ValueError(f"{where(name, key)} must be one of {options}, got {value!r}")
    return value


def probabilities(state, key: str, name: str) -> np.ndarray:
    """A non-empty 1-D array of finite numbers in [0, 1]."""
    path = where(name, key)
    value = seq(field(state, key, name), path)
    if not value:
        raise ValueError(f"{path} must not be empty")
    numeric = [not isinstance(v, bool) and isinstance(v, int | float) for v in value]
    if not all(numeric):
        i = numeric.index(False)
        raise ValueError(f"{path}[{i}] must be a number, got {value[i]!r}")
    try:
        arr = np.asarray(value, dtype=np.float64)
    except OverflowError:  # a JSON integer beyond the float range
        raise ValueError(f"{path} holds a number beyond the float range") from None
    bad = ~(np.isfinite(arr) & (arr >= 0.0) & (arr <= 1.0))
    if bad.any():
        i = int(np.argmax(bad))
        raise ValueError(f"{path}[{i}] must be a finite number in [0, 1], got {value[i]!r}")
    return arr


def kind(state, name: str, expected: str, writer: str) -> dict:
    """``state`` as an object whose ``kind`` is ``expected`` (written by ``writer``)."""
    if not isinstance(state, dict) or state.get("kind") != expected:
        raise ValueError(f"{name} must be a dict written by {writer} (kind {expected!r})")
    return state


def increasing(x: np.ndarray, path: str, *, strict: bool) -> None:
    """Refuse knots that are not (strictly) increasing, naming the first offending position."""
    step = np.diff(x)
    bad = step <= 0 if strict else step < 0
    if bad.any():
        i = int(np.argmax(bad)) + 1
        raise ValueError(f"{path} must be {'strictly ' if strict else 'non-'}"
                         f"{'increasing' if strict else 'decreasing'}, not at [{i}]")
