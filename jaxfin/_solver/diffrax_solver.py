"""Plain diffrax: any diffrax solver with a PID step-size controller.

`DiffraxSolver.solve` is `diffrax.diffeqsolve` on a save grid; `DiffraxSolver.observe` runs
the same solver and controller step by step (`solver.step`, `PIDController.adapt_step_size`,
as `diffeqsolve`'s own loop) and hands every accepted step, with the solver's dense
interpolant, to an observer (`loop.AbstractObserver`): the online metrics of
`jaxfin.simulate_metrics` come from the continuous solution for every solver.
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import diffrax
import equinox as eqx
import equinox.internal as eqxi
import jax
import jax.numpy as jnp
from jax import lax
from diffrax._root_finder import use_stepsize_tol  # diffrax's own sentinel (not exported)
from jaxtyping import Array

from .base import AbstractSolver, RawSolution
from .loop import AbstractObserver
from .rodas4 import _msum


class DenseStep(eqx.Module):
    """One accepted diffrax step [t0, t1] with the solver's dense interpolant (`interp`, a
    `diffrax.AbstractLocalInterpolation`): the interface of `loop.Step` that observers use.
    No schedule breakpoints are stepped onto (as `solve`), so `at_break` is False."""

    t0: Array
    t1: Array
    y0: Array
    y1: Array
    interp: diffrax.AbstractLocalInterpolation
    at_break: Array

    @property
    def t1_left(self):
        return self.t1

    def at(self, s):
        """y(t0 + s·(t1 − t0)), s ∈ [0, 1], from the solver's interpolant."""
        return self.interp.evaluate(self.t0 + s * (self.t1 - self.t0))

    def linear(self, w):
        """The dense output of the scalar w·y, a callable of s."""
        return lambda s: _msum(w * self.at(s))


class _Carry(eqx.Module):
    t: Array
    t_next: Array  # end of the next attempt [s]
    y: Array
    solver_state: object
    controller_state: object
    n_acc: Array
    n_rej: Array
    result: diffrax.RESULTS  # the first error of the solver or controller (else successful)
    obs: object


class DiffraxSolver(AbstractSolver):
    """`diffrax.diffeqsolve` with an adaptive PID controller.

    The default, `Kvaerno5` (ESDIRK, L-stable), handles both stiffnesses of the loop: modal
    frequencies up to ~3e4 rad/s and the fast adaptive feedback (ν̂₁·Σc₀b₁ up to ~1e4 1/s).
    Gradients use diffrax's recursive checkpoint adjoint. The divergence bound
    (`ClosedLoop.diverged`) is a terminating `diffrax.Event`, so a run that blows up ends with
    `event_occurred` ("diverged") at the step that crossed it, as in jaxfin's own loop.

    **Fields:** `solver` (a diffrax solver), `adjoint` (a diffrax adjoint),
    `dt0` initial step [s], `h_max` largest step [s] (the PID controller's `dtmax`; it bounds
    how many points of a grid one step covers, as `RosenbrockSolver.h_max`), `rtol`/`atol`
    default tolerances (Kvaerno5 meets the accuracy standard at 1e-7/1e-9 with margin).
    """

    solver: diffrax.AbstractSolver = diffrax.Kvaerno5()
    adjoint: diffrax.AbstractAdjoint = diffrax.RecursiveCheckpointAdjoint()
    dt0: float = eqx.field(default=1e-6, static=True)
    h_max: float = eqx.field(default=0.25, static=True)
    rtol: float = eqx.field(default=1e-7, static=True)
    atol: float = eqx.field(default=1e-9, static=True)

    supports_observers: ClassVar[bool] = True

    def forward_mode(self) -> "DiffraxSolver":
        return dataclasses.replace(self, adjoint=diffrax.ForwardMode())

    def observe(self, closed_loop, y0, t0, t1, observer: AbstractObserver, *, rtol, atol, max_steps):
        """Integrate from t0 to t1 with `solver` and a `PIDController(rtol, atol, dtmax=h_max)`, feeding
        every accepted step (a `DenseStep`) to `observer`. Step by step as `diffeqsolve`'s
        loop, with the step-size decisions `stop_gradient`-ed; `RecursiveCheckpointAdjoint` runs it checkpointed (reverse mode), any other
        adjoint as a plain `lax.while_loop` (forward mode, `jax.jvp`).

        **Returns:** `(observer_state, result, num_steps, num_rejected, t_stop, y_stop)`, as
        `loop.integrate`: the time and state where the run ended (t1, or where it diverged).
        """
        term = diffrax.ODETerm(lambda t, y, args: closed_loop(t, y))
        ctrl = diffrax.PIDController(rtol=rtol, atol=atol, dtmax=self.h_max)
        reverse = isinstance(self.adjoint, diffrax.RecursiveCheckpointAdjoint)
        solver = _with_root_tolerances(self.solver, ctrl)
        if isinstance(solver, diffrax.AbstractRungeKutta) and solver.scan_kind is None:
            # The stages' loop kind, as diffrax's adjoints choose it: a checkpointed stage loop
            # is a custom_vjp, which forward mode cannot differentiate.
            solver = eqx.tree_at(lambda v: v.scan_kind, solver, "bounded" if reverse else "lax", is_leaf=lambda x: x is None)
        dtype = y0.dtype
        t0 = jnp.asarray(t0, dtype=dtype)
        t1 = jnp.asarray(t1, dtype=dtype)
        order = solver.error_order(term)
        t_next = lax.stop_gradient(jnp.minimum(t0 + self.dt0, t1))
        _, ctrl_state = ctrl.init(term, t0, t1, y0, self.dt0, None, solver.func, order)
        # A step that would end within ~100 ulp of t1 ends on t1 (diffrax's `_clip_to_end`).
        t1_floor = t1
        for _ in range(100):
            t1_floor = eqxi.prevbefore(t1_floor)
        init = _Carry(
            t=t0, t_next=t_next, y=y0, solver_state=solver.init(term, t0, t_next, y0, None), controller_state=ctrl_state,
            n_acc=jnp.asarray(0), n_rej=jnp.asarray(0), result=diffrax.RESULTS.successful, obs=observer.init(closed_loop, t0, y0),
        )

        def cond(c):
            return (c.t < t1) & (c.n_acc + c.n_rej < max_steps) & (c.result == diffrax.RESULTS.successful)

        def body(c):
            y1, err, dense_info, solver_state, s_res = solver.step(term, c.t, c.t_next, c.y, None, c.solver_state, False)
            err = jnp.where(jnp.isnan(err), jnp.inf, err)
            keep, t_prev, t_next, _, ctrl_state, c_res = ctrl.adapt_step_size(
                c.t, c.t_next, c.y, y1, None, err, order, c.controller_state
            )
            t_prev = jnp.minimum(t_prev, t1)
            t_next = jnp.where(t_next > t1_floor, jnp.where(keep, t1, t_prev + 0.5 * (t1 - t_prev)), t_next)
            # Step-size decisions are not differentiated (as jaxfin's RODAS4 loop): the
            # derivative is that of the discrete solution for its step sequence. Through the
            # controller it would add du/dt·∂t_node/∂p at every node, which at a sharp peak
            # (a steep u between the nodes) swamps the derivative of the peak itself.
            t_prev, t_next = lax.stop_gradient(t_prev), lax.stop_gradient(t_next)
            ctrl_state = lax.stop_gradient(ctrl_state)
            # A rejected (possibly non-finite) attempt must not poison the derivatives.
            y1 = jnp.where(keep, y1, c.y)
            dense_info = jax.tree.map(lambda d: jnp.where(keep, d, jnp.zeros_like(d)), dense_info)
            interp = solver.interpolation_cls(t0=c.t, t1=c.t_next, **dense_info)
            step = DenseStep(t0=c.t, t1=c.t_next, y0=c.y, y1=y1, interp=interp, at_break=jnp.zeros((), dtype=bool))
            obs = observer.update(closed_loop, c.obs, step, keep)
            res = diffrax.RESULTS.where(keep, s_res, diffrax.RESULTS.successful)
            res = diffrax.RESULTS.where(res == diffrax.RESULTS.successful, c_res, res)
            # The divergence bound, as `solve`'s terminating event and jaxfin's own loop: stop on
            # the first accepted state beyond it ("diverged").
            diverged = keep & lax.stop_gradient(closed_loop.diverged(c.t_next, y1))
            res = diffrax.RESULTS.where(diverged, diffrax.RESULTS.event_occurred, res)
            return _Carry(
                t=t_prev,
                t_next=t_next,
                y=y1,
                solver_state=jax.tree.map(lambda a, b: jnp.where(keep, a, b), solver_state, c.solver_state),
                controller_state=ctrl_state,
                n_acc=c.n_acc + keep.astype(c.n_acc.dtype),
                n_rej=c.n_rej + (~keep).astype(c.n_rej.dtype),
                result=diffrax.RESULTS.where(c.result == diffrax.RESULTS.successful, res, c.result),
                obs=obs,
            )

        if reverse:
            final = eqxi.while_loop(cond, body, init, max_steps=max_steps, buffers=lambda c: observer.buffers(c.obs),
                                    kind="checkpointed", checkpoints=self.adjoint.checkpoints)
        else:
            final = lax.while_loop(cond, body, init)
        short = (final.result == diffrax.RESULTS.successful) & (final.t < t1)
        result = diffrax.RESULTS.where(short, diffrax.RESULTS.max_steps_reached, final.result)
        return final.obs, result, final.n_acc, final.n_rej, final.t, final.y

    def solve(self, closed_loop, y0, ts, *, rtol, atol, max_steps) -> RawSolution:
        sol = diffrax.diffeqsolve(
            diffrax.ODETerm(lambda t, y, args: closed_loop(t, y)),
            self.solver,
            t0=ts[0],
            t1=ts[-1],
            dt0=self.dt0,
            y0=y0,
            saveat=diffrax.SaveAt(subs=[diffrax.SubSaveAt(ts=ts), diffrax.SubSaveAt(t1=True)]),
            stepsize_controller=diffrax.PIDController(rtol=rtol, atol=atol, dtmax=self.h_max),
            adjoint=self.adjoint,
            max_steps=max_steps,
            event=diffrax.Event(cond_fn=lambda t, y, args, **kwargs: closed_loop.diverged(t, y)),
            throw=False,
        )
        (_, t_stop), (ys, y_stop) = sol.ts, sol.ys
        return RawSolution(
            ys=ys,
            result=sol.result,
            num_steps=sol.stats["num_accepted_steps"],
            num_rejected=sol.stats["num_rejected_steps"],
            t_stop=t_stop[-1],
            y_stop=y_stop[-1],
        )


def _with_root_tolerances(solver, ctrl):
    """An implicit solver's root-finder tolerances left to the step-size controller
    (`diffrax.use_stepsize_tol`) set from it, as `diffeqsolve` does."""
    if not isinstance(solver, diffrax.AbstractImplicitSolver):
        return solver
    attrs = [a for a in ("rtol", "atol", "norm") if getattr(solver.root_finder, a) is use_stepsize_tol]
    if not attrs:
        return solver
    return eqx.tree_at(lambda s: tuple(getattr(s.root_finder, a) for a in attrs), solver, tuple(getattr(ctrl, a) for a in attrs))

