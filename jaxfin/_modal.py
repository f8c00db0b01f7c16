"""Modal model (eqs 15-19) and the strict-positive-realness certificate (eqs 24-28).

docs/model.md §4-5. The generalized symmetric eigenproblem K_m v = ω² M v is solved through the
Cholesky factor of M, so it runs under `jit`; it is differentiable in forward and reverse mode
through `eigh`, a guarded symmetric eigensolver whose derivative stays finite at repeated
eigenvalues (crossing modes; docs/codesign.md "Derivatives").
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from ._aero import AeroPoint
from ._beam import FEModel
from ._state_space import StateSpace
from ._validate import check_range, is_tracer, warn

_Modes = Float[Array, " 2n"]

# Two eigenvalues belong to one degenerate cluster when |λ_j − λ_i| ≤ DEGENERATE_RTOL·max(|λ_i|, |λ_j|)
# + n·ε·max_k |λ_k| (ε the float64 machine epsilon: the second term is the absolute accuracy of
# the computed eigenvalues themselves). `eigh`'s eigenvector derivative drops the coupling of a
# cluster's members to each other.
DEGENERATE_RTOL = 1e-10


@jax.custom_jvp
def eigh(A: Float[Array, "n n"]) -> tuple[Float[Array, " n"], Float[Array, "n n"]]:
    """`jnp.linalg.eigh` of a symmetric A (ascending eigenvalues λ, orthonormal eigenvectors U,
    A = U diag(λ) Uᵀ) with a derivative that is finite at repeated eigenvalues.

    Derivative (first-order perturbation theory, e.g. Giles 2008, "An extended collection of
    matrix derivative results", §3.1; degenerate case: Kato, "Perturbation theory for linear
    operators", II §2): with P = Uᵀ dA U (dA symmetrized, as `jnp.linalg.eigh` does),

        dλ_i = P_ii,      dU = U (F ∘ P),   F_ij = 1/(λ_j − λ_i)  (i ≠ j, distinct),

    and F_ij = 0 when λ_i, λ_j are one degenerate cluster (`DEGENERATE_RTOL`) and F_ii = 0.
    Outside degenerate clusters this is jax's own rule (the same numbers, to rounding); at a
    repeated eigenvalue jax's rule divides by 0 and gives NaN (inf·0). Inside a cluster the
    eigenvectors are not unique: the rule then keeps U's basis of the cluster's subspace
    fixed to first order (the standard degenerate-perturbation choice). The cluster's
    spectral projector and eigenvalue sum always get their exact derivative; everything is
    exact when that basis diagonalizes P on the cluster (P_ij = 0 for i ≠ j in it: uncoupled
    modes that cross); otherwise a crossing eigenvalue's derivative is a point of the convex
    hull of its one-sided derivatives, and a function of the cluster's eigenvectors misses
    P's off-diagonal cluster terms, but every derivative is finite. The rule is linear in
    dA, so `jax.grad` transposes it.
    """
    lam, U = jnp.linalg.eigh(A)
    return lam, U


@eigh.defjvp
def _eigh_jvp(primals, tangents):
    (A,), (dA,) = primals, tangents
    lam, U = eigh(A)
    n = lam.shape[0]
    gap = lam[None, :] - lam[:, None]  # λ_j − λ_i
    tol = DEGENERATE_RTOL * jnp.maximum(jnp.abs(lam)[None, :], jnp.abs(lam)[:, None])
    tol = tol + n * jnp.finfo(lam.dtype).eps * jnp.max(jnp.abs(lam))
    distinct = jnp.abs(gap) > tol  # False on the diagonal
    F = jnp.where(distinct, 1.0 / jnp.where(distinct, gap, 1.0), 0.0)
    dot = lambda X, Y: jnp.matmul(X, Y, precision=jax.lax.Precision.HIGHEST)
    P = dot(dot(U.T, 0.5 * (dA + dA.T)), U)
    return (lam, U), (jnp.diagonal(P), dot(U, F * P))


class ModalModel(eqx.Module):
    """η̈_i = −2ζ_iω_i η̇_i − ω_i² η_i + b_{1i} u + d_i,  θ = C_0 η  (eq 18-19).

    Modes are sorted by ω². Eigenvector signs are fixed so that c_{0i} ≥ 0 (the sign is
    arbitrary in the eigenproblem; c_{0i}·b_{1i} does not depend on it).

    **Fields:**
    - `omega_sq`: ω_i² [rad²/s²]; a non-positive value means the aerodynamic stiffness p_a
      overwhelms the structure (an unstable plant).
    - `zeta`: modal damping ratios ζ_i [-].
    - `b1`: Vᵀ B0, modal input gains [√kg·m/(s²·V)·…] (mass-normalized modal units).
    - `c0`: e*ᵀV/L, fin angle per unit modal coordinate [rad per modal unit].
    - `ba`: Vᵀ e*/L, modal gains of the aerodynamic moment [per N·m·s²].
    - `m_a0`: aerodynamic moment at θ = 0 [N·m]; the disturbance is d = ba·m_a0.
    - `V`: (2n, 2n) mass-normalized eigenvectors, q = V η.
    """

    omega_sq: _Modes
    zeta: _Modes
    b1: _Modes
    c0: _Modes
    ba: _Modes
    m_a0: Float[Array, ""]
    V: Float[Array, "2n 2n"]

    @property
    def omega(self) -> _Modes:
        """Natural frequencies ω_i [rad/s] (0 for a non-positive ω²)."""
        return jnp.sqrt(jnp.clip(self.omega_sq, 0.0))

    @property
    def damping(self) -> _Modes:
        """Modal damping coefficients 2ζ_iω_i [1/s] (eq 19); also μ*'s modes (eq 28)."""
        return 2.0 * self.zeta * self.omega

    @property
    def d(self) -> _Modes:
        """Aerodynamic disturbance d = Vᵀ B_a m_a0 of eq (18)."""
        return self.ba * self.m_a0

    @property
    def stable(self) -> Bool[Array, ""]:
        return jnp.all(self.omega_sq > 0)

    @property
    def frequency_hz(self) -> _Modes:
        """Natural frequencies f_i = ω_i/2π [Hz]."""
        return self.omega / (2.0 * jnp.pi)

    def state_space(self, mu) -> StateSpace:
        """The plant of eq (19) as a linear system (docs/model.md §11), x = (η, η̇) ∈ R^{4n}:

            ẋ = [[0, I], [−Ω², −2ZΩ]] x + [[0, 0], [b₁, b_a]] (u, m_a),
            (θ, θ̇, y, w_tip) = [[C₀, 0], [0, C₀], [μC₀, C₀], [L·C₀, 0]] x,   D = 0,

        with Ω² = diag(ω_i²), 2ZΩ = diag(2ζ_iω_i), y = θ̇ + μθ the SPR output of eq (26) and
        w_tip = L·θ the tip displacement w_{n+1} (eq 13). The second input m_a [N·m] is the
        aerodynamic moment beyond the stiffness p_a·θ already in K_m: the simulated plant gets
        m_a = m_a0 (d = b_a·m_a0, eq 18). Jittable and differentiable in every field and in `mu`
        [1/s]. A non-positive ω_i² (an aerodynamically unstable plant) is kept as it is: A then
        has an eigenvalue with a non-negative real part.

        **Returns:** a `StateSpace` with inputs (`u` [V], `m_a` [N·m]) and outputs (`theta`
        [rad], `theta_dot` [rad/s], `y` [rad/s], `w_tip` [m]), and `mu` recorded (y depends on it).

        **Raises:** `ValueError` for a concrete μ ≤ 0 or non-finite (the range the scenario
        file and `CGTController` accept, `controller.mu` > 0).
        """
        check_range("mu", mu, low=0.0)  # skipped for a tracer
        mu = jnp.asarray(mu, dtype=jnp.float64)
        n = self.omega_sq.shape[0]
        zero, eye = jnp.zeros((n, n)), jnp.eye(n)
        A = jnp.block([[zero, eye], [-jnp.diag(self.omega_sq), -jnp.diag(self.damping)]])
        B = jnp.concatenate([jnp.zeros((n, 2)), jnp.stack([self.b1, self.ba], axis=1)], axis=0)
        z = jnp.zeros(n)
        # w_{n+1} = e*ᵀ V η (the tip displacement row of V; c₀ = that row / L).
        w_row = self.V[self.V.shape[0] - 2]
        C = jnp.stack([
            jnp.concatenate([self.c0, z]),
            jnp.concatenate([z, self.c0]),
            jnp.concatenate([mu * self.c0, self.c0]),
            jnp.concatenate([w_row, z]),
        ])
        return StateSpace(
            A=A, B=B, C=C, D=jnp.zeros((4, 2)),
            states=tuple(f"eta{i + 1}" for i in range(n)) + tuple(f"eta_dot{i + 1}" for i in range(n)),
            inputs=("u", "m_a"), outputs=("theta", "theta_dot", "y", "w_tip"),
            input_units=("V", "N*m"), output_units=("rad", "rad/s", "rad/s", "m"), mu=mu,
        )


def modal_model(fe: FEModel, aero: AeroPoint, zeta) -> ModalModel:
    """Modal decomposition of the aero-stiffened FE model (eqs 16-18).

    K_m = K − (p_a/L²)·e* e*ᵀ (eq 16, docs/model.md §3) is symmetric, so K_m v = ω² M v is a
    symmetric-definite problem: with M = R Rᵀ, R⁻¹ K_m R⁻ᵀ = U Λ Uᵀ and V = R⁻ᵀ U, which
    gives Vᵀ M V = I and V⁻¹ = Vᵀ M. Differentiable through `eigh` (finite at repeated
    eigenvalues).
    """
    n_dof = fe.M.shape[0]
    tip = fe.tip
    e_star = jnp.zeros(n_dof).at[tip].set(1.0)
    K_m = fe.K - (aero.p_a / fe.L**2) * jnp.outer(e_star, e_star)
    R = jnp.linalg.cholesky(fe.M)
    solve_R = lambda X: jax.scipy.linalg.solve_triangular(R, X, lower=True)
    A = solve_R(solve_R(K_m).T).T
    A = 0.5 * (A + A.T)
    lam, U = eigh(A)  # derivative finite at crossing modes
    V = jax.scipy.linalg.solve_triangular(R.T, U, lower=False)
    # Fix the arbitrary eigenvector sign: tip displacement component non-negative.
    sign = jnp.where(V[tip] < 0, -1.0, 1.0)
    V = V * sign[None, :]
    b1 = V.T @ fe.B0
    c0 = V[tip] / fe.L
    ba = V[tip] / fe.L  # Vᵀ B_a with B_a = e*/L (eq 15)
    zeta = jnp.broadcast_to(jnp.asarray(zeta, dtype=jnp.float64), lam.shape)
    return ModalModel(omega_sq=lam, zeta=zeta, b1=b1, c0=c0, ba=ba, m_a0=aero.m_a0, V=V)


class SPRCertificate(eqx.Module):
    """Modal SPR test of y = θ̇ + μθ (eqs 24-28, docs/model.md §5).

    Each term c_{0i}b_{1i}(s + μ)/(s² + 2ζ_iω_i s + ω_i²) is SPR iff c_{0i}b_{1i} > 0 and
    0 < μ < 2ζ_iω_i, and a sum of SPR terms is SPR.

    **Fields:**
    - `mu`: the output weight μ tested [1/s].
    - `mu_star`: μ* = min_i 2ζ_iω_i [1/s].
    - `c0b1`: c_{0i}b_{1i} per mode [rad/(s²·V)].
    - `margin`: μ* − μ [1/s]; positive when μ is inside the SPR range.
    - `stable`: all ω_i² > 0.
    - `omega_sq`: the modal ω_i² tested [rad²/s²] (so a warning can quote the bad ones).
    - `ok`: the verdict: stable, every c_{0i}b_{1i} > 0 and 0 < μ < μ*.
    """

    mu: Float[Array, ""]
    mu_star: Float[Array, ""]
    c0b1: _Modes
    margin: Float[Array, ""]
    stable: Bool[Array, ""]
    ok: Bool[Array, ""]
    omega_sq: _Modes


def spr_certificate(modal: ModalModel, mu) -> SPRCertificate:
    mu = jnp.asarray(mu, dtype=jnp.float64)
    mu_star = jnp.min(modal.damping)
    c0b1 = modal.c0 * modal.b1
    margin = mu_star - mu
    stable = modal.stable
    ok = stable & jnp.all(c0b1 > 0) & (margin > 0) & (mu > 0)
    return SPRCertificate(
        mu=mu, mu_star=mu_star, c0b1=c0b1, margin=margin, stable=stable, ok=ok, omega_sq=modal.omega_sq
    )


def warn_if_unsafe(cert: SPRCertificate) -> None:
    """Warn (never raise) with numbers when the certificate fails. Concrete values only."""
    if is_tracer(cert.ok):
        return
    if not bool(cert.stable):
        w2 = np.asarray(cert.omega_sq)
        neg = np.flatnonzero(w2 <= 0)
        warn(
            f"plant is unstable: modal omega^2 = {np.array2string(w2[neg], precision=4)} rad^2/s^2 <= 0 for modes "
            f"{neg.tolist()} (the aerodynamic stiffness p_a overwhelms the beam)"
        )
    bad = np.flatnonzero(np.asarray(cert.c0b1) <= 0)
    if bad.size:
        warn(f"SPR violated: c0_i*b1_i <= 0 for modes {bad.tolist()} (values {np.asarray(cert.c0b1)[bad]})")
    if float(cert.margin) <= 0:
        warn(
            f"SPR violated: mu = {float(cert.mu):.6g} >= mu* = min 2*zeta_i*omega_i = {float(cert.mu_star):.6g} "
            f"(margin {float(cert.margin):+.3g} 1/s); the adaptive law's stability proof does not apply"
        )
