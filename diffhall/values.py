"""What a scene's values may be (docs/scene_file.md): one rule per kind of field,
shared by the scene file reader and :meth:`diffhall.Scene.set`, so that a value a file
may not hold is refused in Python too, with the same words.

A rule checks one number; :func:`check_value` applies a path's rules to a whole value
(a scalar, a colour, a vector) and raises ``ValueError`` with the message that the
caller prefixes with where the value came from (``FILE:LINE: KEY`` or the path).
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import numpy as np


class Rule(NamedTuple):
    """One number's rule: what it is called in a message, and its range."""

    what: str  # the words after "expected"
    low: float | None = None
    low_open: bool = False
    high: float | None = None
    high_open: bool = False
    geometry: bool = False  # a coordinate or length: its square must stay finite


def range_text(low: float | None, low_open: bool, high: float | None) -> str:
    if low is not None and high is not None:
        return f"a number in [{low:g}, {high:g}]"
    if low is not None:
        return f"a number {'>' if low_open else '>='} {low:g}"
    return "a number"


def _range(low=None, low_open=False, high=None, geometry=False) -> Rule:
    return Rule(range_text(low, low_open, high), low, low_open, high, geometry=geometry)


COEFFICIENT = _range(0.0, high=1.0)
EXPONENT = _range(0.0)
POSITIVE = _range(0.0, low_open=True)
LENGTH = _range(0.0, low_open=True, geometry=True)
CHANNEL = Rule("a colour channel >= 0", low=0.0)
GREY = Rule("a colour (numbers >= 0)", low=0.0)
COORDINATE = Rule("a number", geometry=True)
FOV = Rule("a field of view in degrees, 0 < fov < 180", low=0.0, low_open=True, high=180.0,
           high_open=True)


def largest(dtype: Any) -> float:
    """The largest finite value of ``dtype``."""
    return float(np.finfo(dtype).max)


def geometry_limit(dtype: Any) -> float:
    """The largest coordinate or length a scene may hold in ``dtype``: a power of ten
    whose square, summed over three axes and differences of two points, stays finite
    (1e18 in float32, 1e153 in float64). Beyond it a sphere or light would silently
    vanish: its squared distance overflows to inf."""
    return 10.0 ** math.floor(math.log10(math.sqrt(largest(dtype)) / 8))


def describe(value: Any) -> str:
    """A value as the user wrote it, shortened for a message."""
    if isinstance(value, bool | np.bool_):
        return "true" if value else "false"
    if isinstance(value, str):
        text = repr(value)
    elif isinstance(value, dict):
        text = "a table"
    elif isinstance(value, list | tuple):
        text = str(list(value))
    elif isinstance(value, np.ndarray):
        text = np.array2string(value, threshold=8, separator=", ")
    elif isinstance(value, float | np.floating):
        text = repr(float(value))
    else:
        text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def is_number(value: Any) -> bool:
    return isinstance(value, int | float | np.integer | np.floating) and not isinstance(
        value, bool | np.bool_
    )


def check_number(value: Any, rule: Rule, dtype: Any) -> float:
    """``value`` as a float of ``dtype``, or ``ValueError`` saying what was expected."""
    if not is_number(value):
        raise ValueError(f"expected {rule.what}, got {describe(value)}")
    try:
        x = float(value)
    except OverflowError:  # an integer beyond any float
        x = math.inf
    name = np.dtype(dtype).name
    if not math.isfinite(x) or abs(x) > largest(dtype):
        raise ValueError(f"expected a finite number ({name}), got {describe(value)}")
    x = float(np.asarray(x, dtype=dtype))
    if (rule.low is not None and (x < rule.low or (rule.low_open and x == rule.low))) or (
        rule.high is not None and (x > rule.high or (rule.high_open and x == rule.high))
    ):
        raise ValueError(f"expected {rule.what}, got {describe(value)}")
    if rule.geometry and abs(x) > geometry_limit(dtype):
        raise ValueError(
            f"expected a coordinate or length of magnitude at most "
            f"{geometry_limit(dtype):.0e} in {name} (a larger one overflows when squared "
            f"and the object vanishes; use smaller units, or float64 with "
            f"JAX_ENABLE_X64=1), got {describe(value)}")
    return x


# ------------------------------------------------------------------ rules by path

_MATERIAL_RULES = {"k_dr": COEFFICIENT, "k_sr": COEFFICIENT, "k_st": COEFFICIENT,
                   "n": EXPONENT, "n_t": EXPONENT, "eta": POSITIVE, "F_dr": CHANNEL,
                   "F_sr": CHANNEL, "F_st": CHANNEL, "T": CHANNEL, "kappa": CHANNEL}
_COLOURS = ("ambient", "ambient.color", "medium.T", "background", "render.background")


def rule_of(path: str) -> Rule:
    """The rule for each number at a :meth:`diffhall.Scene.set` path."""
    parts = path.split(".")
    if parts[0] == "materials" and len(parts) == 3 and parts[2] in _MATERIAL_RULES:
        return _MATERIAL_RULES[parts[2]]
    if parts[0] == "materials" and len(parts) > 3 and parts[2] == "eta":
        # a law of the wavelength: n_d and the Abbe number > 0, Sellmeier's B and C >= 0
        return POSITIVE if parts[3] in ("n_d", "abbe") else CHANNEL
    if path in _COLOURS or (parts[0] == "lights" and parts[-1] == "color"):
        return CHANNEL
    if path == "medium.eta":
        return POSITIVE
    if parts[-1] == "radius":
        return LENGTH
    if parts[-1] == "fov":
        return FOV
    return COORDINATE  # positions, centres, points, normals, eye, look_at, up


def check_value(path: str, value: Any, dtype: Any) -> None:
    """Refuse (``ValueError``, message without the path) a concrete value that the
    scene file reader would refuse at ``path``; the value's shape is checked by the
    caller. Per number: its rule (:func:`rule_of`); per vector: a light's w is 0 or 1
    with a non-zero direction for w = 0, and a plane's normal is non-zero."""
    if isinstance(value, str) or isinstance(value, bool | np.bool_):
        raise ValueError(f"expected {rule_of(path).what}, got {describe(value)}")
    try:
        array = np.asarray(value)
    except (ValueError, TypeError):  # ragged nested lists
        raise ValueError(f"expected {rule_of(path).what}, got {describe(value)}") from None
    if array.dtype.kind not in "iuf":  # booleans, strings, objects, complex numbers
        raise ValueError(f"expected {rule_of(path).what}, got {describe(value)}")
    rule = rule_of(path)
    flat = array.reshape(-1)
    numbers = flat.astype(np.float64) if array.dtype.kind == "f" else flat
    bad = first_bad(numbers, rule, dtype)
    if bad is not None:
        try:
            check_number(flat[bad].item(), rule, dtype)
        except ValueError as err:
            where = f"[{', '.join(map(str, np.unravel_index(bad, array.shape)))}]" \
                if array.ndim else ""
            raise ValueError(f"{where}: {err}" if where else str(err)) from None
    parts = path.split(".")
    if parts[0] == "lights" and parts[-1] == "position" and array.shape[-1:] == (4,):
        w = np.asarray(array, dtype=np.float64)[..., 3].reshape(-1)
        odd = w[(w != 0.0) & (w != 1.0)]
        if odd.size:
            raise ValueError(f"w = {describe(odd[0])}: expected w = 1 (a point light) "
                             "or w = 0 (a directional light)")
        if np.any((w == 0.0) & ~np.any(np.asarray(array)[..., :3] != 0, axis=-1)):
            raise ValueError("a directional light (w = 0) needs a non-zero direction "
                             "(x, y, z)")
    if parts[0] == "objects" and parts[-1] == "scale" and np.any(array == 0):
        raise ValueError("has a zero: a mesh's scale must be non-zero along x, y and z")
    if parts[-1] == "normal" and array.size and not np.any(array != 0):
        raise ValueError("is zero: expected a non-zero direction (the plane's outside)")


def first_bad(numbers: np.ndarray, rule: Rule, dtype: Any) -> int | None:
    """The index of the first number ``rule`` refuses, or None; vectorised so that a
    large value (a texture) costs no Python loop."""
    x = np.asarray(numbers, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        bad = ~np.isfinite(x) | (np.abs(x) > largest(dtype))
        if rule.low is not None:
            bad |= (x <= rule.low) if rule.low_open else (x < rule.low)
        if rule.high is not None:
            bad |= (x >= rule.high) if rule.high_open else (x > rule.high)
        if rule.geometry:
            bad |= np.abs(x) > geometry_limit(dtype)
    hits = np.flatnonzero(bad)
    return int(hits[0]) if hits.size else None


__all__ = ["Rule", "check_number", "check_value", "describe", "first_bad", "geometry_limit",
           "rule_of"]
