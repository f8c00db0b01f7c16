"""Beam section and FEM assembly against analytic Euler–Bernoulli results and the reference."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxfin
from . import reference as ref


def test_section_properties_match_model_md():
    sec = jaxfin.Beam().section()
    # docs/model.md §1 prints EI ≈ 0.03450, ρA ≈ 0.12756, c ≈ −7.234e-5.
    assert float(sec.EI) == pytest.approx(0.03450, rel=2e-4)
    assert float(sec.rhoA) == pytest.approx(0.12756, rel=1e-4)
    assert float(sec.c) == pytest.approx(-7.234e-5, rel=1e-4)
    r = ref.section_properties()
    for k in ("EI", "rhoA", "c"):
        assert float(getattr(sec, k)) == pytest.approx(r[k], rel=1e-13)


@pytest.mark.parametrize("n", [1, 3, 5, 8])
def test_fem_matrices_equal_independent_assembly(n):
    fe = jaxfin.Beam(n_elements=n).assemble()
    M, K, B0 = ref.fem_matrices(ref.params(n_elements=n))
    np.testing.assert_allclose(fe.M, M, rtol=1e-13, atol=1e-16)
    np.testing.assert_allclose(fe.K, K, rtol=1e-13, atol=1e-10)
    np.testing.assert_allclose(fe.B0, B0, rtol=1e-13, atol=0)
    # Corrected piezo load (docs/model.md §2): a pure tip moment |c|·u on φ_{n+1}.
    c = float(jaxfin.Beam().section().c)
    np.testing.assert_allclose(fe.B0, np.r_[np.zeros(2 * n - 1), -c], atol=1e-18)
    assert np.allclose(fe.M, fe.M.T) and np.allclose(fe.K, fe.K.T)


def _fe_frequencies(beam):
    fe = beam.assemble()
    modal = jaxfin.modal_model(fe, jaxfin.AeroPoint(m_a0=0.0, p_a=0.0), 0.005)
    return np.asarray(modal.omega)


@pytest.mark.parametrize("J_f", [0.0, 2.0e-4])
def test_frequencies_converge_to_analytic_cantilever(J_f):
    beam = jaxfin.Beam(n_elements=20, J_f=J_f)
    sec = beam.section()
    # jaxfin adds J_f/L² as a translational tip mass (eq 9), so the analytic equivalent is a
    # tip point mass m_t = J_f/L² in the clamped–free frequency equation.
    exact = ref.cantilever_frequencies_analytic(float(sec.EI), float(sec.rhoA), 0.14, 4, tip_mass=J_f / 0.14**2)
    fem = _fe_frequencies(beam)[:4]
    # Discretization error grows with mode number (O((k·h)⁴)): ~5e-8, 2e-6, 2e-5, 6e-5.
    np.testing.assert_allclose(fem[0], exact[0], rtol=1e-7)
    np.testing.assert_allclose(fem, exact, rtol=1e-4)
    assert np.all(fem >= exact * (1 - 1e-12))  # consistent mass: FE frequencies bound from above


def test_frequency_mesh_convergence_is_monotone_and_fourth_order():
    sec = jaxfin.Beam().section()
    exact = ref.cantilever_frequencies_analytic(float(sec.EI), float(sec.rhoA), 0.14, 2, tip_mass=2e-4 / 0.14**2)
    errs = np.array([_fe_frequencies(jaxfin.Beam(n_elements=n))[1] / exact[1] - 1 for n in (2, 4, 8)])
    # Consistent-mass Hermite elements converge from above at O(h⁴) in frequency.
    assert np.all(errs > 0) and np.all(np.diff(errs) < 0)
    orders = np.log2(errs[:-1] / errs[1:])
    assert np.all(orders > 3.5), orders


def test_static_tip_moment_deflection_is_exact():
    beam = jaxfin.Beam(n_elements=5)
    fe = beam.assemble()
    EI = float(beam.section().EI)
    M_tip = 1e-3
    q = np.linalg.solve(np.asarray(fe.K), np.r_[np.zeros(9), M_tip])
    # Hermite cubics reproduce the quadratic deflection under a tip moment exactly.
    assert q[-2] == pytest.approx(ref.static_tip_deflection_moment(M_tip, EI, 0.14), rel=1e-12)
    assert q[-1] == pytest.approx(ref.static_tip_slope_moment(M_tip, EI, 0.14), rel=1e-12)


def _omega1(**leaves):
    beam = jaxfin.Beam(**leaves)
    return jaxfin.modal_model(beam.assemble(), jaxfin.AeroPoint(0.0, 0.0), 0.005).omega[0]


def test_beam_is_vmappable_over_leaves():
    E = jnp.array([60e9, 70e9, 80e9])
    batched = jax.vmap(lambda e: _omega1(E_b=e))(E)
    loop = [float(_omega1(E_b=float(e))) for e in E]
    np.testing.assert_allclose(batched, loop, rtol=1e-11)


@pytest.mark.parametrize("name, x0", [("E_b", 70e9), ("E_p", 63e9), ("rho_b", 8300.0), ("h_p", 0.127e-3), ("J_f", 2e-4)])
def test_beam_gradient_matches_finite_differences(name, x0):
    g = jax.grad(lambda x: _omega1(**{name: x}))(x0)
    h = 1e-4 * x0
    fd = (float(_omega1(**{name: x0 + h})) - float(_omega1(**{name: x0 - h}))) / (2 * h)
    assert float(g) == pytest.approx(fd, rel=1e-6)
    assert float(g) != 0


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"E_b": -1.0}, r"beam\.E_b = -1 .*\(0, inf\)"),
        ({"h_p": 0.0}, r"beam\.h_p = 0 "),
        ({"L": float("nan")}, r"beam\.L = nan"),
        ({"zeta": 1.5}, r"beam\.zeta = 1\.5 .*\(0, 1\)"),
        ({"J_f": -1e-4}, r"beam\.J_f"),
        ({"n_elements": 0}, r"beam\.n_elements = 0"),
        ({"zeta": [0.01, 0.02]}, r"beam\.zeta has shape \(2,\)"),
    ],
)
def test_bad_beam_parameters_raise(kwargs, match):
    with pytest.raises(ValueError, match=match):
        jaxfin.Beam(**kwargs)
