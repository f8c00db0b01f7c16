"""Per-point functions for `run_points`: the chosen metrics (`FinValues`) and their gradients
with respect to the uncertain parameters (`FinGradients`, `fin_gradients`)."""

from __future__ import annotations

from typing import Callable

import equinox as eqx
import jax
import jax.numpy as jnp

from .evaluate import evaluate_params
from .status import SPR_VIOLATED


def metric_value(r: dict, name: str):
    """Metric `name` of an `evaluate_params` result (NaN unless the run finished)."""
    if name in r["metrics"]:
        return r["metrics"][name]
    return jnp.where(r["status"] <= SPR_VIOLATED, r[name], jnp.nan)


class FinValues(eqx.Module):
    """Per-point function: the chosen metrics and the status (for `run_points`)."""

    metrics: tuple[str, ...] = eqx.field(static=True)

    def __call__(self, scenario, params):
        r = evaluate_params(scenario, params, 2)
        return {"values": jnp.stack([metric_value(r, m) for m in self.metrics]), "status": r["status"]}


class FinGradients(eqx.Module):
    """Per-point function: the metrics "values" (m,), their gradients "grad:<param>"
    ∂metric/∂param (m,) and the status. `mode` "fwd": `jax.jacfwd` (d directions);
    "rev": `jax.jacrev` (one pass per metric)."""

    metrics: tuple[str, ...] = eqx.field(static=True)
    mode: str = eqx.field(static=True, default="fwd")

    def __call__(self, scenario, params):
        def f(p):
            r = evaluate_params(scenario, p, 2)
            v = jnp.stack([metric_value(r, m) for m in self.metrics])
            return v, (v, r["status"])

        jac = jax.jacfwd if self.mode == "fwd" else jax.jacrev
        g, (values, status) = jac(f, has_aux=True)(params)
        # (jax orders a dict's keys: name the gradients, the caller stacks them in its order)
        return {"values": values, "status": status, **{f"grad:{n}": g[n] for n in params}}


def fin_gradients(metrics: tuple[str, ...], run: Callable) -> dict:
    """Run `run(FinGradients)` in forward mode, or in reverse mode where the solver's loop
    supports only that (a checkpointed loop is a custom_vjp: no jvp)."""
    try:
        return run(FinGradients(metrics, "fwd"))
    except TypeError as e:
        if "custom_vjp" not in str(e) and "forward-mode" not in str(e):
            raise
        return run(FinGradients(metrics, "rev"))

