"""A structure-exploiting Rosenbrock solver for the closed loop (see README.md here).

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

The method is a `diffrax.AbstractAdaptiveSolver`, so `diffrax.diffeqsolve` supplies the
step-size control, `SaveAt(ts)`, per-sample result codes (`throw=False`) and
reverse-mode gradients (`RecursiveCheckpointAdjoint`).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import ClassVar

import diffrax
import equinox as eqx
import equinox.internal as eqxi
import jax
import jax.numpy as jnp
from jax import lax
from jaxtyping import Array

from .base import AbstractSolver, RawSolution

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


def _msum(x):
    """Σ over the mode axis as unrolled adds of slices.

    Under `vmap` a `jnp.sum` over a length-2n minor axis is a separate, poorly vectorized
    reduction kernel; unrolled adds are elementwise over the batch and fuse with their
    neighbours (about 6× faster on CPU, see README.md).
    """
    s = x[0]
    for i in range(1, x.shape[0]):
        s = s + x[i]
    return s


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
    plant = closed_loop.plant
    n = plant.omega_sq.shape[0]
    n_state = y.shape[0]
    nz = n_state - 2 * n
    c0 = plant.c0
    om2 = plant.omega_sq
    cdamp = 2.0 * plant.zeta * plant.omega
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
    cdamp = 2.0 * plant.zeta * plant.omega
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
        s = (t0 - self.t0) / (self.t1 - self.t0)
        s1 = 1.0 - s
        return s1 * self.y0 + s * (self.y1 + s1 * (self.k2 + s * self.k3))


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


def rodas4_step(f, closed_loop, t0, h, y0):
    """One RODAS4 step of size h from (t0, y0).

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
            fi = f(t0 + _C[i] * h, y_stage)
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


def _dense(y0, y1, k2, k3, s):
    s1 = 1.0 - s
    return s1 * y0 + s * (y1 + s1 * (k2 + s * k3))


class _Carry(eqx.Module):
    t: Array
    y: Array
    h: Array  # proposed next step [s]
    n_acc: Array
    n_rej: Array
    steps: Array  # (capacity, 1 + 3 n_state) accepted steps (t₁, y₁, k2, k3): an eqxi buffer


def integrate(closed_loop, y0, ts, *, rtol, atol, max_steps, capacity, dt0, h_max, checkpoints, safety, fac_min, fac_max):
    """Adaptive RODAS4 from ts[0] to ts[-1]; y at every ts from the dense output.

    One loop iteration attempts one step and, if accepted, writes one row (t₁, y₁, k2, k3)
    into a step buffer of `capacity` rows. After the loop every save time is located among
    the accepted steps (`searchsorted`) and the dense output is evaluated there, all at once.
    So the loop has no inner loop and no cap on the step from the save grid, and under `vmap`
    only its termination test is batched. The loop is
    `equinox.internal.while_loop(kind="checkpointed")`: reverse-mode differentiable with
    `checkpoints` stored carries (the buffer is not checkpointed).
    """
    f = lambda t, y: closed_loop(t, y)
    n_state = y0.shape[0]
    t0, t_end = ts[0], ts[-1]
    width = 1 + 3 * n_state
    init = _Carry(
        t=t0,
        y=y0,
        h=jnp.asarray(dt0, dtype=y0.dtype),
        n_acc=jnp.asarray(0),
        n_rej=jnp.asarray(0),
        steps=jnp.zeros((capacity, width), dtype=y0.dtype),
    )

    def cond(c):
        return (c.t < t_end) & (c.n_acc + c.n_rej < max_steps) & (c.n_acc < capacity)

    def body(c):
        # Under vmap, finished samples keep running (masked) until the last one ends: give
        # them a harmless step, since h = 0 would put 1/h = inf into the reverse pass.
        active = c.t < t_end
        t1 = jnp.minimum(c.t + c.h, t_end)
        h = jnp.where(active, t1 - c.t, dt0)
        t1 = c.t + h
        y1, err, k2, k3 = rodas4_step(f, closed_loop, c.t, h, c.y)
        scale = atol + rtol * jnp.maximum(jnp.abs(c.y), jnp.abs(y1))
        e = lax.stop_gradient(err / scale)
        en = jnp.sqrt(_msum(e * e) / n_state)
        ok = jnp.isfinite(en)
        accept = active & ok & (en <= 1.0)
        # Elementary (I-)controller, error order 4; safety and growth limits as rodas.f.
        en_safe = jnp.where(ok, jnp.maximum(en, 1e-10), 1.0)
        fac = jnp.where(ok, safety * en_safe ** (-0.25), fac_min)
        fac = jnp.clip(fac, fac_min, jnp.where(accept, fac_max, 1.0))
        h_new = lax.stop_gradient(jnp.minimum(h * fac, h_max))
        # Rejected (possibly non-finite) attempts must not poison reverse mode: 0 · inf = nan.
        y1 = jnp.where(accept, y1, c.y)
        k2 = jnp.where(accept, k2, 0.0)
        k3 = jnp.where(accept, k3, 0.0)
        row = jnp.concatenate([t1[None], y1, k2, k3])
        steps = c.steps.at[jnp.minimum(c.n_acc, capacity - 1)].set(row, pred=accept)
        return _Carry(
            t=jnp.where(accept, t1, c.t),
            y=y1,
            h=h_new,
            n_acc=c.n_acc + accept.astype(c.n_acc.dtype),
            n_rej=c.n_rej + (~accept).astype(c.n_rej.dtype),
            steps=steps,
        )

    final = eqxi.while_loop(
        cond,
        body,
        init,
        max_steps=max_steps,
        buffers=lambda c: c.steps,
        kind="checkpointed",
        checkpoints=checkpoints,
    )
    # Dense output at the save times: step k covers (t_{k-1}, t_k], with t_{-1} = t0, y_{-1} = y0.
    steps = final.steps
    t_hi = jnp.where(jnp.arange(capacity) < final.n_acc, steps[:, 0], jnp.inf)
    k = jnp.clip(jnp.searchsorted(t_hi, ts, side="left"), 0, capacity - 1)
    row = steps[k]
    prev = steps[jnp.maximum(k - 1, 0)]
    t_lo = jnp.where(k > 0, prev[:, 0], t0)
    y_lo = jnp.where((k > 0)[:, None], prev[:, 1 : 1 + n_state], y0[None, :])
    y_hi = row[:, 1 : 1 + n_state]
    k2 = row[:, 1 + n_state : 1 + 2 * n_state]
    k3 = row[:, 1 + 2 * n_state :]
    dt = row[:, 0] - t_lo
    s = jnp.where(dt > 0, (ts - t_lo) / jnp.where(dt > 0, dt, 1.0), 0.0)
    ys = _dense(y_lo, y_hi, k2, k3, s[:, None])
    ys = ys.at[0].set(y0)
    done = final.t >= t_end
    ys = jnp.where(done, ys, jnp.inf)
    result = diffrax.RESULTS.where(done, diffrax.RESULTS.successful, diffrax.RESULTS.max_steps_reached)
    return ys, result, final.n_acc, final.n_rej


class RosenbrockSolver(AbstractSolver):
    """The default solver: structured RODAS4 in a loop of its own (`integrate`).

    Linearly implicit (no Newton iterations), L-stable, with O(n) stage solves through the
    modal block structure plus a low-rank plant↔controller coupling (`_solver/README.md`).
    Reverse-mode gradients through a checkpointed loop. `DiffraxSolver(StructuredRodas4())`
    runs the same method under `diffrax.diffeqsolve` (slower under `vmap`: see README.md).

    **Fields:**
    - `rtol`, `atol`: default tolerances, used when `SimulationOptions.rtol/atol` are None
      (the default). The defaults (1e-4, 1e-8) meet the accuracy standard of
      `benchmarks/README.md` (θ within 1e-4°, u within 1e-5·max|u| + 1e-3 V of a tight
      reference) on the whole benchmark ensemble; `SimulationOptions`' defaults are tuned for
      `DiffraxSolver`'s Kvaerno5 and would cost this method ~3× the steps for no need.
    - `dt0`: first trial step [s].
    - `h_max`: largest step [s]. The third-order dense output, not the error estimate,
      limits the late, slow part of a run: steps over ~0.5 s miss the accuracy standard at
      the save points in between.
    - `capacity`: most accepted steps one solve may take (rows of the step buffer that the
      dense output is evaluated from); more is reported as `RESULTS.max_steps_reached`.
    - `checkpoints`: stored loop carries for reverse mode (≥ the steps taken: each step is
      recomputed once; fewer: treeverse recomputation, less memory).
    - `safety`, `fac_min`, `fac_max`: step-size controller constants (as in `rodas.f`).
    """

    rtol: float = eqx.field(default=1e-4, static=True)
    atol: float = eqx.field(default=1e-8, static=True)
    dt0: float = eqx.field(default=1e-6, static=True)
    h_max: float = eqx.field(default=0.25, static=True)
    capacity: int = eqx.field(default=1024, static=True)
    checkpoints: int = eqx.field(default=1024, static=True)
    safety: float = eqx.field(default=0.9, static=True)
    fac_min: float = eqx.field(default=0.2, static=True)
    fac_max: float = eqx.field(default=6.0, static=True)

    def solve(self, closed_loop, y0, ts, *, rtol, atol, max_steps) -> RawSolution:
        ys, result, n_acc, n_rej = integrate(
            closed_loop,
            y0,
            ts,
            rtol=rtol,
            atol=atol,
            max_steps=max_steps,
            dt0=self.dt0,
            h_max=self.h_max,
            capacity=min(self.capacity, max_steps),
            checkpoints=min(self.checkpoints, max_steps),
            safety=self.safety,
            fac_min=self.fac_min,
            fac_max=self.fac_max,
        )
        return RawSolution(ys=ys, result=result, num_steps=n_acc, num_rejected=n_rej)
