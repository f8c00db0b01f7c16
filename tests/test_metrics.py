"""`compute_metrics` against analytic step responses (closed forms, or scipy root finding on
the closed-form response), on `Solution`s built from analytic arrays: no ODE solve, no
compilation beyond a few eager jnp calls.

- First order, θ = θ_c(1 − e^{−t/τ}): settling (2 %) τ ln 50, rise (10 → 90 %) τ ln 9, no
  overshoot, ISE θ_c²τ/2·(1 − e^{−2T/τ}), IAE θ_c τ(1 − e^{−T/τ}).
- Second order, ω_n²/(s² + 2ζω_n s + ω_n²): overshoot 100·exp(−πζ/√(1 − ζ²)),
  ISE θ_c²(1 + 4ζ²)/(4ζω_n) (T → ∞), rise and settling from brentq on the exact response.
"""

import math

import diffrax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import brentq

from jaxfin import Solution, compute_metrics

TH_C = math.radians(10.0)
T_END = 10.0
N_T = 20001  # h = 5e-4 s: trapezoid and interpolation errors ~h² stay far below the tolerances
T = np.linspace(0.0, T_END, N_T)


def _solution(theta, *, theta_ref=None, u=None, u_cmd=None, u_max=math.inf, y_tilde=None, eta=None, cmd=TH_C):
    n = T.size
    z = np.zeros(n)
    eta = np.zeros((n, 2)) if eta is None else eta
    return Solution(
        t=jnp.asarray(T),
        theta=jnp.asarray(theta),
        theta_dot=jnp.asarray(np.gradient(theta, T)),
        u=jnp.asarray(z if u is None else u),
        nu=jnp.zeros((n, 3)),
        eta=jnp.asarray(eta),
        eta_dot=jnp.zeros_like(jnp.asarray(eta)),
        x_m=jnp.asarray(z),
        y_m=jnp.asarray(z),
        y_tilde=jnp.asarray(z if y_tilde is None else y_tilde),
        theta_cmd=jnp.asarray(cmd),
        theta_ref=jnp.asarray(theta if theta_ref is None else theta_ref),
        result=diffrax.RESULTS.successful,
        num_steps=jnp.asarray(0),
        num_rejected=jnp.asarray(0),
        u_cmd=jnp.asarray(z if u_cmd is None else u_cmd),
        u_max=jnp.asarray(u_max),
        theta_cmd_t=jnp.full(n, cmd),
        alpha_deg=jnp.full(n, jnp.nan),
    )


def _first_order(tau, cmd=TH_C):
    return cmd * (1.0 - np.exp(-T / tau))


@pytest.mark.parametrize("cmd", [TH_C, -TH_C])
def test_first_order_step(cmd):
    tau, tau_r, U0, Y, w = 1.0, 0.4, 1500.0, 0.3, 2 * math.pi  # y_tilde: 10 full periods
    th = _first_order(tau, cmd)
    eta = np.stack([2.0 * (1 - np.exp(-T / tau)), -3.0 * np.exp(-T) * np.sin(T)], axis=1)
    m = compute_metrics(
        _solution(th, theta_ref=_first_order(tau_r, cmd), u=U0 * np.exp(-T / tau), u_cmd=U0 * T / T_END, u_max=U0 / 2,
                  y_tilde=Y * np.sin(w * T), eta=eta, cmd=cmd)
    )
    E = lambda k: 1.0 - math.exp(-T_END * k)  # noqa: E731  finite-horizon factor of ∫_0^T e^{-kt} dt
    tau12 = 1.0 / (1.0 / tau + 1.0 / tau_r)
    exact = {
        "settling_time": tau * math.log(50.0),
        "rise_time": tau * math.log(9.0),
        "overshoot": 0.0,
        "theta_6s_deg": math.degrees(cmd * (1 - math.exp(-6.0 / tau))),
        "theta_final_deg": math.degrees(cmd * (1 - math.exp(-T_END / tau))),
        "peak_voltage": U0,
        "final_voltage": U0 * math.exp(-T_END / tau),
        "ise_theta": cmd**2 * tau / 2 * E(2 / tau),
        "iae_theta": abs(cmd) * tau * E(1 / tau),
        # ∫(θ − θ_ref)² = θ_c² ∫(e^{−t/τ_r} − e^{−t/τ})²
        "ise_ref": cmd**2 * (tau / 2 * E(2 / tau) + tau_r / 2 * E(2 / tau_r) - 2 * tau12 * E(1 / tau12)),
        "ise_y": Y**2 * T_END / 2,
        "iae_y": Y * 2 * T_END / math.pi,
        "ise_u": U0**2 * tau / 2 * E(2 / tau),
        "time_saturated": T_END / 2,  # |u_cmd| = U0·t/T ≥ U0/2 on [T/2, T]
    }
    got = {k: float(getattr(m, k)) for k in exact}
    for k, v in exact.items():
        # time_saturated integrates an indicator on the grid: exact to one step h.
        # The trapezoid rule on |sin| (kinks at nodes) errs by ~h²πY/3 per half period: 8e-7 rel.
        tol = T[1] if k == "time_saturated" else 2e-6 * (1e-3 if k == "overshoot" else abs(v))
        assert abs(got[k] - v) <= tol, (k, got[k], v)
    # max_t |η_i|: 2(1 − e^{−T}) and 3·max e^{−t}|sin t| = 3 e^{−π/4} sin(π/4) (at t = π/4).
    np.testing.assert_allclose(np.asarray(m.peak_modal), [2 * E(1.0), 3 * math.exp(-math.pi / 4) * math.sin(math.pi / 4)],
                               rtol=1e-6)


def _second_order(zeta, wn):
    wd = wn * math.sqrt(1 - zeta**2)
    k = zeta / math.sqrt(1 - zeta**2)
    th = lambda t: TH_C * (1 - np.exp(-zeta * wn * t) * (np.cos(wd * t) + k * np.sin(wd * t)))  # noqa: E731
    return th, wd


@pytest.mark.parametrize("zeta, wn", [(0.3, 5.0), (0.6, 3.0)])
def test_second_order_step(zeta, wn):
    th, wd = _second_order(zeta, wn)
    m = compute_metrics(_solution(th(T)))
    # Overshoot at the first peak t = π/ω_d.
    assert float(m.overshoot) == pytest.approx(100 * math.exp(-math.pi * zeta / math.sqrt(1 - zeta**2)), rel=5e-6)  # grid max: ≤ f''h²/8
    # Rise: first crossings of 10 % and 90 %, where θ still increases (before the peak).
    t10 = brentq(lambda t: th(t) - 0.1 * TH_C, 0.0, math.pi / wd, xtol=1e-14)
    t90 = brentq(lambda t: th(t) - 0.9 * TH_C, 0.0, math.pi / wd, xtol=1e-14)
    assert float(m.rise_time) == pytest.approx(t90 - t10, rel=1e-6)
    # Settling: |e| peaks at t_j = jπ/ω_d with value θ_c e^{−ζω_n t_j}; after the last peak
    # above the 2 % band the error leaves the band once, before its next zero.
    j = math.floor(math.log(50.0) * wd / (zeta * wn * math.pi))
    t_j = j * math.pi / wd
    band = lambda t: abs(th(t) - TH_C) - 0.02 * TH_C  # noqa: E731
    t_zero = brentq(lambda t: th(t) - TH_C, t_j + 1e-9, t_j + math.pi / wd - 1e-9, xtol=1e-14)
    assert band(t_j) > 0 > band(t_zero)
    t_s = brentq(band, t_j, t_zero, xtol=1e-14)
    assert float(m.settling_time) == pytest.approx(t_s, rel=1e-6)
    # ISE of the step error: θ_c²(1 + 4ζ²)/(4ζω_n); the tail beyond T is < e^{−2ζω_n T}.
    assert float(m.ise_theta) == pytest.approx(TH_C**2 * (1 + 4 * zeta**2) / (4 * zeta * wn), rel=1e-6)


def test_never_settles_is_nan():
    # τ = 5 s over T = 10 s: the final error θ_c e^{−2} is 13.5 % of the command, outside 2 %.
    m = compute_metrics(_solution(_first_order(5.0)))
    assert math.isnan(float(m.settling_time))
    assert not bool(m.settled)
