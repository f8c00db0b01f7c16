"""The seam between the closed-loop model and its time integration.

A solver integrates `closed_loop(t, y)` (a `jaxfin.ClosedLoop`, flat state
y = (η, η̇, z)) from `ts[0]` to `ts[-1]` and returns the state at every `ts`. It never
raises on a numerical failure: the outcome is a `diffrax.RESULTS` code per solve, so a
batch under `vmap` carries one code per sample.
"""

from __future__ import annotations

import abc
from typing import ClassVar

import diffrax
import equinox as eqx
from jaxtyping import Array, Float, Int


class RawSolution(eqx.Module):
    """**Fields:** `ys` (n_t, n_state) states at `ts`; `result` the solver outcome;
    `num_steps` accepted steps; `num_rejected` rejected steps."""

    ys: Float[Array, "n_t n_state"]
    result: diffrax.RESULTS
    num_steps: Int[Array, ""]
    num_rejected: Int[Array, ""]


class AbstractSolver(eqx.Module):
    """Integrates a closed loop on a save grid. Subclasses: `RosenbrockSolver`, `DiffraxSolver`.

    `rtol`, `atol` are the solver's default tolerances, used when `SimulationOptions` gives
    none: each method knows which tolerances meet the accuracy standard for it.
    """

    rtol: eqx.AbstractVar[float]
    atol: eqx.AbstractVar[float]
    # Whether `observe(closed_loop, y0, t0, t1, observer, ...)` exists (online metrics).
    supports_observers: ClassVar[bool] = False

    def forward_mode(self) -> "AbstractSolver":
        """This solver set up for forward-mode derivatives (`jax.jvp`, `jax.jacfwd`) and for
        runs that need no derivative at all (cheapest loop)."""
        return self

    @abc.abstractmethod
    def solve(
        self,
        closed_loop,
        y0: Float[Array, " n_state"],
        ts: Float[Array, " n_t"],
        *,
        rtol: float,
        atol: float,
        max_steps: int,
    ) -> RawSolution:
        raise NotImplementedError
