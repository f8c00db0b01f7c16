"""`OnlineResult`, what `simulate_metrics` returns, and its assembly from the observer's final state."""

from __future__ import annotations

import diffrax
import jax.numpy as jnp
from jaxtyping import Array, Float, Int

from .._metrics import Metrics
from .._solver.base import Outcome
from .observer import MetricsObserver, MetricsState


class OnlineResult(Outcome):
    """`simulate_metrics`' output.

    **Fields:** `metrics` (`Metrics`), `t` (n_traj,) [s], `theta` [rad] and `u` [V] on it,
    `result` (`diffrax.RESULTS`; its word: `outcome`), `num_steps`, `num_rejected`, and
    `t_stop` [s], `y_stop` where the integration ended (see `Solution`); `peak_nu` max |ν̂ᵢ|
    over the continuous solution (`GainPeaks`; filled by `simulate_with_metrics` only).
    """

    metrics: Metrics
    t: Float[Array, " n_traj"]
    theta: Float[Array, " n_traj"]
    u: Float[Array, " n_traj"]
    result: object
    num_steps: Int[Array, ""]
    num_rejected: Int[Array, ""]
    t_stop: Float[Array, ""] = None
    y_stop: Float[Array, " n_state"] = None
    peak_nu: Float[Array, "3"] | None = None  # max |ν̂ᵢ| (simulate_with_metrics only)


def online_result(obs: MetricsObserver, st: MetricsState, result, n_acc, n_rej, t_stop, y_stop) -> OnlineResult:
    done = result == diffrax.RESULTS.successful
    return OnlineResult(
        metrics=obs.metrics(st, st.theta_c[-1], done),
        t=obs.ts,
        theta=jnp.where(done, st.theta_c, jnp.nan),
        u=jnp.where(done, st.u_c, jnp.nan),
        result=result,
        num_steps=n_acc,
        num_rejected=n_rej,
        t_stop=t_stop,
        y_stop=y_stop,
    )
