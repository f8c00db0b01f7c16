"""Gradient-based tuning of the CGT gains μ and Γ (optionally ν̂(0), Γ_p) over an uncertain
ensemble, by differentiating through the ODE solve (optax).

The loss, for a batch of scenarios s_1..s_N (same distributions as the sweep):

    L(p) = mean_{i ok} [ w_e·E_i(p)/E_0 + w_u·U_i(p)/U_0 ] + w_spr·P(p)

- E_i: ∫(θ − θ_cmd)² dt (objective `"command"`) or ∫(θ − θ_ref)² dt (objective
  `"reference"`, the tracking error of the reference angle trajectory; the natural target of
  the `"angle"` reading, docs/model.md §6), on the save grid (trapezoid) up to the horizon T.
- U_i: ∫u² dt (`voltage = "ise_u"`) or a smooth peak voltage, the p-norm
  max|u|·(mean (|u|/max|u|)^p)^(1/p) (`voltage = "peak"`; → max|u| as p → ∞).
- E_0, U_0: the ensemble means at the initial parameters, so the weights are dimensionless.
- P: the SPR penalty (eqs 24-28, docs/model.md §5). With g_i = μ/(μ*_i(1 − margin)) − 1 it is
  τ·softplus(smoothmax_i(g_i)/τ) where smoothmax is τ·logsumexp(·/τ) ≥ max: a smooth hinge
  on the worst sample, so the condition is enforced for every sample, not on average.

Parameterization (raw, unconstrained → user units):
- μ = μ_max·sigmoid(a), μ_max = min_i μ*_i·(1 − margin) over the training ensemble (a fixed
  ensemble is then SPR by construction; with fresh samples the penalty covers new ones).
- Γ = diag(exp(l)) with l ∈ R³ (`gamma = "diagonal"`) or Γ = exp(l)·I (`"scalar"`), or fixed.
- ν̂(0) = ν̂(0)_init + nu0_scale·n (optional); Γ_p = exp(l_p)·I (optional, needs Γ_p > 0).

Failed samples: a sample whose solve did not succeed (diffrax `throw=False` result code) or
whose loss or per-sample gradient is not finite is dropped from the mean by a mask (its
gradient is zeroed with `where` on the gradient itself, so NaNs cannot leak) and counted
in `StepInfo.n_failed`.

Devices and processes: with more than one device (`jax.devices()`: all local devices, and
after `jax.distributed.initialize` those of every process) the ensembles are padded to a
multiple of the device count (padding masked out) and sharded over a 1-D mesh. Each device
evaluates its own shard (one jitted dispatch per device, no collective inside the solve);
forward results are all-gathered; for a step each device sums its samples' masked losses
and gradients, then one `shard_map` `psum`s the sums and all-gathers the per-sample μ* for
the SPR penalty (`reduce_over_mesh`), so every process applies the same update, equal to
the one-device step up to rounding. (The solves stay outside `shard_map`: see
`reduce_over_mesh` for the equinox limitation; lineax ≤ 0.1.1 fails there too.)

Gradients use the solver's adjoint: `DiffraxSolver` defaults to diffrax's
`RecursiveCheckpointAdjoint` (discretise-then-optimise, exact gradients of the discrete
solve), which is what the finite-difference test checks.
"""

from __future__ import annotations

import math
import sys
import time
from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.flatten_util import ravel_pytree
from jax.sharding import Mesh

from . import _distributed as _dist
from ._metrics import Metrics
from ._online import forward_mode, simulate_metrics
from ._modal import spr_certificate
from ._scenario import Scenario, SimulationOptions

OBJECTIVES = ("command", "reference")
VOLTAGE_TERMS = ("ise_u", "peak")
GAMMA_MODES = ("diagonal", "scalar", "fixed")
OPTIMIZERS = ("adam", "adamw", "sgd", "rmsprop", "adabelief", "lion", "nadam")


# --------------------------------------------------------------------------- configuration


class TuneConfig(eqx.Module):
    """The `[tune]` table (all static: it fixes the compiled step).

    **Fields:**
    - `objective`: `"command"` (∫(θ−θ_cmd)²) or `"reference"` (∫(θ−θ_ref)²); None picks
      `"command"` for the `"paper"` reading and `"reference"` for `"angle"`.
    - `w_e`, `w_u`: weights of the tracking and voltage terms (each normalized by its
      initial ensemble mean). `voltage`: `"ise_u"` or `"peak"`; `peak_p`: p of the p-norm.
    - `spr_margin`: relative margin m: μ < μ*·(1 − m). `w_spr`, `spr_tau`: penalty weight and
      smoothing (in units of the relative violation g).
    - `tune_mu`, `gamma` (`"diagonal"`/`"scalar"`/`"fixed"`), `tune_nu0`, `tune_gamma_p`;
      `mu_init` [1/s] (None: the scenario's μ, or 0.9·μ_max if that is not below μ_max);
      `nu0_scale` [V per unit raw]; `gamma_p_init` (used when the scenario's Γ_p is 0).
    - `optimizer` (optax name), `learning_rate`, `clip_norm` (global-norm clipping; 0: off).
    - `steps`, `n_samples` (training), `n_val` (validation), `seed`, `resample` (fresh
      training samples each step instead of a fixed ensemble), `n_calib`: size of an extra
      draw (disjoint indices, eigenvalues only: cheap) whose lowest μ* also bounds μ_max, so
      that held-out samples from a bounded distribution are SPR too (0: training only).
    - `T` [s], `n_save`: horizon and save grid for tuning (None: `[simulation]`'s).
    - `solver`: `"scenario"` (the scenario's solver), `"rosenbrock"` (jaxfin's structured
      RODAS4) or a diffrax solver class name (e.g. `"Tsit5"`: explicit, several times faster
      than Kvaerno5 for the coarse meshes used here).
    """

    objective: str | None = eqx.field(default=None, static=True)
    w_e: float = eqx.field(default=1.0, static=True)
    w_u: float = eqx.field(default=0.1, static=True)
    voltage: str = eqx.field(default="ise_u", static=True)
    peak_p: float = eqx.field(default=8.0, static=True)
    spr_margin: float = eqx.field(default=0.02, static=True)
    w_spr: float = eqx.field(default=10.0, static=True)
    spr_tau: float = eqx.field(default=0.01, static=True)
    tune_mu: bool = eqx.field(default=True, static=True)
    gamma: str = eqx.field(default="diagonal", static=True)
    tune_nu0: bool = eqx.field(default=False, static=True)
    tune_gamma_p: bool = eqx.field(default=False, static=True)
    mu_init: float | None = eqx.field(default=None, static=True)
    nu0_scale: float = eqx.field(default=10.0, static=True)
    gamma_p_init: float = eqx.field(default=1e4, static=True)
    optimizer: str = eqx.field(default="adam", static=True)
    learning_rate: float = eqx.field(default=0.1, static=True)
    clip_norm: float = eqx.field(default=1.0, static=True)
    steps: int = eqx.field(default=20, static=True)
    n_samples: int = eqx.field(default=4, static=True)
    n_val: int = eqx.field(default=8, static=True)
    seed: int = eqx.field(default=0, static=True)
    resample: bool = eqx.field(default=False, static=True)
    n_calib: int = eqx.field(default=256, static=True)
    T: float | None = eqx.field(default=None, static=True)
    n_save: int | None = eqx.field(default=None, static=True)
    solver: str = eqx.field(default="scenario", static=True)

    def __check_init__(self):
        _choice("tune.objective", self.objective, OBJECTIVES + (None,))
        _choice("tune.voltage", self.voltage, VOLTAGE_TERMS)
        _choice("tune.gamma", self.gamma, GAMMA_MODES)
        _choice("tune.optimizer", self.optimizer, OPTIMIZERS)
        for name in ("w_e", "w_u", "w_spr", "clip_norm"):
            if not (getattr(self, name) >= 0 and math.isfinite(getattr(self, name))):
                raise ValueError(f"tune.{name} = {getattr(self, name)!r}: must be a finite number ≥ 0")
        for name in ("learning_rate", "spr_tau", "nu0_scale", "gamma_p_init"):
            if not (getattr(self, name) > 0 and math.isfinite(getattr(self, name))):
                raise ValueError(f"tune.{name} = {getattr(self, name)!r}: must be a finite number > 0")
        if not (0.0 <= self.spr_margin < 1.0):
            raise ValueError(f"tune.spr_margin = {self.spr_margin!r}: must be in [0, 1)")
        if not self.peak_p >= 1.0:
            raise ValueError(f"tune.peak_p = {self.peak_p!r}: must be ≥ 1")
        for name, low in (("steps", 1), ("n_samples", 1), ("n_val", 1), ("n_calib", 0)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < low:
                raise ValueError(f"tune.{name} = {v!r}: must be an integer ≥ {low}")
        if self.T is not None and not (self.T > 0 and math.isfinite(self.T)):
            raise ValueError(f"tune.T = {self.T!r}: must be finite and > 0 [s]")
        if self.n_save is not None and (isinstance(self.n_save, bool) or self.n_save < 2):
            raise ValueError(f"tune.n_save = {self.n_save!r}: must be an integer ≥ 2")
        if self.mu_init is not None and not (self.mu_init > 0):
            raise ValueError(f"tune.mu_init = {self.mu_init!r}: must be > 0 [1/s]")
        if not (self.tune_mu or self.gamma != "fixed" or self.tune_nu0 or self.tune_gamma_p):
            raise ValueError("[tune] tunes nothing: set tune_mu, gamma, tune_nu0 or tune_gamma_p")
        if self.solver not in ("scenario", "rosenbrock"):
            import diffrax

            cls = getattr(diffrax, self.solver, None)
            if not (isinstance(cls, type) and issubclass(cls, diffrax.AbstractSolver)):
                raise ValueError(f"tune.solver = {self.solver!r}: must be 'scenario', 'rosenbrock' (jaxfin's structured RODAS4) or a diffrax solver name (e.g. 'Tsit5', 'Kvaerno5')")


def _choice(name, value, options):
    if value not in options:
        shown = ", ".join(repr(o) for o in options if o is not None)
        raise ValueError(f"{name} = {value!r}: must be one of {shown}")


_TUNE_KEYS = {f: (TuneConfig.__dataclass_fields__[f]) for f in TuneConfig.__dataclass_fields__}
_INT_KEYS = ("steps", "n_samples", "n_val", "seed", "n_save", "n_calib")
_BOOL_KEYS = ("tune_mu", "tune_nu0", "tune_gamma_p", "resample")
_STR_KEYS = ("objective", "voltage", "gamma", "optimizer", "solver")


def tune_config_from_dict(table: dict, **overrides) -> TuneConfig:
    """Validate a `[tune]` table (unknown keys and wrong types are errors naming the key)."""
    import difflib

    data = dict(table)
    data.update({k: v for k, v in overrides.items() if v is not None})
    for key, value in data.items():
        if key not in _TUNE_KEYS:
            close = difflib.get_close_matches(key, list(_TUNE_KEYS), n=1, cutoff=0.6)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise ValueError(f"unknown key {key!r} in [tune]{hint}; valid keys: {', '.join(sorted(_TUNE_KEYS))}")
        if key in _BOOL_KEYS:
            ok = isinstance(value, bool)
        elif key in _INT_KEYS:
            ok = isinstance(value, int) and not isinstance(value, bool)
        elif key in _STR_KEYS:
            ok = isinstance(value, str)
        else:
            ok = isinstance(value, (int, float)) and not isinstance(value, bool)
            if ok:
                data[key] = float(value)
        if not ok:
            raise TypeError(f"tune.{key} = {value!r} has type {type(value).__name__}: wrong type")
    return TuneConfig(**data)


# --------------------------------------------------------------------------- ensembles


def stack_scenarios(scenarios) -> Scenario:
    """Stack scenarios with identical static structure into one batched `Scenario` (every
    array leaf gets a leading sample axis). **Raises:** `ValueError` if the static parts
    (n_elements, reference, solver, options) differ."""
    scenarios = list(scenarios)
    dyn, static = zip(*(eqx.partition(s, eqx.is_array) for s in scenarios))
    for s in static[1:]:
        if jax.tree.structure(s) != jax.tree.structure(static[0]) or s != static[0]:
            raise ValueError("cannot stack scenarios whose static fields (n_elements, reference, options) differ")
    return eqx.combine(jax.tree.map(lambda *xs: jnp.stack(xs), *dyn), static[0])


def batch_size(batch: Scenario) -> int:
    return int(jnp.shape(batch.alpha_deg)[0])


def index_batch(batch: Scenario, idx) -> Scenario:
    dyn, static = eqx.partition(batch, eqx.is_array)
    return eqx.combine(jax.tree.map(lambda x: x[idx], dyn), static)


def with_tuning_options(sc: Scenario, cfg: TuneConfig) -> Scenario:
    """The scenario with the tuning horizon, save grid and solver."""
    o = sc.options
    solver = o.solver
    if cfg.solver == "rosenbrock":
        from ._solver.rosenbrock import RosenbrockSolver

        solver = RosenbrockSolver()
    elif cfg.solver != "scenario":
        import diffrax

        from ._solver import DiffraxSolver

        solver = DiffraxSolver(solver=getattr(diffrax, cfg.solver)())
    T = float(cfg.T) if cfg.T is not None else o.T
    n_save = cfg.n_save if cfg.n_save is not None else (o.n_save if cfg.T is None else max(2, int(round(100 * T)) + 1))
    opts = SimulationOptions(T=T, n_save=n_save, rtol=o.rtol, atol=o.atol, max_steps=o.max_steps, solver=solver)
    return eqx.tree_at(lambda s: s.options, sc, opts)


# Used when the config has no [uncertain] table (same syntax as the sweep's).
DEFAULT_UNCERTAIN = {
    "zeta": {"dist": "uniform", "rel_low": -0.2, "rel_high": 0.2},
    "alpha_deg": {"dist": "uniform", "low": -10.0, "high": 10.0},
    "J_f": {"dist": "uniform", "rel_low": -0.1, "rel_high": 0.1},
}
# Disjoint index ranges of the sweep's sample stream (jax.random.key(seed), sample i):
# training starts at 0 (the sweep's own first samples), validation and the μ_max
# calibration draw far away, so the held-out set never overlaps a training set.
VAL_OFFSET = 1 << 30
CALIB_OFFSET = 1 << 29


def sample_ensemble(base: Scenario, spec, seed: int, indices) -> tuple[Scenario, np.ndarray]:
    """The samples `indices` of the sweep's ensemble (`jaxfin._distributions`: sample i
    depends only on the seed and i), as one batched `Scenario`, keeping only valid draws.

    **Returns:** `(batch, kept_indices)`.
    """
    from ._distributions import apply_parameters, parameters_valid, sample_parameters

    idx = jnp.asarray(np.asarray(indices, dtype=np.int64))
    draws = sample_parameters(spec, jax.random.key(seed), idx)
    valid = np.asarray(parameters_valid(draws))
    keep = np.flatnonzero(valid)
    draws = {k: jnp.asarray(np.asarray(v)[keep]) for k, v in draws.items()}
    batch = eqx.filter_vmap(lambda p: apply_parameters(base, p))(draws)
    return batch, np.asarray(indices)[keep]


# --------------------------------------------------------------------------- parameters


class Constants(NamedTuple):
    """Per-run constants of the loss (arrays, so changing them never recompiles)."""

    mu_max: jax.Array  # () [1/s], upper end of the μ map
    E0: jax.Array  # () normalizer of the tracking term
    U0: jax.Array  # () normalizer of the voltage term
    base_nu0: jax.Array  # (3,) ν̂(0) at the start [V/(rad/s), ...]
    base_gamma: jax.Array  # (3, 3) Γ of the scenario (used when gamma = "fixed")
    base_gamma_p: jax.Array  # (3, 3)


def _logit(x):
    return math.log(x / (1.0 - x))


def params_to_gains(params: dict, consts: Constants, cfg: TuneConfig, mu_fixed) -> dict:
    """Raw parameters → user units: μ [1/s], Γ (3, 3), ν̂(0) (3,), Γ_p (3, 3)."""
    mu = consts.mu_max * jax.nn.sigmoid(params["a_mu"]) if cfg.tune_mu else mu_fixed
    if cfg.gamma == "diagonal":
        Gamma = jnp.diag(jnp.exp(params["log_gamma"]))
    elif cfg.gamma == "scalar":
        Gamma = jnp.exp(params["log_gamma"]) * jnp.eye(3)
    else:
        Gamma = consts.base_gamma
    nu0 = consts.base_nu0 + cfg.nu0_scale * params["nu0"] if cfg.tune_nu0 else consts.base_nu0
    Gamma_p = jnp.exp(params["log_gamma_p"]) * jnp.eye(3) if cfg.tune_gamma_p else consts.base_gamma_p
    return {"mu": mu, "Gamma": Gamma, "nu0": nu0, "Gamma_p": Gamma_p}


def apply_gains(sc: Scenario, gains: dict) -> Scenario:
    # tree_at skips __check_init__, which is what we want under tracing: the map keeps the
    # values valid (μ > 0, Γ_p ≥ 0) by construction.
    c = sc.controller
    return eqx.tree_at(
        lambda s: (s.controller.mu, s.controller.Gamma, s.controller.nu0, s.controller.Gamma_p),
        sc,
        (jnp.asarray(gains["mu"], c.mu.dtype), gains["Gamma"], gains["nu0"], gains["Gamma_p"]),
    )


def gains_to_user(gains: dict) -> dict:
    G = np.asarray(gains["Gamma"])
    Gp = np.asarray(gains["Gamma_p"])
    return {
        "mu": float(gains["mu"]),
        "Gamma_diag": np.diag(G).tolist(),
        "Gamma": G.tolist(),
        "nu0": np.asarray(gains["nu0"]).tolist(),
        "Gamma_p_diag": np.diag(Gp).tolist(),
    }


# --------------------------------------------------------------------------- loss


def smooth_peak(u, p: float):
    """max|u|·(mean (|u|/max|u|)^p)^(1/p): a smooth peak (p-norm; ≤ max|u|, → it as p → ∞)."""
    a = jnp.abs(u)
    m = jax.lax.stop_gradient(jnp.maximum(jnp.max(a), 1e-300))
    return m * jnp.mean((a / m) ** p) ** (1.0 / p)


class SampleTerms(NamedTuple):
    E: jax.Array  # tracking term [rad²·s]
    U: jax.Array  # voltage term [V²·s] or [V]
    ok: jax.Array  # solve succeeded and terms finite


def _objective(cfg: TuneConfig, sc: Scenario) -> str:
    if cfg.objective is not None:
        return cfg.objective
    return "command" if sc.controller.reference == "paper" else "reference"


def sample_terms(params, consts, cfg, sc: Scenario, plant=None) -> tuple[SampleTerms, Metrics, Any]:
    """Simulate one (unbatched) sample at the given raw parameters, metrics online
    (`simulate_metrics`; `plant` = `sc.modal()` when the caller has it: the gains do not
    change the plant). The smooth peak is taken over the run's θ/u grid of `n_save` points."""
    gains = params_to_gains(params, consts, cfg, sc.controller.mu)
    n_grid = sc.options.n_save if cfg.voltage == "peak" else 2
    run = simulate_metrics(forward_mode(apply_gains(sc, gains)), n_grid, plant=plant)
    m = run.metrics
    E = m.ise_theta if _objective(cfg, sc) == "command" else m.ise_ref
    U = m.ise_u if cfg.voltage == "ise_u" else smooth_peak(run.u, cfg.peak_p)
    ok = run.ok & jnp.isfinite(E) & jnp.isfinite(U)
    return SampleTerms(E=E, U=U, ok=ok), m, run


def _weighted(terms: SampleTerms, consts, cfg):
    return cfg.w_e * terms.E / consts.E0 + cfg.w_u * terms.U / consts.U0


def _sample_loss(params, consts, cfg, sc, plant=None):
    terms, _, _ = sample_terms(params, consts, cfg, sc, plant)
    return _weighted(terms, consts, cfg), terms


def value_and_jacfwd(f, params):
    """(f(params), ∂f/∂params, aux) for scalar f with aux, in forward mode: one `jax.jvp` per
    raw parameter, batched with `vmap` (the primal is shared). For the few tuned gains this is
    several times cheaper than reverse mode through the checkpointed loop
    (`benchmarks/README.md`)."""
    flat, unravel = ravel_pytree(params)

    def jvp(v):
        return jax.jvp(lambda x: f(unravel(x)), (flat,), (v,), has_aux=True)

    value, tangents, aux = jax.vmap(jvp, out_axes=(None, 0, None))(jnp.eye(flat.shape[0], dtype=flat.dtype))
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


def mu_star_of(sc: Scenario, plant=None):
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


class StepInfo(NamedTuple):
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
        J, g, terms = value_and_jacfwd(lambda p: _sample_loss(p, consts, cfg, sc, plant), params)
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


def _finish(params, consts, cfg, sums: _Sums, mu_star, certifiable, mu_fixed) -> StepInfo:
    """The ensemble loss and gradient from the (global) sums and per-sample certificates."""
    n_ok = jnp.maximum(sums.n_ok, 1)
    g_data = jax.tree.map(lambda x: x / n_ok, sums.grad)
    pen, g_pen = jax.value_and_grad(spr_penalty)(params, consts, cfg, mu_star, certifiable)
    grad = jax.tree.map(lambda a, b: a + cfg.w_spr * b, g_data, g_pen)
    data = sums.J / n_ok
    loss = data + cfg.w_spr * pen  # = combine(J, ok, pen, cfg)
    gains = params_to_gains(params, consts, cfg, mu_fixed)
    gn = optax.global_norm(grad)
    return StepInfo(loss=loss, data_loss=data, penalty=pen, n_failed=sums.n_failed, grad=grad, grad_norm=gn, gains=gains)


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
    from jax.sharding import PartitionSpec as P

    def reduce(sums, mu_star, certifiable):
        gather = lambda x: jax.lax.all_gather(x, "s", tiled=True)
        return jax.lax.psum(jax.tree.map(lambda x: x[0], sums), "s"), gather(mu_star), gather(certifiable)

    f = jax.shard_map(reduce, mesh=mesh, in_specs=P("s"), out_specs=P(), check_vma=False)
    sums, mu_star, certifiable = f(*per_device)
    return _finish(params, consts, cfg, sums, mu_star.reshape(-1), certifiable.reshape(-1), mu_fixed)


def make_optimizer(cfg: TuneConfig) -> optax.GradientTransformation:
    opt = getattr(optax, cfg.optimizer)(cfg.learning_rate)
    return optax.chain(optax.clip_by_global_norm(cfg.clip_norm), opt) if cfg.clip_norm > 0 else opt


# --------------------------------------------------------------------------- the tuner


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
        from ._distributions import parse_uncertain

        self.cfg = cfg
        self.base = with_tuning_options(base, cfg)
        table = DEFAULT_UNCERTAIN if uncertain is None else uncertain
        if cfg.tune_mu and isinstance(table, dict) and "mu" in table:
            raise ValueError("[uncertain] samples mu, but [tune] tunes it (tune_mu = true): remove one of them")
        self.spec = parse_uncertain(table, self.base, source="[uncertain]")
        self.sample_source = "default [uncertain] of jaxfin._tune" if uncertain is None else "[uncertain] of the config"
        self.optimizer = make_optimizer(cfg)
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
                terms, m, run = sample_terms(params, consts, cfg, sc, plant)  # one solve per sample
                J = _weighted(terms, consts, cfg)
                ms, cert = mu_star_of(sc, plant)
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
        from jax.sharding import NamedSharding, PartitionSpec as P

        return _dist.global_tree(tree, NamedSharding(self.mesh, P()))

    def _sharded(self, batch: Scenario) -> tuple[Scenario, Any, int]:
        """`batch` padded (repeating its last sample) to a multiple of the device count and
        sharded over the mesh; with the mask of its real samples and its size."""
        n = batch_size(batch)
        if self.mesh is None:
            return batch, None, n
        from jax.sharding import NamedSharding, PartitionSpec as P

        width = self.mesh.size
        n_pad = -(-n // width) * width
        idx = np.minimum(np.arange(n_pad), n - 1)
        dyn, static = eqx.partition(batch, eqx.is_array)
        padded = eqx.combine(jax.tree.map(lambda x: np.asarray(x)[idx], dyn), static)
        sharding = NamedSharding(self.mesh, P("s"))
        return _dist.global_tree(padded, sharding), _dist.global_array(np.arange(n_pad) < n, sharding), n

    # -- ensembles
    def samples(self, start: int, n: int) -> Scenario:
        """`n` valid samples of the sweep's stream from index `start` on (invalid draws,
        e.g. a normal E_b < 0, are skipped deterministically)."""
        got, kept, k = [], 0, start
        while kept < n:
            want = 2 * (n - kept) + 4
            b, idx = sample_ensemble(self.base, self.spec, self.cfg.seed, range(k, k + want))
            got.append(b)
            kept += idx.size
            k += want
            if k - start > 100 * n + 100:
                raise ValueError("the [uncertain] distributions give almost no valid samples")
        dyn = [eqx.partition(b, eqx.is_array) for b in got]
        static = dyn[0][1]
        cat = jax.tree.map(lambda *xs: jnp.concatenate(xs)[:n], *[d for d, _ in dyn])
        return eqx.combine(cat, static)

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
        mu_star, certifiable = (np.asarray(x) for x in eqx.filter_vmap(mu_star_of)(train))
        if calib is not None:
            ms_c, cert_c = (np.asarray(x) for x in eqx.filter_vmap(mu_star_of)(calib))
            mu_star, certifiable = np.concatenate([mu_star, ms_c]), np.concatenate([certifiable, cert_c])
        if not certifiable.any():
            raise ValueError("no training sample is SPR-certifiable (unstable or some c0i*b1i <= 0): μ cannot be tuned")
        mu_max = float(mu_star[certifiable].min() * (1.0 - cfg.spr_margin))
        mu0 = cfg.mu_init if cfg.mu_init is not None else float(c.mu)
        if cfg.tune_mu and not (0 < mu0 < mu_max):
            mu0 = 0.9 * mu_max if cfg.mu_init is None else mu0
            if not (0 < mu0 < mu_max):
                raise ValueError(f"tune.mu_init = {cfg.mu_init!r} is not in (0, mu_max = {mu_max:.6g}) [1/s]")
        params: dict = {}
        if cfg.tune_mu:
            params["a_mu"] = jnp.asarray(_logit(mu0 / mu_max))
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
        from jax.sharding import NamedSharding, PartitionSpec as P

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
        from jax.sharding import NamedSharding, PartitionSpec as P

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


# --------------------------------------------------------------------------- the run


def _summary(ev: EnsembleEval, mu: float) -> dict:
    ok = np.asarray(ev.terms.ok)
    m = ev.metrics

    def stats(x):
        """Mean and 95th percentile over the finished samples; a time never reached (NaN
        settling, see `jaxfin.Metrics`) is counted apart in `n_not_reached`, not averaged."""
        x = np.asarray(x, dtype=float)[ok]
        reached = x[np.isfinite(x)]
        out = {"mean": float("nan"), "p95": float("nan")}
        if reached.size:
            out = {"mean": float(np.mean(reached)), "p95": float(np.percentile(reached, 95))}
        if reached.size < x.size:
            out["n_not_reached"] = int(x.size - reached.size)
        return out

    mu_star = np.asarray(ev.mu_star)
    cert = np.asarray(ev.certifiable)
    margin = mu_star - mu
    return {
        "n": int(ok.size),
        "n_failed": int((~ok).sum()),
        "loss_terms": {"E": stats(ev.terms.E), "U": stats(ev.terms.U)},
        "J_mean": float(np.mean(np.asarray(ev.J)[ok])) if ok.any() else float("nan"),
        "ise_theta": stats(m.ise_theta),
        "ise_ref": stats(m.ise_ref),
        "settling_time": stats(m.settling_time),
        "peak_voltage": stats(m.peak_voltage),
        "ise_u": stats(m.ise_u),
        "spr": {
            "mu": mu,
            "min_mu_star": float(mu_star.min()),
            "min_margin": float(margin.min()),
            "n_spr_ok": int(((margin > 0) & cert).sum()),
            "n_not_certifiable": int((~cert).sum()),
        },
    }


class _LossBar:
    """The sweep's progress bar (`jaxfin._progress.Progress`, stderr, only on a TTY) with
    the current loss in its label."""

    def __init__(self, total: int, enabled: bool | None = None):
        from ._progress import Progress

        self.bar = Progress(total=total, label="tune", unit="steps", enabled=enabled)

    def update(self, loss: float) -> None:
        self.bar.label = f"tune loss {loss:.6g}"
        self.bar.update(1)

    def close(self) -> None:
        self.bar.close()


def run_tuning(tuner: Tuner, *, progress: bool | None = None, log=None) -> dict:
    """Tune, then evaluate on the held-out validation ensemble. **Returns** a JSON-able dict
    (also the contents of `tune.json`) plus `_trajectories` for the figure."""
    cfg = tuner.cfg
    log = log or (lambda *a: None)
    train = tuner.train_batch(0)
    val = tuner.val_batch()
    calib = None
    if cfg.n_calib > 0:  # μ_max also from a larger draw; the penalty covers the rest
        calib = tuner.samples(CALIB_OFFSET, cfg.n_calib)
    params0, consts, opt_state = tuner.init(train, calib=calib)
    chunk = cfg.n_samples

    # Forward cost: one jitted ensemble evaluation of the training batch (compiled in init).
    reps = []
    for _ in range(3):  # median of 3: the machine may be shared
        t0 = time.perf_counter()
        jax.block_until_ready(tuner.forward(params0, consts, train))
        reps.append(time.perf_counter() - t0)
    t_forward = float(np.median(reps))

    nominal = stack_scenarios([tuner.base] * chunk)
    gains0 = tuner.gains(params0, consts)
    scenario_gains = {
        "mu": tuner.base.controller.mu,
        "Gamma": tuner.base.controller.Gamma,
        "nu0": tuner.base.controller.nu0,
        "Gamma_p": tuner.base.controller.Gamma_p,
    }
    log(f"ensemble: {tuner.sample_source}; mu_max = {float(consts.mu_max):.6g} 1/s; evaluating validation before tuning")
    val_scn = tuner.evaluate(*params_for_gains(cfg, consts, scenario_gains), val, chunk)
    val0 = tuner.evaluate(params0, consts, val, chunk)
    nom0 = tuner.evaluate(params0, consts, nominal, chunk)

    losses, penalties, failed, times, gains_hist = [], [], [], [], []
    params, best = params0, None
    bar = _LossBar(cfg.steps, enabled=progress) if progress is not False else None
    t_compile = None
    for k in range(cfg.steps):
        batch = train if not cfg.resample else tuner.train_batch(k)
        t0 = time.perf_counter()
        new_params, opt_state, info = tuner.step(params, opt_state, consts, batch)
        jax.block_until_ready((new_params, info.loss))
        dt = time.perf_counter() - t0
        if k == 0:
            t_compile = dt
        else:
            times.append(dt)
        loss = float(info.loss)
        losses.append(loss)
        penalties.append(float(info.penalty))
        failed.append(int(info.n_failed))
        gains_hist.append(gains_to_user(info.gains))
        if math.isfinite(loss) and (best is None or loss < best[0]):
            best = (loss, params)
        params = new_params
        if bar is not None:
            bar.update(loss)
    if bar is not None:
        bar.close()
    # The final parameters' loss (the last update is not yet evaluated by a step).
    final_loss = tuner.loss(params, consts, train) if not cfg.resample else float("nan")
    if best is not None and math.isfinite(final_loss) and best[0] < final_loss:
        params = best[1]  # keep the best iterate seen on the training ensemble
        final_loss = best[0]
    gains1 = tuner.gains(params, consts)
    val1 = tuner.evaluate(params, consts, val, chunk)
    nom1 = tuner.evaluate(params, consts, nominal, chunk)
    # What the SPR cap costs: the tuned Γ with μ doubled past the cap (a forward probe).
    probe_gains = dict(gains1, mu=2.0 * consts.mu_max)
    probe = tuner.evaluate(*params_for_gains(cfg, consts, probe_gains), val, chunk) if cfg.tune_mu else None

    t_step = float(np.median(times)) if times else float("nan")
    mu0, mu1 = float(gains0["mu"]), float(gains1["mu"])
    out = {
        "config": {k: getattr(cfg, k) for k in TuneConfig.__dataclass_fields__},
        "objective": _objective(cfg, tuner.base),
        "reference": tuner.base.controller.reference,
        "ensemble": tuner.sample_source,
        "uncertain": tuner.spec.describe(),
        "mu_max": float(consts.mu_max),
        "normalizers": {"E0": float(consts.E0), "U0": float(consts.U0)},
        "scenario_gains": gains_to_user(scenario_gains),
        "initial": gains_to_user(gains0),
        "tuned": gains_to_user(gains1),
        "loss_per_step": losses,
        "penalty_per_step": penalties,
        "failed_per_step": failed,
        "gains_per_step": gains_hist,
        "final_train_loss": final_loss,
        "validation": {
            "scenario_gains": _summary(val_scn, float(scenario_gains["mu"])),
            "before": _summary(val0, mu0),
            "after": _summary(val1, mu1),
            "spr_relaxed_probe": _summary(probe, 2.0 * float(consts.mu_max)) if probe is not None else None,
        },
        "timing": {
            "forward_ensemble_s": t_forward,  # median of 3 jitted evaluations of the training batch
            "step_s": t_step,  # median over steps 2..K (step 1 includes compilation)
            "first_step_incl_compile_s": t_compile,
            "gradient_forward_ratio": t_step / t_forward if t_forward > 0 else float("nan"),
            "n_samples": cfg.n_samples,
            "step_traces": tuner.trace_count,
        },
        "_trajectories": {
            "t": np.asarray(nom0.t[0]),
            "theta_before": np.asarray(nom0.theta[0]),
            "u_before": np.asarray(nom0.u[0]),
            "theta_after": np.asarray(nom1.theta[0]),
            "u_after": np.asarray(nom1.u[0]),
            "theta_cmd": float(tuner.base.controller.theta_cmd),
        },
    }
    for name in ("before", "after"):
        v = out["validation"][name]
        v["loss"] = v["J_mean"]
    return out


def params_for_gains(cfg: TuneConfig, consts: Constants, gains: dict) -> tuple[dict, Constants]:
    """Raw parameters and constants that reproduce given user-unit gains, μ included even
    beyond μ_max (μ_max' = 2μ, a = 0): used to evaluate the scenario's own gains and the
    SPR-relaxed probe with the same compiled forward function."""
    params: dict = {}
    if cfg.tune_mu:
        params["a_mu"] = jnp.zeros(())
        consts = consts._replace(mu_max=2.0 * jnp.asarray(gains["mu"], dtype=jnp.float64))
    G = jnp.asarray(gains["Gamma"])
    if cfg.gamma == "diagonal":
        params["log_gamma"] = jnp.log(jnp.diag(G))
    elif cfg.gamma == "scalar":
        params["log_gamma"] = jnp.log(jnp.mean(jnp.diag(G)))
    if cfg.tune_nu0:
        params["nu0"] = (jnp.asarray(gains["nu0"]) - consts.base_nu0) / cfg.nu0_scale
    if cfg.tune_gamma_p:
        params["log_gamma_p"] = jnp.log(jnp.maximum(jnp.mean(jnp.diag(jnp.asarray(gains["Gamma_p"]))), 1e-300))
    return params, consts
