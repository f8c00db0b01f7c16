"""Input checks that run before any tracing.

Every check names the parameter, the value given and the valid range. Checks act only on
concrete values: inside `jit`/`vmap` the values are tracers and were (or will be) checked at
the edge where they entered, e.g. when a scenario file or a sweep distribution was read.
"""

from __future__ import annotations

import difflib
import math
import warnings
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np


class JaxfinWarning(UserWarning):
    """A legal but dangerous condition (e.g. SPR violated, unstable plant)."""


class IgnoredTablesWarning(JaxfinWarning):
    """A command read only the scenario part of a file and skipped its other tables (e.g.
    `jaxfin simulate --config` of a sweep file skips `[uncertain]`)."""


def warn(msg: str) -> None:
    warnings.warn(msg, JaxfinWarning, stacklevel=3)


FIELD_HINT_V_PER_M = 1e4  # a drive-field limit below this is implausible in V/m (PZT: ~1e6-2e6 V/m)


def check_field_unit(where: str, v) -> None:
    """Warn when a field limit [V/m] looks typed in kV/mm: below
    `FIELD_HINT_V_PER_M`, "entered in kV/mm? 2 kV/mm is 2e6 V/m"."""
    if v is not None and math.isfinite(float(v)) and 0 < float(v) < FIELD_HINT_V_PER_M:
        v = float(v)
        warn(f"{where} = {v:g} V/m is implausible for a piezo drive-field limit (< {FIELD_HINT_V_PER_M:g} V/m; a PZT layer "
             f"takes about 1e6-2e6 V/m): entered in kV/mm? {v:g} kV/mm is {v * 1e6:g} V/m")


def did_you_mean(word: str, options) -> str:
    """' (did you mean 'x'?)' for the closest of `options` to a mistyped `word`, or ''. A
    statistic that is a quantile by another name ("median") points to the quantile."""
    if str(word).lower() == "median" and "quantile" in options:
        return " (did you mean 'quantile' with quantile = 0.5? the median is the 0.5 quantile)"
    close = difflib.get_close_matches(str(word), list(options), n=1, cutoff=0.6)
    return f" (did you mean {close[0]!r}?)" if close else ""


def is_tracer(x: Any) -> bool:
    """True for a value being traced by jit/vmap/grad (its value is not known yet)."""
    return isinstance(x, jax.core.Tracer)


def _is_concrete(x: Any) -> bool:
    return not is_tracer(x)


def as_float(x: Any) -> jax.Array:
    """Converter for float leaves: float64 arrays (x64 is enabled on import of jaxfin)."""
    if isinstance(x, (str, bytes)) or (isinstance(x, (list, tuple)) and any(isinstance(v, str) for v in x)):
        raise TypeError(f"expected a number, got {x!r}")
    if isinstance(x, bool):
        raise TypeError(f"expected a number, got the boolean {x!r}")
    return jnp.asarray(x, dtype=jnp.float64)


def _values(x: Any) -> np.ndarray | None:
    if not _is_concrete(x):
        return None
    try:
        return np.asarray(x, dtype=float).ravel()
    except (TypeError, ValueError):
        return None


def _fmt(v: float) -> str:
    return f"{v:.6g}"


def check_range(
    name: str,
    x: Any,
    *,
    low: float | None = None,
    high: float | None = None,
    low_open: bool = True,
    high_open: bool = True,
) -> None:
    """Raise `ValueError` unless every element of `x` is finite and inside the range."""
    vals = _values(x)
    if vals is None:
        return
    lo = "(" if low_open else "["
    hi = ")" if high_open else "]"
    rng = f"{lo}{_fmt(low) if low is not None else '-inf'}, {_fmt(high) if high is not None else 'inf'}{hi}"
    for v in vals:
        bad = not math.isfinite(v)
        if low is not None:
            bad |= v <= low if low_open else v < low
        if high is not None:
            bad |= v >= high if high_open else v > high
        if bad:
            shown = _fmt(v) if vals.size == 1 else f"{_fmt(v)} (in {np.array2string(vals, precision=4)})"
            raise ValueError(f"{name} = {shown} is invalid: must be finite and in {rng}")


def check_positive(name: str, x: Any) -> None:
    check_range(name, x, low=0.0)


def check_finite(name: str, x: Any) -> None:
    check_range(name, x)


def check_int(name: str, x: Any, *, low: int | None = None, high: int | None = None) -> None:
    if isinstance(x, bool) or not isinstance(x, (int, np.integer)):
        raise TypeError(f"{name} = {x!r} is invalid: must be an integer")
    if (low is not None and x < low) or (high is not None and x > high):
        rng = f"[{low if low is not None else '-inf'}, {high if high is not None else 'inf'}]"
        raise ValueError(f"{name} = {x} is invalid: must be an integer in {rng}")


def check_shape(name: str, x: Any, shapes: tuple[tuple[int, ...], ...]) -> None:
    shape = tuple(jnp.shape(x))
    if shape not in shapes:
        want = " or ".join(str(s) for s in shapes)
        raise ValueError(f"{name} has shape {shape}: must have shape {want}")


def check_choice(name: str, x: Any, choices: tuple[str, ...]) -> None:
    if x not in choices:
        raise ValueError(f"{name} = {x!r} is invalid: must be one of {', '.join(map(repr, choices))}")


def check_table(name: str, data: dict, keys, *, ints=(), strs=(), bools=()) -> dict:
    """A config table's keys and types (`[tune]`, `[codesign]`): an unknown key is a
    `ValueError` naming it and the valid keys, a wrong type a `TypeError` naming `name.key`;
    every other key is a number, returned as float. **Returns:** the checked copy."""
    data = dict(data)
    for key, value in data.items():
        if key not in keys:
            raise ValueError(f"unknown key {key!r} in [{name}]{did_you_mean(key, keys)}; valid keys: {', '.join(sorted(keys))}")
        if key in bools:
            ok = isinstance(value, bool)
        elif key in ints:
            ok = isinstance(value, int) and not isinstance(value, bool)
        elif key in strs:
            ok = isinstance(value, str)
        else:
            ok = isinstance(value, (int, float)) and not isinstance(value, bool)
            if ok:
                data[key] = float(value)
        if not ok:
            raise TypeError(f"{name}.{key} = {value!r} has type {type(value).__name__}: wrong type")
    return data
