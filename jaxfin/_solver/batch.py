"""The batch-first structured Rosenbrock step and the lane loop that refills.

Every array carries the lanes as its leading axis: `(L,)` scalars, `(L, 2n)` modal vectors,
`(L, n_state)` states. The closed loop is a *batched* `ClosedLoop` (every array leaf with a
leading lane axis). Only the controller — a function of 3 + n_z scalars per lane,
`ClosedLoop.inputs(t, θ, θ̇, z)` — is evaluated through `jax.vmap`, where it stays elementwise;
the modal arithmetic, the stage solves, the step control and the loop are written for the batch
(XLA:CPU runs the same arithmetic obtained by `vmap` of a per-sample loop ~1.7× slower:
README.md here). A single solve is a batch of one.

The structure (README.md, "The structure exploited"): y = (η, η̇, z), dη/dt = η̇, modal
acceleration −Ω²η − Cη̇ + b₁u + d + b_a·Δm_a with (u, Δm_a, ż) = inputs(t, c₀·η, c₀·η̇, z),
so (I − gJ)k = b is solved in O(n·n_z + n_z²) per lane (`Factor.solve`).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import lax
from jaxtyping import Array

from .tableau import RosenbrockTableau


def lsum(x):
    """Σ_i x[..., i] over the last (mode) axis, as unrolled adds of slices (elementwise over
    the lanes; never a batched dot)."""
    s = x[..., 0]
    for i in range(1, x.shape[-1]):
        s = s + x[..., i]
    return s


def lanes(tree):
    """The lane count of a batched pytree (its first array leaf's leading axis)."""
    return jax.tree.leaves(tree)[0].shape[0]


def _lincomb(coeffs, vecs):
    out = None
    for c, v in zip(coeffs, vecs):
        if c == 0.0:
            continue
        term = c * v
        out = term if out is None else out + term
    return out


# ------------------------------------------------------------------------ the vector field


def _inputs_one(cl, t, theta, theta_dot, z):
    u, dm, z_dot = cl.inputs(t, theta, theta_dot, z)
    return jnp.concatenate([jnp.stack([u, dm]), z_dot])


class Plant(eqx.Module):
    """The modal plant's arrays per lane, each (L, 2n): Ω² [1/s²], C = 2ζω [1/s], c₀, b₁, the
    disturbance d and b_a (eq (19); `ModalModel`'s properties, evaluated per lane)."""

    omega_sq: Array
    damping: Array
    c0: Array
    b1: Array
    d: Array
    ba: Array


def plant_arrays(cl) -> Plant:
    """`Plant` of a batched closed loop (its `ModalModel` properties, per lane)."""
    return eqx.filter_vmap(lambda p: Plant(omega_sq=p.omega_sq, damping=p.damping, c0=p.c0, b1=p.b1, d=p.d, ba=p.ba))(
        cl.plant)


def _split(p: Plant, y):
    n = p.omega_sq.shape[-1]
    return y[:, :n], y[:, n : 2 * n], y[:, 2 * n :]


def _acceleration(cl, p: Plant, eta, eta_dot, g):
    """The modal acceleration, eq (19): −Cη̇ − Ω²η + b₁u + d (+ b_a·Δm_a with a maneuver);
    g = (u, Δm_a, ż) per lane (L, 2 + n_z)."""
    acc = -p.damping * eta_dot - p.omega_sq * eta + p.b1 * g[:, 0:1] + p.d
    if cl.maneuver is not None:
        acc = acc + p.ba * g[:, 1:2]
    return acc


def field(cl, p: Plant, t, y):
    """f(t, y) for every lane: (L, n_state)."""
    eta, eta_dot, z = _split(p, y)
    g = eqx.filter_vmap(_inputs_one)(cl, t, lsum(eta * p.c0), lsum(eta_dot * p.c0), z)
    return jnp.concatenate([eta_dot, _acceleration(cl, p, eta, eta_dot, g), g[:, 2:]], axis=-1)


class Linearization(eqx.Module):
    """f(t, y), f_t and the coupling columns of J at one point, per lane.

    `dinputs`: (L, 2 + n_z, 3 + n_z), the Jacobian of (u, Δm_a, ż) w.r.t. (t, θ, θ̇, z);
    `u0`: u(t, y) (L,).
    """

    f0: Array
    f_t: Array
    P_theta: Array  # (L, 2n)
    P_thetad: Array  # (L, 2n)
    P_z: tuple  # n_z × (L, 2n)
    dinputs: Array
    u0: Array


def linearize(cl, p: Plant, t, y) -> Linearization:
    """One forward-mode Jacobian of `inputs` per lane (a function of 3 + n_z scalars, never of
    the whole vector field): P_θ = b₁ ∂u/∂θ + b_a ∂Δm_a/∂θ (likewise θ̇, z_j), f_t = (0,
    b₁u_t + b_a Δm_a,t, ż_t)."""
    eta, eta_dot, z = _split(p, y)
    nz = z.shape[-1]
    x = jnp.concatenate([jnp.stack([t, lsum(eta * p.c0), lsum(eta_dot * p.c0)], axis=-1), z], axis=-1)

    def one(c, x):
        g = lambda x: _inputs_one(c, x[0], x[1], x[2], x[3:])
        return g(x), jax.jacfwd(g)(x)

    g0, J = eqx.filter_vmap(one)(cl, x)  # (L, 2 + n_z), (L, 2 + n_z, 3 + n_z)
    has_aero = cl.maneuver is not None
    col = lambda k: p.b1 * J[:, 0, k : k + 1] + (p.ba * J[:, 1, k : k + 1] if has_aero else 0.0)
    zeros = jnp.zeros_like(eta)
    f0 = jnp.concatenate([eta_dot, _acceleration(cl, p, eta, eta_dot, g0), g0[:, 2:]], axis=-1)
    return Linearization(
        f0=f0,
        f_t=jnp.concatenate([zeros, col(0), J[:, 2:, 0]], axis=-1),
        P_theta=col(1),
        P_thetad=col(2),
        P_z=tuple(col(3 + j) for j in range(nz)),
        dinputs=J,
        u0=g0[:, 0],
    )


@jax.custom_jvp
def _small_inverse(M: list[list[Array]]) -> list[list[Array]]:
    """Gauss–Jordan inverse of a tiny matrix held as a list of (L,) entries (elementwise over
    the lanes). No pivoting: the matrix is I − γh·(controller block) bordered by one row and
    column (README.md); eliminating the controller states first keeps the pivots away from
    zero for dissipative controllers."""
    m = len(M)
    A = [list(row) + [1.0 if i == j else 0.0 for j in range(m)] for i, row in enumerate(M)]
    for p in list(range(1, m)) + [0]:  # controller rows first, the θ̇-row last
        inv_piv = 1.0 / A[p][p]
        A[p] = [a * inv_piv for a in A[p]]
        for i in range(m):
            if i != p:
                f = A[i][p]
                A[i] = [a - f * b for a, b in zip(A[i], A[p])]
    return [row[m:] for row in A]


@_small_inverse.defjvp
def _small_inverse_jvp(primals, tangents):
    # d(M⁻¹) = −M⁻¹ dM M⁻¹ (two tiny products per direction) instead of the tangent of every
    # elimination, which made the differentiated step ~3× dearer (benchmarks/README.md).
    (M,), (dM,) = primals, tangents
    Minv = _small_inverse(M)
    r = range(len(M))
    dM_Minv = [[sum(dM[k][l] * Minv[l][j] for l in r) for j in r] for k in r]
    return Minv, [[-sum(Minv[i][k] * dM_Minv[k][j] for k in r) for j in r] for i in r]


class Factor(eqx.Module):
    """(I − gJ) factored through the structure, for one step (g = γh), per lane (README.md)."""

    g: Array  # (L,)
    c0: Array  # (L, 2n)
    dinv: Array  # D⁻¹ = 1/(1 + gC + g²Ω²)
    e_dinv: Array  # −gΩ²D⁻¹
    wv: Array  # c₀D⁻¹
    we: Array  # −g c₀Ω²D⁻¹
    cr: Array  # c₀·r_θ (L,)
    r_theta: Array  # gD⁻¹P_θ
    q: Array  # gD⁻¹(gP_θ + P_θ̇)
    Qz: tuple  # gD⁻¹P_z, n_z × (L, 2n)
    gz_theta: tuple  # g ∂ż_j/∂θ, n_z × (L,)
    Minv: list  # the (1 + n_z)² bordered system's inverse, entries (L,)

    def solve(self, b):
        """k with (I − gJ) k = b, b (L, n_state) (README.md for the elimination)."""
        n = self.c0.shape[-1]
        nz = len(self.Qz)
        b_eta, b_v = b[:, :n], b[:, n : 2 * n]
        c0b = lsum(self.c0 * b_eta)
        s = lsum(self.wv * b_v + self.we * b_eta) + self.cr * c0b
        rhs = [s] + [b[:, 2 * n + j] + c0b * self.gz_theta[j] for j in range(nz)]
        sol = [sum((Mij * rj for Mij, rj in zip(row, rhs)), start=jnp.zeros_like(s)) for row in self.Minv]
        beta, k_z = sol[0], sol[1:]
        k_v = self.dinv * b_v + self.e_dinv * b_eta + c0b[:, None] * self.r_theta + beta[:, None] * self.q
        for j in range(nz):
            k_v = k_v + k_z[j][:, None] * self.Qz[j]
        k_eta = b_eta + self.g[:, None] * k_v
        parts = [k_eta, k_v] + ([jnp.stack(k_z, axis=-1)] if nz else [])
        return jnp.concatenate(parts, axis=-1)


def factor(p: Plant, lin: Linearization, g) -> Factor:
    om2, c0, cdamp = p.omega_sq, p.c0, p.damping
    J = lin.dinputs
    nz = len(lin.P_z)
    gc = g[:, None]
    dinv = 1.0 / (1.0 + gc * cdamp + gc * gc * om2)
    gd = gc * dinv
    r_theta = gd * lin.P_theta
    q = gd * (gc * lin.P_theta + lin.P_thetad)
    Qz = tuple(gd * lin.P_z[j] for j in range(nz))
    # ż rows: z_θ = J[2 + i, 1], z_θ̇ = J[2 + i, 2], ∂ż_i/∂z_j = J[2 + i, 3 + j].
    a = [g * (g * J[:, 2 + i, 1] + J[:, 2 + i, 2]) for i in range(nz)]
    M = [[1.0 - lsum(c0 * q)] + [-lsum(c0 * Qz[j]) for j in range(nz)]]
    for i in range(nz):
        M.append([-a[i]] + [(1.0 if i == j else 0.0) - g * J[:, 2 + i, 3 + j] for j in range(nz)])
    e_dinv = -gc * om2 * dinv
    return Factor(
        g=g,
        c0=c0,
        dinv=dinv,
        e_dinv=e_dinv,
        wv=c0 * dinv,
        we=c0 * e_dinv,
        cr=lsum(c0 * r_theta),
        r_theta=r_theta,
        q=q,
        Qz=Qz,
        gz_theta=tuple(g * J[:, 2 + j, 1] for j in range(nz)),
        Minv=_small_inverse(M),
    )


class StepOut(eqx.Module):
    """One attempted step per lane: the order-p solution `y1`, the error estimate `err`
    (state), `err_u` the error estimate of the controller output u (the linearized u of
    `err`), `u0` = u(t₀, y₀), `u1` ≈ u(t₁, y₁) (linearized: the error scale), and the dense
    output's `k2`, `k3`."""

    y1: Array
    err: Array
    err_u: Array
    u0: Array
    u1: Array
    k2: Array
    k3: Array


def step(tab: RosenbrockTableau, cl, t0, h, y0, t_last=None, plant: Plant | None = None) -> StepOut:
    """One step of `tab` of size h (L,) from (t0, y0) on every lane.

    `plant`: `plant_arrays(cl)`, when the caller has it (the loops compute it once).

    `t_last` (L,) or None: the latest time a stage may be evaluated at (the left limit of a
    step that ends on a breakpoint of a schedule).
    """
    p = plant_arrays(cl) if plant is None else plant
    lin = linearize(cl, p, t0, y0)
    fac = factor(p, lin, tab.gamma * h)
    g = fac.g[:, None]
    inv_h = (1.0 / h)[:, None]
    hc = h[:, None]
    ks: list = []
    fi = lin.f0
    for i in range(tab.stages):
        if i > 0 and not tab.reuses(i):
            y_stage = y0 + _lincomb(tab.a[i], ks)
            t_i = t0 + tab.c[i] * h
            fi = field(cl, p, t_i if t_last is None else jnp.minimum(t_i, t_last), y_stage)
        r = fi
        if tab.d[i] != 0.0:
            r = r + (tab.d[i] * hc) * lin.f_t
        if i > 0 and any(c != 0.0 for c in tab.cc[i]):
            r = r + inv_h * _lincomb(tab.cc[i], ks)
        ks.append(fac.solve(g * r))  # (1/(γh) I − J)⁻¹ r = γh (I − γhJ)⁻¹ r
    dy = _lincomb(tab.m, ks)
    err = _lincomb(tab.e, ks)
    # u's error: the linearized u of the state error, ∂u/∂(θ, θ̇, z) · (c₀·e_η, c₀·e_η̇, e_z).
    n = p.omega_sq.shape[-1]
    c0 = p.c0
    Ju = lin.dinputs[:, 0, :]  # (L, 3 + n_z): ∂u/∂(t, θ, θ̇, z)
    nz = y0.shape[-1] - 2 * n

    def du(v):
        out = Ju[:, 1] * lsum(c0 * v[:, :n]) + Ju[:, 2] * lsum(c0 * v[:, n : 2 * n])
        return out + lsum(Ju[:, 3:] * v[:, 2 * n :]) if nz else out

    return StepOut(
        y1=y0 + dy,
        err=err,
        err_u=du(err),
        u0=lin.u0,
        u1=lin.u0 + du(dy) + Ju[:, 0] * h,
        k2=_lincomb(tab.d2, ks[: len(tab.d2)]),
        k3=_lincomb(tab.d3, ks[: len(tab.d3)]),
    )


def dense(y0, y1, k2, k3, s):
    """The dense output at s ∈ [0, 1] of a step y0 → y1 (tableau.py's formula)."""
    s1 = 1.0 - s
    return s1 * y0 + s * (y1 + s1 * (k2 + s * k3))


def error_norm(out: StepOut, y0, rtol, atol, atol_u, rtol_u):
    """The step's error norm per lane (L,): the larger of the weighted RMS over the states
    (atol + rtol·|y|) and u's weighted error (atol_u + rtol_u·max(|u₀|, |u₁|)). u has a norm
    of its own (a max, not one more RMS component): the accuracy standard is relative to
    max|u| (1e-5·max|u| + 1e-3 V), ten times tighter than rtol at the default 1e-4."""
    scale = atol + rtol * jnp.maximum(jnp.abs(y0), jnp.abs(out.y1))
    e = lax.stop_gradient(out.err / scale)
    eu = lax.stop_gradient(out.err_u / (atol_u + rtol_u * jnp.maximum(jnp.abs(out.u0), jnp.abs(out.u1))))
    return jnp.maximum(jnp.sqrt(lsum(e * e) / y0.shape[-1]), jnp.abs(eu))


def propose(en, h, accept, *, order, safety, fac_min, fac_max, h_max):
    """The next step size from the error norm (elementary controller, exponent 1/order, the
    limits of rodas.f): ×[fac_min, fac_max] after an acceptance, ×[fac_min, 1] after a
    rejection, a non-finite norm shrinks by fac_min."""
    ok = jnp.isfinite(en)
    en_safe = jnp.where(ok, jnp.maximum(en, 1e-10), 1.0)
    fac = jnp.where(ok, safety * en_safe ** (-1.0 / order), fac_min)
    fac = jnp.clip(fac, fac_min, jnp.where(accept, fac_max, 1.0))
    return lax.stop_gradient(jnp.minimum(h * fac, h_max))


def take(tree, idx):
    """The lanes `idx` of a batched pytree (array leaves gathered, others kept)."""
    return jax.tree.map(lambda a: a[idx] if eqx.is_array(a) else a, tree)


def where_lanes(mask, new, old):
    """Per lane, `new` where mask else `old` (mask (L,), leaves with a leading lane axis)."""

    def sel(a, b):
        m = mask.reshape(mask.shape + (1,) * (a.ndim - 1))
        return jnp.where(m, a, b)

    return jax.tree.map(sel, new, old)

