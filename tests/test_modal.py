"""Modal model and SPR certificate vs the independent reference and the frequency domain."""

import warnings

import jax
import numpy as np
import pytest

import jaxfin
from . import reference as ref


@pytest.mark.parametrize("alpha", [-10.0, 10.0])
def test_modal_model_matches_reference(alpha):
    sc = jaxfin.Scenario.paper(alpha_deg=alpha)
    m = sc.modal()
    m_a0, p_a = ref.aero_default(alpha)
    assert float(sc.aero.m_a0) == pytest.approx(m_a0, rel=1e-13)
    assert float(sc.aero.p_a) == pytest.approx(p_a, rel=1e-13)
    r = ref.modal(ref.params(), m_a0, p_a)
    np.testing.assert_allclose(m.omega, r["omega"], rtol=1e-10)
    # Eigenvector signs are arbitrary; products of a mode's own coefficients are not.
    np.testing.assert_allclose(m.c0 * m.b1, r["c0"] * r["b1"], rtol=1e-8)
    np.testing.assert_allclose(m.c0 * m.d, r["c0"] * r["d"], rtol=1e-8, atol=1e-30)
    # Mass normalization Vᵀ M V = I.
    M = np.asarray(sc.beam.assemble().M)
    np.testing.assert_allclose(np.asarray(m.V).T @ M @ np.asarray(m.V), np.eye(10), atol=1e-10)


def test_frequencies_and_mu_star_of_model_md():
    m = jaxfin.Scenario.paper(-10.0).modal()
    np.testing.assert_allclose(m.omega[:4], [50.2, 444.6, 1370, 2838], rtol=1e-3)
    assert float(m.omega[-1]) == pytest.approx(3.2e4, rel=0.02)
    for alpha, margin in [(-10.0, 0.002), (10.0, 0.021)]:
        cert = jaxfin.Scenario.paper(alpha).spr()
        assert bool(cert.ok)
        assert float(cert.mu_star) == pytest.approx(0.5 + margin, abs=1e-3)
        assert float(cert.margin) == pytest.approx(margin, abs=1e-3)
        assert np.all(np.asarray(cert.c0b1) > 0)


def _transfer_physical(alpha, mu, w):
    """G(jω) = (jω + μ)·e*ᵀ/L·(−ω²M + jωC + K_m)⁻¹B0 from the FE matrices (no modal sum)."""
    m_a0, p_a = ref.aero_default(alpha)
    r = ref.modal(ref.params(), m_a0, p_a)
    M, Km, B0, V = r["M"], r["K_m"], r["B0"], r["V"]
    C = M @ V @ np.diag(2 * r["zeta"] * r["omega"]) @ V.T @ M
    e = np.zeros(10)
    e[-2] = 1.0 / 0.14
    return np.array([(1j * x + mu) * e @ np.linalg.solve(-(x**2) * M + 1j * x * C + Km, B0) for x in w])


@pytest.mark.parametrize("alpha", [-10.0, 10.0])
def test_spr_certificate_agrees_with_frequency_domain(alpha):
    w = np.logspace(-2, 5.5, 3000)
    cert = jaxfin.Scenario.paper(alpha).spr()
    assert bool(cert.ok)
    G = _transfer_physical(alpha, 0.5, w)
    assert np.all(G.real > 0), "certificate says SPR, but Re G(jω) ≤ 0 somewhere"
    # Past μ* the first mode's term loses positive realness (Re H₁ < 0 at high ω), so the
    # mode-wise certificate must fail there.
    mu_bad = float(cert.mu_star) * 1.5
    m = jaxfin.Scenario.paper(alpha).modal()
    k, z, om = float(m.c0[0] * m.b1[0]), float(m.zeta[0]), float(m.omega[0])
    H1 = k * (1j * w + mu_bad) / (-(w**2) + 2j * z * om * w + om**2)
    assert np.any(H1.real < 0)
    bad = jaxfin.spr_certificate(m, mu_bad)
    assert not bool(bad.ok) and float(bad.margin) < 0


def test_spr_violation_warns_with_numbers_not_raises():
    m = jaxfin.Scenario.paper(-10.0).modal()
    cert = jaxfin.spr_certificate(m, 0.6)
    from jaxfin._modal import warn_if_unsafe

    with pytest.warns(jaxfin.JaxfinWarning, match=r"mu = 0\.6 >= mu\* = .*0\.5017"):
        warn_if_unsafe(cert)


def test_unstable_plant_is_flagged():
    # A large positive p_a (destabilizing aerodynamic stiffness) makes ω₁² ≤ 0.
    sc = jaxfin.Scenario.paper(-10.0)
    fe = sc.beam.assemble()
    K_tip = float(np.linalg.inv(np.asarray(fe.K))[-2, -2]) ** -1  # tip stiffness [N/m]
    m = jaxfin.modal_model(fe, jaxfin.AeroPoint(m_a0=0.0, p_a=2.0 * K_tip * 0.14**2), 0.005)
    assert float(m.omega_sq[0]) < 0
    cert = jaxfin.spr_certificate(m, 0.5)
    assert not bool(cert.stable) and not bool(cert.ok)
    from jaxfin._modal import warn_if_unsafe

    with pytest.warns(jaxfin.JaxfinWarning, match="unstable"):
        warn_if_unsafe(cert)


def test_modal_model_gradient_matches_finite_differences():
    def mu_star(h_p):
        b = jaxfin.Beam(h_p=h_p)
        return jaxfin.spr_certificate(jaxfin.modal_model(b.assemble(), jaxfin.AeroPoint(-0.005, 0.0263), b.zeta), 0.5).mu_star

    x, h = 0.127e-3, 1e-8
    fd = (mu_star(x + h) - mu_star(x - h)) / (2 * h)
    assert float(jax.grad(mu_star)(x)) == pytest.approx(float(fd), rel=1e-6)
