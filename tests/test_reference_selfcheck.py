"""Self-checks of the independent numpy/scipy reference (tests/reference.py).

These test the reference against closed-form results and against the numbers that
docs/model.md gives, so that the reference can then be trusted to check jaxfin.
"""

import math

import numpy as np
import pytest

from . import reference as R


def _printed(x, printed, last_digit):
    """|x - printed| within half a unit of the last printed digit."""
    return abs(x - printed) <= 0.5 * last_digit


# --- MODEL §1 ----------------------------------------------------------------


def test_section_properties_match_model_md():
    sp = R.section_properties(R.PAPER)
    assert _printed(sp["EI"], 0.03450, 1e-5)
    assert _printed(sp["rhoA"], 0.12756, 1e-5)
    assert _printed(sp["c"], -7.234e-5, 1e-8)
    # neutral axis lies inside the substrate-above-mid-plane region
    assert 0.5 * R.PAPER["h_b"] < sp["z_n"] < R.PAPER["h_b"] + R.PAPER["h_p"]


# --- MODEL §2 ----------------------------------------------------------------


def test_fem_structure():
    p = R.params()
    M, K, B0 = R.fem_matrices(p)
    n = p["n_elements"]
    assert M.shape == K.shape == (2 * n, 2 * n) and B0.shape == (2 * n,)
    assert np.allclose(M, M.T) and np.allclose(K, K.T)
    assert np.all(np.linalg.eigvalsh(M) > 0) and np.all(np.linalg.eigvalsh(K) > 0)
    c = R.section_properties(p)["c"]
    expect = np.zeros(2 * n)
    expect[-1] = -c
    np.testing.assert_array_equal(B0, expect)
    assert B0[-1] > 0
    # total translational mass: rigid-body check  1^T M_ww 1 (incl. clamped node) is
    # not available after reduction; check fin mass added at w_{n+1} instead
    M0, _, _ = R.fem_matrices(R.params(J_f=0.0))
    dM = M - M0
    assert np.isclose(dM[2 * n - 2, 2 * n - 2], p["J_f"] / p["L"] ** 2)
    dM[2 * n - 2, 2 * n - 2] = 0.0
    assert np.all(dM == 0.0)


@pytest.mark.parametrize("n_el", [20])
def test_fem_converges_to_analytic_cantilever(n_el):
    p = R.params(n_elements=n_el, J_f=0.0)
    sp = R.section_properties(p)
    md = R.modal(p, 0.0, 0.0)
    ana = R.cantilever_frequencies_analytic(sp["EI"], sp["rhoA"], p["L"], 3)
    # classic lambda_k = 1.8751, 4.6941, 7.8548
    lam = np.sqrt(ana / math.sqrt(sp["EI"] / (sp["rhoA"] * p["L"] ** 4)))
    np.testing.assert_allclose(lam, [1.875104069, 4.694091133, 7.854757438], rtol=1e-9)
    np.testing.assert_allclose(md["omega"][:3], ana, rtol=1e-4)


def test_fem_converges_with_tip_mass():
    """J_f/L^2 at w_{n+1} == tip point mass m_t = J_f/L^2 (MODEL §2, eq 9)."""
    p = R.params(n_elements=20)
    sp = R.section_properties(p)
    md = R.modal(p, 0.0, 0.0)
    ana = R.cantilever_frequencies_analytic(
        sp["EI"], sp["rhoA"], p["L"], 3, tip_mass=p["J_f"] / p["L"] ** 2
    )
    np.testing.assert_allclose(md["omega"][:3], ana, rtol=1e-4)
    # and it must differ from the no-mass case (the test has teeth)
    ana0 = R.cantilever_frequencies_analytic(sp["EI"], sp["rhoA"], p["L"], 3)
    assert ana[0] < 0.9 * ana0[0]


def test_tip_rotary_inertia_frequency_equation():
    """FE with a rotary inertia J_t on phi_{n+1} vs the general frequency equation."""
    import scipy.linalg

    p = R.params(n_elements=20, J_f=0.0)
    sp = R.section_properties(p)
    L = p["L"]
    J_t = 0.02 * sp["rhoA"] * L**3
    m_t = 0.3 * sp["rhoA"] * L
    M, K, _ = R.fem_matrices(p)
    M = M.copy()
    M[-1, -1] += J_t
    M[-2, -2] += m_t
    w = np.sqrt(scipy.linalg.eigh(K, M, eigvals_only=True)[:3])
    ana = R.cantilever_frequencies_analytic(sp["EI"], sp["rhoA"], L, 3, tip_inertia_J=J_t, tip_mass=m_t)
    np.testing.assert_allclose(w, ana, rtol=1e-4)


def test_frequency_equation_matches_bc_determinant():
    for Mr, Jr in [(0.0, 0.0), (0.7, 0.0), (0.0, 0.05), (0.5, 0.02)]:
        for lam in [0.5, 1.3, 2.7, 4.1, 6.0, 9.3]:
            a = R.cantilever_frequency_equation(lam, Mr, Jr)
            b = R._cantilever_det(lam, Mr, Jr) / (2.0 * math.cosh(lam))
            assert abs(a - b) <= 1e-9 * max(1.0, abs(a))


@pytest.mark.parametrize("n_el", [1, 5, 13])
def test_static_tip_moment_exact(n_el):
    p = R.params(n_elements=n_el)
    sp = R.section_properties(p)
    _, K, _ = R.fem_matrices(p)
    Mt = 0.37  # N m
    f = np.zeros(2 * n_el)
    f[-1] = Mt
    q = np.linalg.solve(K, f)
    L, EI = p["L"], sp["EI"]
    assert np.isclose(q[-2], R.static_tip_deflection_moment(Mt, EI, L), rtol=1e-12)
    assert np.isclose(q[-1], R.static_tip_slope_moment(Mt, EI, L), rtol=1e-12)
    assert np.isclose(R.static_tip_deflection_moment(Mt, EI, L), Mt * L**2 / (2 * EI))


# --- MODEL §3 ----------------------------------------------------------------


def test_aero_default():
    assert np.allclose(R.aero_default(-10.0), (-0.005, 0.0263), rtol=0, atol=1e-15)
    assert np.allclose(R.aero_default(10.0), (0.005, -0.0286), rtol=0, atol=1e-15)
    for a in [-7.0, 0.0, 3.5]:
        m, pa = R.aero_default(a)
        assert np.isclose(m, 0.0005 * a, atol=1e-15)
        assert np.isclose(pa, -0.001150 - 0.002745 * a, atol=1e-15)


# --- MODEL §4, §5 ----------------------------------------------------------------


def test_modal_defaults():
    md = R.modal(R.PAPER, *R.aero_default(-10.0))
    om = md["omega"]
    assert om.shape == (10,)
    assert np.all(np.diff(om) > 0)
    np.testing.assert_allclose(om[:4], [50.2, 444.6, 1370, 2838], rtol=1e-3)
    assert 3.0e4 < om[-1] < 3.4e4
    np.testing.assert_allclose(md["V"].T @ md["M"] @ md["V"], np.eye(10), atol=1e-10)
    np.testing.assert_allclose(md["V"].T @ md["K_m"] @ md["V"], np.diag(om**2), rtol=0, atol=1e-6 * om[-1] ** 2)
    assert np.all(md["c0"] * md["b1"] > 0)
    # mu* ~ 0.50 with margin ~ +0.002 at -10 deg and ~ +0.021 at +10 deg (MODEL §5)
    assert abs(md["mu_star"] - 0.50) < 0.005
    assert abs((md["mu_star"] - 0.5) - 0.002) < 0.0005
    md2 = R.modal(R.PAPER, *R.aero_default(10.0))
    assert abs((md2["mu_star"] - 0.5) - 0.021) < 0.0005
    # d = V^T (e*/L) m_a0
    e = np.zeros(10)
    e[8] = 1.0
    np.testing.assert_allclose(md["d"], md["V"].T @ e / R.PAPER["L"] * -0.005)


# --- MODEL §6 ----------------------------------------------------------------


_CTRLS = [
    None,
    dict(reference="angle"),
    dict(Gamma_p=np.diag([1e3, 2e2, 5e2]) + 1e2, Gamma=np.diag([5e6, 1e6, 2e6])),
    dict(deadzone=1e-3),
]


@pytest.mark.parametrize("kind", ["modal", "physical"])
@pytest.mark.parametrize("ci", range(len(_CTRLS)))
def test_analytic_jacobian_vs_finite_differences(kind, ci):
    loop = R._make_loop(kind, R.PAPER, *R.aero_default(-10.0), _CTRLS[ci])
    rng = np.random.default_rng(ci)
    z = rng.normal(size=loop.nz) * 1e-3
    z[loop.i_nu] = [-10.0, 3.0, 2.0]
    J = loop.jac(0.0, z)
    Jfd = np.zeros_like(J)
    for k in range(loop.nz):
        h = 1e-7 * max(1.0, abs(z[k]))
        zp, zm = z.copy(), z.copy()
        zp[k] += h
        zm[k] -= h
        Jfd[:, k] = (loop.rhs(0.0, zp) - loop.rhs(0.0, zm)) / (2 * h)
    assert np.max(np.abs(J - Jfd)) <= 1e-8 * np.max(np.abs(J))


def test_reference_readings():
    """u_m and y_m per MODEL §6 for both readings."""
    c = dict(R.CTRL_PAPER)
    th = math.radians(10.0)
    assert R._reference_coeffs(c) == pytest.approx((0.5 * th, 1.0, 0.0))
    c["reference"] = "angle"
    assert R._reference_coeffs(c) == pytest.approx((th, -6.0 + 0.5, 6.0))
    with pytest.raises(ValueError):
        R._reference_coeffs(dict(c, reference="bogus"))


@pytest.mark.parametrize(
    "alpha, reference, T, tol_ph, tol_mo",
    [
        (-10.0, "paper", 1.0, (1e-7, 1e-10), (1e-9, 1e-11)),
        (10.0, "angle", 0.1, (1e-6, 1e-9), (1e-8, 1e-10)),
    ],
)
def test_physical_and_modal_closed_loop_agree(alpha, reference, T, tol_ph, tol_mo):
    """Independent paths: physical (q, q_dot) vs modal (eta, eta_dot) coordinates.

    The "angle" reading has a fast initial transient (y_m jumps by B_m u_m at t=0),
    which makes it ~3x more expensive; it is run over a shorter horizon.
    """
    t = np.linspace(0.0, T, 201)
    a = R.aero_default(alpha)
    ctrl = dict(reference=reference)
    ph = R.closed_loop_physical(R.PAPER, *a, ctrl, t, rtol=tol_ph[0], atol=tol_ph[1])
    mo = R.closed_loop_modal_numpy(R.PAPER, *a, ctrl, t, rtol=tol_mo[0], atol=tol_mo[1])
    assert ph["success"] and mo["success"]
    assert ph["nu"].shape == (201, 3) and ph["q"].shape == (201, 10) and mo["eta"].shape == (201, 10)
    assert np.max(np.abs(ph["theta"] - mo["theta"])) < 1e-7
    np.testing.assert_allclose(ph["u"], mo["u"], rtol=1e-5, atol=1e-3)
    np.testing.assert_allclose(ph["x_m"], mo["x_m"], rtol=1e-7, atol=1e-12)
    assert ph["theta"][0] == 0.0 and ph["x_m"][0] == 0.0
    np.testing.assert_allclose(ph["nu"][0], [-10.0, 0.0, 0.0])
    np.testing.assert_allclose(ph["theta"], ph["q"][:, 8] / R.PAPER["L"])
    np.testing.assert_allclose(
        ph["y_tilde"], ph["y_m"] - (ph["theta_dot"] + 0.5 * ph["theta"]), atol=1e-12
    )
    assert ph["theta"][-1] > 0.0  # it moves toward the +10 deg command


def test_lsoda_runs_and_agrees():
    t = np.linspace(0.0, 0.3, 61)
    a = R.aero_default(-10.0)
    ra = R.closed_loop_modal_numpy(R.PAPER, *a, None, t, rtol=1e-8, atol=1e-11)
    ls = R.closed_loop_modal_numpy(R.PAPER, *a, None, t, rtol=1e-7, atol=1e-10, method="LSODA")
    assert ls["success"] and ls["njev"] > 0
    assert np.max(np.abs(ra["theta"] - ls["theta"])) < 1e-7
