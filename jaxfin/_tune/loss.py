"""The loss: per-sample terms, the SPR penalty, masking of failed samples, the forward-mode
gradient, its reduction over a device mesh, and the optimizer (package doc)."""

from __future__ import annotations

from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import optax
from jax.flatten_util import ravel_pytree
from jax.sharding import PartitionSpec as P

from .._metrics import Metrics
from .._modal import spr_certificate
from .._online import forward_mode, simulate_metrics
from .._scenario import Scenario
from .config import _objective
from .._study.optim import value_and_jacfwd
from .._study.scenarios import batch_size
from .params import apply_gains, params_to_gains


class SampleTerms(NamedTuple):
    E: jax.Array  # tracking term [rad²·s]
    U: jax.Array  # voltage term: ∫u² dt [V²·s] or max|u| [V]
    ok: jax.Array  # solve succeeded and terms finite


def sample_terms(params, consts, cfg, sc: Scenario, plant=None, n_traj: int = 2) -> tuple[SampleTerms, Metrics, Any]:
    """Simulate one (unbatched) sample at the given raw parameters, metrics online
    (`simulate_metrics`; `plant` = `sc.modal()` when the caller has it: the gains do not
    change the plant). Every term comes from the continuous solution: E and ∫u² by the
    observer's quadrature, the peak |u| (`voltage = "peak"`) as the observer's maximum over
    every step's nodes (exact up to the dense output; its derivative is that of |u| at the
    maximizing instant). `n_traj` (static): points of the coarse θ, u grid returned in the
    `OnlineResult` (the loss never uses it; the figure's nominal runs ask for `n_save`)."""
    gains = params_to_gains(params, consts, cfg, sc.controller.mu)
    run = simulate_metrics(forward_mode(apply_gains(sc, gains)), n_traj, plant=plant)
    m = run.metrics
    E = m.ise_theta if _objective(cfg, sc) == "command" else m.ise_ref
    U = m.ise_u if cfg.voltage == "ise_u" else m.peak_voltage
    ok = run.ok & jnp.isfinite(E) & jnp.isfinite(U)
    return SampleTerms(E=E, U=U, ok=ok), m, run


def _weighted(terms: SampleTerms, consts, cfg):
    return cfg.w_e * terms.E / consts.E0 + cfg.w_u * terms.U / consts.U0


def _sample_loss(params, consts, cfg, sc, plant=None):
    terms, _, _ = sample_terms(params, consts, cfg, sc, plant)
    return _weighted(terms, consts, cfg), terms


def value_and_grad_forward(f, params):
    """(f(params), ∂f/∂params, aux) for scalar f with aux, in forward mode over the raveled
    raw parameters (`jaxfin._study.optim.value_and_jacfwd`)."""
    flat, unravel = ravel_pytree(params)
    value, tangents, aux = value_and_jacfwd(lambda x: f(unravel(x)), flat)
    return value, unravel(tangents), aux


def spr_penalty(params, consts, cfg, mu_star, certifiable):
    """Smooth hinge on the worst relative SPR violation over the batch (see module doc)."""
    if not cfg.tune_mu:
        return jnp.zeros(())
    mu = params_to_gains(params, consts, cfg, None)["mu"]
    cap = jnp.where(certifiable, mu_star * (1.0 - cfg.spr_margin), jnp.inf)
    g = jnp.where(certifiable, mu / cap - 1.0, -jnp.inf)
    tau = cfg.spr_tau
    worst = tau * jax.nn.logsumexp(g / tau)
    return tau * jax.nn.softplus(worst / tau)


def mu_star_and_certifiable(sc: Scenario, plant=None):
    """μ* = min 2ζ_iω_i and whether the sample is SPR-certifiable at all (stable, all
    c_{0i}b_{1i} > 0), for one unbatched sample (`plant`: its `modal()` if known)."""
    cert = spr_certificate(sc.modal() if plant is None else plant, sc.controller.mu)
    return cert.mu_star, cert.stable & jnp.all(cert.c0b1 > 0)


def combine(J, ok, penalty, cfg):
    n_ok = jnp.sum(ok)
    data = jnp.sum(jnp.where(ok, J, 0.0)) / jnp.maximum(n_ok, 1)
    return data + cfg.w_spr * penalty, data


def masked_mean(tree, ok):
    """Mean over the leading (sample) axis of every leaf, over the samples where `ok`.
    `where` acts on the values themselves, so a NaN in a dropped sample cannot leak."""
    n_ok = jnp.maximum(jnp.sum(ok), 1)
    return jax.tree.map(lambda x: jnp.sum(jnp.where(ok.reshape((-1,) + (1,) * (x.ndim - 1)), x, 0.0), axis=0) / n_ok, tree)


class TuneStepInfo(NamedTuple):
    loss: jax.Array  # () total loss at the parameters before the update
    data_loss: jax.Array  # () tracking + voltage part
    penalty: jax.Array  # () SPR penalty (unweighted)
    n_failed: jax.Array  # () samples dropped by the mask
    grad: dict  # gradient of the loss w.r.t. the raw parameters
    grad_norm: jax.Array  # ()
    gains: dict  # user-unit gains at the parameters before the update


class _Sums(NamedTuple):
    """Sums over (a shard of) the training batch; `psum` makes them global (`reduce_over_mesh`)."""

    n_ok: jax.Array  # () samples kept by the mask
    n_failed: jax.Array  # () real samples dropped by the mask
    J: jax.Array  # () Σ_ok J_i
    grad: dict  # Σ_ok ∇J_i


def _batch_sums(params, consts, cfg, batch, real) -> tuple[_Sums, jax.Array, jax.Array]:
    """Per-sample losses and gradients of `batch`, masked (module doc) and summed; `real`
    marks the samples that are not padding. **Returns** `(sums, mu_star, certifiable)`, the
    latter two per sample (padding: not certifiable, so the penalty ignores it)."""
    def one(sc):
        plant = jax.lax.stop_gradient(sc.modal())  # the gains do not change the plant
        J, g, terms = value_and_grad_forward(lambda p: _sample_loss(p, consts, cfg, sc, plant), params)
        return (J, terms), g, spr_certificate(plant, sc.controller.mu)

    (J, terms), g, certs = eqx.filter_vmap(one)(batch)
    g_ok = jax.vmap(lambda gi: jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(gi)])))(g)
    ok = real & terms.ok & jnp.isfinite(J) & g_ok
    mask = lambda x: jnp.where(ok.reshape((-1,) + (1,) * (x.ndim - 1)), x, 0.0)
    sums = _Sums(
        n_ok=jnp.sum(ok),
        n_failed=jnp.sum(real & ~ok),
        J=jnp.sum(jnp.where(ok, J, 0.0)),
        grad=jax.tree.map(lambda x: jnp.sum(mask(x), axis=0), g),
    )
    mu_star, certifiable = certs.mu_star, certs.stable & jnp.all(certs.c0b1 > 0, axis=-1)
    return sums, mu_star, certifiable & real


def _finish(params, consts, cfg, sums: _Sums, mu_star, certifiable, mu_fixed) -> TuneStepInfo:
    """The ensemble loss and gradient from the (global) sums and per-sample certificates."""
    n_ok = jnp.maximum(sums.n_ok, 1)
    g_data = jax.tree.map(lambda x: x / n_ok, sums.grad)
    pen, g_pen = jax.value_and_grad(spr_penalty)(params, consts, cfg, mu_star, certifiable)
    grad = jax.tree.map(lambda a, b: a + cfg.w_spr * b, g_data, g_pen)
    data = sums.J / n_ok
    loss = data + cfg.w_spr * pen  # = combine(J, ok, pen, cfg)
    gains = params_to_gains(params, consts, cfg, mu_fixed)
    gn = optax.global_norm(grad)
    return TuneStepInfo(loss=loss, data_loss=data, penalty=pen, n_failed=sums.n_failed, grad=grad, grad_norm=gn, gains=gains)


def _mu_fixed(cfg, batch):
    return jnp.zeros(()) if cfg.tune_mu else batch.controller.mu[0]


def loss_and_grad(params, consts, cfg, batch):
    """Ensemble loss and its gradient, with per-sample gradients masked (module doc)."""
    real = jnp.ones(batch_size(batch), dtype=bool)
    sums, mu_star, certifiable = _batch_sums(params, consts, cfg, batch, real)
    return _finish(params, consts, cfg, sums, mu_star, certifiable, _mu_fixed(cfg, batch))


def reduce_over_mesh(params, consts, cfg, per_device, mu_fixed, mesh):
    """`loss_and_grad` of a batch sharded over `mesh`'s axis "s" (all devices of all
    processes), from each device's `_batch_sums` of its own samples (`per_device`: every leaf
    stacked on a leading device axis, sharded over "s"): the sums, gradient included, are
    `psum`med and the per-sample SPR certificates all-gathered inside `shard_map`, so every
    device finishes with the same global loss and gradient (`loss_and_grad`'s up to the
    rounding of the sums).

    The per-device sums are computed outside `shard_map` (one dispatch per device): the
    checkpointed adjoint loop of diffrax/equinox (equinox ≤ 0.13.8) fails there with
    "Closure-converted function called with different dynamic arguments" (sharding
    metadata of the manual mesh on one side only; equinox PR 1261)."""
    def reduce(sums, mu_star, certifiable):
        gather = lambda x: jax.lax.all_gather(x, "s", tiled=True)
        return jax.lax.psum(jax.tree.map(lambda x: x[0], sums), "s"), gather(mu_star), gather(certifiable)

    f = jax.shard_map(reduce, mesh=mesh, in_specs=P("s"), out_specs=P(), check_vma=False)
    sums, mu_star, certifiable = f(*per_device)
    return _finish(params, consts, cfg, sums, mu_star.reshape(-1), certifiable.reshape(-1), mu_fixed)
