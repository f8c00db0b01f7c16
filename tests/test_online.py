"""The buffer-free solve path: online metrics against the offline ones on a fine saved
trajectory, the scenarios a step buffer used to fail (long, noisy, scheduled, the README's
comparison) against tight Kvaerno5, the reduced linearization against the black-box one for
every controller option, forward-mode derivatives against central differences, and RODAS4's
observed order of convergence.
"""

import math

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxfin
from jaxfin._io import scenario_from_dict
from jaxfin._metrics import SCALAR_METRICS, compute_metrics
from jaxfin._online import forward_mode, simulate_metrics
from jaxfin._solver import batch
from jaxfin._solver.rodas4 import linearize_blackbox, one_lane, rodas4_step

FWD = jaxfin.RosenbrockSolver(adjoint="forward")
_sim_metrics = jax.jit(simulate_metrics, static_argnums=1)


def _tight(sc, rtol=1e-10):
    """The same scenario under Kvaerno5 at tight tolerances (the accuracy reference)."""
    o = sc.options
    opts = jaxfin.SimulationOptions(T=o.T, n_save=o.n_save, rtol=rtol, atol=rtol * 1e-3, max_steps=400_000, solver=jaxfin.DiffraxSolver())
    return eqx.tree_at(lambda s: s.options, sc, opts)


def _meets_accuracy_standard(fast: jaxfin.Solution, ref: jaxfin.Solution):
    """θ within 1e-4°, u within 1e-5·max|u| + 1e-3 V over the whole run."""
    assert bool(fast.ok) and bool(ref.ok)
    th = math.degrees(float(jnp.max(jnp.abs(fast.theta - ref.theta))))
    du = float(jnp.max(jnp.abs(fast.u - ref.u)))
    tol_u = 1e-5 * float(jnp.max(jnp.abs(ref.u))) + 1e-3
    assert th < 1e-4, f"theta error {th:.3g} deg"
    assert du < tol_u, f"u error {du:.3g} V > {tol_u:.3g} V"


@pytest.fixture(scope="module")
def paper_fine():
    """The paper's 10-s run saved every 0.5 ms, and its online metrics."""
    sc = jaxfin.Scenario.paper(-10.0, n_save=20001, solver=FWD)
    return jaxfin.simulate(sc), _sim_metrics(sc, 101)


def test_online_metrics_equal_offline_on_a_fine_trajectory(paper_fine):
    sol, run = paper_fine
    off, on = compute_metrics(sol), run.metrics
    assert bool(run.ok) and int(run.num_steps) == int(sol.num_steps)
    # Smooth quantities: the fine trapezoidal rule (h = 5e-4 s) agrees to its own error.
    for k, rtol in (("theta_6s_deg", 1e-10), ("theta_final_deg", 1e-12), ("final_voltage", 1e-12),
                    ("peak_voltage", 1e-9), ("ise_theta", 1e-7), ("iae_theta", 1e-7), ("ise_ref", 1e-6),
                    ("ise_u", 1e-6), ("settling_time", 1e-6), ("rise_time", 1e-6), ("iae_y", 3e-3)):
        np.testing.assert_allclose(float(getattr(on, k)), float(getattr(off, k)), rtol=rtol, err_msg=k)
    np.testing.assert_allclose(np.asarray(on.peak_modal), np.asarray(off.peak_modal), rtol=1e-6)
    assert float(on.overshoot) == float(off.overshoot) == 0.0
    # ∫ỹ² lives in the first ~5 ms (ỹ decays at ~1e3 1/s): check it on a 1-µs grid there.
    ts = np.linspace(0.0, 0.02, 20001)
    early = jaxfin.simulate(jaxfin.Scenario.paper(-10.0, T=0.02, n_save=20001, solver=FWD))
    tail = float(on.ise_y) - np.trapezoid(np.asarray(early.y_tilde) ** 2, ts)
    late = np.asarray(sol.y_tilde)[40:] ** 2  # t ≥ 0.02 s on the 0.5-ms grid
    np.testing.assert_allclose(tail, np.trapezoid(late, np.asarray(sol.t)[40:]), rtol=1e-3, atol=1e-12)


def test_online_coarse_grid_is_the_dense_trajectory(paper_fine):
    sol, run = paper_fine
    t = np.asarray(run.t)
    th = np.interp(t, np.asarray(sol.t), np.asarray(sol.theta))
    u = np.interp(t, np.asarray(sol.t), np.asarray(sol.u))
    np.testing.assert_allclose(np.asarray(run.theta), th, rtol=0, atol=1e-12)  # same dense output
    np.testing.assert_allclose(np.asarray(run.u), u, rtol=0, atol=1e-4)  # quartic through the nodes


def test_settling_and_rise_are_nan_when_never_reached():
    run = _sim_metrics(jaxfin.Scenario.paper(-10.0, T=0.5), 11)
    assert bool(run.ok)
    assert math.isnan(float(run.metrics.settling_time))  # 0.5 s: far from the 2 % band
    assert math.isnan(float(run.metrics.rise_time))  # θ has not reached 90 %
    assert np.isfinite(float(run.metrics.ise_theta))


SCENARIOS = {
    "noise": dict(simulation=dict(T=0.5, n_save=51), measurement=dict(noise_theta=1e-4, noise_dt=1e-3)),
    # The α kinks and the command step ring the lightly damped modes; u = ν̂ᵀΦ amplifies θ̇, so
    # meeting the u standard needs θ̇ resolved to ~1e-9: atol 1e-9 (the default 1e-8 gives
    # 3.8× the u tolerance here, θ well inside; benchmarks/README.md).
    "schedules": dict(
        simulation=dict(T=4.0, n_save=401, atol=1e-9),
        aero=dict(alpha_deg=-10.0, alpha_schedule_deg=[[0, -10], [1, -10], [2, 8]]),
        command=dict(schedule_deg=[[0, 8], [2.5, 8], [2.5, -4]]),
    ),
}


@pytest.mark.parametrize("name", sorted(SCENARIOS))
def test_scenarios_beyond_the_old_step_buffer(name):
    """Noisy and scheduled runs need thousands of steps; they run and meet the standard."""
    sc, _ = scenario_from_dict(SCENARIOS[name])
    fast = jaxfin.simulate(sc)
    assert int(fast.num_steps) > 1024  # more than the old buffer held
    _meets_accuracy_standard(fast, jaxfin.simulate(_tight(sc, rtol=1e-9)))
    run = _sim_metrics(sc, 41)
    e = np.asarray(fast.theta) - np.asarray(fast.theta_cmd_t)  # against the command θ_cmd(t)
    # The 10-ms trapezoid smears the 12° command step by up to Δt/2·Δθ² ≈ 2e-4 rad²·s.
    np.testing.assert_allclose(float(run.metrics.ise_theta), np.trapezoid(e**2, np.asarray(fast.t)), rtol=0, atol=2.5e-4)


def test_long_horizon_runs():
    """T = 300 s (about 1,400 steps) runs and converges onto the command."""
    run = _sim_metrics(jaxfin.Scenario.paper(-10.0, T=300.0), 301)
    assert bool(run.ok) and int(run.num_steps) > 1024
    assert float(run.metrics.theta_final_deg) == pytest.approx(10.0, abs=1e-6)
    assert float(run.metrics.settling_time) == pytest.approx(8.69, abs=0.01)


def _controllers():
    base = dict(aero=dict(alpha_deg=-10.0))
    yield "paper", base
    yield "angle", {**base, "controller": dict(reference="angle")}
    yield "sigma+smooth_deadzone", {**base, "controller": dict(modification="sigma", sigma=1e-7, deadzone=1e-4, deadzone_width=1e-4)}
    yield "e+ellipsoid", {**base, "controller": dict(modification="e", sigma=1e-5, projection="ellipsoid", proj_radius=[500.0, 2e4, 2e4])}
    yield "box", {**base, "controller": dict(projection="box", proj_radius=[500.0, 2e4, 2e4], Gamma_p=10.0)}
    yield "saturation+aw+lag", {**base, "controller": dict(u_max=800.0, anti_windup="augmented", amp_tau=1e-4)}
    yield "maneuver+schedule+noise+delay", {
        "aero": dict(alpha_deg=-10.0, alpha_schedule_deg=[[0, -10], [1, 5]]),
        "command": dict(schedule_deg=[[0, 8], [0.5, 2]]),
        "measurement": dict(noise_theta=1e-4, noise_theta_dot=1e-3, delay=1e-5),
    }


@pytest.mark.parametrize("name,table", list(_controllers()), ids=[n for n, _ in _controllers()])
def test_reduced_linearization_equals_blackbox(name, table):
    """The Jacobian columns from `ClosedLoop.inputs` equal those of the whole vector field."""
    sc, _ = scenario_from_dict(table)
    cl = sc.closed_loop()
    key = jax.random.PRNGKey(3)
    scale = jnp.concatenate([jnp.full(2 * cl.n_modes, 1e-4), jnp.full(cl.controller.n_state, 0.3)])
    y = cl.init() + scale * jax.random.normal(key, cl.init().shape)
    cl1 = one_lane(cl)
    lin = batch.linearize(cl1, batch.plant_arrays(cl1), jnp.asarray([0.7]), y[None])
    J = lin.dinputs[0]  # ∂(u, Δm_a, ż)/∂(t, θ, θ̇, z)
    nz = J.shape[0] - 2
    a = dict(f0=lin.f0[0], f_t=lin.f_t[0], P_theta=lin.P_theta[0], P_thetad=lin.P_thetad[0],
             P_z=jnp.stack([c[0] for c in lin.P_z]) if nz else jnp.zeros((0, cl.n_modes)),
             z_theta=J[2:, 1], z_thetad=J[2:, 2], Z_z=J[2:, 3:].T)
    b = linearize_blackbox(cl, 0.7, y)
    for f in a:
        x, r = np.asarray(a[f]), np.asarray(getattr(b, f))
        np.testing.assert_allclose(x, r, rtol=1e-10, atol=1e-10 * (np.max(np.abs(r)) + 1e-300), err_msg=f"{name}: {f}")


def test_forward_mode_gradient_matches_central_differences():
    """d ISE/d(μ, Γ) in forward mode through the online path (the tuner's gradient)."""
    sc = jaxfin.Scenario.paper(-10.0, T=0.3)

    def ise(p):
        s = eqx.tree_at(lambda s: (s.controller.mu, s.controller.Gamma), sc, (p[0], p[1] * jnp.eye(3)))
        return simulate_metrics(forward_mode(s), 2).metrics.ise_theta

    p0 = jnp.array([0.5, 5e6])
    g = jax.jit(jax.jacfwd(ise))(p0)
    f = jax.jit(ise)
    for i, eps in enumerate((1e-4, 5e2)):
        e = jnp.zeros(2).at[i].set(eps)
        fd = (f(p0 + e) - f(p0 - e)) / (2 * eps)
        assert float(jnp.abs(g[i] - fd)) <= 1e-4 * float(jnp.abs(fd)), (i, float(g[i]), float(fd))


def test_rodas4_observed_order_is_four():
    """Fixed steps on the paper's closed loop over [0.75, 1.5] s: error ∝ h⁴."""
    cl = jaxfin.Scenario.paper(-10.0).closed_loop()
    ref = jaxfin.simulate(_tight(jaxfin.Scenario.paper(-10.0, T=1.5, n_save=3)))
    state = lambda k: jnp.concatenate([ref.eta[k], ref.eta_dot[k], ref.nu[k], ref.x_m[k][None]])  # noqa: E731
    y0, y_ref = state(1), np.asarray(state(2))

    @jax.jit
    def integrate(h):
        n = jnp.round(0.75 / h).astype(int)
        return jax.lax.fori_loop(0, n, lambda i, y: rodas4_step(cl, 0.75 + i * h, h, y)[0], y0)

    theta = lambda y: float(np.dot(np.asarray(y)[: cl.n_modes], np.asarray(cl.plant.c0)))  # noqa: E731
    errs = [abs(theta(integrate(0.75 / n)) - theta(y_ref)) for n in (3, 6, 12)]
    orders = np.log2(np.array(errs[:-1]) / np.array(errs[1:]))
    assert np.all(orders > 3.5) and np.all(orders < 5.0), (errs, orders)


def test_max_steps_is_a_result_code_with_nan_metrics():
    run = _sim_metrics(jaxfin.Scenario.paper(-10.0, T=300.0, max_steps=600), 301)
    assert run.result == diffrax.RESULTS.max_steps_reached
    assert all(math.isnan(float(getattr(run.metrics, k))) for k in SCALAR_METRICS if k != "settled")
    assert not bool(run.metrics.settled)
    assert np.all(np.isnan(np.asarray(run.theta)))
