"""The parser of `[uncertain]` tables (`jaxfin._distributions`, whose docstring is the
table's format): one entry into a `Distribution` (`parse_distribution`, relative keys resolved
against the nominal value, checked against the parameter's valid range), the whole table into
an `UncertainSpec` (`parse_uncertain`), its `[uncertain.correlation]` (`parse_correlation`)."""

from __future__ import annotations

import math
from typing import Any

import jax.numpy as jnp

from .._params import UNCERTAIN
from .._validate import did_you_mean, warn
from .distribution import DISTRIBUTIONS, Distribution, UncertainSpec
from .values import PARAMETER_NAMES, parameter_value

_KEYS = {
    "uniform": ("low", "high"),
    "normal": ("mean", "std"),
    "lognormal": ("median", "sigma"),
    "truncnormal": ("mean", "std", "low", "high"),
}
_REQUIRED = {"uniform": ("low", "high"), "normal": ("std",), "lognormal": ("sigma",), "truncnormal": ("std",)}
_NO_REL = ("sigma",)  # keys without a relative twin


def _scalar_nominal(scenario, name: str):
    """The nominal value as a float, or None if it is not a scalar (a per-mode ζ)."""
    v = parameter_value(scenario, name)
    try:
        a = jnp.asarray(v)
    except TypeError:
        return None
    if a.ndim == 0:
        return float(a)
    if a.size >= 1 and bool(jnp.all(a == a.reshape(-1)[0])):
        return float(a.reshape(-1)[0])
    return None


def _number(where: str, key: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise TypeError(f"{where}.{key} = {value!r} has type {type(value).__name__}: must be a number")
    v = float(value)
    if not math.isfinite(v):
        raise ValueError(f"{where}.{key} = {v!r} is invalid: must be finite")
    return v


def parse_distribution(name: str, entry: Any, nominal: float | None, *, where: str | None = None) -> Distribution:
    """Validate one `[uncertain]` entry and resolve its relative keys against `nominal`.

    **Raises:** `TypeError` / `ValueError` naming `uncertain.<name>.<key>`, the value and
    what is valid.
    """
    where = where or f"uncertain.{name}"
    if not isinstance(entry, dict):
        raise TypeError(
            f"{where} = {entry!r} is invalid: must be a table such as "
            f'{{ dist = "uniform", low = ..., high = ... }} (dist one of {", ".join(DISTRIBUTIONS)})'
        )
    if "dist" not in entry:
        raise ValueError(f"{where}: missing key 'dist': must be one of {', '.join(map(repr, DISTRIBUTIONS))}")
    kind = entry["dist"]
    if not isinstance(kind, str) or kind not in DISTRIBUTIONS:
        raise ValueError(
            f"{where}.dist = {kind!r} is invalid{did_you_mean(str(kind), DISTRIBUTIONS)}: "
            f"must be one of {', '.join(map(repr, DISTRIBUTIONS))}"
        )
    base = _KEYS[kind]
    allowed = ("dist",) + base + tuple(f"rel_{k}" for k in base if k not in _NO_REL)
    for key in entry:
        if key not in allowed:
            raise ValueError(
                f"unknown key {key!r} in {where}{did_you_mean(key, allowed)}; "
                f"valid keys for dist = {kind!r}: {', '.join(allowed[1:])}"
            )
    vals: dict[str, float] = {}
    typed: dict[str, str] = {}  # the key as typed (`std` or `rel_std`), for the messages
    for key in base:
        absolute, relative = key in entry, f"rel_{key}" in entry
        typed[key] = f"rel_{key}" if relative else key
        if absolute and relative:
            raise ValueError(f"{where}: give either {key!r} or 'rel_{key}', not both")
        if absolute:
            vals[key] = _number(where, key, entry[key])
        elif relative:
            r = _number(where, f"rel_{key}", entry[f"rel_{key}"])
            if nominal is None:
                raise ValueError(f"{where}.rel_{key}: relative keys need a scalar nominal value of {name}; give {key!r} instead")
            if nominal == 0.0:
                raise ValueError(f"{where}.rel_{key}: the nominal {name} is 0, so relative keys are meaningless; give {key!r} instead")
            vals[key] = r * abs(nominal) if key in ("std",) else nominal + r * abs(nominal)
    for key in _REQUIRED[kind]:
        if key not in vals:
            twin = f" or 'rel_{key}'" if key not in _NO_REL else ""
            raise ValueError(f"{where}: dist = {kind!r} needs {key!r}{twin}")
    for key in ("mean", "median"):
        if key in base and key not in vals:
            if nominal is None:
                raise ValueError(f"{where}: the nominal {name} is not a scalar; give {key!r}")
            vals[key] = nominal
    for key in ("std", "sigma"):
        if key in vals and not vals[key] > 0:
            if typed[key] != key:  # name what was typed, then what it means
                raise ValueError(f"{where}.{typed[key]} = {entry[typed[key]]!r} is invalid: must be > 0 "
                                 f"({key} = {typed[key]}·|x₀| = {vals[key]:.6g})")
            raise ValueError(f"{where}.{key} = {vals[key]:.6g} is invalid: must be > 0")
    if kind == "uniform":
        lo, hi = vals["low"], vals["high"]
        if not lo < hi:
            raise ValueError(f"{where}: low = {lo:.6g} must be < high = {hi:.6g}")
        dist = Distribution(kind=kind, loc=lo, scale=hi - lo, low=lo, high=hi)
    elif kind == "normal":
        dist = Distribution(kind=kind, loc=vals["mean"], scale=vals["std"])
    elif kind == "lognormal":
        if not vals["median"] > 0:
            raise ValueError(f"{where}.median = {vals['median']:.6g} is invalid: a lognormal needs a median > 0")
        dist = Distribution(kind=kind, loc=math.log(vals["median"]), scale=vals["sigma"])
    else:
        lo, hi = vals.get("low", -math.inf), vals.get("high", math.inf)
        if not lo < hi:
            raise ValueError(f"{where}: low = {lo:.6g} must be < high = {hi:.6g}")
        mean, std = vals["mean"], vals["std"]
        # Beyond ~8σ from the mean the truncated sampler loses accuracy (and the user most
        # likely mistyped a bound).
        if (lo - mean) / std > 8.0 or (hi - mean) / std < -8.0:
            raise ValueError(
                f"{where}: the interval [{lo:.6g}, {hi:.6g}] lies more than 8 std from mean = {mean:.6g} (std {std:.6g})"
            )
        dist = Distribution(kind=kind, loc=mean, scale=std, low=lo, high=hi)
    decl = UNCERTAIN[name]
    vlo, vhi, closed = decl.low, decl.high, not decl.low_open
    p_out = dist.mass_outside(vlo, vhi)
    if dist.kind in ("uniform", "truncnormal"):
        bad_lo = vlo is not None and (dist.low < vlo or (dist.low == vlo and not closed))
        bad_hi = vhi is not None and dist.high > vhi
        if bad_lo or bad_hi:
            raise ValueError(
                f"{where}: the interval [{dist.low:.6g}, {dist.high:.6g}] leaves the valid range of {name}, {UNCERTAIN[name].range_text()}"
            )
    elif p_out > 1e-6:
        warn(
            f"{where}: {p_out:.3g} of the {kind} distribution lies outside the valid range of {name}, "
            f"{UNCERTAIN[name].range_text()}; those samples are marked invalid_sample (use truncnormal or lognormal to avoid them)"
        )
    return dist


def parse_uncertain(table: Any, scenario, *, source: str = "uncertain") -> UncertainSpec:
    """Validate an `[uncertain]` table against `scenario` (which gives the nominal values).

    **Returns:** an `UncertainSpec` with the parameters in `PARAMETER_NAMES` order.

    **Raises:** `TypeError` / `ValueError` naming the entry, the value and what is valid.
    """
    if not isinstance(table, dict):
        raise TypeError(f"[uncertain] in {source} must be a table, got {table!r}")
    if not table:
        raise ValueError(f"[uncertain] in {source} is empty: give at least one uncertain parameter, e.g. zeta = {{ dist = \"uniform\", low = 0.003, high = 0.008 }}")
    table = dict(table)
    corr = table.pop("correlation", None)
    if not table:
        raise ValueError(f"[uncertain] in {source} has only a correlation table: give the distributions of its parameters")
    for name in table:
        if name not in UNCERTAIN:
            raise ValueError(
                f"unknown uncertain parameter {name!r} in [uncertain] of {source}{did_you_mean(name, UNCERTAIN)}; "
                f"valid: {', '.join(PARAMETER_NAMES)}"
            )
    names = tuple(n for n in PARAMETER_NAMES if n in table)
    nominal = tuple(_scalar_nominal(scenario, n) for n in names)
    dists = tuple(parse_distribution(n, table[n], x0) for n, x0 in zip(names, nominal))
    nominal = tuple(float("nan") if x0 is None else x0 for x0 in nominal)
    correlated, matrix = ((), ()) if corr is None else parse_correlation(corr, names, dists, source)
    return UncertainSpec(names=names, dists=dists, nominal=nominal, correlated=correlated, correlation=matrix)


def parse_correlation(corr: Any, names: tuple[str, ...], dists, source: str):
    """Validate `[uncertain.correlation]` {names, matrix}; **returns** (names in `PARAMETERS`
    order, the matrix in that order as row tuples)."""
    import numpy as np

    where = f"uncertain.correlation in {source}"
    if not isinstance(corr, dict) or set(corr) != {"names", "matrix"}:
        raise ValueError(f"{where} = {corr!r} is invalid: must be a table with exactly the keys names and matrix")
    cn, mat = corr["names"], corr["matrix"]
    if not isinstance(cn, list) or len(cn) < 2 or not all(isinstance(n, str) for n in cn) or len(set(cn)) != len(cn):
        raise ValueError(f"{where}: names = {cn!r} must list two or more distinct parameter names")
    for n in cn:
        if n not in names:
            raise ValueError(f"{where}: {n!r} has no entry in [uncertain]{did_you_mean(n, names)}; give it a normal distribution")
        if dists[names.index(n)].kind != "normal":
            raise ValueError(f"{where}: {n!r} is {dists[names.index(n)].kind!r}: only normal entries can be correlated")
    try:
        m = np.asarray(mat, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{where}: matrix = {mat!r} must be a square list of lists of numbers") from None
    k = len(cn)
    if m.shape != (k, k) or not np.all(np.isfinite(m)):
        raise ValueError(f"{where}: matrix must be {k}×{k} finite numbers (one row per name), got shape {m.shape}")
    if not np.allclose(m, m.T, rtol=0, atol=1e-12) or not np.allclose(np.diag(m), 1.0, rtol=0, atol=1e-12):
        raise ValueError(f"{where}: matrix = {m.tolist()} must be symmetric with a unit diagonal (a correlation matrix)")
    try:
        np.linalg.cholesky(m)
    except np.linalg.LinAlgError:
        raise ValueError(f"{where}: matrix = {m.tolist()} is not positive definite "
                         f"(eigenvalues {np.round(np.linalg.eigvalsh(m), 6).tolist()})") from None
    order = sorted(range(k), key=lambda i: names.index(cn[i]))
    m = m[np.ix_(order, order)]
    return tuple(cn[i] for i in order), tuple(tuple(float(v) for v in row) for row in m)
