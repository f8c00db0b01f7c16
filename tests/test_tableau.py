"""Every Rosenbrock tableau in `jaxfin._solver.tableau.TABLEAUS`, checked by a small numpy
Rosenbrock stepper written here (dense solves of (1/(γh) I − J) k = r, the stage equations of
tableau.py's docstring; every stage evaluates f afresh, so no reuse rule is trusted):

- fixed-step global convergence order p on a nonlinear, non-autonomous 2-state problem with a
  known solution (which exercises the f_t coefficients d);
- the embedded solution y₁ − err converges with order p − 1, and err itself is O(h^p) locally;
- the dense output (where the tableau has one) at s = 0.5 is of order ≥ 3, and RODAS5P's
  three-row dense output (RODAS5P_DENSE) is of order 4;
- the stiffly accurate methods are L-stable and track Prothero–Robinson at λ = −10⁶ through an
  initial transient, every method is A-stable on the sampled imaginary and negative real axes;
- ROS34PW2's transformed coefficients against a transformation of Rang & Angermann's
  (α, Γ, B, B̂) done here.

numpy only, no jax compile: the file runs in about a second.
"""

import numpy as np
import pytest

from jaxfin._solver.tableau import RODAS5P_DENSE, TABLEAUS

NAMES = sorted(TABLEAUS)


def _step(tab, f, jac, f_t, t, y, h):
    """One step of `tab` (Hairer & Wanner II, §IV.7, eq (7.25)): the stages k_i, y₁, err."""
    n = y.shape[0]
    w_inv = np.linalg.inv(np.eye(n) / (tab.gamma * h) - jac(t, y))
    ft = f_t(t, y)
    ks = []
    for i in range(tab.stages):
        y_i = y + sum((a * k for a, k in zip(tab.a[i], ks)), np.zeros_like(y))
        r = f(t + tab.c[i] * h, y_i) + h * tab.d[i] * ft
        r = r + sum((c * k for c, k in zip(tab.cc[i], ks)), np.zeros_like(y)) / h
        ks.append(w_inv @ r)
    y1 = y + sum(m * k for m, k in zip(tab.m, ks))
    err = sum(e * k for e, k in zip(tab.e, ks))
    return y1, err, ks


def _rows(rows, ks):
    return [sum(c * k for c, k in zip(row, ks)) for row in rows]


# The test problem: y' = F(y) + Y'(t) − F(Y(t)), F(y) = (−y₀² + y₁, −y₀ y₁), whose solution
# from Y(0) is Y(t) = (cos t + 2, sin 2t).
def _exact(t):
    return np.array([np.cos(t) + 2.0, np.sin(2.0 * t)])


def _exact_dot(t):
    return np.array([-np.sin(t), 2.0 * np.cos(2.0 * t)])


def _exact_ddot(t):
    return np.array([-np.cos(t), -4.0 * np.sin(2.0 * t)])


def _field(y):
    return np.array([-y[0] ** 2 + y[1], -y[0] * y[1]])


def _field_jac(y):
    return np.array([[-2.0 * y[0], 1.0], [-y[1], -y[0]]])


def _f(t, y):
    return _field(y) + _exact_dot(t) - _field(_exact(t))


def _jac(t, y):
    return _field_jac(y)


def _f_t(t, y):
    # ∂/∂t of the forcing Y'(t) − F(Y(t)).
    return _exact_ddot(t) - _field_jac(_exact(t)) @ _exact_dot(t)


def _global_error(tab, n_steps, embedded=False):
    h = 1.0 / n_steps
    t, y = 0.0, _exact(0.0)
    for _ in range(n_steps):
        y1, err, _ = _step(tab, _f, _jac, _f_t, t, y, h)
        y = y1 - err if embedded else y1  # err = y₁ − ŷ₁
        t += h
    return np.max(np.abs(y - _exact(1.0)))


def _slope(errors):
    """Observed order from errors at step sizes halving each time (the last pair)."""
    return float(np.log2(errors[-2] / errors[-1]))


def _stiffly_accurate(tab):
    # y₁ = (stage s's point) + k_s, at t₀ + h: m_j = a_sj (j < s), m_s = 1, c_s = 1.
    return tab.c[-1] == 1.0 and tuple(tab.m) == tuple(tab.a[-1]) + (1.0,)


def test_tableau_shapes():
    for name, tab in TABLEAUS.items():
        s = tab.stages
        assert name == tab.name
        assert [len(r) for r in tab.a] == list(range(s)) == [len(r) for r in tab.cc]
        assert len(tab.m) == len(tab.e) == len(tab.d) == s
        assert len(tab.d2) == len(tab.d3) <= s
        # d₁ = γ₁ = γ: Γ's first row is γ alone.
        assert tab.d[0] == tab.gamma


def test_documented_properties():
    """What tableau.py's comments claim: evaluations, stiff accuracy, dense output."""
    evaluations = {"rodas4": 6, "rodas3": 4, "ros34pw2": 4, "grk4a": 3, "rodas5p": 8}
    assert {n: TABLEAUS[n].evaluations for n in evaluations} == evaluations
    assert {n for n in NAMES if _stiffly_accurate(TABLEAUS[n])} == {"rodas4", "rodas3", "ros34pw2", "rodas5p"}
    assert {n for n in NAMES if TABLEAUS[n].d2} == {"rodas4"}
    # GRK4A's embedded formula uses k₁..k₃ only: m̂₄ = m₄ − e₄ = 0 fixes e's sign.
    grk = TABLEAUS["grk4a"]
    assert grk.m[3] - grk.e[3] == 0.0
    assert len(RODAS5P_DENSE) == 3 and all(len(r) == TABLEAUS["rodas5p"].stages for r in RODAS5P_DENSE)


@pytest.mark.parametrize("name", NAMES)
def test_convergence_order(name):
    tab = TABLEAUS[name]
    steps = (20, 40, 80)
    errs = [_global_error(tab, n) for n in steps]
    assert abs(_slope(errs) - tab.order) < 0.3, (name, errs)
    errs_hat = [_global_error(tab, n, embedded=True) for n in steps]
    assert abs(_slope(errs_hat) - (tab.order - 1)) < 0.3, (name, errs_hat)


@pytest.mark.parametrize("name", NAMES)
def test_error_estimate_local_order(name):
    """err = y₁ − ŷ₁ = C h^p + O(h^(p+1)) over one step from the exact solution."""
    tab = TABLEAUS[name]
    t0 = 0.3
    errs = [np.max(np.abs(_step(tab, _f, _jac, _f_t, t0, _exact(t0), h)[1])) for h in (0.05, 0.025, 0.0125)]
    assert abs(_slope(errs) - tab.order) < 0.3, (name, errs)


def _dense_local_errors(tab, rows, hs, s=0.5):
    t0 = 0.3
    y0 = _exact(t0)
    out = []
    for h in hs:
        y1, _, ks = _step(tab, _f, _jac, _f_t, t0, y0, h)
        ys = (1.0 - s) * y0 + s * y1
        # y(s) = (1 − s) y₀ + s (y₁ + (1 − s)(K₁ + s (K₂ + s (K₃ + …)))), K_j = Σ_i H_ji k_i.
        inner = 0.0
        for kj in reversed(_rows(rows, ks)):
            inner = kj + s * inner
        out.append(np.max(np.abs(ys + s * (1.0 - s) * inner - _exact(t0 + s * h))))
    return out


@pytest.mark.parametrize("name", [n for n in NAMES if TABLEAUS[n].d2])
def test_dense_output_order(name):
    tab = TABLEAUS[name]
    errs = _dense_local_errors(tab, (tab.d2, tab.d3), (0.05, 0.025, 0.0125))
    # A dense output of order q has local error O(h^(q+1)); q ≥ 3.
    assert _slope(errs) - 1.0 > 3.0 - 0.3, (name, errs)


def test_rodas5p_three_row_dense_output_order():
    errs = _dense_local_errors(TABLEAUS["rodas5p"], RODAS5P_DENSE, (0.05, 0.025, 0.0125))
    assert abs(_slope(errs) - 1.0 - 4.0) < 0.3, errs


def _stability(tab, z):
    """R(z): one step of y' = λy, h = 1, λ = z, from y = 1."""
    y = np.array([1.0 + 0.0j])
    y1, _, _ = _step(tab, lambda t, v: z * v, lambda t, v: np.array([[z]]), lambda t, v: 0.0 * v, 0.0, y, 1.0)
    return complex(y1[0])


@pytest.mark.parametrize("name", NAMES)
def test_stability(name):
    tab = TABLEAUS[name]
    axis = np.concatenate([1j * np.logspace(-3, 6, 60), -np.logspace(-3, 6, 60)])
    assert max(abs(_stability(tab, z)) for z in axis) <= 1.0 + 1e-12
    r_inf = abs(_stability(tab, -1e8))
    if _stiffly_accurate(tab):
        assert r_inf < 1e-6  # L-stable: R(∞) = 0
    else:
        assert r_inf > 0.5  # GRK4A: R(∞) ≈ 0.995, A- but not L-stable


@pytest.mark.parametrize("name", [n for n in NAMES if _stiffly_accurate(TABLEAUS[n])])
def test_prothero_robinson_stiff(name):
    """y' = λ(y − g) + g', g = sin t + 1, λ = −10⁶, from g(0) + 1: the transient is damped in
    one step and the steps that follow stay on g (h = 0.1, λh = −10⁵)."""
    tab = TABLEAUS[name]
    lam = -1e6

    def g(t):
        return np.array([np.sin(t) + 1.0])

    def f(t, y):
        return lam * (y - g(t)) + np.cos(t)

    def f_t(t, y):
        return -lam * np.cos(t) - np.sin(t) + 0.0 * y

    h, t, y = 0.1, 0.0, g(0.0) + 1.0
    errs = []
    for _ in range(10):
        y, _, _ = _step(tab, f, lambda t, v: np.array([[lam]]), f_t, t, y, h)
        t += h
        errs.append(abs(y[0] - g(t)[0]))
    assert errs[0] < 1e-3, errs
    assert max(errs[1:]) < 1e-6, errs


def test_ros34pw2_against_rang_angermann():
    """Rang & Angermann (2005), ROS34PW2: α, Γ, B, B̂ transformed per Hairer & Wanner II
    §IV.7 (a = αΓ⁻¹, C = diag(Γ⁻¹) − Γ⁻¹, m = BΓ⁻¹, e = (B − B̂)Γ⁻¹, c, d the row sums)."""
    g = 4.3586652150845900e-1
    alpha = np.array(
        [
            [0.0, 0.0, 0.0, 0.0],
            [8.7173304301691801e-1, 0.0, 0.0, 0.0],
            [8.4457060015369423e-1, -1.1299064236484185e-1, 0.0, 0.0],
            [0.0, 0.0, 1.0, 0.0],
        ]
    )
    big_gamma = np.array(
        [
            [g, 0.0, 0.0, 0.0],
            [-8.7173304301691801e-1, g, 0.0, 0.0],
            [-9.0338057013044082e-1, 5.4180672388095326e-2, g, 0.0],
            [2.4212380706095346e-1, -1.2232505839045147, 5.4526025533510214e-1, g],
        ]
    )
    b = np.array([2.4212380706095346e-1, -1.2232505839045147, 1.5452602553351020, 4.3586652150845900e-1])
    b_hat = np.array([3.7810903145819369e-1, -9.6042292212423178e-2, 0.5, 2.1793326075422950e-1])
    inv = np.linalg.inv(big_gamma)
    a = alpha @ inv
    cc = np.diag(np.diag(inv)) - inv
    tab = TABLEAUS["ros34pw2"]
    for i in range(4):
        np.testing.assert_allclose(tab.a[i], a[i, :i], rtol=1e-13, atol=1e-13)
        np.testing.assert_allclose(tab.cc[i], cc[i, :i], rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(tab.m, b @ inv, rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(tab.e, (b - b_hat) @ inv, rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(tab.c, alpha.sum(axis=1), rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(tab.d, big_gamma.sum(axis=1), rtol=1e-13, atol=1e-13)
    assert tab.gamma == g
