"""Property tests (hypothesis) over the valid parameter box.

- For every stable plant the solve succeeds and every scalar metric is finite.
- The SPR certificate agrees with an independent frequency-domain check: scipy's generalized
  eigenproblem of the FE matrices gives μ* and the stability verdict, and when the certificate
  says ok, Re G(jω) > 0 on a dense grid for y = θ̇ + μθ (G from the modal sum of scipy's
  modes, itself checked against the direct solve of (s²M + sD + K_m) q = B0 u).

`n_elements = 2` and a short horizon keep each example to a fraction of a second; the
examples are derandomized so that CI is reproducible.
"""

import math

import numpy as np
import pytest
import scipy.linalg
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

import jaxfin
from jaxfin._metrics import NOT_REACHED_NAN, SCALAR_METRICS, compute_metrics

SETTINGS = settings(max_examples=12, deadline=None, derandomize=True, database=None,
                    suppress_health_check=[HealthCheck.too_slow])

# The physical box: around the paper's values (docs/model.md §1, §3), wide enough to move μ*, the
# mode shapes and (through p_a) the stability margin of the first mode.
BOX = dict(
    E_b=st.floats(40e9, 120e9),
    zeta=st.floats(0.002, 0.05),
    h_p=st.floats(0.05e-3, 0.3e-3),
    J_f=st.floats(0.5e-4, 5e-4),
    p_a=st.floats(-0.05, 0.3),
    m_a0=st.floats(-0.01, 0.01),
)


def _scenario(E_b, zeta, h_p, J_f, p_a, m_a0, mu=0.3, n=2):
    return jaxfin.Scenario(
        beam=jaxfin.Beam(E_b=E_b, zeta=zeta, h_p=h_p, J_f=J_f, n_elements=n),
        aero=jaxfin.AeroPoint(m_a0=m_a0, p_a=p_a),
        controller=jaxfin.CGTController(mu=mu),
        options=jaxfin.SimulationOptions(T=0.5, n_save=21),
    )


@settings(SETTINGS, max_examples=8)
@given(**BOX, mu=st.floats(0.05, 0.6))
def test_metrics_finite_for_every_stable_plant(E_b, zeta, h_p, J_f, p_a, m_a0, mu):
    sc = _scenario(E_b, zeta, h_p, J_f, p_a, m_a0, mu=mu)
    assume(bool(sc.spr().stable))
    sol = jaxfin.simulate(sc)
    assert bool(sol.ok), sol.result
    m = compute_metrics(sol)
    # Every metric is finite, except the times of events not reached within T, which are NaN
    # exactly when they are not reached (checked here against the rule, on the saved θ).
    bad = {k: float(getattr(m, k)) for k in SCALAR_METRICS if k not in NOT_REACHED_NAN and not math.isfinite(float(getattr(m, k)))}
    assert not bad, bad
    th, cmd = np.asarray(sol.theta), float(sol.theta_cmd)
    settled = abs(th[-1] - cmd) <= 0.02 * abs(cmd)
    assert bool(m.settled) == settled and math.isfinite(float(m.settling_time)) == settled
    reached_90 = np.any(np.sign(cmd) * th / abs(cmd) >= 0.9)
    assert math.isfinite(float(m.rise_time)) == bool(reached_90)
    assert np.all(np.isfinite(np.asarray(sol.theta))) and np.all(np.isfinite(np.asarray(sol.u)))


def _independent(sc, mu):
    """μ*, stability and G(jω) from the FE matrices, without jaxfin's modal code."""
    fe = sc.beam.assemble()
    M, K, B0, L = (np.asarray(a, dtype=float) for a in (fe.M, fe.K, fe.B0, fe.L))
    tip = M.shape[0] - 2
    e = np.zeros(M.shape[0])
    e[tip] = 1.0
    K_m = K - float(sc.aero.p_a) / L**2 * np.outer(e, e)  # eq (16)
    lam, Phi = scipy.linalg.eigh(K_m, M)  # Φᵀ M Φ = I
    zeta = np.broadcast_to(np.asarray(sc.beam.zeta, dtype=float), lam.shape)
    stable = bool(np.all(lam > 0))
    w = np.sqrt(np.clip(lam, 0.0, None))
    mu_star = float(np.min(2 * zeta * w))
    c0b1 = (Phi[tip] / L) * (Phi.T @ B0)
    D = M @ Phi @ np.diag(2 * zeta * w) @ Phi.T @ M  # modal damping in physical coordinates

    def G_direct(om):
        s = 1j * om
        q = np.linalg.solve(s**2 * M + s * D + K_m, B0.astype(complex))
        return (s + mu) * q[tip] / L

    def G_modal(om):
        s = 1j * np.asarray(om)[:, None]
        return ((s + mu) * c0b1 / (s**2 + 2 * zeta * w * s + lam)).sum(axis=1)

    return dict(stable=stable, mu_star=mu_star, c0b1=c0b1, w=w, G_direct=G_direct, G_modal=G_modal)


@SETTINGS
@given(**BOX, frac=st.floats(0.05, 1.6))
def test_spr_certificate_agrees_with_frequency_domain(E_b, zeta, h_p, J_f, p_a, m_a0, frac):
    sc0 = _scenario(E_b, zeta, h_p, J_f, p_a, m_a0)
    ind0 = _independent(sc0, 0.0)
    assume(ind0["mu_star"] > 0 and abs(frac - 1.0) > 1e-3)
    mu = frac * ind0["mu_star"]
    sc = _scenario(E_b, zeta, h_p, J_f, p_a, m_a0, mu=mu)
    cert = sc.spr()
    ind = _independent(sc, mu)
    assert bool(cert.stable) == ind["stable"]
    assert float(cert.mu_star) == pytest.approx(ind["mu_star"], rel=1e-7)
    np.testing.assert_allclose(np.asarray(cert.c0b1), ind["c0b1"], rtol=1e-6, atol=1e-12 * np.abs(ind["c0b1"]).max())
    expect_ok = ind["stable"] and bool(np.all(ind["c0b1"] > 0)) and frac < 1.0
    assert bool(cert.ok) == expect_ok
    w = ind["w"][ind["w"] > 0]
    grid = np.unique(np.concatenate([np.logspace(np.log10(w.min()) - 3, np.log10(w.max()) + 2, 4000), w,
                                     np.sqrt(w[1:] * w[:-1])]))
    G = ind["G_modal"](grid)
    # The modal sum is the transfer function of the physical model (checked where it is well conditioned).
    for om in grid[:: len(grid) // 8]:
        if om < 10 * w.max():
            assert ind["G_direct"](om) == pytest.approx(G[grid == om][0], rel=1e-6, abs=1e-12 * np.abs(G).max())
    if bool(cert.ok):
        assert np.all(G.real > 0), (mu, grid[G.real <= 0][:5])
    elif ind["stable"] and frac > 1.0:
        # Past μ* the lowest mode's term has Re < 0 at high frequency; with a single dominant
        # mode (the usual case) the whole G does. The certificate is sufficient, not necessary,
        # so only check the term it blames.
        i = int(np.argmin(2 * np.broadcast_to(np.asarray(sc.beam.zeta), ind["w"].shape) * ind["w"]))
        s = 1j * grid[-1]
        term = (s + mu) * ind["c0b1"][i] / (s**2 + 2 * float(np.asarray(sc.beam.zeta).ravel()[0]) * ind["w"][i] * s + ind["w"][i] ** 2)
        assert term.real < 0
