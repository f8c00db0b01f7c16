"""The parametrisation: raw, unconstrained parameters ↔ gains in user units (package doc)."""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._params import TUNABLE, get
from .._scenario import Scenario
from .config import TuneConfig


class Constants(NamedTuple):
    """Per-run constants of the loss (arrays, so changing them never recompiles)."""

    mu_max: jax.Array  # () [1/s], upper end of the μ map
    E0: jax.Array  # () normalizer of the tracking term
    U0: jax.Array  # () normalizer of the voltage term
    base_nu0: jax.Array  # (3,) ν̂(0) at the start [V/(rad/s), ...]
    base_gamma: jax.Array  # (3, 3) Γ of the scenario (used when gamma = "fixed")
    base_gamma_p: jax.Array  # (3, 3)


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
    """`sc` with the gains `{name: value}` at their declared field paths (`_params.TUNABLE`)."""
    # tree_at skips __check_init__, which is what we want under tracing: the map keeps the
    # values valid (μ > 0, Γ_p ≥ 0) by construction.
    names = [n for n in TUNABLE if n in gains]
    return eqx.tree_at(
        lambda s: [get(s, TUNABLE[n].path) for n in names], sc, [jnp.asarray(gains[n], jnp.float64) for n in names]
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
