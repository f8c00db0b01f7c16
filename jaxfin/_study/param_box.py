"""The box of registry parameters a study varies: each parameter (a TOML key of the registry,
`jaxfin._params`) with its bounds [low, high] and scale, the `[design]`-style table parser that
validates them against the registry, and the map from box coordinates z ∈ [0, 1]^d to values and
into a scenario. The co-design varies a design in it; the calibration estimates parameters in it.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._params import BY_TOML, DESIGNABLE, get
from .._scenario import Scenario
from .._validate import did_you_mean

SCALES = ("auto", "linear", "log")


class BoxedParameter(eqx.Module):
    """One registry parameter with its box: an entry of the co-design's `[design]` table or of
    the calibration's `[calibrate.parameters]` table.

    **Fields:** `key` (the registry's TOML key, e.g. `"beam.h_p"`), `path` (its field path in
    a `Scenario`), `unit`, `low`, `high` (the box, in the field's unit), `scale`
    (`"linear"`: x = low + (high − low)·z, `"log"`: x = low·(high/low)^z, z ∈ [0, 1]) and
    `init` (the starting value: the scenario's, or the table's `init`).
    """

    key: str = eqx.field(static=True)
    path: str = eqx.field(static=True)
    unit: str = eqx.field(static=True)
    low: float = eqx.field(static=True)
    high: float = eqx.field(static=True)
    scale: str = eqx.field(static=True)
    init: float = eqx.field(static=True)

    @property
    def name(self) -> str:
        return self.key.split(".")[-1]

    def to_unit(self, x: float) -> float:
        """The box coordinate z ∈ [0, 1] of a value x (concrete)."""
        if self.scale == "log":
            return math.log(x / self.low) / math.log(self.high / self.low)
        return (x - self.low) / (self.high - self.low)


def _resolve_key(key: str, entry, registry: dict = DESIGNABLE, where: str = "design", role: str = "designable",
                 why: str = "a material, aerodynamic or option parameter") -> str:
    """`h_p` or `beam.h_p` → `beam.h_p`; unknown keys or keys without the `role` in the
    `registry` (`DESIGNABLE`, `CALIBRATABLE`) are one-line errors naming the key, its value
    and the valid keys (with a did-you-mean)."""
    short = [k for k in BY_TOML if k.split(".")[-1] == key]
    full = key if key in BY_TOML else (short[0] if len(short) == 1 else None)
    valid = ", ".join(registry)
    if full is None:
        names = list(registry) + [k.split(".")[-1] for k in registry]
        raise ValueError(f"unknown key {key!r} in [{where}] (= {entry!r}){did_you_mean(key, names)}; {role} keys: {valid}")
    if full not in registry:
        raise ValueError(f"[{where}] {key} = {entry!r}: {full!r} is not {role} ({why}); {role} keys: {valid}")
    return full


def _number(where: str, v) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(float(v)):
        raise ValueError(f"{where} = {v!r}: must be a finite number")
    return float(v)


def parse_param_box(table: dict, base: Scenario, *, registry: dict = DESIGNABLE, where: str = "design",
                 role: str = "designable", why: str = "a material, aerodynamic or option parameter",
                 extra_keys: tuple[str, ...] = ()) -> tuple[BoxedParameter, ...]:
    """Validate a `[design]` table `{key: {low, high[, scale][, init]}}` against the registry
    (before anything is traced). **Raises:** `ValueError` naming the key, value and what is
    valid: an unknown or non-designable key, low ≥ high, bounds outside the registry's range,
    a start outside the box, a log scale with low ≤ 0.

    The calibration reads its `[calibrate.parameters]` table with the same rules
    (`registry=CALIBRATABLE`, `where`, `role`, `why` for the messages; `extra_keys`: the
    entries' further keys, e.g. `prior`, which the caller reads)."""
    if not isinstance(table, dict) or not table:
        raise ValueError(f"[{where}] is empty: name at least one {role} key, e.g. "
                         + ("h_p = { low = 1e-4, high = 1e-3 }" if where == "design" else
                            f"{next(iter(registry)).split('.')[-1]} = {{ low = ..., high = ... }}"))
    out, seen = [], set()
    optional = ("scale", "init", *extra_keys)
    allowed = {"low", "high", *optional}
    for key, entry in table.items():
        full = _resolve_key(key, entry, registry, where, role, why)
        if full in seen:
            raise ValueError(f"[{where}] names {full!r} twice")
        seen.add(full)
        p = registry[full]
        if not isinstance(entry, dict):
            raise ValueError(f"[{where}] {key} = {entry!r}: must be a table {{ low = ..., high = ... }}")
        extra = set(entry) - allowed
        if extra or "low" not in entry or "high" not in entry:
            raise ValueError(f"[{where}] {key} = {entry!r}: needs low and high (and optionally "
                             f"{', '.join(optional)}); unknown keys: {sorted(extra)}" if extra
                             else f"[{where}] {key} = {entry!r}: needs low and high")
        low, high = _number(f"{where}.{key}.low", entry["low"]), _number(f"{where}.{key}.high", entry["high"])
        if not low < high:
            raise ValueError(f"{where}.{key}: low = {low!r} must be < high = {high!r}")
        lo_ok = p.low is None or (low > p.low if p.low_open else low >= p.low)
        hi_ok = p.high is None or (high < p.high if p.high_open else high <= p.high)
        if not (lo_ok and hi_ok):
            raise ValueError(f"{where}.{key} = [{low!r}, {high!r}] is outside the valid range of {full}: {p.range_text()} {p.unit}")
        scale = entry.get("scale", "auto")
        if scale not in SCALES:
            raise ValueError(f"{where}.{key}.scale = {scale!r}: must be one of {', '.join(map(repr, SCALES))}")
        if scale == "auto":
            scale = "log" if low > 0 and high / low >= 10.0 else "linear"
        if scale == "log" and not low > 0:
            raise ValueError(f"{where}.{key}.scale = 'log' needs low > 0, got low = {low!r}")
        if "init" in entry:
            init = _number(f"{where}.{key}.init", entry["init"])
        else:
            v = np.asarray(get(base, p.path), dtype=float)
            if v.ndim == 2:  # a matrix gain: designed as a multiple of I
                if not np.allclose(v, v[0, 0] * np.eye(v.shape[0])):
                    raise ValueError(f"{where}.{key}: the scenario's {full} = {v.tolist()} is not a multiple of the identity; "
                                     f"give {where}.{key}.init (the gain is designed as a scalar times I)")
                v = v[0, 0]
            elif v.ndim == 1:  # a per-mode ζ: one value for every mode
                if not np.all(v == v[0]):
                    raise ValueError(f"{where}.{key}: the scenario's {full} = {v.tolist()} differs per mode; give "
                                     f"{where}.{key}.init (one value is set for every mode)")
                v = v[0]
            init = float(v)
        if not low <= init <= high:
            raise ValueError(f"{where}.{key}: the start {init!r} {p.unit} is outside [low, high] = [{low!r}, {high!r}]")
        out.append(BoxedParameter(key=full, path=p.path, unit=p.unit, low=low, high=high, scale=scale, init=init))
    return tuple(out)


class Box(NamedTuple):
    """The bounds of a box of parameters, as arrays (changing them never recompiles)."""

    low: jax.Array  # (d,) in each field's unit
    high: jax.Array  # (d,)


def logit(z):
    """The inverse of the sigmoid that maps unbounded coordinates into a box (or (0, 1)):
    ln z − ln(1 − z), z clipped to [1e-9, 1 − 1e-9] so a start on a bound stays finite
    (log1p keeps the digits of 1 − z near 1). Host-side (numpy); shared by tuning's μ/μ_max
    and calibration's unit-box starts."""
    z = np.clip(np.asarray(z, dtype=np.float64), 1e-9, 1 - 1e-9)
    return np.log(z) - np.log1p(-z)


def box_of(dvars: tuple[BoxedParameter, ...]) -> Box:
    return Box(low=jnp.asarray([v.low for v in dvars], jnp.float64), high=jnp.asarray([v.high for v in dvars], jnp.float64))


def from_unit_box(z, spec, box: Box):
    """Box coordinates z ∈ [0, 1]^d → values x (each in its field's unit; `spec.scales` the
    parameters' scales): linear,
    x = low + (high − low)·z, or logarithmic, x = low·(high/low)^z."""
    xs = []
    for k, scale in enumerate(spec.scales):
        lo, hi = box.low[k], box.high[k]
        xs.append(lo * (hi / lo) ** z[k] if scale == "log" else lo + (hi - lo) * z[k])
    return jnp.stack(xs)


def apply_values(sc: Scenario, x, spec) -> Scenario:
    """`sc` with the values x at their registry field paths `spec.paths` (a matrix gain as x·I).
    `tree_at` skips `__check_init__`: the box keeps the values in their valid ranges."""
    vals = []
    for k, path in enumerate(spec.paths):
        cur = get(sc, path)
        vals.append(x[k] * jnp.eye(cur.shape[0]) if jnp.ndim(cur) == 2 else jnp.asarray(x[k], jnp.float64))
    return eqx.tree_at(lambda s: [get(s, path) for path in spec.paths], sc, vals)
