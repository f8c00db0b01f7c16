"""`Tuner`: the jitted step and forward evaluation of one base scenario and `[tune]`, on
one device or sharded over a mesh (package doc)."""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from .. import _distributed as _dist
from .._distributions import parse_uncertain
from .._metrics import Metrics
from .._online import OnlineResult, no_derivatives, simulate_metrics
from .._scenario import Scenario
from .._study.spr_box import search_mu_star
from .config import TuneConfig, with_tuning_options
from .._study.scenarios import DEFAULT_TUNING_UNCERTAIN, VAL_OFFSET, batch_size, index_batch, valid_samples
from .loss import (
    SampleTerms,
    _batch_sums,
    _mu_fixed,
    _weighted,
    combine,
    loss_and_grad,
    mu_star_and_certifiable,
    reduce_over_mesh,
    sample_terms,
    spr_penalty,
)
from .._study.optim import make_optimizer
from .._study.param_box import logit
from .params import Constants, apply_gains, params_to_gains


class EnsembleEval(NamedTuple):
    """Per-sample results of a forward ensemble evaluation (leading axis: samples)."""

    J: jax.Array
    terms: SampleTerms
    metrics: Metrics
    mu_star: jax.Array
    certifiable: jax.Array
    t: jax.Array
    theta: jax.Array
    u: jax.Array


class Tuner:
    """Holds the jitted step and forward evaluation for one base scenario and `[tune]`.

    `step(params, opt_state, batch)` is `eqx.filter_jit`-ed once; `trace_count` counts how
    often it has been traced (a Python side effect runs only while tracing), so a test can
    assert that nothing recompiles between steps. `devices` (default `jax.devices()`): more
    than one shards the ensembles over them (module doc).
    """

    def __init__(self, base: Scenario, cfg: TuneConfig, uncertain: dict | None = None, *, devices=None):
        self.cfg = cfg
        self.base = with_tuning_options(base, cfg)
        table = DEFAULT_TUNING_UNCERTAIN if uncertain is None else uncertain
        if cfg.tune_mu and isinstance(table, dict) and "mu" in table:
            raise ValueError("[uncertain] samples mu, but [tune] tunes it (tune_mu = true): remove one of them")
        self.spec = parse_uncertain(table, self.base, source="[uncertain]")
        self.sample_source = "default [uncertain] of jaxfin._tune" if uncertain is None else "[uncertain] of the config"
        self.optimizer = make_optimizer(cfg.optimizer, cfg.learning_rate, clip_norm=cfg.clip_norm)
        self.trace_count = 0
        self.forward_trace_count = 0

        # Devices: one (a plain vmap), or all devices of all processes (`jax.devices()`; a
        # multi-process run after `jax.distributed.initialize`): the ensembles are sharded
        # over a mesh and the gradient sums psummed (`sharded_loss_and_grad`).
        devices = list(jax.devices() if devices is None else devices)
        self.mesh = Mesh(np.asarray(devices), ("s",)) if len(devices) > 1 else None

        def _update(params, opt_state, info):
            updates, opt_state = self.optimizer.update(info.grad, opt_state, params)
            return optax.apply_updates(params, updates), opt_state, info

        def _step(params, opt_state, consts, batch):
            self.trace_count += 1  # Python side effect: runs once per (re)compilation
            return _update(params, opt_state, loss_and_grad(params, consts, cfg, batch))

        def _device_sums(params, consts, batch, real):  # one device's shard (mesh only)
            self.trace_count += 1
            return _batch_sums(params, consts, cfg, batch, real)

        def _reduce_step(params, opt_state, consts, per_device, mu_fixed):
            info = reduce_over_mesh(params, consts, cfg, per_device, mu_fixed, self.mesh)
            return _update(params, opt_state, info)

        def _forward(params, consts, batch):
            self.forward_trace_count += 1

            def one(sc):
                plant = sc.modal()  # one eigensolve per sample
                # values only: a vmap of `no_derivatives` solves runs the batch on the lane loop
                terms, m, run = sample_terms(params, consts, cfg, sc, plant, derivatives=False)
                J = _weighted(terms, consts, cfg)
                ms, cert = mu_star_and_certifiable(sc, plant)
                return J, terms, m, ms, cert, run.t, run.theta, run.u

            return EnsembleEval(*eqx.filter_vmap(one)(batch))  # on a mesh: one device's shard

        self._step = eqx.filter_jit(_step)
        self._device_sums = eqx.filter_jit(_device_sums)
        self._reduce_step = eqx.filter_jit(_reduce_step)
        self._forward = eqx.filter_jit(_forward)

    # -- placement on the mesh (no-ops on one device)
    def _replicated(self, tree):
        if self.mesh is None:
            return tree
        return _dist.global_tree(tree, NamedSharding(self.mesh, P()))

    def _sharded(self, batch: Scenario) -> tuple[Scenario, Any, int]:
        """`batch` padded (repeating its last sample) to a multiple of the device count and
        sharded over the mesh; with the mask of its real samples and its size."""
        n = batch_size(batch)
        if self.mesh is None:
            return batch, None, n
        width = self.mesh.size
        n_pad = -(-n // width) * width
        idx = np.minimum(np.arange(n_pad), n - 1)
        dyn, static = eqx.partition(batch, eqx.is_array)
        padded = eqx.combine(jax.tree.map(lambda x: np.asarray(x)[idx], dyn), static)
        sharding = NamedSharding(self.mesh, P("s"))
        return _dist.global_tree(padded, sharding), _dist.global_array(np.arange(n_pad) < n, sharding), n

    # -- ensembles
    def samples(self, start: int, n: int) -> Scenario:
        """`n` valid samples of the sweep's stream from index `start` on (`valid_samples`)."""
        return valid_samples(self.base, self.spec, self.cfg.seed, start, n)

    def train_batch(self, step: int) -> Scenario:
        n = self.cfg.n_samples
        return self.samples(step * n if self.cfg.resample else 0, n)

    def val_batch(self) -> Scenario:
        return self.samples(VAL_OFFSET, self.cfg.n_val)

    # -- parameters
    def init(self, train: Scenario, *, calib: Scenario | None = None):
        """Initial raw parameters, constants and optimizer state. μ_max comes from the
        certifiable samples of the training batch and of `calib` (if given)."""
        cfg, c = self.cfg, self.base.controller
        mu_star, certifiable = (np.asarray(x) for x in eqx.filter_vmap(mu_star_and_certifiable)(train))
        if calib is not None:
            ms_c, cert_c = (np.asarray(x) for x in eqx.filter_vmap(mu_star_and_certifiable)(calib))
            mu_star, certifiable = np.concatenate([mu_star, ms_c]), np.concatenate([certifiable, cert_c])
        if not certifiable.any():
            raise ValueError("no training sample is SPR-certifiable (unstable or some c0i*b1i <= 0): μ cannot be tuned")
        # The cap holds over the [uncertain] box, not only over the drawn samples
        # (a draw can miss the worst corner): ζ at its lowest value, the other parameters by a search (`jaxfin._study.spr_box`).
        self.spr_box = search_mu_star(self.base, self.spec, seed=cfg.seed)
        mu_max = float(min(mu_star[certifiable].min(), self.spr_box.mu_star) * (1.0 - cfg.spr_margin))
        mu0 = cfg.mu_init if cfg.mu_init is not None else float(c.mu)
        if cfg.tune_mu and not (0 < mu0 < mu_max):
            mu0 = 0.9 * mu_max if cfg.mu_init is None else mu0
            if not (0 < mu0 < mu_max):
                raise ValueError(f"tune.mu_init = {cfg.mu_init!r} is not in (0, mu_max = {mu_max:.6g}) [1/s]")
        params: dict = {}
        if cfg.tune_mu:
            params["a_mu"] = jnp.asarray(logit(mu0 / mu_max))
        G = np.asarray(c.Gamma)
        if cfg.gamma == "diagonal":
            d = np.diag(G)
            if np.any(d <= 0):
                raise ValueError(f"controller.Gamma diagonal {d.tolist()} must be > 0 to tune log Γ")
            params["log_gamma"] = jnp.log(jnp.asarray(d))
        elif cfg.gamma == "scalar":
            d = float(np.mean(np.diag(G)))
            if d <= 0:
                raise ValueError(f"controller.Gamma = {G.tolist()} must have a positive diagonal to tune log Γ")
            params["log_gamma"] = jnp.asarray(math.log(d))
        if cfg.tune_nu0:
            params["nu0"] = jnp.zeros(3)
        if cfg.tune_gamma_p:
            gp = float(np.mean(np.diag(np.asarray(c.Gamma_p))))
            params["log_gamma_p"] = jnp.asarray(math.log(gp if gp > 0 else cfg.gamma_p_init))
        consts = Constants(
            mu_max=jnp.asarray(mu_max),
            E0=jnp.asarray(1.0),
            U0=jnp.asarray(1.0),
            base_nu0=c.nu0,
            base_gamma=c.Gamma,
            base_gamma_p=c.Gamma_p,
        )
        # Strong float64 leaves: a weak-typed leaf would change type after the first update
        # (or when the normalizers are filled in) and force a second compilation.
        f64 = lambda t: jax.tree.map(lambda x: jnp.asarray(x, dtype=jnp.float64), t)
        params, consts = f64(params), f64(consts)
        # Normalizers: the ensemble means of the terms at the start (dimensionless weights).
        ev = self.forward(params, consts, train)
        ok = np.asarray(ev.terms.ok)
        if not ok.any():
            raise ValueError("every training sample failed to solve at the initial gains")
        E0 = float(np.mean(np.asarray(ev.terms.E)[ok]))
        U0 = float(np.mean(np.asarray(ev.terms.U)[ok]))
        consts = f64(consts._replace(E0=E0 if E0 > 0 else 1.0, U0=U0 if U0 > 0 else 1.0))
        return params, consts, self.optimizer.init(params)

    def step(self, params, opt_state, consts, batch):
        if self.mesh is None:
            return self._step(params, opt_state, consts, batch)
        try:
            return jax.block_until_ready(self._mesh_step(params, opt_state, consts, batch))
        except Exception as e:
            if _dist.is_lost_peer(e):
                raise _dist.lost(e, "a tuning step") from None
            raise

    def _mesh_step(self, params, opt_state, consts, batch):
        """The step over the mesh: each local device differentiates its shard (own dispatch),
        then one jitted `shard_map` psums the sums and applies the update (replicated)."""
        mu_fixed = _mu_fixed(self.cfg, batch)
        sharded, real, _ = self._sharded(batch)
        rep = self._replicated
        params, opt_state, consts, mu_fixed = rep(params), rep(opt_state), rep(consts), rep(mu_fixed)
        on = _dist.local_part
        devices = self._local_devices()
        outs = [self._device_sums(on(params, d), on(consts, d), on(sharded, d), on(real, d)) for d in devices]
        stacked = _dist.stack_over_mesh(outs, devices, NamedSharding(self.mesh, P("s")))
        return self._reduce_step(params, opt_state, consts, stacked, mu_fixed)

    def forward(self, params, consts, batch) -> EnsembleEval:
        """Per-sample results of `batch` (numpy on every process when sharded)."""
        if self.mesh is None:
            return self._forward(params, consts, batch)
        sharded, _, n = self._sharded(batch)
        params, consts = self._replicated(params), self._replicated(consts)
        devices = self._local_devices()
        on = _dist.local_part
        outs = [self._forward(on(params, d), on(consts, d), on(sharded, d)) for d in devices]
        stacked = _dist.stack_over_mesh(outs, devices, NamedSharding(self.mesh, P("s")))
        ev = _dist.gather(stacked)  # (devices, samples per device, ...) in sample order
        return jax.tree.map(lambda x: x.reshape(-1, *x.shape[2:])[:n], ev)

    def _local_devices(self) -> list:
        """This process's devices of the mesh, in mesh order."""
        return [d for d in self.mesh.devices.reshape(-1) if d.process_index == jax.process_index()]

    def nominal_run(self, params, consts) -> OnlineResult:
        """The nominal scenario (no sampled parameter) at the given parameters, with θ and u on
        the tuning save grid (`n_save` points, read from the dense output): the figure's
        trajectories. One compilation serves every call (the gains are array leaves)."""
        local = lambda t: jax.tree.map(lambda x: jnp.asarray(np.asarray(x)), t)  # off the mesh: this process
        sc = apply_gains(self.base, self.gains(local(params), local(consts)))
        return simulate_metrics(no_derivatives(sc), self.base.options.n_save)

    def gains(self, params, consts) -> dict:
        return params_to_gains(params, consts, self.cfg, self.base.controller.mu)

    def loss(self, params, consts, batch) -> float:
        """The training loss from a forward evaluation (the same formula as the step)."""
        ev = self.forward(params, consts, batch)
        pen = spr_penalty(params, consts, self.cfg, ev.mu_star, ev.certifiable)
        ok = ev.terms.ok & jnp.isfinite(ev.J)
        return float(combine(ev.J, ok, pen, self.cfg)[0])

    def evaluate(self, params, consts, batch, chunk: int) -> EnsembleEval:
        """Forward evaluation in chunks of `chunk` samples (the padded last chunk repeats
        its final sample), so any ensemble size reuses one compilation."""
        n = batch_size(batch)
        outs = []
        for start in range(0, n, chunk):
            idx = np.minimum(np.arange(start, start + chunk), n - 1)
            outs.append(self.forward(params, consts, index_batch(batch, jnp.asarray(idx))))
        cat = jax.tree.map(lambda *xs: np.concatenate([np.asarray(x) for x in xs])[:n], *outs)
        return cat

