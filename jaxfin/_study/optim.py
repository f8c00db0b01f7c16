"""Optimizer construction and forward-mode Jacobians, shared by the gradient studies (tuning,
co-design)."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import optax

# The optax optimizers a study may name (its `optimizer` key); a study may accept a subset.
OPTIMIZERS = ("adam", "adamw", "sgd", "rmsprop", "adabelief", "lion", "nadam")


def make_optimizer(name: str, learning_rate: float | None = None, *, clip_norm: float = 0.0) -> optax.GradientTransformation:
    """The optax optimizer `name`. With a `learning_rate`: at that fixed rate, after a global
    norm clip when `clip_norm > 0`. Without: the rate lives in the state
    (`inject_hyperparams`, initialized to 1), one object per name, so a compiled step that
    takes the optimizer as a static argument is shared across rates."""
    if learning_rate is None:
        return _injected(name)
    opt = getattr(optax, name)(learning_rate)
    return optax.chain(optax.clip_by_global_norm(clip_norm), opt) if clip_norm > 0 else opt


@functools.lru_cache(maxsize=None)
def _injected(name: str) -> optax.GradientTransformation:
    return optax.inject_hyperparams(getattr(optax, name))(learning_rate=1.0)


def value_and_jacfwd(f, z):
    """(f(z), ∂f/∂z with a leading axis over z's d entries, aux) for `f(z) -> (value, aux)` of
    a vector z (d,), in forward mode: one `jax.jvp` per entry, batched with `vmap` (the primal
    is shared). For the few parameters of a study this is several times cheaper than reverse
    mode through the checkpointed loop (`benchmarks/README.md`)."""

    def jvp(v):
        return jax.jvp(f, (z,), (v,), has_aux=True)

    return jax.vmap(jvp, out_axes=(None, 0, None))(jnp.eye(z.shape[0], dtype=z.dtype))
