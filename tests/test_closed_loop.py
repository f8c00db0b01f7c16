"""Closed loop against an independent scipy solve, the Lyapunov function of eq (36),
gradients against finite differences, and vmap against a loop."""

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxfin
from . import reference as ref
from .helpers import tree_allclose
from jaxfin._metrics import compute_metrics


def _ctrl_dict(sc):
    c = sc.controller
    return dict(
        mu=float(c.mu), Gamma=np.asarray(c.Gamma), Gamma_p=np.asarray(c.Gamma_p), nu0=np.asarray(c.nu0),
        deadzone=float(c.deadzone), theta_cmd_deg=math.degrees(float(c.theta_cmd)),
        A_m=float(c.ref.A_m), B_m=float(c.ref.B_m), C_m=float(c.ref.C_m), reference=c.reference,
    )


def _reference_solve(sc, T, n_save, *, physical=False, **kw):
    """Independent scipy Radau solve. Modal coordinates by default (rtol 1e-10 is practical
    there); physical coordinates (q, q̇) are ill-conditioned (M⁻¹K_m ~ 1e10), so the reference
    uses rtol ≈ 1e-7 for them (see tests/reference.py)."""
    t = np.linspace(0, T, n_save)
    f = ref.closed_loop_physical if physical else ref.closed_loop_modal_numpy
    return f(ref.params(n_elements=sc.beam.n_elements), float(sc.aero.m_a0), float(sc.aero.p_a), _ctrl_dict(sc), t, **kw)


@pytest.mark.parametrize("alpha", [-10.0, 10.0])
def test_default_solve_meets_accuracy_standard_vs_scipy_radau(alpha):
    """θ within 1e-4° and u within 1e-5·max|u| + 1e-3 V of a tight independent solve (issue 2)."""
    T, n_save = 10.0, 201
    sc = jaxfin.Scenario.paper(alpha, T=T, n_save=n_save)
    sol = jaxfin.simulate(sc)
    assert bool(sol.ok)
    r = _reference_solve(sc, T, n_save, rtol=1e-10, atol=1e-12)
    assert r["success"]
    err_theta_deg = np.max(np.abs(np.rad2deg(np.asarray(sol.theta) - r["theta"])))
    err_u = np.max(np.abs(np.asarray(sol.u) - r["u"]))
    assert err_theta_deg < 1e-4, err_theta_deg
    assert err_u < 1e-5 * np.max(np.abs(r["u"])) + 1e-3, err_u
    np.testing.assert_allclose(sol.nu, r["nu"], rtol=1e-5, atol=1e-3)
    # x_m between solver steps comes from the dense output (interpolation), hence 1e-5.
    np.testing.assert_allclose(sol.x_m, r["x_m"], rtol=1e-5, atol=1e-10)
    # docs/model.md §7: ≈ 9.31° at 6 s, ≈ 9.89° at 10 s, ≈ 1.18 kV at 10 s.
    m = compute_metrics(sol)
    assert float(m.theta_6s_deg) == pytest.approx(9.31, abs=0.01)
    assert float(m.theta_final_deg) == pytest.approx(9.89, abs=0.01)
    assert float(m.final_voltage) == pytest.approx(1180, rel=0.01)


@pytest.mark.parametrize(
    "change",
    [
        dict(reference="angle"),
        dict(Gamma_p=1e3, deadzone=1e-3),
        dict(Gamma=np.diag([1e6, 3e6, 2e6]), nu0=(-5.0, 1.0, 2.0)),
    ],
    ids=["angle", "gamma_p+deadzone", "matrix-gamma"],
)
def test_controller_variants_vs_scipy(change):
    T, n_save = 2.0, 101
    base = jaxfin.Scenario.paper(10.0, T=T, n_save=n_save)  # default solver and tolerances
    sc = eqx.tree_at(lambda s: s.controller, base, jaxfin.CGTController(**change, theta_cmd=base.controller.theta_cmd))
    sol = jaxfin.simulate(sc)
    assert bool(sol.ok)
    r = _reference_solve(sc, T, n_save, rtol=1e-10, atol=1e-12)
    # The accuracy standard: θ within 1e-4°, u within 1e-5·max|u| + 1e-3 V.
    np.testing.assert_allclose(np.rad2deg(sol.theta), np.rad2deg(r["theta"]), rtol=0, atol=1e-4)
    np.testing.assert_allclose(sol.u, r["u"], rtol=0, atol=1e-5 * np.max(np.abs(r["u"])) + 1e-3)
    np.testing.assert_allclose(sol.y_m, r["y_m"], rtol=1e-5, atol=1e-9)


def test_modal_response_equals_full_fem_response():
    """η mapped back through q = Vη reproduces the physical-coordinate FE solution."""
    T, n_save = 1.0, 51
    sc = jaxfin.Scenario.paper(-10.0, T=T, n_save=n_save, rtol=1e-9, atol=1e-12, solver=jaxfin.DiffraxSolver())
    sol = jaxfin.simulate(sc)
    r = _reference_solve(sc, T, n_save, physical=True, rtol=1e-7, atol=1e-10)
    q = np.asarray(sol.eta) @ np.asarray(sc.modal().V).T
    scale = np.max(np.abs(r["q"]), axis=0)
    assert np.max(np.abs(q - r["q"]) / scale) < 1e-5


def _lyapunov_trajectory(sc, sol):
    """V = x̃ᵀPx̃ + ν̃ᵀΓ⁻¹ν̃ of eq (36) (Γ as the gain, docs/model.md §6), with P from the
    mode-wise KYP solution and x* = S₁₁x_m + S₁₂u_m from the CGT equations (31)."""
    m = sc.modal()
    om, ze, b, c = (np.asarray(v) for v in (m.omega, m.zeta, m.b1, m.c0))
    mu = float(sc.controller.mu)
    N = om.size
    A = np.block([[np.zeros((N, N)), np.eye(N)], [-np.diag(om**2), -np.diag(2 * ze * om)]])
    B = np.r_[np.zeros(N), b]
    C = np.r_[mu * c, c]
    # P: per mode [[p11, p12], [p12, p22]] with PB = Cᵀ: p12 = μc/b, p22 = c/b, and p11
    # chosen to cancel the cross term, giving AᵀP + PA = −Q with Q > 0 iff μ < 2ζω.
    P = np.zeros((2 * N, 2 * N))
    for i in range(N):
        p12, p22 = mu * c[i] / b[i], c[i] / b[i]
        p11 = 2 * ze[i] * om[i] * p12 + om[i] ** 2 * p22
        P[i, i], P[i, N + i], P[N + i, i], P[N + i, N + i] = p11, p12, p12, p22
    np.testing.assert_allclose(P @ B, C, rtol=1e-12)
    assert np.all(np.linalg.eigvalsh(A.T @ P + P @ A) < 1e-9)
    # CGT (eq 31) for a constant u_m: unknowns S11, S12 (2N each), S21, S22 (scalars).
    A_m, B_m, C_m = (float(v) for v in (sc.controller.ref.A_m, sc.controller.ref.B_m, sc.controller.ref.C_m))
    n = 2 * N
    Mx = np.zeros((2 * n + 2, 2 * n + 2))
    rhs = np.zeros(2 * n + 2)
    # S11·A_m = A S11 + B S21 ; S11·B_m = A S12 + B S22 ; C S11 = C_m ; C S12 = 0
    Mx[:n, :n] = A - A_m * np.eye(n)
    Mx[:n, 2 * n] = B
    Mx[n : 2 * n, :n] = -B_m * np.eye(n)
    Mx[n : 2 * n, n : 2 * n] = A
    Mx[n : 2 * n, 2 * n + 1] = B
    Mx[2 * n, :n] = C
    rhs[2 * n] = C_m
    Mx[2 * n + 1, n : 2 * n] = C
    S = np.linalg.solve(Mx, rhs)
    S11, S12, S21, S22 = S[:n], S[n : 2 * n], S[2 * n], S[2 * n + 1]
    u_m = mu * float(sc.controller.theta_cmd)
    K_e = 0.0  # any K_e* ≥ 0 works: {A − BK_eC, B, C} stays SPR with the same P (eq 28)
    nu_star = np.array([K_e, S21, S22])
    x = np.c_[np.asarray(sol.eta), np.asarray(sol.eta_dot)]
    x_star = np.asarray(sol.x_m)[:, None] * S11 + u_m * S12
    xt = x_star - x
    nut = nu_star - np.asarray(sol.nu)
    Ginv = np.linalg.inv(np.asarray(sc.controller.Gamma))
    return np.einsum("ti,ij,tj->t", xt, P, xt) + np.einsum("ti,ij,tj->t", nut, Ginv, nut)


def test_lyapunov_function_is_non_increasing_without_disturbance():
    sc = jaxfin.Scenario.paper(-10.0, T=3.0, n_save=601, rtol=1e-10, atol=1e-13, solver=jaxfin.DiffraxSolver())
    sc = eqx.tree_at(lambda s: s.aero.m_a0, sc, jnp.asarray(0.0))  # d = 0 (the design assumption)
    sol = jaxfin.simulate(sc)
    V = _lyapunov_trajectory(sc, sol)
    assert V[0] > 0
    dV = np.diff(V)
    assert np.all(dV <= 1e-9 * V[0]), dV.max() / V[0]
    assert V[-1] < 0.5 * V[0]  # and it actually decreases


def _loss(mu, E_b, T=0.5):
    # Kvaerno5 through diffrax's checkpointed adjoint; the structured solver's own gradient
    # check is in test_solver.py.
    sc = jaxfin.Scenario.paper(-10.0, T=T, n_save=51, rtol=1e-10, atol=1e-12, solver=jaxfin.DiffraxSolver())
    sc = eqx.tree_at(lambda s: (s.controller.mu, s.beam.E_b), sc, (mu, E_b))
    return compute_metrics(jaxfin.simulate(sc)).ise_theta


def test_gradient_of_metric_matches_finite_differences():
    mu, E_b = jnp.asarray(0.5), jnp.asarray(70e9)
    g_mu, g_E = jax.grad(_loss, argnums=(0, 1))(mu, E_b)
    f = jax.jit(_loss)
    fd_mu = (f(mu + 1e-4, E_b) - f(mu - 1e-4, E_b)) / 2e-4
    fd_E = (f(mu, E_b * (1 + 1e-4)) - f(mu, E_b * (1 - 1e-4))) / (2e-4 * E_b)
    assert float(g_mu) == pytest.approx(float(fd_mu), rel=1e-4)
    assert float(g_E) == pytest.approx(float(fd_E), rel=1e-4)
    assert float(g_mu) != 0 and float(g_E) != 0


def test_vmap_equals_python_loop():
    base = jaxfin.Scenario.paper(-10.0, T=1.0, n_save=51)
    params = [(0.004, 60e9), (0.005, 70e9), (0.008, 75e9)]
    build = lambda z, e: eqx.tree_at(lambda s: (s.beam.zeta, s.beam.E_b), base, (z, e))
    looped = [jaxfin.simulate(build(jnp.asarray(z), jnp.asarray(e))) for z, e in params]
    zs, es = (jnp.asarray(v) for v in zip(*params))
    batched = jax.jit(jax.vmap(lambda z, e: jaxfin.simulate(build(z, e))))(zs, es)
    for i, sol in enumerate(looped):
        one = jax.tree.map(lambda x: x[i], batched)
        assert tree_allclose((one.theta, one.u, one.nu, one.eta), (sol.theta, sol.u, sol.nu, sol.eta), rtol=1e-7, atol=1e-10)


def test_step_budget_exhaustion_is_a_result_code_not_an_exception():
    sol = jaxfin.simulate(jaxfin.Scenario.paper(-10.0, T=1.0, n_save=11, max_steps=5))
    assert not bool(sol.ok)
