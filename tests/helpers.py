"""Shared test helpers."""

import jax
import numpy as np


def tree_allclose(a, b, *, rtol=1e-10, atol=1e-12) -> bool:
    la, ta = jax.tree.flatten(a)
    lb, tb = jax.tree.flatten(b)
    if ta != tb:
        return False
    return all(np.allclose(np.asarray(x), np.asarray(y), rtol=rtol, atol=atol, equal_nan=True) for x, y in zip(la, lb))

