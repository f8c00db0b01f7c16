"""`RosenbrockSolver`: the default solver, structured RODAS4 in jaxfin's own loop."""

from __future__ import annotations

import dataclasses
import math
from typing import ClassVar, Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .base import AbstractSolver, RawSolution
from .loop import ADJOINTS, AbstractObserver, SaveGrid, integrate
from .rodas4 import StructuredRodas4 as StructuredRodas4


class RosenbrockSolver(AbstractSolver):
    """The default solver: structured RODAS4 (`rodas4.py`) in an adaptive loop (`loop.py`).

    Linearly implicit (no Newton iterations), L-stable, with O(n) stage solves through the
    modal block structure plus a low-rank plant↔controller coupling (`_solver/README.md`).
    No step buffer: accepted steps feed observers (a save grid, or the online metrics), so
    the step count is bounded only by `max_steps`.

    **Fields:**
    - `rtol`, `atol`: default tolerances, used when `SimulationOptions.rtol/atol` are None
      (the default). (1e-4, 1e-8) meet the accuracy standard of `benchmarks/README.md` (θ
      within 1e-4°, u within 1e-5·max|u| + 1e-3 V of a tight reference).
    - `dt0`: first trial step [s].
    - `h_max`: largest step [s]. The third-order dense output, not the error estimate,
      limits the late, slow part of a run: steps over ~0.5 s miss the accuracy standard at
      the save points in between.
    - `adjoint`: `"reverse"` (default; `jax.grad` through a checkpointed loop) or
      `"forward"` (`jax.jvp`/`jax.jacfwd` through a plain loop; cheaper for a few parameters,
      what the tuner uses). Each supports only its own mode, like diffrax's adjoints.
    - `checkpoints`: stored loop carries for reverse mode (treeverse recomputation beyond).
    - `safety`, `fac_min`, `fac_max`: step-size controller constants (as in `rodas.f`).
    """

    rtol: float = eqx.field(default=1e-4, static=True)
    atol: float = eqx.field(default=1e-8, static=True)
    dt0: float = eqx.field(default=1e-6, static=True)
    h_max: float = eqx.field(default=0.25, static=True)
    adjoint: Literal["reverse", "forward"] = eqx.field(default="reverse", static=True)
    checkpoints: int = eqx.field(default=1024, static=True)
    safety: float = eqx.field(default=0.9, static=True)
    fac_min: float = eqx.field(default=0.2, static=True)
    fac_max: float = eqx.field(default=6.0, static=True)
    supports_observers: ClassVar[bool] = True

    def __check_init__(self):
        if self.adjoint not in ADJOINTS:
            raise ValueError(f"RosenbrockSolver.adjoint = {self.adjoint!r} is invalid: must be one of {ADJOINTS}")
        for name in ("dt0", "h_max"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"RosenbrockSolver.{name} = {v!r} is invalid: must be a finite number in (0, inf)")

    def forward_mode(self) -> "RosenbrockSolver":
        return dataclasses.replace(self, adjoint="forward")

    def observe(self, closed_loop, y0, t0, t1, observer: AbstractObserver, *, rtol, atol, max_steps):
        """Integrate from t0 to t1, feeding every accepted step to `observer`.

        **Returns:** `(observer_state, result, num_steps, num_rejected, t_stop, y_stop)` (see
        `loop.integrate`).
        """
        return integrate(
            closed_loop,
            y0,
            t0,
            t1,
            observer,
            rtol=rtol,
            atol=atol,
            max_steps=max_steps,
            dt0=self.dt0,
            h_max=self.h_max,
            safety=self.safety,
            fac_min=self.fac_min,
            fac_max=self.fac_max,
            adjoint=self.adjoint,
            checkpoints=self.checkpoints,
        )

    def solve(self, closed_loop, y0, ts, *, rtol, atol, max_steps) -> RawSolution:
        # ts is the uniform grid of SimulationOptions.ts: Δt = (T − t0)/(n − 1).
        n = ts.shape[0]
        per_step = points_per_step(self.h_max, ts)
        ys, result, n_acc, n_rej, t_stop, y_stop = self.observe(
            closed_loop, y0, ts[0], ts[-1], SaveGrid(ts=jnp.asarray(ts), per_step=per_step), rtol=rtol, atol=atol, max_steps=max_steps
        )
        return RawSolution(ys=ys, result=result, num_steps=n_acc, num_rejected=n_rej, t_stop=t_stop, y_stop=y_stop)


def points_per_step(h_max: float, ts) -> int:
    """Most points of a uniform grid `ts` (concrete) that one step of at most h_max can cover:
    ⌊h_max/Δt⌋ + 2, capped at the grid's length."""
    if isinstance(ts, jax.core.Tracer):
        raise TypeError("RosenbrockSolver needs a concrete, uniform save grid (SimulationOptions.ts)")
    tv = np.asarray(ts)
    if tv.shape[0] < 2:
        return 1
    return int(min(tv.shape[0], math.floor(h_max / float(np.min(np.diff(tv)))) + 2))
