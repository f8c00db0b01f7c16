"""Tiny linear algebra written for `vmap` on CPU.

Under `vmap`, a `@` between per-sample vectors or a 3×3 matrix and a vector becomes a
`dot_general` with a batch dimension, which XLA:CPU runs as one tiny matrix product per
sample (measured: most of the cost of a solver step, `benchmarks/README.md`). A sum of
slices is elementwise over the batch and fuses with its neighbours, so the hot path (the
vector field, the controller, the structured stage solves) uses these instead.
"""

from __future__ import annotations

import jax.numpy as jnp


def msum(x):
    """Σ_i x[i] over the leading axis, as unrolled adds of slices."""
    s = x[0]
    for i in range(1, x.shape[0]):
        s = s + x[i]
    return s


def dot(a, b):
    """a·b for two vectors of the same (short) length."""
    return msum(a * b)


def matvec(A, x):
    """A x for a small (m, k) matrix A, as unrolled adds (stacked into an (m,) vector)."""
    return jnp.stack([msum(A[i] * x) for i in range(A.shape[0])])
