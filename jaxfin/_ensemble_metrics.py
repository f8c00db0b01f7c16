"""`simulate_metrics_batch`: the online metrics of a whole batch of scenarios in one call, on
the batch-first lane loop, so that its derivatives are batch-first too.

`jax.vmap(simulate_metrics)` of a forward-mode scenario batches a one-lane loop by `vmap`'s
own rules, and `jax.jacfwd` inside it pushes every sample's tangents through that loop
(`_solver/README.md`, "The lanes"). Here the batch is handed whole to
`_solver.loop.integrate_lanes`: the primal is the lane loop itself (the sweep's program), and
`jax.jvp`/`jax.jacfwd` of it differentiate one `lax.while_loop` whose carry is the lanes'
state, so the tangents ride along in the lane layout — (L, …) per direction, (d, L, …) under
`jacfwd`'s vmap over directions — and no per-sample loop is ever vmapped. The step's
arithmetic per lane is the same as the one-lane loop's (elementwise in its lane), so values
and derivatives equal those of `vmap(simulate_metrics)` on `forward_mode` scenarios.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from ._online import OnlineResult, metrics_observer, online_result, simulate_metrics
from ._scenario import Scenario
from ._solver import RosenbrockSolver
from ._solver.loop import Controls, integrate_lanes, result_of
from ._solver.tableau import TABLEAUS


def _controls(solver: RosenbrockSolver, rtol: float, atol: float, max_steps: int) -> Controls:
    """The loop's constants for `solver` (those `RosenbrockSolver.observe` builds)."""
    return Controls(rtol=float(rtol), atol=float(atol), atol_u=float(solver.atol_u),
                    rtol_u_factor=float(solver.rtol_u_factor), max_steps=int(max_steps), dt0=solver.dt0,
                    h_max=solver.h_max, safety=solver.safety, fac_min=solver.fac_min, fac_max=solver.fac_max)


def _batch_size(scenarios: Scenario) -> int:
    """Q, the leading axis every array leaf of a stacked `Scenario` shares."""
    sizes = {jnp.shape(a)[0] if jnp.ndim(a) else None for a in jax.tree.leaves(scenarios) if eqx.is_array(a)}
    if len(sizes) != 1 or None in sizes:
        raise ValueError(f"simulate_metrics_batch: `scenarios` must be a stacked Scenario (every array leaf with one "
                         f"leading sample axis Q, e.g. eqx.filter_vmap of a function returning a Scenario); its array "
                         f"leaves have leading sizes {sorted(sizes, key=str)} (None: a scalar leaf)")
    return sizes.pop()


@eqx.filter_jit
def simulate_metrics_batch(scenarios: Scenario, n_traj: int = 101, *, plants=None) -> OnlineResult:
    """`simulate_metrics` of Q scenarios at once, on the batch-first lane loop, forward-mode
    differentiable: one of the routes for ensemble derivatives (`docs/gradients.md`).

    **Arguments:**
    - `scenarios`: a stacked `Scenario` — every array leaf with a leading sample axis Q, the
      static parts (options, solver, reference) shared — e.g.
      `eqx.filter_vmap(lambda p: make_scenario(p))(params)`.
    - `n_traj` (static): points of the coarse θ, u grid on [0, T] (as `simulate_metrics`).
    - `plants`: the scenarios' stacked `modal()`, when the caller has them already.

    **Returns:** an `OnlineResult` whose every field has the leading axis Q, equal to
    `jax.vmap(simulate_metrics)` of the same scenarios in forward mode (`forward_mode`).

    `jax.jvp`, `jax.jacfwd` and `jax.linearize` go through it for any array leaf the stacked
    scenarios depend on; the tangents are carried by the lane loop in its own layout. Reverse
    mode (`jax.grad`, `jax.jacrev`) does not (the lane loop is a plain `lax.while_loop`): use
    `jax.vmap(simulate_metrics)` with the default `RosenbrockSolver(adjoint="reverse")` for it.
    The solver's `adjoint` setting is ignored here (the lane loop serves values and forward
    derivatives alike). A solver other than `RosenbrockSolver` falls back to
    `jax.vmap(simulate_metrics)`.
    """
    solver = scenarios.options.solver
    if not isinstance(solver, RosenbrockSolver):
        return eqx.filter_vmap(lambda s, p: simulate_metrics(s, n_traj, plant=p))(scenarios, plants)
    _batch_size(scenarios)
    opts = scenarios.options
    cl_q = eqx.filter_vmap(lambda s, p: s.closed_loop(p))(scenarios, plants)
    obs_q = eqx.filter_vmap(lambda s, c: metrics_observer(s, c, n_traj))(scenarios, cl_q)
    y0_q = eqx.filter_vmap(lambda c: c.init())(cl_q)
    rtol, atol = opts.tolerances
    k = _controls(solver, rtol, atol, opts.max_steps)
    T = float(opts.T)
    st, code, n_acc, n_rej, t_stop, y_stop = integrate_lanes(
        TABLEAUS[solver.method], cl_q, y0_q, jnp.asarray(0.0, dtype=y0_q.dtype), jnp.asarray(T, dtype=y0_q.dtype), obs_q, k,
        n_lanes=solver.n_lanes)
    return eqx.filter_vmap(lambda o, s, c, a, r, t, y: online_result(o, s, result_of(c), a, r, t, y))(
        obs_q, st, code, n_acc, n_rej, t_stop, y_stop)
