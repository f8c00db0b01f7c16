"""Piecewise-linear schedules in time: the command θ_cmd(t) and the maneuver α(t)."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from ._validate import check_finite, is_tracer as _is_tracer


def piecewise_linear(t, times, values):
    """Piecewise-linear schedule through (times[i], values[i]), held constant outside.

    `times` must be non-decreasing; two equal consecutive times make a step (the value jumps
    to the second one at that instant). Differentiable in `values` (and in `times` away from
    the knots); works on a scalar `t`.
    """
    times = jnp.asarray(times)
    values = jnp.asarray(values)
    t0, t1 = times[:-1], times[1:]
    dv = values[1:] - values[:-1]
    dt = t1 - t0
    is_step = dt <= 0
    safe = jnp.where(is_step, 1.0, dt)
    ramp = dv / safe * (jnp.clip(t, t0, t1) - t0)
    step = jnp.where(t >= t0, dv, 0.0)
    return values[0] + jnp.sum(jnp.where(is_step, step, ramp))


def check_schedule(name: str, times, values) -> None:
    """Validate a piecewise-linear schedule (concrete values only)."""
    if _is_tracer(times) or _is_tracer(values):
        return
    tv, vv = np.asarray(times, dtype=float), np.asarray(values, dtype=float)
    if tv.ndim != 1 or vv.ndim != 1 or tv.shape != vv.shape or tv.size < 1:
        raise ValueError(
            f"{name}: times has shape {tv.shape} and values {vv.shape}: must be two equally long, non-empty 1-D lists"
        )
    check_finite(f"{name} times", tv)
    check_finite(f"{name} values", vv)
    if tv.size > 1 and np.any(np.diff(tv) < 0):
        i = int(np.flatnonzero(np.diff(tv) < 0)[0])
        raise ValueError(f"{name}: times must be non-decreasing, got {tv[i]:.6g} then {tv[i + 1]:.6g} (index {i + 1})")
    if tv.size > 2 and np.any((np.diff(tv)[1:] == 0) & (np.diff(tv)[:-1] == 0)):
        raise ValueError(f"{name}: at most two equal consecutive times (a step) are allowed")


