"""RODAS4 for `diffrax.diffeqsolve` (`StructuredRodas4`), and the black-box linearization
the tests compare the structured one with.

The step itself is the batch-first structured step of `batch.py` on one lane (RODAS4's
tableau: `tableau.py`), the same arithmetic jaxfin's own loops run.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import ClassVar

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array

from .._small import msum as _msum
from . import batch
from .tableau import RODAS4


def one_lane(tree):
    """A pytree as a batch of one lane (a leading axis of 1 on every array leaf)."""
    return jax.tree.map(lambda a: a[None] if eqx.is_array(a) else a, tree)


def rodas4_step(closed_loop, t0, h, y0, t_last=None):
    """One RODAS4 step of size h from (t0, y0) of an unbatched closed loop.

    **Returns:** `(y1, err, k2, k3)`: the order-4 solution, the error estimate (order-4
    minus order-3 solution) and the two dense-output coefficient vectors.
    """
    arr = lambda x: jnp.asarray(x, dtype=y0.dtype)[None]
    out = batch.step(RODAS4, one_lane(closed_loop), arr(t0), arr(h), y0[None], None if t_last is None else arr(t_last))
    return out.y1[0], out.err[0], out.k2[0], out.k3[0]


class BlackboxLinearization(eqx.Module):
    """f(t, y), f_t and the coupling columns of J at one point (unbatched), from the whole vector field."""

    f0: Array
    f_t: Array
    P_theta: Array  # ∂(modal force)/∂θ (2n,)
    P_thetad: Array  # ∂(modal force)/∂θ̇ (2n,)
    P_z: Array  # ∂(modal force)/∂z (n_z, 2n): row j is ∂/∂z_j
    z_theta: Array  # (n_z,)
    z_thetad: Array  # (n_z,)
    Z_z: Array  # ∂ż/∂z (n_z, n_z): Z_z[j, i] = ∂ż_i/∂z_j


def linearize_blackbox(closed_loop, t, y) -> BlackboxLinearization:
    """The same columns by pushing n_z + 3 directions through the whole vector field
    `closed_loop(t, y)` (the generic reference that `tests/test_solver.py` compares with)."""
    plant = closed_loop.plant
    n = plant.omega_sq.shape[0]
    n_state = y.shape[0]
    nz = n_state - 2 * n
    c0 = plant.c0
    om2 = plant.omega_sq
    cdamp = plant.damping
    # A direction in η (and in η̇) that moves θ (θ̇) by exactly one unit.
    v = c0 / _msum(c0 * c0)
    zeros_n = jnp.zeros(n, dtype=y.dtype)
    dy_theta = jnp.concatenate([v, zeros_n, jnp.zeros(nz, dtype=y.dtype)])
    dy_thetad = jnp.concatenate([zeros_n, v, jnp.zeros(nz, dtype=y.dtype)])
    dy_z = jnp.concatenate([jnp.zeros((nz, 2 * n), dtype=y.dtype), jnp.eye(nz, dtype=y.dtype)], axis=1)
    dys = jnp.concatenate([jnp.zeros((1, n_state), dtype=y.dtype), dy_theta[None], dy_thetad[None], dy_z], axis=0)
    dts = jnp.zeros(nz + 3, dtype=y.dtype).at[0].set(1.0)
    f0, lin = jax.linearize(lambda t_, y_: closed_loop(t_, y_), t, y)
    cols = jax.vmap(lin)(dts, dys)  # (n_z + 3, n_state)
    return BlackboxLinearization(
        f0=f0,
        f_t=cols[0],
        # Remove the diagonal modal part the jvp also sees: −Ω²v and −Cv.
        P_theta=cols[1, n : 2 * n] + om2 * v,
        P_thetad=cols[2, n : 2 * n] + cdamp * v,
        P_z=cols[3:, n : 2 * n],
        z_theta=cols[1, 2 * n :],
        z_thetad=cols[2, 2 * n :],
        Z_z=cols[3:, 2 * n :],
    )


class RodasInterpolation(diffrax.AbstractLocalInterpolation):
    """RODAS4's stiffly accurate third-order dense output on [t0, t1]."""

    t0: Array
    t1: Array
    y0: Array
    y1: Array
    k2: Array
    k3: Array

    def evaluate(self, t0, t1=None, left=True):
        del left
        if t1 is not None:
            return self.evaluate(t1) - self.evaluate(t0)
        return batch.dense(self.y0, self.y1, self.k2, self.k3, (t0 - self.t0) / (self.t1 - self.t0))


class StructuredRodas4(diffrax.AbstractAdaptiveSolver):
    """RODAS4 whose stage solves exploit the closed loop's structure.

    For `diffrax.diffeqsolve` with `args` = the `ClosedLoop` and a term whose vector field
    is `closed_loop(t, y)`. Order 4, error estimate of order 3 (so `error_order` 4).
    """

    term_structure: ClassVar = diffrax.AbstractTerm
    interpolation_cls: ClassVar[Callable[..., RodasInterpolation]] = RodasInterpolation

    def order(self, terms):
        return 4

    def error_order(self, terms):
        return 4

    def init(self, terms, t0, t1, y0, args):
        return None

    def func(self, terms, t0, y0, args):
        return terms.vf(t0, y0, args)

    def step(self, terms, t0, t1, y0, args, solver_state, made_jump):
        del solver_state, made_jump
        y1, err, k2, k3 = rodas4_step(args, t0, t1 - t0, y0)
        dense_info = dict(y0=y0, y1=y1, k2=k2, k3=k3)
        return y1, err, dense_info, None, diffrax.RESULTS.successful
