"""The runs that feed the observers: `simulate_metrics` (metrics only), `simulate_with_metrics`
(a save grid, the metrics and the gains' peaks from one solve), and the solver modes they run in."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from .._closed_loop import ClosedLoop, Solution, make_solution
from .._scenario import Scenario
from .._solver import AbstractObserver
from .._solver.loop import SaveGrid
from .._solver.rosenbrock import points_per_step
from .observer import _NODES, MetricsObserver
from .result import OnlineResult, online_result


def forward_mode(scenario: Scenario) -> Scenario:
    """The scenario with its solver in forward mode (`AbstractSolver.forward_mode`): what
    forward-mode derivatives (`jvp`, `jacfwd`: the tuner, co-design, the studies' gradients)
    run. Sweeps are never differentiated and run `no_derivatives`."""
    return eqx.tree_at(lambda s: s.options.solver, scenario, scenario.options.solver.forward_mode())


def no_derivatives(scenario: Scenario) -> Scenario:
    """The scenario with its solver set up for runs that are never differentiated
    (`AbstractSolver.no_derivatives`): `RosenbrockSolver`'s batch rule hands a `vmap` of
    solves whole to the batch-first lane loop. What the sweep and the single runs use."""
    return eqx.tree_at(lambda s: s.options.solver, scenario, scenario.options.solver.no_derivatives())


def metrics_observer(scenario: Scenario, cl: ClosedLoop, n_traj: int) -> MetricsObserver:
    solver = scenario.options.solver
    if not solver.supports_observers:
        raise TypeError(f"simulate_metrics: the solver {type(solver).__name__} cannot feed observers (no `observe`); "
                        "use RosenbrockSolver or DiffraxSolver")
    T = float(scenario.options.T)
    ts_c = np.linspace(0.0, T, n_traj)
    return MetricsObserver(cmd_final=cl.controller.final_command, t_end=jnp.asarray(T), ts=jnp.asarray(ts_c),
                           closed_loop=cl, per_step=points_per_step(solver.h_max, ts_c))


@eqx.filter_jit
def simulate_metrics(scenario: Scenario, n_traj: int = 101, *, plant=None) -> OnlineResult:
    """Metrics and a coarse θ(t), u(t) of one scenario, computed online (no trajectory kept).

    Pure, jittable and vmappable like `simulate`; differentiable in the solver's adjoint mode
    (`RosenbrockSolver(adjoint="forward")` for `jax.jvp`/`jacfwd`). Every solver runs it from
    its continuous solution: `RosenbrockSolver` from RODAS4's dense output, `DiffraxSolver`
    from the diffrax solver's own interpolant (`DiffraxSolver.observe`); never a save grid.
    `n_traj` (static): points of the coarse θ, u grid on [0, T], read from the dense output
    (2: just the ends, the cheapest). `plant`: the scenario's `modal()`, when the caller has
    it already (one eigensolve per sample).
    """
    opts = scenario.options
    cl = scenario.closed_loop(plant)
    obs = metrics_observer(scenario, cl, n_traj)
    rtol, atol = opts.tolerances
    st, *outcome = opts.solver.observe(cl, cl.init(), 0.0, float(opts.T), obs, rtol=rtol, atol=atol,
                                       max_steps=opts.max_steps)
    return online_result(obs, st, *outcome)


class GainPeaks(AbstractObserver):
    """max |ν̂ᵢ(t)| over the run (3,), from the dense output at the 5 Lobatto nodes of every
    accepted step, as the voltage peak (never a save grid)."""

    def init(self, cl, t0, y0):
        return jnp.abs(cl.split(y0)[2][:3])

    def buffers(self, state):
        return ()

    def update(self, cl, state, step, accept):
        nodes = jnp.stack([jnp.abs(cl.split(step.at(s))[2][:3]) for s in _NODES[1:]])
        return jnp.where(accept, jnp.maximum(state, jnp.max(nodes, axis=0)), state)


class _Both(AbstractObserver):
    """A save grid, the online metrics and the gains' peaks, fed the same steps."""

    grid: SaveGrid
    online: MetricsObserver
    gains: GainPeaks

    def init(self, cl, t0, y0):
        return (self.grid.init(cl, t0, y0), self.online.init(cl, t0, y0), self.gains.init(cl, t0, y0))

    def buffers(self, state):
        return (self.grid.buffers(state[0]), self.online.buffers(state[1]))

    def update(self, cl, state, step, accept):
        return (self.grid.update(cl, state[0], step, accept), self.online.update(cl, state[1], step, accept),
                self.gains.update(cl, state[2], step, accept))


@eqx.filter_jit
def simulate_with_metrics(scenario: Scenario) -> tuple[Solution, OnlineResult]:
    """`simulate(scenario)` (the trajectory on the save grid) and `simulate_metrics(scenario,
    2)` (the metrics of the continuous solution) from ONE solve: both observers watch the same
    steps, and the gains' peaks max |ν̂ᵢ| (`OnlineResult.peak_nu`). What `jaxfin simulate`,
    `reproduce` and `compare` run."""
    opts = scenario.options
    cl = scenario.closed_loop()
    ts = opts.ts
    obs = _Both(grid=SaveGrid(ts=jnp.asarray(ts), per_step=points_per_step(opts.solver.h_max, ts)),
                online=metrics_observer(scenario, cl, 2), gains=GainPeaks())
    rtol, atol = opts.tolerances
    (ys, st, nu_peak), *outcome = opts.solver.observe(cl, cl.init(), 0.0, float(opts.T), obs, rtol=rtol, atol=atol,
                                                      max_steps=opts.max_steps)
    sol = make_solution(cl, jnp.asarray(ts), ys, *outcome)
    return sol, eqx.tree_at(lambda r: r.peak_nu, online_result(obs.online, st, *outcome), nu_peak,
                            is_leaf=lambda x: x is None)
