"""The distribution types of `[uncertain]` (`jaxfin._distributions`): one resolved
`Distribution` (draw, quantile function, moments, mass outside a range) and the validated
table, `UncertainSpec` (the distributions of the uncertain parameters, their nominal values
and their correlation)."""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

DISTRIBUTIONS = ("uniform", "normal", "lognormal", "truncnormal")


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
    """The validated `[uncertain]` table: parameter names (in `PARAMETER_NAMES` order) and their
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
