"""One step of RODAS4 that exploits the closed loop's structure (see README.md here).

RODAS4 (Hairer & Wanner, *Solving ODEs II*, §IV.7, coefficients of `rodas.f`, METH = 1):
a 6-stage, L-stable, stiffly accurate linearly-implicit method of order 4 with an embedded
order-3 error estimate and a stiffly accurate order-3 dense output. Each stage solves
(I − γhJ)k = r. The Jacobian J of the closed loop is

    J = [[ 0,               I,                 0   ],
         [ −Ω² + P_θ c₀ᵀ,   −C + P_θ̇ c₀ᵀ,      P_z ],
         [ z_θ c₀ᵀ,         z_θ̇ c₀ᵀ,           Z_z ]]

(modal 2×2 blocks plus a coupling of rank 2 + n_z), so each stage solve costs O(n·n_z)
plus one (1 + n_z)-square matrix-vector product: never a dense (4n+n_z)² LU.

The coupling columns are read off the closed loop itself, as a black box, with n_z + 3
forward-mode directional derivatives per step (t, θ, θ̇ and each controller state). The
only structural facts used are the ones `ClosedLoop` documents: the state is
y = (η, η̇, z), dη/dt = η̇, and the plant's modal acceleration is −Ω²η − Cη̇ (Ω² =
`plant.omega_sq`, C = 2ζω) plus a force that depends on (η, η̇) only through
(θ, θ̇) = (c₀·η, c₀·η̇). Any controller (extra states, saturation, σ-modification,
amplifier lag) and any θ- or t-dependent plant force (aerodynamic stiffness) fit that.

`rodas4_step` is used by jaxfin's own adaptive loop (`loop.py`); `StructuredRodas4` wraps
the same step as a `diffrax.AbstractAdaptiveSolver` for `diffrax.diffeqsolve`.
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


# RODAS4 coefficients (rodas.f, ROCOE, METH = 1), in the transformed form where the stage
# equations read (1/(γh) I − J) k_i = f(t + c_i h, y + Σ a_ij k_j) + (1/h) Σ c_ij k_j + h d_i f_t.
_GAMMA = 0.25
_C = (0.0, 0.386, 0.21, 0.63, 1.0, 1.0)
_D = (0.25, -0.1043, 0.1035, -0.3620000000000023e-01, 0.0, 0.0)
_A = (
    (),
    (1.544,),
    (0.9466785280815826, 0.2557011698983284),
    (3.314825187068521, 2.896124015972201, 0.9986419139977817),
    (1.221224509226641, 6.019134481288629, 12.53708332932087, -0.687886036105895),
    (1.221224509226641, 6.019134481288629, 12.53708332932087, -0.687886036105895, 1.0),
)
_CC = (
    (),
    (-5.6688,),
    (-2.430093356833875, -0.2063599157091915),
    (-0.1073529058151375, -9.594562251023355, -20.47028614809616),
    (7.496443313967647, -10.24680431464352, -33.99990352819905, 11.7089089320616),
    (8.083246795921522, -7.981132988064893, -31.52159432874371, 16.31930543123136, -6.058818238834054),
)
# Dense output: y(s) = (1 − s) y₀ + s (y₁ + (1 − s)(Σ d2_j k_j + s Σ d3_j k_j)), s ∈ [0, 1].
_D2 = (10.12623508344586, -7.487995877610167, -34.80091861555747, -7.992771707568823, 1.025137723295662)
_D3 = (-0.6762803392801253, 6.087714651680015, 16.43084320892478, 24.76722511418386, -6.594389125716872)


def _lincomb(coeffs, vecs):
    out = None
    for c, v in zip(coeffs, vecs):
        if c == 0.0:
            continue
        term = c * v
        out = term if out is None else out + term
    return out


def _small_inverse(M: list[list[Array]]) -> list[list[Array]]:
    """Gauss–Jordan inverse of a tiny matrix held as a list of scalar entries.

    Unrolled in Python so that under `vmap` every operation is elementwise over the batch
    (XLA's batched LAPACK calls on 5×5 matrices are far slower than this). No pivoting: the
    matrix is I − γh·(controller block) bordered by one row and column (see README.md); its
    leading controller block has a unit diagonal for small h and eliminating the controller
    states first keeps the pivots away from zero for dissipative controllers.
    """
    m = len(M)
    A = [list(row) + [1.0 if i == j else 0.0 for j in range(m)] for i, row in enumerate(M)]
    order = list(range(1, m)) + [0]  # controller rows first, the θ̇-row last
    for p in order:
        inv_piv = 1.0 / A[p][p]
        A[p] = [a * inv_piv for a in A[p]]
        for i in range(m):
            if i == p:
                continue
            f = A[i][p]
            A[i] = [a - f * b for a, b in zip(A[i], A[p])]
    return [row[m:] for row in A]


class _Factor(eqx.Module):
    """(I − gJ) factored through the structure, for one step (g = γh). See README.md."""

    g: Array
    c0: Array  # (2n,)
    dinv: Array  # D⁻¹ = 1 / (1 + gC + g²Ω²) (2n,)
    e_dinv: Array  # −g Ω² D⁻¹ (2n,)
    wv: Array  # c₀ D⁻¹ (2n,)
    we: Array  # −g c₀ Ω² D⁻¹ (2n,)
    cr: Array  # c₀·r_θ (scalar)
    r_theta: Array  # g D⁻¹ P_θ (2n,)
    q: Array  # g D⁻¹ (g P_θ + P_θ̇) (2n,)
    Qz: list  # g D⁻¹ P_z, one (2n,) column per controller state
    gz_theta: list  # g ∂ż_j/∂θ (scalars)
    Minv: list  # inverse of the (1+n_z)² bordered controller system (scalars)

    def solve(self, b):
        """k with (I − gJ) k = b (see README.md for the elimination)."""
        n = self.c0.shape[0]
        nz = len(self.Qz)
        b_eta, b_v = b[:n], b[n : 2 * n]
        c0b = _msum(self.c0 * b_eta)
        s = _msum(self.wv * b_v + self.we * b_eta) + self.cr * c0b
        rhs = [s] + [b[2 * n + j] + c0b * self.gz_theta[j] for j in range(nz)]
        sol = [sum((Mij * rj for Mij, rj in zip(row, rhs)), start=jnp.zeros(())) for row in self.Minv]
        beta, k_z = sol[0], sol[1:]
        k_v = self.dinv * b_v + self.e_dinv * b_eta + c0b * self.r_theta + beta * self.q
        for j in range(nz):
            k_v = k_v + k_z[j] * self.Qz[j]
        k_eta = b_eta + self.g * k_v
        return jnp.concatenate([k_eta, k_v, jnp.stack(k_z)]) if nz else jnp.concatenate([k_eta, k_v])


class _Linearization(eqx.Module):
    """f(t, y), f_t and the coupling columns of J at one point."""

    f0: Array
    f_t: Array
    P_theta: Array  # ∂(modal force)/∂θ (2n,)
    P_thetad: Array  # ∂(modal force)/∂θ̇ (2n,)
    P_z: Array  # ∂(modal force)/∂z (n_z, 2n): row j is ∂/∂z_j
    z_theta: Array  # (n_z,)
    z_thetad: Array  # (n_z,)
    Z_z: Array  # ∂ż/∂z (n_z, n_z): Z_z[j, i] = ∂ż_i/∂z_j


def _linearize(closed_loop, t, y) -> _Linearization:
    """f(t, y), f_t and the coupling columns, from the Jacobian of `closed_loop.inputs`.

    The plant force is b₁u + d + b_a·Δm_a with (u, Δm_a, ż) = `inputs(t, θ, θ̇, z)`, so
    P_θ = b₁ ∂u/∂θ + b_a ∂Δm_a/∂θ (likewise θ̇, z_j), f_t = (0, b₁u_t + b_a Δm_a,t, ż_t), and
    the controller rows are the Jacobian of ż. One forward-mode Jacobian of a function of
    3 + n_z scalars, never of the whole 4n + n_z vector field.
    """
    plant = closed_loop.plant
    n = plant.omega_sq.shape[0]
    eta, eta_dot, z = closed_loop.split(y)
    theta, theta_dot = _msum(eta * plant.c0), _msum(eta_dot * plant.c0)
    nz = z.shape[0]

    def g(x):
        u, dm, z_dot = closed_loop.inputs(x[0], x[1], x[2], x[3:])
        return jnp.concatenate([jnp.stack([u, dm]), z_dot])

    x = jnp.concatenate([jnp.stack([jnp.asarray(t, dtype=y.dtype), theta, theta_dot]), z])
    g0, lin = jax.linearize(g, x)
    J = jax.vmap(lin, out_axes=1)(jnp.eye(3 + nz, dtype=y.dtype))  # (2 + n_z, 3 + n_z)
    f0 = closed_loop.assemble(eta, eta_dot, g0[0], g0[1], g0[2:])
    has_aero = closed_loop.maneuver is not None
    col = (lambda k: plant.b1 * J[0, k] + plant.ba * J[1, k]) if has_aero else (lambda k: plant.b1 * J[0, k])
    return _Linearization(
        f0=f0,
        f_t=jnp.concatenate([jnp.zeros(n, dtype=y.dtype), col(0), J[2:, 0]]),
        P_theta=col(1),
        P_thetad=col(2),
        P_z=jnp.stack([col(3 + j) for j in range(nz)]) if nz else jnp.zeros((0, n), dtype=y.dtype),
        z_theta=J[2:, 1],
        z_thetad=J[2:, 2],
        Z_z=J[2:, 3:].T,
    )


def _linearize_blackbox(closed_loop, t, y) -> _Linearization:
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
    return _Linearization(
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


def _factor(closed_loop, lin: _Linearization, g) -> _Factor:
    plant = closed_loop.plant
    om2 = plant.omega_sq
    c0 = plant.c0
    cdamp = plant.damping
    nz = lin.z_theta.shape[0]
    dinv = 1.0 / (1.0 + g * cdamp + g * g * om2)
    gd = g * dinv
    r_theta = gd * lin.P_theta
    q = gd * (g * lin.P_theta + lin.P_thetad)
    Qz = [gd * lin.P_z[j] for j in range(nz)]
    a = g * (g * lin.z_theta + lin.z_thetad)  # (n_z,)
    M = [[1.0 - _msum(c0 * q)] + [-_msum(c0 * Qz[j]) for j in range(nz)]]
    for i in range(nz):
        M.append([-a[i]] + [(1.0 if i == j else 0.0) - g * lin.Z_z[j, i] for j in range(nz)])
    e_dinv = -g * om2 * dinv
    return _Factor(
        g=g,
        c0=c0,
        dinv=dinv,
        e_dinv=e_dinv,
        wv=c0 * dinv,
        we=c0 * e_dinv,
        cr=_msum(c0 * r_theta),
        r_theta=r_theta,
        q=q,
        Qz=Qz,
        gz_theta=[g * lin.z_theta[j] for j in range(nz)],
        Minv=_small_inverse(M),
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
        return dense(self.y0, self.y1, self.k2, self.k3, (t0 - self.t0) / (self.t1 - self.t0))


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
        y1, err, k2, k3 = rodas4_step(lambda t, y: terms.vf(t, y, args), args, t0, t1 - t0, y0)
        dense_info = dict(y0=y0, y1=y1, k2=k2, k3=k3)
        return y1, err, dense_info, None, diffrax.RESULTS.successful


def rodas4_step(f, closed_loop, t0, h, y0, t_last=None):
    """One RODAS4 step of size h from (t0, y0).

    `t_last`: the latest time a stage may be evaluated at (the left limit of a step that ends
    on a breakpoint of a schedule: stages with c_i = 1 then see the value before the jump).

    **Returns:** `(y1, err, k2, k3)`: the order-4 solution, the error estimate (order-4
    minus order-3 solution) and the two dense-output coefficient vectors.
    """
    lin = _linearize(closed_loop, t0, y0)
    fac = _factor(closed_loop, lin, _GAMMA * h)
    g = fac.g
    inv_h = 1.0 / h
    ks = []
    y_stage = y0
    for i in range(6):
        if i == 0:
            fi = lin.f0
        else:
            y_stage = y0 + _lincomb(_A[i], ks)
            t_i = t0 + _C[i] * h
            fi = f(t_i if t_last is None else jnp.minimum(t_i, t_last), y_stage)
        r = fi
        if _D[i] != 0.0:
            r = r + (h * _D[i]) * lin.f_t
        if i > 0:
            r = r + inv_h * _lincomb(_CC[i], ks)
        # (1/(γh) I − J)⁻¹ r = γh (I − γhJ)⁻¹ r
        ks.append(fac.solve(g * r))
    y1 = y_stage + ks[5]
    k2 = _lincomb(_D2, ks[:5])
    k3 = _lincomb(_D3, ks[:5])
    return y1, ks[5], k2, k3


def dense(y0, y1, k2, k3, s):
    """RODAS4's dense output at s ∈ [0, 1] of a step y0 → y1 (`_D2`, `_D3` above)."""
    s1 = 1.0 - s
    return s1 * y0 + s * (y1 + s1 * (k2 + s * k3))
