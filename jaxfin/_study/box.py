"""The box of the uncertain parameters (`uncertainty_box`) and the multi-start projected
ascent over [0, 1]^d that the worst-case and SPR-over-the-box searches use."""

from __future__ import annotations

import math
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
import optax

from .._distributions import UncertainSpec


def uncertainty_box(spec: UncertainSpec) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) (d,) in the parameters' units (see the module docs)."""
    lo, hi = [], []
    for d in spec.dists:
        if d.kind == "uniform":
            a, b = d.low, d.high
        elif d.kind == "normal":
            a, b = d.loc - 3 * d.scale, d.loc + 3 * d.scale
        elif d.kind == "lognormal":
            a, b = math.exp(d.loc - 3 * d.scale), math.exp(d.loc + 3 * d.scale)
        else:
            a = d.low if math.isfinite(d.low) else d.loc - 3 * d.scale
            b = d.high if math.isfinite(d.high) else d.loc + 3 * d.scale
        lo.append(a)
        hi.append(b)
    return np.array(lo), np.array(hi)


@jax.jit
def _adam_step(z, g, state, lr):
    opt = optax.adam(lr)
    updates, state = jax.vmap(opt.update)(g, state)
    return jnp.clip(z + updates, 0.0, 1.0), state


def projected_ascent(value_and_grad: Callable, z0: np.ndarray, *, steps: int, learning_rate: float = 0.05,
                     maximize: bool = True) -> dict:
    """Multi-start projected Adam ascent (descent with `maximize=False`) on [0, 1]ᵈ.

    `value_and_grad(z (K, d)) -> (values (K,), grads (K, d))` in z-coordinates, batched.

    **Returns:** {"z" (d,), "value": the best finite value met, "start_z", "start_value":
    the best of the K starting points, "path_best" (K,), "history" (steps + 1, K): the value
    at each start's point at each step (NaN where it failed), "n_evals", "n_failed"
    (evaluations with a non-finite value or gradient)}; value None-like NaN when nothing finished.
    """
    z = np.asarray(z0, dtype=np.float64)
    sign = 1.0 if maximize else -1.0
    state = jax.vmap(optax.adam(learning_rate).init)(jnp.asarray(z))
    best_v, best_z = np.full(z.shape[0], -np.inf), z.copy()
    start = None
    n_failed = 0
    history = []
    for s in range(steps + 1):
        v, g = value_and_grad(z)
        v, g = np.asarray(v, dtype=np.float64), np.asarray(g, dtype=np.float64)
        history.append(np.where(np.isfinite(v), v, np.nan))
        ok = np.isfinite(v) & np.all(np.isfinite(g), axis=1)
        n_failed += int((~ok).sum())
        score = np.where(np.isfinite(v), sign * v, -np.inf)
        if start is None:
            start = (z.copy(), score.copy())
        better = score > best_v
        best_v, best_z = np.where(better, score, best_v), np.where(better[:, None], z, best_z)
        if s == steps:
            break
        # optax minimises: feed −sign·∇f; a failed point gets a zero gradient and stays put.
        grad = np.where(ok[:, None], -sign * g, 0.0)
        z_new, state = _adam_step(jnp.asarray(z), jnp.asarray(grad), state, learning_rate)
        z = np.where(ok[:, None], np.asarray(z_new), z)
    k, k0 = int(np.argmax(best_v)), int(np.argmax(start[1]))
    return {"z": best_z[k], "value": sign * best_v[k], "start_z": start[0][k0], "start_value": sign * start[1][k0],
            "path_best": sign * best_v, "history": np.stack(history), "n_evals": int(z.shape[0] * (steps + 1)),
            "n_failed": n_failed}


def search_box(f: Callable, lo, hi, *, starts: int = 8, steps: int = 50, seed: int = 0, maximize: bool = True,
               learning_rate: float = 0.05) -> dict:
    """`projected_ascent` of a jax scalar function `f(x (d,))` over the box [lo, hi]; also
    returns "x" (the best point in x-coordinates)."""
    lo, hi = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
    g = jax.jit(jax.vmap(jax.value_and_grad(lambda z: f(jnp.asarray(lo) + z * jnp.asarray(hi - lo)))))
    z0 = np.asarray(jax.random.uniform(jax.random.key(seed), (starts, lo.size), dtype=jnp.float64))
    r = projected_ascent(g, z0, steps=steps, learning_rate=learning_rate, maximize=maximize)
    return {**r, "x": lo + r["z"] * (hi - lo)}

