"""Plain diffrax: any diffrax solver with a PID step-size controller."""

from __future__ import annotations

import dataclasses

import diffrax
import equinox as eqx

from .base import AbstractSolver, RawSolution


class DiffraxSolver(AbstractSolver):
    """`diffrax.diffeqsolve` with an adaptive PID controller.

    The default, `Kvaerno5` (ESDIRK, L-stable), handles both stiffnesses of the loop: modal
    frequencies up to ~3e4 rad/s and the fast adaptive feedback (ν̂₁·Σc₀b₁ up to ~1e4 1/s).
    Gradients use diffrax's recursive checkpoint adjoint. The divergence bound
    (`ClosedLoop.diverged`) is a terminating `diffrax.Event`, so a run that blows up ends with
    `event_occurred` ("diverged") at the step that crossed it, as in jaxfin's own loop.

    **Fields:** `solver` (a diffrax solver), `adjoint` (a diffrax adjoint),
    `dt0` initial step [s], `rtol`/`atol` default tolerances (Kvaerno5 meets the accuracy
    standard at 1e-7/1e-9 with margin).
    """

    solver: diffrax.AbstractSolver = diffrax.Kvaerno5()
    adjoint: diffrax.AbstractAdjoint = diffrax.RecursiveCheckpointAdjoint()
    dt0: float = eqx.field(default=1e-6, static=True)
    rtol: float = eqx.field(default=1e-7, static=True)
    atol: float = eqx.field(default=1e-9, static=True)

    def forward_mode(self) -> "DiffraxSolver":
        return dataclasses.replace(self, adjoint=diffrax.ForwardMode())

    def solve(self, closed_loop, y0, ts, *, rtol, atol, max_steps) -> RawSolution:
        sol = diffrax.diffeqsolve(
            diffrax.ODETerm(lambda t, y, args: closed_loop(t, y)),
            self.solver,
            t0=ts[0],
            t1=ts[-1],
            dt0=self.dt0,
            y0=y0,
            saveat=diffrax.SaveAt(subs=[diffrax.SubSaveAt(ts=ts), diffrax.SubSaveAt(t1=True)]),
            stepsize_controller=diffrax.PIDController(rtol=rtol, atol=atol),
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
