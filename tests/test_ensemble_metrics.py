"""`simulate_metrics_batch` (the batch-level online metrics, forward-mode differentiable on the
lane loop) against `vmap(simulate_metrics)` of forward-mode scenarios, central differences, and
the tangent of the step's small bordered inverse against `jnp.linalg.inv`'s."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxfin
from jaxfin._ensemble_metrics import simulate_metrics_batch
from jaxfin._solver.batch import _small_inverse

# Three samples of the paper's case (different damping and stiffness: different step sequences).
ZETA = jnp.array([0.003, 0.005, 0.008])
E_SCALE = jnp.array([0.95, 1.0, 1.05])


def _batch(theta, T=0.3, **options):
    """The three samples with the gains (μ, log Γ₁₁, log Γ₂₂, log Γ₃₃) = theta, stacked."""
    sc = jaxfin.Scenario.paper(-10.0, T=T, **options)

    def one(z, e):
        s = eqx.tree_at(lambda s: (s.beam.zeta, s.beam.E_b), sc, (z, e * sc.beam.E_b))
        return eqx.tree_at(lambda s: (s.controller.mu, s.controller.Gamma), s, (theta[0], jnp.diag(jnp.exp(theta[1:]))))

    return eqx.filter_vmap(one)(ZETA, E_SCALE)


THETA = jnp.array([0.5, np.log(5e6), np.log(5e6), np.log(5e6)])


def _per_sample(theta):
    """The present route: a forward-mode scenario per sample under `vmap`."""
    return jax.vmap(lambda s: jaxfin.simulate_metrics(jaxfin.forward_mode(s), 11))(_batch(theta))


@pytest.mark.parametrize("n_lanes", [256, 2])  # every sample on its lane; a queue of 3 on 2 lanes
def test_batch_values_equal_the_per_sample_route(n_lanes):
    batch = _batch(THETA)
    batch = eqx.tree_at(lambda s: s.options.solver, batch, jaxfin.RosenbrockSolver(n_lanes=n_lanes))
    got = simulate_metrics_batch(batch, 11)
    ref = jax.jit(_per_sample)(THETA)
    for name in ("ise_theta", "peak_voltage", "overshoot", "ise_u", "theta_final_deg"):
        np.testing.assert_allclose(np.asarray(getattr(got.metrics, name)), np.asarray(getattr(ref.metrics, name)),
                                   rtol=1e-10, atol=0, err_msg=name)
    np.testing.assert_allclose(np.asarray(got.theta), np.asarray(ref.theta), rtol=1e-10, atol=1e-14)
    np.testing.assert_array_equal(np.asarray(got.num_steps), np.asarray(ref.num_steps))
    assert len(set(np.asarray(got.num_steps).tolist())) > 1  # the samples differ in their steps


def test_batch_jacobian_equals_per_sample_route_and_central_differences():
    """∂ mean ISE/∂(μ, log Γ) through the batch route = `vmap(jacfwd(one))` (1e-10) and
    central differences (1e-4 relative)."""
    batch_loss = lambda th: jnp.mean(simulate_metrics_batch(_batch(th), 11).metrics.ise_theta)

    def one(th, i):
        s = jax.tree.map(lambda a: a[i] if eqx.is_array(a) else a, _batch(th))
        return jaxfin.simulate_metrics(jaxfin.forward_mode(s), 11).metrics.ise_theta

    jac_batch = jax.jit(jax.jacfwd(batch_loss))(THETA)
    jac_each = jax.jit(jax.vmap(jax.jacfwd(one), in_axes=(None, 0)))(THETA, jnp.arange(3))
    np.testing.assert_allclose(np.asarray(jac_batch), np.asarray(jnp.mean(jac_each, axis=0)), rtol=1e-10, atol=0)
    f = jax.jit(batch_loss)
    eps = 1e-4
    fd = np.array([(f(THETA + eps * e) - f(THETA - eps * e)) / (2 * eps) for e in np.eye(4)])
    np.testing.assert_allclose(np.asarray(jac_batch), fd, rtol=1e-4, atol=0)


def test_small_inverse_tangent_equals_that_of_a_dense_inverse():
    rng = np.random.default_rng(0)
    L, m = 3, 5
    M = jnp.asarray(np.eye(m)[None] + 0.3 * rng.standard_normal((L, m, m)))
    dM = jnp.asarray(rng.standard_normal((L, m, m)))
    as_list = lambda A: [[A[:, i, j] for j in range(m)] for i in range(m)]
    _, t = jax.jvp(lambda A: _small_inverse(as_list(A)), (M,), (dM,))
    _, t_ref = jax.jvp(jnp.linalg.inv, (M,), (dM,))
    np.testing.assert_allclose(np.stack([np.stack(r, -1) for r in t], -2), np.asarray(t_ref), rtol=1e-12, atol=1e-12)


def test_batch_without_a_sample_axis_is_refused():
    with pytest.raises(ValueError, match="stacked Scenario"):
        simulate_metrics_batch(jaxfin.Scenario.paper(-10.0, T=0.1), 2)

