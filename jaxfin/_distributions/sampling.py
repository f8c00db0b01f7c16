"""Deterministic sampling of an `UncertainSpec` (`jaxfin._distributions`): sample i,
parameter p is drawn from its own stream, `fold_in(fold_in(key, i), UNCERTAIN[p].uncertain)`,
so a sample depends only on the seed, its index and its own distribution; the entries of
`[uncertain.correlation]` are then mixed by the Cholesky factor of their correlation matrix."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, Int

from .._params import UNCERTAIN
from .distribution import UncertainSpec


def draw_sample(spec: UncertainSpec, key, index) -> dict[str, Float[Array, ""]]:
    """Sample `index` of `spec` (its values, `{name: float64 scalar}`): parameter p from
    `fold_in(fold_in(key, index), UNCERTAIN[p].uncertain)`, then the correlated normals mixed.
    Jittable; `sample_parameters` is its `vmap` over indices."""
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
    return jax.vmap(lambda i: draw_sample(spec, key, i))(indices)
