"""Conversions of user input into what the binding expects, with errors that name the parameter.

Ranges and physics are checked in the Rust core; this only turns Python objects into floats,
ints and float64 arrays.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from hybrid_dem.errors import ConfigError


def _fail(name: str, value: Any, expected: str) -> ConfigError:
    err = ConfigError(f"invalid {name} = {value!r}: {expected}")
    err.parameter, err.value, err.expected = name, repr(value), expected
    return err


def to_float(name: str, value: Any) -> float:
    if isinstance(value, bool):
        raise _fail(name, value, "must be a number")
    try:
        return float(value)
    except (TypeError, ValueError):
        raise _fail(name, value, "must be a number") from None


def to_int(name: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        if isinstance(value, float) and value.is_integer():
            return int(value)
        raise _fail(name, value, "must be an integer")
    return int(value)


def to_optional_int(name: str, value: Any) -> int | None:
    return None if value is None else to_int(name, value)


def to_triple(name: str, value: Any, kind: type) -> tuple[Any, Any, Any]:
    try:
        items = tuple(value)
    except TypeError:
        raise _fail(name, value, "must be a sequence of 3 values") from None
    if len(items) != 3:
        raise _fail(name, value, "must have exactly 3 values")
    if kind is bool:
        if not all(isinstance(v, bool | np.bool_) for v in items):
            raise _fail(name, value, "must be 3 booleans")
        return (bool(items[0]), bool(items[1]), bool(items[2]))
    return tuple(to_float(f"{name}[{k}]", v) for k, v in enumerate(items))  # type: ignore[return-value]


def to_array(name: str, value: Any) -> np.ndarray:
    try:
        return np.ascontiguousarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise _fail(name, value, "must be an array of numbers") from None


def per_particle(name: str, value: Any, n: int) -> np.ndarray:
    """A scalar broadcast to (n,), or an (n,) array."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise _fail(name, value, "must be a number or an array of numbers") from None
    if arr.ndim == 0:
        return np.full(n, float(arr))
    return np.ascontiguousarray(arr)
