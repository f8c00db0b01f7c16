"""`evaluate_params`: everything kept of one parameter point, the per-sample unit of every
ensemble (sweep, sensitivity, worst case)."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .._distributions import apply_parameters, nominal_parameters, parameters_valid
from .._metrics import NOT_REACHED_NAN, SCALAR_METRICS
from .._modal import spr_certificate
from .._online import forward_mode, no_derivatives, simulate_metrics
from .._scenario import Scenario
from .status import DIVERGED, INVALID, NONFINITE, OK, SOLVER_FAILED, SPR_VIOLATED, UNSTABLE

# ---------------------------------------------------------------------------------------
# The batched computation.


def evaluate_params(scenario: Scenario, params: dict, n_traj: int, *, derivatives: bool = True) -> dict:
    """Everything kept of one parameter point (the per-sample unit of every ensemble).

    `params` maps uncertain-parameter names (`_distributions.PARAMETERS`) to scalars; the
    point is checked (`parameters_valid`), mapped into `scenario`, certified (SPR) and, when
    runnable, integrated; otherwise the nominal scenario is integrated in its place and the
    metrics are NaN. Jittable and vmappable; used by `sweep` and by the sensitivity and
    worst-case studies. **Returns** a dict: `params`, `metrics` {name: scalar},
    `mu_star`, `spr_margin`, `spr_ok`, `status` (int8, `STATUS`), `num_steps`, and the
    coarse `theta`, `u` on `n_traj` points.
    """
    names = tuple(params)
    nominal = nominal_parameters(scenario, names)
    valid = parameters_valid(params)
    plant = apply_parameters(scenario, params).modal()
    cert = spr_certificate(plant, apply_parameters(scenario, params).controller.mu)
    runnable = valid & cert.stable
    # Integrate the nominal plant in place of an invalid/unstable one: a diverging lane would
    # otherwise hold its whole microbatch until max_steps. The nominal plant does not depend
    # on the sample (one eigensolve per batch); the drawn one is reused (one per sample).
    safe = {n: jnp.where(runnable, params[n], nominal[n]) for n in names}
    nominal_plant = apply_parameters(scenario, nominal).modal()
    plant = jax.tree.map(lambda a, b: jnp.where(runnable, a, b), plant, nominal_plant)
    # The sweep's samples are never differentiated: `no_derivatives` hands the vmapped batch whole
    # to the batch-first lane loop; the studies that differentiate keep the forward-mode loop.
    mode = forward_mode if derivatives else no_derivatives
    run = simulate_metrics(mode(apply_parameters(scenario, safe)), n_traj, plant=plant)
    metrics = {k: jnp.asarray(getattr(run.metrics, k), dtype=jnp.float64) for k in SCALAR_METRICS}
    theta_c, u_c = run.theta, run.u
    # NaN settling/rise times mean "never reached" (`Metrics`), not a numerical failure.
    finite = jnp.all(jnp.stack([jnp.isfinite(v) for k, v in metrics.items() if k not in NOT_REACHED_NAN]))
    finite &= jnp.all(jnp.isfinite(theta_c)) & jnp.all(jnp.isfinite(u_c))
    status = jnp.where(
        ~valid,
        INVALID,
        jnp.where(
            ~cert.stable,
            UNSTABLE,
            jnp.where(
                run.diverged,
                DIVERGED,
                jnp.where(~run.ok, SOLVER_FAILED, jnp.where(~finite, NONFINITE, jnp.where(cert.ok, OK, SPR_VIOLATED))),
            ),
        ),
    ).astype(jnp.int8)
    good = status <= SPR_VIOLATED
    nan = jnp.asarray(jnp.nan, dtype=jnp.float64)
    return {
        "params": params,
        "metrics": {k: jnp.where(good, v, nan) for k, v in metrics.items()},
        "mu_star": cert.mu_star,
        "spr_margin": cert.margin,
        "spr_ok": cert.ok,
        "status": status,
        "num_steps": jnp.asarray(run.num_steps, dtype=jnp.int64),
        "theta": jnp.where(good, theta_c, nan),
        "u": jnp.where(good, u_c, nan),
    }


