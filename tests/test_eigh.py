"""The guarded symmetric eigensolver `jaxfin._modal.eigh` (docs/codesign.md "Derivatives"):
where eigenvalues are distinct its derivative is jax's own (`jnp.linalg.eigh`) and matches
central differences; at a repeated eigenvalue it is finite where jax's is NaN, and the
quantities that are smooth through a crossing (a cluster's spectral projector and eigenvalue
sum, a transfer function) have the right derivative. The crossing goes through the real
`modal_model` code path with an FE model whose modes cross at t* = 1.

Everything here is eager on matrices of size ≤ 6 (no compilation of a closed loop).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxfin._modal as modal_mod
from jaxfin._aero import AeroPoint
from jaxfin._beam import FEModel
from jaxfin._modal import DEGENERATE_RTOL, eigh, modal_model, spr_certificate


def _jax_eigh(A):
    lam, U = jnp.linalg.eigh(A)
    return lam, U


def _jvp(e):
    return jax.jit(lambda A, dA: jax.jvp(e, (A,), (dA,)))


def _sym(rng, n):
    X = rng.normal(size=(n, n))
    return X + X.T


def _fix_signs(U):
    """Each column with its largest-magnitude entry positive (eigenvectors' sign is arbitrary)."""
    k = np.argmax(np.abs(U), axis=0)
    return U * np.sign(U[k, np.arange(U.shape[1])])


def _central(f, x, dx, h):
    return (np.asarray(f(x + h * dx)) - np.asarray(f(x - h * dx))) / (2 * h)


@pytest.mark.parametrize("gap", [None, 1e-6])
def test_eigh_is_jax_rule_and_matches_central_differences_when_distinct(gap):
    """Random symmetric A (gap=None), and one with a relative gap of 1e-6 (well above
    DEGENERATE_RTOL): forward mode equals jax's rule to rounding, and central differences;
    reverse mode (the transposed rule) equals jax's gradient."""
    rng = np.random.default_rng(1)
    A = _sym(rng, 5)
    if gap is not None:
        Q, _ = np.linalg.qr(rng.normal(size=(5, 5)))
        A = Q @ np.diag([1.0, 1.0 + gap, 2.0, -1.5, 3.0]) @ Q.T
        A = 0.5 * (A + A.T)
    dA = rng.normal(size=(5, 5))  # not symmetric: both rules use its symmetric part
    A, dA = jnp.asarray(A), jnp.asarray(dA)
    (lam, U), (dlam, dU) = _jvp(eigh)(A, dA)
    (lam_j, U_j), (dlam_j, dU_j) = _jvp(_jax_eigh)(A, dA)
    np.testing.assert_array_equal(np.asarray(lam), np.asarray(lam_j))
    np.testing.assert_array_equal(np.asarray(U), np.asarray(U_j))
    scale_U = float(jnp.max(jnp.abs(dU_j)))
    np.testing.assert_allclose(np.asarray(dlam), np.asarray(dlam_j), rtol=1e-13, atol=1e-14)
    np.testing.assert_allclose(np.asarray(dU), np.asarray(dU_j), rtol=0, atol=1e-13 * scale_U)
    # Central differences (h small against the smallest gap; signs fixed as U's).
    h = 1e-5 if gap is None else 1e-10
    sym_dA = 0.5 * (dA + dA.T)
    fd_lam = _central(lambda X: np.linalg.eigh(np.asarray(X))[0], A, sym_dA, h)
    s = np.sign(np.asarray(U)[np.argmax(np.abs(np.asarray(U)), axis=0), np.arange(5)])
    fd_U = _central(lambda X: _fix_signs(np.linalg.eigh(np.asarray(X))[1]), A, sym_dA, h)
    # (rounding: ~ε‖A‖/h = 1e-6 on λ at h = 1e-10; U's tangents are ~1/gap = 1e6 there.)
    np.testing.assert_allclose(np.asarray(dlam), fd_lam, rtol=1e-6, atol=1e-8 if gap is None else 1e-5)
    np.testing.assert_allclose(np.asarray(dU) * s, fd_U, rtol=0, atol=1e-5 * scale_U)
    # Reverse mode: the gradient of a scalar of (λ, U).
    w, C = jnp.asarray(rng.normal(size=5)), jnp.asarray(rng.normal(size=(5, 5)))
    scalar = lambda e: lambda X: w @ e(X)[0] + jnp.sum(C * e(X)[1] ** 2)
    g, g_j = jax.jit(jax.grad(scalar(eigh)))(A), jax.jit(jax.grad(scalar(_jax_eigh)))(A)
    np.testing.assert_allclose(np.asarray(g), np.asarray(g_j), rtol=1e-12, atol=1e-12 * float(jnp.max(jnp.abs(g_j))))


def test_eigh_at_a_repeated_eigenvalue_is_finite_and_right_on_smooth_quantities():
    """A = blockdiag(diag(1, 1), B) has the double eigenvalue 1 (exactly), and a generic
    (non-symmetric) tangent dA couples the double pair to each other and to B. jax's rule
    gives NaN; ours is finite, and the quantities that are smooth through the double
    eigenvalue — the pair's spectral projector Π = u_1u_1ᵀ + u_2u_2ᵀ and λ_1 + λ_2 — get
    central differences' derivative; each eigenvalue's derivative is one of the pair's
    one-sided derivatives' convex hull (the eigenvalues of the pair's block of Uᵀ dA U)."""
    rng = np.random.default_rng(2)
    B = _sym(rng, 3) + 8.0 * np.eye(3)  # eigenvalues well above 1
    A = np.zeros((5, 5))
    A[0, 0] = A[1, 1] = 1.0
    A[2:, 2:] = B
    A, dA = jnp.asarray(A), jnp.asarray(rng.normal(size=(5, 5)))
    (lam, U), (dlam, dU) = _jvp(eigh)(A, dA)
    assert float(lam[0]) == float(lam[1]) == 1.0
    _, (dlam_j, dU_j) = _jvp(_jax_eigh)(A, dA)
    assert not np.all(np.isfinite(np.asarray(dU_j)))  # the behaviour this guards against
    assert np.all(np.isfinite(np.asarray(dU))) and np.all(np.isfinite(np.asarray(dlam)))
    np.testing.assert_allclose(np.asarray(dlam[2:]), np.asarray(dlam_j[2:]), rtol=1e-13)

    def projector(X):
        V = np.linalg.eigh(np.asarray(X))[1][:, :2]
        return V @ V.T

    sym_dA = 0.5 * (dA + dA.T)
    dPi = dU[:, :2] @ U[:, :2].T + U[:, :2] @ dU[:, :2].T
    np.testing.assert_allclose(np.asarray(dPi), _central(projector, A, sym_dA, 1e-6), rtol=0, atol=1e-8)
    fd_sum = _central(lambda X: np.sum(np.linalg.eigh(np.asarray(X))[0][:2]), A, sym_dA, 1e-6)
    np.testing.assert_allclose(float(dlam[0] + dlam[1]), fd_sum, rtol=1e-8)
    P = np.asarray(U[:, :2].T @ sym_dA @ U[:, :2])
    lo, hi = np.linalg.eigvalsh(P)  # the one-sided derivatives of λ_1, λ_2
    assert lo - 1e-12 <= float(dlam[0]) <= hi + 1e-12 and lo - 1e-12 <= float(dlam[1]) <= hi + 1e-12
    # Inside a relative gap of DEGENERATE_RTOL / 10 the pair is one cluster too.
    A2 = A.at[1, 1].set(1.0 + 0.1 * DEGENERATE_RTOL)
    _, (_, dU2) = _jvp(eigh)(A2, dA)
    assert np.all(np.isfinite(np.asarray(dU2))) and float(jnp.max(jnp.abs(dU2))) < 1e3


# -- modes that cross, through modal_model -------------------------------------------------
# Four DOFs, unit masses on the crossing pair: DOF 2 (the tip w_{n+1}, observed by θ, with
# stiffness K22 = k·t) and DOF 3 (k), uncoupled, cross at t* = 1 (ω² = k exactly); DOFs 0, 1
# are a coupled pair above them whose stiffness also moves with t. p_a = 0, so that K_m = K.
K_CROSS = 4.0e4
L_CROSS = 0.14
ZETA = 0.005
S = 10.0  # 1/s: the real frequency of the transfer function G(s) = θ(s)/u(s)
AERO = AeroPoint(m_a0=-0.005, p_a=0.0)
B0 = jnp.asarray([0.3, -0.2, 0.5, 0.7])


def _fe(t):
    K = jnp.zeros((4, 4))
    K = K.at[0, 0].set(9.0e4 * (1.0 + 0.2 * t)).at[0, 1].set(2.0e4).at[1, 0].set(2.0e4).at[1, 1].set(7.0e4)
    K = K.at[2, 2].set(K_CROSS * t).at[3, 3].set(K_CROSS)
    return FEModel(M=jnp.diag(jnp.asarray([1.5, 0.8, 1.0, 1.0])), K=K, B0=B0, L=jnp.asarray(L_CROSS))


def _quantities(t):
    m = modal_model(_fe(t), AERO, ZETA)
    G = jnp.sum(m.c0 * m.b1 / (S**2 + 2.0 * m.zeta * m.omega * S + m.omega_sq))  # eq 19's θ/u at s = S
    return {"omega_sq": m.omega_sq, "mu_star": spr_certificate(m, 0.1).mu_star, "G": G, "c0b1": jnp.sum(m.c0 * m.b1),
            "b1": m.b1, "c0": m.c0, "V": m.V}


def _G_analytic(t):
    """Only the tip DOF is observed: G(s) = (B0_tip/L)/(s² + 2ζ√(kt)s + kt)."""
    a = K_CROSS * t
    return (float(B0[2]) / L_CROSS) / (S**2 + 2.0 * ZETA * np.sqrt(a) * S + a)


def test_crossing_modes_through_modal_model_have_finite_right_derivatives(monkeypatch):
    t_star, h = 1.0, 1e-6
    values, tangents = jax.jit(_quantities), jax.jit(lambda t: jax.jvp(_quantities, (t,), (jnp.ones_like(t),)))
    q = lambda t: {k: np.asarray(v) for k, v in values(jnp.asarray(t)).items()}
    val, tan = tangents(jnp.asarray(t_star))
    assert float(val["omega_sq"][0]) == float(val["omega_sq"][1]) == K_CROSS  # an exact crossing
    for k, v in tan.items():
        assert np.all(np.isfinite(np.asarray(v))), k
    qp, qm = q(t_star + h), q(t_star - h)
    central = {k: (qp[k] - qm[k]) / (2 * h) for k in qp}
    # Smooth through the crossing: G(S) (analytic and central differences), Σ c0_i b1_i, ω_1² + ω_2².
    dG = (_G_analytic(t_star + 1e-7) - _G_analytic(t_star - 1e-7)) / 2e-7
    np.testing.assert_allclose(float(tan["G"]), dG, rtol=1e-7)
    np.testing.assert_allclose(float(tan["G"]), central["G"], rtol=1e-7)
    np.testing.assert_allclose(float(val["G"]), _G_analytic(t_star), rtol=1e-13)
    assert abs(float(tan["c0b1"])) < 1e-12
    np.testing.assert_allclose(float(tan["omega_sq"][0] + tan["omega_sq"][1]), K_CROSS, rtol=1e-12)
    # Each crossing ω² is a kink: its derivative is one of the one-sided ones ({0, k}).
    left = (q(t_star)["omega_sq"] - qm["omega_sq"]) / h
    right = (qp["omega_sq"] - q(t_star)["omega_sq"]) / h
    np.testing.assert_allclose(sorted(np.asarray(tan["omega_sq"][:2])), sorted([0.0, K_CROSS]), atol=1e-9)
    np.testing.assert_allclose(sorted(left[:2]), sorted(right[:2]), atol=1e-3 * K_CROSS)  # {k, 0} both sides
    # The other modes (distinct) are smooth: ω², b1, V, c0 against central differences.
    np.testing.assert_allclose(np.asarray(tan["omega_sq"][2:]), central["omega_sq"][2:], rtol=1e-7)
    for k in ("b1", "c0"):
        np.testing.assert_allclose(np.asarray(tan[k][2:]), central[k][2:], rtol=1e-6, atol=1e-9, err_msg=k)
    np.testing.assert_allclose(np.asarray(tan["V"][:, 2:]), central["V"][:, 2:], rtol=1e-6, atol=1e-9)
    # μ* = min 2ζω_i (eq 28) has a kink at t*: left slope ζ√k, right 0; the tie's derivative
    # (JAX: the mean of the tied modes') lies between.
    mu_left = (q(t_star)["mu_star"] - qm["mu_star"]) / h
    mu_right = (qp["mu_star"] - q(t_star)["mu_star"]) / h
    np.testing.assert_allclose([mu_left, mu_right], [ZETA * np.sqrt(K_CROSS), 0.0], atol=1e-6)
    assert mu_right - 1e-9 <= float(tan["mu_star"]) <= mu_left + 1e-9
    # Reverse mode through the crossing: the same derivative of G.
    grad_G = jax.jit(jax.grad(lambda t: _quantities(t)["G"]))
    np.testing.assert_allclose(float(grad_G(jnp.asarray(t_star))), float(tan["G"]), rtol=1e-12)
    # Near the crossing (relative gap 1e-3): every quantity smooth, against central
    # differences and equal to jax's own rule.
    t_near = 1.0 - 1e-3
    _, tan_n = tangents(jnp.asarray(t_near))
    qp, qm = q(t_near + 1e-7), q(t_near - 1e-7)
    for k in ("omega_sq", "b1", "c0", "G", "mu_star"):
        np.testing.assert_allclose(np.asarray(tan_n[k]), (qp[k] - qm[k]) / 2e-7, rtol=1e-5, atol=1e-7, err_msg=k)
    # jax's own rule (the old modal_model): the same numbers near the crossing, NaN at it.
    monkeypatch.setattr(modal_mod, "eigh", _jax_eigh)
    old = jax.jit(lambda t: jax.jvp(_quantities, (t,), (jnp.ones_like(t),)))  # traced with jax's rule
    _, tan_j = old(jnp.asarray(t_near))
    for k in tan_n:
        np.testing.assert_allclose(np.asarray(tan_n[k]), np.asarray(tan_j[k]), rtol=1e-12, atol=1e-15, err_msg=k)
    _, tan_old = old(jnp.asarray(t_star))
    assert not np.isfinite(float(tan_old["G"]))
