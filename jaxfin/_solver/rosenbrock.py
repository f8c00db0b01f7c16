"""`RosenbrockSolver`: the default solver, structured RODAS4 in jaxfin's own batch-first loop."""

from __future__ import annotations

import dataclasses
import math
from typing import ClassVar, Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .base import AbstractSolver, RawSolution
from .loop import ADJOINTS, AbstractObserver, Controls, SaveGrid, integrate, integrate_lanes, result_of
from .rodas4 import StructuredRodas4 as StructuredRodas4
from .tableau import TABLEAUS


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
    - `adjoint`: `"reverse"` (default; `jax.grad` through a checkpointed loop), `"forward"`
      (`jax.jvp`/`jax.jacfwd` through the lane loop on one lane, batched by `vmap`'s own rules:
      what the tuner, co-design and the studies' gradients use) or `"none"` (never
      differentiated: a `vmap` hands the batch whole to the lane loop, the sweep's and the
      single runs' path). Each supports only its own mode, like diffrax's adjoints.
    - `checkpoints`: stored loop carries for reverse mode (treeverse recomputation beyond).
    - `safety`, `fac_min`, `fac_max`: step-size controller constants (as in `rodas.f`).
    - `atol_u` [V], `rtol_u_factor`: the tolerances of the controller output u, whose error
      estimate has a norm of its own (atol_u + rtol_u_factor·rtol·|u|): u = ν̂ᵀΦ is not a
      state, and the standard holds for it too (README.md here, "u under error control").
    - `method`: the Rosenbrock tableau (`tableau.TABLEAUS`).
    - `n_lanes`: lanes of the batch-first loop (forward mode): a `vmap` of Q solves runs on
      min(n_lanes, Q) lanes that refill from the Q samples (README.md here, "Lanes").
    """

    rtol: float = eqx.field(default=1e-4, static=True)
    atol: float = eqx.field(default=1e-8, static=True)
    dt0: float = eqx.field(default=1e-6, static=True)
    h_max: float = eqx.field(default=0.25, static=True)
    adjoint: Literal["reverse", "forward", "none"] = eqx.field(default="reverse", static=True)
    checkpoints: int = eqx.field(default=1024, static=True)
    safety: float = eqx.field(default=0.9, static=True)
    fac_min: float = eqx.field(default=0.2, static=True)
    fac_max: float = eqx.field(default=6.0, static=True)
    atol_u: float = eqx.field(default=1e-3, static=True)
    rtol_u_factor: float = eqx.field(default=0.1, static=True)
    method: str = eqx.field(default="rodas4", static=True)
    n_lanes: int = eqx.field(default=256, static=True)
    supports_observers: ClassVar[bool] = True

    def __check_init__(self):
        if self.adjoint not in ADJOINTS:
            raise ValueError(f"RosenbrockSolver.adjoint = {self.adjoint!r} is invalid: must be one of {ADJOINTS}")
        for name in ("dt0", "h_max"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"RosenbrockSolver.{name} = {v!r} is invalid: must be a finite number in (0, inf)")
        usable = tuple(name for name, tab in TABLEAUS.items() if tab.d2)  # the loop's observers need a dense output
        if self.method not in usable:
            raise ValueError(f"RosenbrockSolver.method = {self.method!r} is invalid: must be one of {usable} (the "
                             "Rosenbrock tableaus with a dense output of the form of tableau.py)")
        if not (isinstance(self.n_lanes, int) and self.n_lanes >= 1):
            raise ValueError(f"RosenbrockSolver.n_lanes = {self.n_lanes!r} is invalid: must be an integer >= 1")

    def forward_mode(self) -> "RosenbrockSolver":
        return dataclasses.replace(self, adjoint="forward")

    def no_derivatives(self) -> "RosenbrockSolver":
        return dataclasses.replace(self, adjoint="none")

    def observe(self, closed_loop, y0, t0, t1, observer: AbstractObserver, *, rtol, atol, max_steps):
        """Integrate from t0 to t1, feeding every accepted step to `observer`.

        `adjoint="none"`: the batch-first lane loop (`loop.integrate_lanes`); one solve is a
        batch of one, and a `jax.vmap` of this call runs the *batch* through that loop (a
        `custom_vmap` rule: the vmapped samples become the lanes' queue, never a vmap of a
        per-sample loop); not differentiable. `adjoint="forward"`: the same lane loop on ONE
        lane, with no batching rule: a `jax.vmap` batches it by JAX's own rules, and
        `jvp`/`jacfwd` go through it. `adjoint="reverse"`: the checkpointed one-lane loop
        (`loop.integrate`).

        **Returns:** `(observer_state, result, num_steps, num_rejected, t_stop, y_stop)`.
        """
        k = Controls(rtol=float(rtol), atol=float(atol), atol_u=float(self.atol_u), rtol_u_factor=float(self.rtol_u_factor),
                     max_steps=int(max_steps),
                     dt0=self.dt0, h_max=self.h_max, safety=self.safety, fac_min=self.fac_min, fac_max=self.fac_max)
        tab = TABLEAUS[self.method]
        if self.adjoint == "reverse":
            st, code, *rest = integrate(closed_loop, y0, t0, t1, observer, k, tab=tab, checkpoints=self.checkpoints)
        elif self.adjoint == "forward":  # one lane; under vmap JAX batches the lane loop (differentiable)
            st, code, *rest = _one_lane(tab, k, self.n_lanes, closed_loop, y0, t0, t1, observer)
        else:  # "none": a vmap hands the batch whole to the lane loop (no derivatives)
            st, code, *rest = _lane_solve(tab, k, self.n_lanes, closed_loop, y0, t0, t1, observer)
        return (st, result_of(code), *rest)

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


def _one_lane(tab, k: Controls, n_lanes: int, closed_loop, y0, t0, t1, observer):
    """One solve through `integrate_lanes` as a batch of one lane, with no batching rule: a
    `jax.vmap` of it batches the lane loop by JAX's own rules, and `jvp`/`jacfwd` go through it."""
    dyn, static = eqx.partition((closed_loop, y0, observer), eqx.is_array)
    cl_q, y0_q, obs_q = eqx.combine(jax.tree.map(lambda a: a[None], dyn), static)
    out = integrate_lanes(tab, cl_q, y0_q, jnp.asarray(t0, dtype=y0.dtype), jnp.asarray(t1, dtype=y0.dtype), obs_q, k,
                          n_lanes=n_lanes)
    return jax.tree.map(lambda a: a[0], out)


def _lane_solve(tab, k: Controls, n_lanes: int, closed_loop, y0, t0, t1, observer):
    """One solve through `integrate_lanes` as a batch of one, with a `custom_vmap` rule that
    hands a vmapped batch to it whole (its samples become the lanes' queue)."""
    dyn, static = eqx.partition((closed_loop, y0, observer), eqx.is_array)
    t0 = jnp.asarray(t0, dtype=y0.dtype)
    t1 = jnp.asarray(t1, dtype=y0.dtype)

    def run(dyn_q, t0, t1):
        cl_q, y0_q, obs_q = eqx.combine(dyn_q, static)
        return integrate_lanes(tab, cl_q, y0_q, t0, t1, obs_q, k, n_lanes=n_lanes)

    def single(dyn, t0, t1):  # a batch of one lane
        out = run(jax.tree.map(lambda a: a[None], dyn), t0, t1)
        return jax.tree.map(lambda a: a[0], out)

    one = jax.custom_batching.custom_vmap(single)

    @one.def_vmap
    def _rule(axis_size, in_batched, dyn, t0, t1):
        b_dyn, b_t0, b_t1 = in_batched
        if b_t0 or b_t1:
            raise NotImplementedError("RosenbrockSolver: a vmap over the integration interval [t0, t1] is not supported")
        flags = jax.tree.leaves(b_dyn)
        if not any(flags):  # nothing batched (the tangent axis of jacfwd): one solve, shared
            out = single(dyn, t0, t1)
            return out, jax.tree.map(lambda _: False, out)
        dyn_q = jax.tree.map(lambda a, b: a if b else jnp.broadcast_to(jnp.asarray(a), (axis_size,) + jnp.shape(a)), dyn, b_dyn)
        out = run(dyn_q, t0, t1)
        return out, jax.tree.map(lambda _: True, out)

    return one(dyn, t0, t1)
