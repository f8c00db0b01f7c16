"""The modes along the beam: the FE eigenvectors interpolated with the Hermite cubics (eq 4)."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from .._beam import FEModel
from .._modal import ModalModel

class ModeShapes(eqx.Module):
    """The modes along the beam, from the FE eigenvectors (Hermite interpolation, eq 4).

    **Fields:** `x` (n_x,) [m] from the clamp (0) to the tip (L); `w` (2n, n_x) the transverse
    displacement of each mass-normalized mode [m per modal unit]; `tip_rotation` (2n,): the
    beam's slope φ_{n+1} at the tip [rad per modal unit]; `fin_angle` (2n,): θ = w_{n+1}/L,
    the fin's angle (eq 13) [rad per modal unit]; `frequency_hz` (2n,).
    """

    x: Float[Array, " n_x"]
    w: Float[Array, "2n n_x"]
    tip_rotation: Float[Array, " 2n"]
    fin_angle: Float[Array, " 2n"]
    frequency_hz: Float[Array, " 2n"]


def mode_shapes(fe: FEModel, modal: ModalModel, *, points_per_element: int = 16) -> ModeShapes:
    """Interpolate each eigenvector (w, φ at the nodes, q = V η) with the Hermite cubics of
    eq (4) on every element: w(ξ) = N₁w_a + N₂φ_a + N₃w_b + N₄φ_b, ξ ∈ [0, 1]."""
    n_dof = fe.M.shape[0]
    n_el = n_dof // 2
    Le = fe.L / n_el
    q = jnp.concatenate([jnp.zeros((2, n_dof)), modal.V], axis=0)  # the clamped node: w = φ = 0
    xi = jnp.linspace(0.0, 1.0, points_per_element + 1)[:-1]
    N = jnp.stack([1 - 3 * xi**2 + 2 * xi**3, Le * (xi - 2 * xi**2 + xi**3), 3 * xi**2 - 2 * xi**3,
                   Le * (-(xi**2) + xi**3)])  # (4, n_xi)
    idx = 2 * jnp.arange(n_el)[:, None] + jnp.arange(4)[None, :]  # (n_el, 4) element DOFs
    w_el = jnp.einsum("ekm,kx->mex", q[idx], N)  # (2n modes, n_el, n_xi)
    w = jnp.concatenate([w_el.reshape(n_dof, -1), q[-2][:, None]], axis=1)
    x = jnp.concatenate([(jnp.arange(n_el)[:, None] + xi[None, :]).ravel() * Le, fe.L[None]])
    return ModeShapes(x=x, w=w, tip_rotation=q[-1], fin_angle=q[-2] / fe.L, frequency_hz=modal.frequency_hz)
