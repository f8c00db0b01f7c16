"""Uncertain parameters: distributions, deterministic sampling, and mapping into a `Scenario`.

A sweep file is a scenario TOML plus an `[uncertain]` table with one entry per uncertain
parameter. Each entry is an inline table with a `dist` key and the distribution's
parameters, given **absolutely** (in the parameter's own unit) or **relative to the
nominal** value x₀ that the scenario's other tables give:

| `dist` | keys (absolute)            | keys (relative)                  | notes |
|---|---|---|---|
| `"uniform"`     | `low`, `high`                  | `rel_low`, `rel_high`            | both bounds required, low < high |
| `"normal"`      | `mean` (optional), `std`       | `rel_mean`, `rel_std`            | mean defaults to x₀ |
| `"lognormal"`   | `median` (optional), `sigma`   | `rel_median`                     | X = median·exp(σ·Z); median defaults to x₀; σ is the std of ln X (≈ the relative std for small σ) |
| `"truncnormal"` | `mean`, `std`, `low`, `high`   | `rel_mean`, `rel_std`, `rel_low`, `rel_high` | a normal restricted to [low, high]; a missing bound is ±∞; mean defaults to x₀ |

**Correlated normals.** An `[uncertain.correlation]` table makes some `normal` entries jointly
normal: `names` (two or more of the table's `normal` parameters) and `matrix`, their
correlation matrix (symmetric, unit diagonal, positive definite). Sample i draws the
standard normals z of those parameters from their own streams (below) and uses
x = mean + std·(C z), C the Cholesky factor of the matrix, so the marginals are the
entries' normals and corr(x_j, x_k) = matrix[j][k]. `jaxfin calibrate` writes one into
`posterior.toml`. The sweep, tuning and co-design ensembles accept it (they draw through
`sample_parameters`); the sensitivity and worst-case studies, which assume independent
inputs, refuse it with a one-line error.

```toml
[uncertain]
E_b = { dist = "normal", mean = 7.1e10, std = 1.2e9 }
d31 = { dist = "normal", mean = 1.75e-10, std = 4e-12 }

[uncertain.correlation]
names = ["E_b", "d31"]
matrix = [[1.0, -0.8], [-0.8, 1.0]]
```

Relative keys are fractions of |x₀|: a location `rel_low = r` means x₀ + r·|x₀| (so
`rel_low = -0.2, rel_high = 0.2` is x₀ ± 20 %, also for a negative x₀ such as α = −10°),
and `rel_std = s` means std = s·|x₀|. A key and its `rel_` twin are exclusive. Examples:

```toml
[uncertain]
zeta = { dist = "uniform", low = 0.003, high = 0.008 }
p_a  = { dist = "normal", rel_std = 0.2 }
E_b  = { dist = "truncnormal", rel_std = 0.05, rel_low = -0.15, rel_high = 0.15 }
J_f  = { dist = "lognormal", sigma = 0.1 }
```

**Parameters** (`PARAMETERS`, with units): `zeta` (all modes get the sampled value),
`p_a`, `m_a0`, `alpha_deg`, `E_b`, `E_p`, `rho_b`, `rho_p`, `h_b`, `h_p`, `b`, `L`, `d31`,
`J_f` (beam/aero tables) and `mu` (controller). Sampling `alpha_deg` recomputes `p_a` and
`m_a0` from the scenario's `aero_poly` at the sampled α, unless those are sampled too.
Samples outside a parameter's valid range (e.g. a normal E_b < 0) are not clipped: the
sweep marks them `invalid_sample`. Bounded distributions must lie inside the valid range
(checked when the table is read); unbounded ones warn if more than 1e-6 of their mass is
outside it.

**Determinism.** Sample i, parameter p is drawn from
`fold_in(fold_in(key, i), PARAMETERS.index(p))`: a sample depends only on the seed, its
index and its own distribution, never on the chunk size, the device count, the batch
composition or which other parameters are uncertain. (Append new parameters at the end of
`PARAMETERS`; reordering would change every sweep.)

The public pieces, for the sweep and for the tuning's training ensembles:
`parse_uncertain(table, scenario) -> UncertainSpec`,
`sample_parameters(spec, key, indices) -> dict[str, Array]`,
`apply_parameters(scenario, params) -> Scenario`,
`nominal_parameters(scenario, names) -> dict[str, Array]`,
`parameters_valid(params) -> Bool[Array, "..."]`.
"""

from __future__ import annotations

import math
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from ._params import UNCERTAIN, get, valid
from ._validate import did_you_mean, warn

# The uncertain parameters, their units, ranges and random-stream indices: `_params.UNCERTAIN`.
PARAMETER_NAMES: tuple[str, ...] = tuple(UNCERTAIN)

DISTRIBUTIONS = ("uniform", "normal", "lognormal", "truncnormal")
_KEYS = {
    "uniform": ("low", "high"),
    "normal": ("mean", "std"),
    "lognormal": ("median", "sigma"),
    "truncnormal": ("mean", "std", "low", "high"),
}
_REQUIRED = {"uniform": ("low", "high"), "normal": ("std",), "lognormal": ("sigma",), "truncnormal": ("std",)}
_NO_REL = ("sigma",)  # keys without a relative twin


class Distribution(eqx.Module):
    """One resolved (absolute) distribution. All fields static: a sweep compiles for its spec.

    **Fields:** `kind` (one of `DISTRIBUTIONS`); `loc`, `scale`: uniform → low, high − low;
    normal/truncnormal → mean, std; lognormal → ln(median), σ. `low`, `high`: the bounds of
    `uniform` and `truncnormal` (±∞ when absent).
    """

    kind: str = eqx.field(static=True)
    loc: float = eqx.field(static=True)
    scale: float = eqx.field(static=True)
    low: float = eqx.field(static=True, default=-math.inf)
    high: float = eqx.field(static=True, default=math.inf)

    def sample(self, key) -> Float[Array, ""]:
        """One draw (float64 scalar) from `key`."""
        if self.kind == "uniform":
            return self.loc + self.scale * jax.random.uniform(key, dtype=jnp.float64)
        if self.kind == "normal":
            return self.loc + self.scale * jax.random.normal(key, dtype=jnp.float64)
        if self.kind == "lognormal":
            return jnp.exp(self.loc + self.scale * jax.random.normal(key, dtype=jnp.float64))
        a = (self.low - self.loc) / self.scale
        b = (self.high - self.loc) / self.scale
        z = jax.random.truncated_normal(key, a, b, dtype=jnp.float64)
        return jnp.clip(self.loc + self.scale * z, self.low, self.high)

    def icdf(self, u) -> Float[Array, "..."]:
        """The inverse CDF (quantile function) at probabilities `u` ∈ (0, 1), elementwise.

        Maps uniform variates to this distribution (the Saltelli designs of
        `jaxfin.sensitivity` sample that way). Truncnormal: Φ⁻¹(Φ(a) + u·(Φ(b) − Φ(a))),
        evaluated on the side of the mean where the tail probabilities are not rounded to 1.
        """
        u = jnp.asarray(u, dtype=jnp.float64)
        if self.kind == "uniform":
            return self.loc + self.scale * u
        if self.kind == "normal":
            return self.loc + self.scale * jax.scipy.special.ndtri(u)
        if self.kind == "lognormal":
            return jnp.exp(self.loc + self.scale * jax.scipy.special.ndtri(u))
        a = (self.low - self.loc) / self.scale
        b = (self.high - self.loc) / self.scale
        ndtr, ndtri = jax.scipy.special.ndtr, jax.scipy.special.ndtri
        if a > -b:  # interval mostly above the mean: use the upper tail, Φ(−x) = 1 − Φ(x)
            z = -ndtri(ndtr(-a) - u * (ndtr(-a) - ndtr(-b)))
        else:
            z = ndtri(ndtr(a) + u * (ndtr(b) - ndtr(a)))
        return jnp.clip(self.loc + self.scale * z, self.low, self.high)

    def moments(self) -> tuple[float, float]:
        """Analytic (mean, std) of the distribution (for checks and reports)."""
        if self.kind == "uniform":
            return self.loc + self.scale / 2, self.scale / math.sqrt(12.0)
        if self.kind == "normal":
            return self.loc, self.scale
        if self.kind == "lognormal":
            s2 = self.scale**2
            m = math.exp(self.loc + s2 / 2)
            return m, m * math.sqrt(math.expm1(s2))
        a, b = (self.low - self.loc) / self.scale, (self.high - self.loc) / self.scale
        phi = lambda x: 0.0 if math.isinf(x) else math.exp(-x * x / 2) / math.sqrt(2 * math.pi)
        cdf = lambda x: 0.5 * math.erfc(-x / math.sqrt(2))
        xphi = lambda x: 0.0 if math.isinf(x) else x * phi(x)
        Z = cdf(b) - cdf(a)
        mean = (phi(a) - phi(b)) / Z
        var = 1.0 + (xphi(a) - xphi(b)) / Z - mean**2
        return self.loc + self.scale * mean, self.scale * math.sqrt(max(var, 0.0))

    def mass_outside(self, low: float | None, high: float | None) -> float:
        """Probability of a draw outside (low, high) (None: unbounded)."""
        cdf = lambda x: 0.5 * math.erfc(-x / math.sqrt(2))
        if self.kind in ("uniform", "truncnormal"):
            bad = (low is not None and self.low < low) or (high is not None and self.high > high)
            return 1.0 if bad else 0.0
        p = 0.0
        if self.kind == "normal":
            if low is not None:
                p += cdf((low - self.loc) / self.scale)
            if high is not None:
                p += 1.0 - cdf((high - self.loc) / self.scale)
        else:  # lognormal: always > 0
            if low is not None and low > 0:
                p += cdf((math.log(low) - self.loc) / self.scale)
            if high is not None:
                p += 1.0 - cdf((math.log(high) - self.loc) / self.scale) if high > 0 else 1.0
        return p

    def describe(self) -> dict:
        """A JSON-able description (used in the sweep manifest and config hash)."""
        d = {"dist": self.kind, "loc": self.loc, "scale": self.scale}
        if self.kind in ("uniform", "truncnormal"):
            d.update(low=self.low if math.isfinite(self.low) else None, high=self.high if math.isfinite(self.high) else None)
        return d


class UncertainSpec(eqx.Module):
    """The validated `[uncertain]` table: parameter names (in `PARAMETERS` order) and their
    resolved distributions, plus the nominal values the relative keys referred to."""

    names: tuple[str, ...] = eqx.field(static=True)
    dists: tuple[Distribution, ...] = eqx.field(static=True)
    nominal: tuple[float, ...] = eqx.field(static=True)
    # `[uncertain.correlation]`: the jointly normal parameters (in `names` order) and their
    # correlation matrix (row tuples); empty: independent.
    correlated: tuple[str, ...] = eqx.field(static=True, default=())
    correlation: tuple[tuple[float, ...], ...] = eqx.field(static=True, default=())

    def __getitem__(self, name: str) -> Distribution:
        return self.dists[self.names.index(name)]

    def describe(self) -> dict:
        out = {n: {**d.describe(), "nominal": x0} for n, d, x0 in zip(self.names, self.dists, self.nominal)}
        for j, n in enumerate(self.correlated):  # each correlated entry names its partners
            out[n]["correlation"] = {m: self.correlation[j][k] for k, m in enumerate(self.correlated) if m != n}
        return out

    def require_independent(self, study: str) -> None:
        """Refuse a correlated spec in a study that assumes independent inputs (one line)."""
        if self.correlated:
            raise ValueError(f"{study} assumes independent inputs, but [uncertain.correlation] correlates "
                             f"{', '.join(self.correlated)}: remove the correlation table (or study it with jaxfin sweep, "
                             "which draws correlated samples)")


def _scalar_nominal(scenario, name: str):
    """The nominal value as a float, or None if it is not a scalar (a per-mode ζ)."""
    v = _get(scenario, name)
    try:
        a = jnp.asarray(v)
    except TypeError:
        return None
    if a.ndim == 0:
        return float(a)
    if a.size >= 1 and bool(jnp.all(a == a.reshape(-1)[0])):
        return float(a.reshape(-1)[0])
    return None


def _get(scenario, name: str):
    return get(scenario, UNCERTAIN[name].path)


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

    **Returns:** an `UncertainSpec` with the parameters in `PARAMETERS` order.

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
    correlated, matrix = ((), ()) if corr is None else _parse_correlation(corr, names, dists, source)
    return UncertainSpec(names=names, dists=dists, nominal=nominal, correlated=correlated, correlation=matrix)


def _parse_correlation(corr: Any, names: tuple[str, ...], dists, source: str):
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


def _draw_one(spec: UncertainSpec, key, index) -> dict[str, Array]:
    k = jax.random.fold_in(key, index)
    out = {n: d.sample(jax.random.fold_in(k, UNCERTAIN[n].uncertain)) for n, d in zip(spec.names, spec.dists)}
    if spec.correlated:
        # Jointly normal (`[uncertain.correlation]`): each entry's own standard normal z_j (its
        # stream, as drawn above: x_j = mean_j + std_j·z_j), then x = mean + std·(C z), C C^T = R.
        ds = [spec[n] for n in spec.correlated]
        z = jnp.stack([(out[n] - d.loc) / d.scale for n, d in zip(spec.correlated, ds)])
        c = jnp.linalg.cholesky(jnp.asarray(spec.correlation, dtype=jnp.float64))
        zc = c @ z
        out.update({n: d.loc + d.scale * zc[j] for j, (n, d) in enumerate(zip(spec.correlated, ds))})
    return out


def sample_parameters(spec: UncertainSpec, key, indices: Int[Array, " n"]) -> dict[str, Float[Array, " n"]]:
    """Draw the samples with the given global `indices` (non-negative, < 2³²).

    **Arguments:** `spec` from `parse_uncertain`; `key` a `jax.random.key`; `indices`
    (n,) integers. Sample i is the same whichever other indices are drawn with it.

    **Returns:** `{name: (n,) float64}` in the parameters' own units (SI; `alpha_deg` in deg).
    Jittable.
    """
    indices = jnp.asarray(indices)
    return jax.vmap(lambda i: _draw_one(spec, key, i))(indices)


def nominal_parameters(scenario, names) -> dict[str, Float[Array, ""]]:
    """The scenario's own values of `names` (a per-mode ζ gives its first mode's value)."""
    return {n: jnp.asarray(_get(scenario, n), dtype=jnp.float64).reshape(-1)[0] for n in names}


def parameters_valid(params: dict[str, Array]) -> Bool[Array, "..."]:
    """True where every sampled value is finite and inside its parameter's declared range
    (`_params.valid`; traceable)."""
    return valid(params)


def apply_parameters(scenario, params: dict[str, Array]):
    """Return `scenario` with the parameter values in `params` substituted at their declared
    field paths (unbatched: scalar values; `vmap` it for a batch). Works under `jit`/`vmap`
    (uses `eqx.tree_at`, so no validation runs: check samples with `parameters_valid`).

    A sampled `zeta` replaces every mode's ζ. A sampled `alpha_deg` recomputes `p_a` and
    `m_a0` from `scenario.aero_poly` unless they are in `params` too.
    """
    for n in params:
        if n not in UNCERTAIN:
            raise ValueError(f"unknown parameter {n!r}{did_you_mean(n, UNCERTAIN)}; valid: {', '.join(PARAMETER_NAMES)}")
    f64 = lambda v: jnp.asarray(v, dtype=jnp.float64)
    values = {UNCERTAIN[n].path: f64(v) for n, v in params.items()}
    if "alpha_deg" in params:  # the aerodynamic point follows α, unless p_a / m_a0 are drawn too
        point = scenario.aero_poly(values["alpha_deg"])
        values.setdefault("aero.p_a", f64(point.p_a))
        values.setdefault("aero.m_a0", f64(point.m_a0))
    paths = list(values)
    where = lambda s: [get(s, path) for path in paths]
    return eqx.tree_at(where, scenario, [values[path] for path in paths])

