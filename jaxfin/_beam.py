"""Composite piezo beam: section properties and Hermite finite elements (paper eqs 1-12).

See docs/model.md §1-2. The beam is clamped at x = 0; its tip x = L is hinged to the rigid fin.
All physical parameters are array leaves, so `jax.vmap` and `jax.grad` act on them;
only `n_elements` is static (it fixes the shapes).
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from ._params import check_fields, field

_Scalar = Float[Array, ""]


class SectionProperties(eqx.Module):
    """Equivalent two-layer section (docs/model.md §1).

    **Fields:**
    - `EI`: bending stiffness about the composite neutral axis [N·m²].
    - `rhoA`: mass per unit length [kg/m].
    - `c`: piezo bending moment per volt, eq (2) [N·m/V] (negative for d31 > 0).
    - `z_n`: neutral-axis height above the substrate's bottom face [m].
    """

    EI: _Scalar
    rhoA: _Scalar
    c: _Scalar
    z_n: _Scalar


class FEModel(eqx.Module):
    """Assembled, clamped FE model M q̈ + K q = B0 u (eq 12), q = (w2, φ2, …, w_{n+1}, φ_{n+1}).

    **Fields:**
    - `M`: (2n, 2n) mass matrix [kg, kg·m, kg·m²], fin inertia J_f/L² included (eq 11).
    - `K`: (2n, 2n) stiffness matrix [N/m, N, N·m].
    - `B0`: (2n,) piezo input vector [N·m/V on φ_{n+1}, 0 elsewhere].
    - `L`: beam length [m] (lever arm of the fin).
    """

    M: Float[Array, "2n 2n"]
    K: Float[Array, "2n 2n"]
    B0: Float[Array, " 2n"]
    L: _Scalar

    @property
    def tip(self) -> int:
        """Index of the tip displacement w_{n+1} in q (the e* direction of eq 14)."""
        return self.B0.shape[0] - 2


class Beam(eqx.Module):
    """Cantilever substrate with a bonded piezo layer, hinged to a rigid fin at its tip.

    Defaults are the paper's values (Section IV), declared in `jaxfin._params`. `J_f` is not printed in the paper: the
    default 2.0e-4 kg·m² is inferred as the value at which the paper's statement "the
    minimum value of μ obtained is 0.5" holds (μ* = min 2ζω_i ≈ 0.50 at α = −10°, ζ = 0.005);
    see docs/model.md §1.

    **Fields (SI units):**
    - `rho_b`, `rho_p`: substrate / piezo density [kg/m³].
    - `E_b`, `E_p`: substrate / piezo Young's modulus [Pa].
    - `L`: length [m]; `b`: width [m]; `h_b`, `h_p`: substrate / piezo thickness [m].
    - `d31`: piezoelectric strain constant [m/V].
    - `J_f`: fin mass moment of inertia about its hinge axis [kg·m²].
    - `zeta`: modal damping ratio ζ_i, scalar or one per mode (eq 19) [-].
    - `field_max`: the piezo's drive-field limit E_max on |u|/h_p [V/m] (inf: none). Not used
      by the dynamics: a design limit, checked by `jaxfin codesign` (docs/model.md §1).
    - `n_elements`: number of equal Euler–Bernoulli elements (static).
    """

    rho_b: _Scalar = field("beam.rho_b")
    rho_p: _Scalar = field("beam.rho_p")
    E_b: _Scalar = field("beam.E_b")
    E_p: _Scalar = field("beam.E_p")
    L: _Scalar = field("beam.L")
    b: _Scalar = field("beam.b")
    h_b: _Scalar = field("beam.h_b")
    h_p: _Scalar = field("beam.h_p")
    d31: _Scalar = field("beam.d31")
    J_f: _Scalar = field("beam.J_f")
    zeta: Float[Array, "..."] = field("beam.zeta")
    # Static (a float, not an array leaf): it does not enter the dynamics, so the sweeps'
    # configuration hash over the array leaves stays what it was.
    field_max: float = field("beam.field_max", static=True)
    n_elements: int = field("beam.n_elements", static=True)

    def __check_init__(self):
        check_fields(self, "beam")  # the declared ranges (_params)
        if not (float(self.field_max) > 0):  # also rejects NaN
            raise ValueError(f"beam.field_max = {float(self.field_max):.6g} is invalid: must be in (0, inf] V/m (inf: no limit)")
        if self.zeta.ndim > 1 or (self.zeta.ndim == 1 and self.zeta.shape[0] not in (1, 2 * self.n_elements)):
            raise ValueError(
                f"beam.zeta has shape {self.zeta.shape}: must be a scalar or have one value per mode "
                f"(shape ({2 * self.n_elements},))"
            )

    def section(self) -> SectionProperties:
        """Composite section properties (docs/model.md §1, eq 2)."""
        Ebh_b = self.E_b * self.h_b
        Eph_p = self.E_p * self.h_p
        # Neutral axis from the substrate's bottom face (modulus-weighted centroid).
        z_n = (Ebh_b * self.h_b / 2 + Eph_p * (self.h_b + self.h_p / 2)) / (Ebh_b + Eph_p)
        d_b = self.h_b / 2 - z_n
        d_p = self.h_b + self.h_p / 2 - z_n
        EI = self.b * (
            self.E_b * (self.h_b**3 / 12 + self.h_b * d_b**2)
            + self.E_p * (self.h_p**3 / 12 + self.h_p * d_p**2)
        )
        rhoA = self.b * (self.rho_b * self.h_b + self.rho_p * self.h_p)
        # Eq (2) as printed.
        c = -self.d31 * (self.h_p + self.h_b) / 2 * (self.E_p * self.h_b * self.E_b) / (Eph_p + Ebh_b) * self.b
        return SectionProperties(EI=EI, rhoA=rhoA, c=c, z_n=z_n)

    def assemble(self) -> FEModel:
        """Assemble M, K, B0 of eq (12) with the fin inertia of eq (11).

        Elements are equal Hermite cubics (eq 4): consistent mass ρA·Le/420·[…] and stiffness
        EI/Le³·[…]. Node 1 is clamped, so its two DOFs are dropped.
        """
        n = self.n_elements
        sec = self.section()
        Le = self.L / n
        m_e = sec.rhoA * Le / 420.0 * jnp.array(
            [
                [156.0, 22 * Le, 54.0, -13 * Le],
                [22 * Le, 4 * Le**2, 13 * Le, -3 * Le**2],
                [54.0, 13 * Le, 156.0, -22 * Le],
                [-13 * Le, -3 * Le**2, -22 * Le, 4 * Le**2],
            ]
        )
        k_e = sec.EI / Le**3 * jnp.array(
            [
                [12.0, 6 * Le, -12.0, 6 * Le],
                [6 * Le, 4 * Le**2, -6 * Le, 2 * Le**2],
                [-12.0, -6 * Le, 12.0, -6 * Le],
                [6 * Le, 2 * Le**2, -6 * Le, 4 * Le**2],
            ]
        )
        # Element i couples global DOFs 2i..2i+3 (with the clamped node's DOFs at 0, 1).
        n_dof = 2 * (n + 1)
        idx = 2 * jnp.arange(n)[:, None] + jnp.arange(4)[None, :]
        rows = jnp.broadcast_to(idx[:, :, None], (n, 4, 4))
        cols = jnp.broadcast_to(idx[:, None, :], (n, 4, 4))
        M_full = jnp.zeros((n_dof, n_dof)).at[rows, cols].add(jnp.broadcast_to(m_e, (n, 4, 4)))
        K_full = jnp.zeros((n_dof, n_dof)).at[rows, cols].add(jnp.broadcast_to(k_e, (n, 4, 4)))
        # Piezo load: each element gets −(∫N'' dx)·c·u with ∫N'' dx = (0, −1, 0, +1)ᵀ. The
        # paper prints (0, −1, 0, −1)ᵀ, a sign typo (docs/model.md §2); the interior moments cancel.
        intN2 = jnp.array([0.0, -1.0, 0.0, 1.0])
        B_full = jnp.zeros(n_dof).at[idx].add(jnp.broadcast_to(-sec.c * intN2, (n, 4)))
        M = M_full[2:, 2:]
        K = K_full[2:, 2:]
        B0 = B_full[2:]
        # Fin kinetic energy ½(J_f/L²)ẇ²_{n+1}, eq (9)/(11).
        tip = 2 * n - 2
        M = M.at[tip, tip].add(self.J_f / self.L**2)
        return FEModel(M=M, K=K, B0=B0, L=self.L)
