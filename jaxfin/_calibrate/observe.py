"""The measured signals at arbitrary sorted times, read from each accepted step's dense output.

`SampleObserver` is the calibration's observer (`jaxfin._solver.AbstractObserver`): for each
accepted step [t₀, t₁] it writes θ, θ̇ and u at the measurement times t₀ < t_k ≤ t₁ (t_0 = 0
at `init`), from RODAS4's dense output y(t₀ + s·h) (θ = c₀·η, θ̇ = c₀·η̇, eq 19; u the
controller's applied voltage at the interpolated state, eqs 20-41). No save grid: the times
need not be uniform, and a step that covers many of them loops over those only (a
`while_loop` from the first time after t₀ to the last one ≤ t₁), so the cost is the number
of measurement times, not steps × grid points.
"""

from __future__ import annotations

import diffrax
import jax.numpy as jnp
from jax import lax
from jaxtyping import Array, Float

from .._scenario import Scenario
from .._solver import AbstractObserver

SIGNALS = ("theta", "theta_dot", "u")  # the rows of the observer's table: [rad], [rad/s], [V]


def _signals(cl, t, y):
    theta, theta_dot = cl.measure(y)
    return jnp.stack([theta, theta_dot, cl.signals(t, y).u])


class SampleObserver(AbstractObserver):
    """θ [rad], θ̇ [rad/s] and u [V] at the sorted times `ts` (m,) [s], ts[0] ≥ 0.

    State: a (3, m) table (NaN until its time is reached)."""

    ts: Float[Array, " m"]

    def init(self, cl, t0, y0):
        m = self.ts.shape[0]
        tab = jnp.full((3, m), jnp.nan, dtype=y0.dtype)
        at0 = self.ts <= t0
        return jnp.where(at0[None, :], _signals(cl, t0, y0)[:, None], tab)

    def update(self, cl, tab, step, accept):
        ts = self.ts
        m = ts.shape[0]
        h = step.t1 - step.t0
        k0 = jnp.searchsorted(ts, step.t0, side="right")
        k1 = jnp.where(accept, jnp.searchsorted(ts, step.t1, side="right"), k0)

        def body(c):
            k, tab = c
            t_k = ts[jnp.minimum(k, m - 1)]
            s = jnp.clip((t_k - step.t0) / jnp.where(h > 0, h, 1.0), 0.0, 1.0)
            # A time on a schedule's breakpoint t1 takes the left limit (the step's own inputs).
            t_eval = jnp.where(s >= 1.0, step.t1_left, t_k)
            col = _signals(cl, t_eval, step.at(s))
            return k + 1, tab.at[:, jnp.minimum(k, m - 1)].set(col)

        _, tab = lax.while_loop(lambda c: c[0] < k1, body, (k0, tab))
        return tab


def observe_samples(scenario: Scenario, ts) -> tuple[Array, Array]:
    """(table (3, m) of θ, θ̇, u at `ts`, solver ok) of one scenario (traceable, vmappable;
    differentiable by `jvp` in the solver's forward mode)."""
    opts = scenario.options
    cl = scenario.closed_loop()
    rtol, atol = opts.tolerances
    tab, result, *_ = opts.solver.observe(cl, cl.init(), 0.0, float(opts.T), SampleObserver(ts=ts), rtol=rtol,
                                          atol=atol, max_steps=opts.max_steps)
    ok = (result == diffrax.RESULTS.successful) & jnp.all(jnp.isfinite(tab))
    return tab, ok
