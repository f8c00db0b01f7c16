"""The seam between the closed-loop model and its time integration.

A solver integrates `closed_loop(t, y)` (a `jaxfin.ClosedLoop`, flat state
y = (η, η̇, z)) from `ts[0]` to `ts[-1]` and returns the state at every `ts`. It never
raises on a numerical failure: the outcome is a `diffrax.RESULTS` code per solve, so a
batch under `vmap` carries one code per sample.

**Outcomes.** Four codes occur, each with a stable word (`outcome_word`, what `metrics.json`
and the messages print; the sweep's `Status` words share "ok" and "diverged"):

| code (`diffrax.RESULTS`) | word                    | meaning                                        |
|--------------------------|-------------------------|------------------------------------------------|
| `successful`             | `"ok"`                  | reached T                                      |
| `event_occurred`         | `"diverged"`            | the closed loop blew up: a state crossed the divergence bound (`ClosedLoop.diverged`); a property of the model, not a solver failure |
| `dt_min_reached`         | `"step_size_collapsed"` | the step size fell below the floor (rejections without progress); a larger `max_steps` does not help |
| `max_steps_reached`      | `"max_steps_reached"`   | the budget of step attempts (`max_steps`, accepted + rejected) was used up before T |

Any other diffrax code (a diffrax solver's own failure) is worded by its diffrax name.
"""

from __future__ import annotations

import abc
from typing import ClassVar

import diffrax
import equinox as eqx
import numpy as np
from jaxtyping import Array, Float, Int

# The words of the outcome codes (module doc); any other code: its diffrax name.
_WORDS = {
    "successful": "ok",
    "event_occurred": "diverged",
    "dt_min_reached": "step_size_collapsed",
    "max_steps_reached": "max_steps_reached",
}
OUTCOMES = tuple(_WORDS.values())


def outcome_word(result: diffrax.RESULTS):
    """The stable word of a concrete outcome code: a `str` for one solve, an array of `str`
    for a batch ("ok", "diverged", "step_size_collapsed", "max_steps_reached"; any other
    diffrax code by its name)."""
    names = {int(item._value): name for name, item in diffrax.RESULTS._name_to_item.items()}
    word = np.vectorize(lambda v: _WORDS.get(names[int(v)], names[int(v)]), otypes=[object])(np.asarray(result._value))
    return str(word) if word.ndim == 0 else word.astype(str)


class Outcome(eqx.Module):
    """The outcome properties of a run result with a `result` field (`Solution`,
    `OnlineResult`): `ok`, `diverged` (a divergence bound was crossed at `t_stop`) and
    `outcome`, the stable word of `outcome_word`."""

    result: eqx.AbstractVar[diffrax.RESULTS]

    @property
    def ok(self):
        return self.result == diffrax.RESULTS.successful

    @property
    def diverged(self):
        """Whether the closed loop diverged (a signal crossed the bound at `t_stop`)."""
        return self.result == diffrax.RESULTS.event_occurred

    @property
    def outcome(self) -> str:
        """The outcome's word: "ok", "diverged", "step_size_collapsed", "max_steps_reached", …"""
        return outcome_word(self.result)


class RawSolution(eqx.Module):
    """**Fields:** `ys` (n_t, n_state) states at `ts`; `result` the solver outcome;
    `num_steps` accepted steps; `num_rejected` rejected steps; `t_stop` [s], `y_stop` where
    the integration ended (None: a solver that does not report them)."""

    ys: Float[Array, "n_t n_state"]
    result: diffrax.RESULTS
    num_steps: Int[Array, ""]
    num_rejected: Int[Array, ""]
    t_stop: Float[Array, ""] | None = None
    y_stop: Float[Array, " n_state"] | None = None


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
        """This solver set up for forward-mode derivatives (`jax.jvp`, `jax.jacfwd`)."""
        return self

    def no_derivatives(self) -> "AbstractSolver":
        """This solver set up for runs that are never differentiated (the cheapest batched loop)."""
        return self.forward_mode()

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
