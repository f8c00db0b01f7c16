"""jaxfin's adaptive RODAS4 loop, with observers instead of a step buffer.

The loop keeps only the current state. Each accepted step [t₀, t₁] is handed, with its
dense output, to an *observer*: `SaveGrid` fills the states on a save grid as steps cross
its times, `jaxfin._online.MetricsObserver` accumulates every metric online. So the number
of steps is bounded by `max_steps` only, and the carry (and, in reverse mode, each stored
checkpoint) does not grow with the step count.

The loop ends in one of four outcomes (`diffrax.RESULTS` codes; their words are `outcome_word`):
`successful` (t_end reached), `event_occurred` = **diverged** (an accepted state crossed the
closed loop's divergence bound, `ClosedLoop.diverged`: the model blew up, the solver did not
fail), `dt_min_reached` = **step size collapsed** (the proposed step fell below `H_FLOOR`·|t_end|:
more steps would not advance t), `max_steps_reached` (the budget of attempts was used up).

An observer's arrays that are written at data-dependent indices (the save grids) are
declared as `buffers`: under `vmap` the checkpointed (reverse-mode) loop then applies the
per-sample write as a scatter of the rows written, not a `select` over the whole array,
and does not store them in its checkpoints. Observers write them with
`equinox.internal.buffer_at_set`, which works in both loop kinds.
"""

from __future__ import annotations

import abc
from typing import Any, Literal

import diffrax
import equinox as eqx
import equinox.internal as eqxi
import jax.numpy as jnp
from jax import lax
from jaxtyping import Array

from .rodas4 import _msum, dense, rodas4_step

ADJOINTS = ("reverse", "forward")


class AbstractObserver(eqx.Module):
    """Watches the accepted steps of the loop.

    `init(closed_loop, t0, y0)` returns the observer's state (a pytree); `update(closed_loop,
    state, step, accept)` returns the state after `step` (a `Step`), and must leave it unchanged
    where `accept` is False (rejected attempts, and finished lanes under `vmap`): scalars via
    `jnp.where(accept, new, old)`, buffers via `.at[i].set(x, pred=accept)`.
    `buffers(state)` names the leaves written at data-dependent indices (see module doc).
    """

    @abc.abstractmethod
    def init(self, closed_loop, t0, y0) -> Any:
        raise NotImplementedError

    @abc.abstractmethod
    def update(self, closed_loop, state, step: "Step", accept) -> Any:
        raise NotImplementedError

    def buffers(self, state):
        return ()


class Step(eqx.Module):
    """One accepted step: [t0, t1], end states y0, y1 and the dense-output vectors k2, k3.

    `at_break`: the step ends on a breakpoint of a schedule (`ClosedLoop.breakpoints`), where
    the inputs may jump: evaluate its end at `t1_left` (the left limit, one ulp before t1) and
    the next step's start at t1 (the right value).
    """

    t0: Array
    t1: Array
    y0: Array
    y1: Array
    k2: Array
    k3: Array
    at_break: Array

    @property
    def t1_left(self):
        return jnp.where(self.at_break, jnp.nextafter(self.t1, self.t0), self.t1)

    def at(self, s):
        """y(t0 + s·(t1 − t0)), s ∈ [0, 1] (RODAS4's stiffly accurate dense output)."""
        return dense(self.y0, self.y1, self.k2, self.k3, s)

    def linear(self, w):
        """The dense output of the scalar w·y, as a `ScalarStep` (w a weight vector)."""
        return ScalarStep(_msum(w * self.y0), _msum(w * self.y1), _msum(w * self.k2), _msum(w * self.k3))


class ScalarStep(eqx.Module):
    """The dense output of one linear functional of the state over a step (a cubic in s)."""

    a0: Array
    a1: Array
    k2: Array
    k3: Array

    def __call__(self, s):
        return dense(self.a0, self.a1, self.k2, self.k3, s)


class _Carry(eqx.Module):
    t: Array
    y: Array
    h: Array  # proposed next step [s]
    n_acc: Array
    n_rej: Array
    stop: Array  # RUNNING, DIVERGED or COLLAPSED
    obs: Any


# Why the loop stopped before t_end (the carry's `stop`).
RUNNING, DIVERGED, COLLAPSED = 0, 1, 2
# The step-size floor, relative to |t_end|: 1e3 ulps of t_end (2.2e-12 s for T = 10 s). A
# proposed step below it (after rejections shrank it by fac_min each) means the step size has
# collapsed: the loop stops with `dt_min_reached` instead of burning its budget on rejections.
H_FLOOR = 1e3 * 2.220446049250313e-16


def integrate(
    closed_loop,
    y0,
    t0,
    t_end,
    observer: AbstractObserver,
    *,
    rtol,
    atol,
    max_steps: int,
    dt0: float,
    h_max: float,
    safety: float,
    fac_min: float,
    fac_max: float,
    adjoint: Literal["reverse", "forward"] = "reverse",
    checkpoints: int | None = None,
):
    """Adaptive RODAS4 from t0 to t_end, feeding each accepted step to `observer`.

    One loop iteration attempts one step (elementary controller, error order 4, limits as in
    `rodas.f`). `adjoint="reverse"`: `equinox.internal.while_loop(kind="checkpointed")`,
    reverse-mode differentiable (`jax.grad`); `"forward"`: a plain `lax` loop, forward-mode
    differentiable (`jax.jvp`, `jax.jacfwd`), which is cheaper for a few parameters (as
    `diffrax.ForwardMode`). Step-size decisions are `stop_gradient`-ed: the derivative is that
    of the discrete solution for its step sequence.

    After each accepted step the loop asks `closed_loop.diverged(t1, y1)` (a documented bound
    on the physical signals) and stops there if so; it also stops when the proposed step falls
    below `H_FLOOR`·|t_end| (module doc).

    **Returns:** `(observer_state, result, n_accepted, n_rejected, t_stop, y_stop)`: `result` a
    `diffrax.RESULTS` (`successful`; `event_occurred` when the closed loop diverged;
    `dt_min_reached` when the step size collapsed; `max_steps_reached` when `max_steps`
    attempts did not reach `t_end`); `t_stop`, `y_stop` the time and state where the loop
    ended (t_end and y(t_end) on success; the first diverged state on divergence).
    """
    if adjoint not in ADJOINTS:
        raise ValueError(f"adjoint = {adjoint!r} is invalid: must be one of {ADJOINTS}")
    f = lambda t, y: closed_loop(t, y)
    n_state = y0.shape[0]
    t0 = jnp.asarray(t0, dtype=y0.dtype)
    t_end = jnp.asarray(t_end, dtype=y0.dtype)
    init = _Carry(
        t=t0,
        y=y0,
        h=jnp.asarray(dt0, dtype=y0.dtype),
        n_acc=jnp.asarray(0),
        n_rej=jnp.asarray(0),
        stop=jnp.asarray(RUNNING),
        obs=observer.init(closed_loop, t0, y0),
    )
    h_floor = H_FLOOR * jnp.abs(t_end)

    def cond(c):
        return (c.t < t_end) & (c.stop == RUNNING) & (c.n_acc + c.n_rej < max_steps)

    breaks = closed_loop.breakpoints()

    def body(c):
        # Under vmap, finished lanes keep running (masked) until the last one ends: give them
        # a harmless step, since h = 0 would put 1/h = inf into the derivatives.
        active = (c.t < t_end) & (c.stop == RUNNING)
        # Step onto the next breakpoint of a schedule, never across it (as diffrax's jump_ts).
        t_break = jnp.min(jnp.where(breaks > c.t, breaks, jnp.inf)) if breaks.shape[0] else jnp.inf
        t1 = jnp.minimum(c.t + c.h, t_end)
        at_break = t_break <= t1
        t1 = jnp.where(at_break, t_break, t1)
        h = jnp.where(active, t1 - c.t, dt0)
        t1 = jnp.where(active, t1, c.t + h)
        t_last = jnp.where(at_break, jnp.nextafter(t1, c.t), t1)
        y1, err, k2, k3 = rodas4_step(f, closed_loop, c.t, h, c.y, t_last if breaks.shape[0] else None)
        scale = atol + rtol * jnp.maximum(jnp.abs(c.y), jnp.abs(y1))
        e = lax.stop_gradient(err / scale)
        en = jnp.sqrt(_msum(e * e) / n_state)
        ok = jnp.isfinite(en)
        accept = active & ok & (en <= 1.0)
        en_safe = jnp.where(ok, jnp.maximum(en, 1e-10), 1.0)
        fac = jnp.where(ok, safety * en_safe ** (-0.25), fac_min)
        fac = jnp.clip(fac, fac_min, jnp.where(accept, fac_max, 1.0))
        h_new = lax.stop_gradient(jnp.minimum(h * fac, h_max))
        # A rejected (possibly non-finite) attempt must not poison the derivatives: 0·inf = nan.
        y1 = jnp.where(accept, y1, c.y)
        k2 = jnp.where(accept, k2, 0.0)
        k3 = jnp.where(accept, k3, 0.0)
        step = Step(t0=c.t, t1=t1, y0=c.y, y1=y1, k2=k2, k3=k3, at_break=at_break & active)
        obs = observer.update(closed_loop, c.obs, step, accept)
        # Stop on the first accepted state beyond the divergence bound (the model blew up), or
        # when the next step would be below the floor (the step size collapsed).
        diverged = accept & lax.stop_gradient(closed_loop.diverged(t1, y1))
        collapsed = active & ~accept & (h_new < h_floor)
        stop = jnp.where(diverged, DIVERGED, jnp.where(collapsed, COLLAPSED, c.stop))
        return _Carry(
            t=jnp.where(accept, t1, c.t),
            y=y1,
            h=h_new,
            n_acc=c.n_acc + accept.astype(c.n_acc.dtype),
            n_rej=c.n_rej + (~accept).astype(c.n_rej.dtype),
            stop=jnp.where(active, stop, c.stop),
            obs=obs,
        )

    buffers = lambda c: observer.buffers(c.obs)
    if adjoint == "reverse":
        final = eqxi.while_loop(
            cond,
            body,
            init,
            max_steps=max_steps,
            buffers=buffers,
            kind="checkpointed",
            checkpoints=min(checkpoints or 1024, max_steps),
        )
    else:
        # A plain lax loop: under vmap it is ~1.7x cheaper than equinox's "lax" kind and ~2.4x
        # than the checkpointed one (benchmarks/README.md). The step budget is in `cond`.
        final = lax.while_loop(cond, body, init)
    R = diffrax.RESULTS
    result = R.where(
        final.stop == DIVERGED,
        R.event_occurred,
        R.where(
            final.stop == COLLAPSED,
            R.dt_min_reached,
            R.where(final.t >= t_end, R.successful, R.max_steps_reached),
        ),
    )
    return final.obs, result, final.n_acc, final.n_rej, final.t, final.y


class SaveGrid(AbstractObserver):
    """The state at the save times `ts` (uniform: `ts = linspace(t0, T, n)`), written as the
    steps cross them.

    A step can cover at most `per_step` grid points (⌊h_max/Δt⌋ + 2, static); those are
    evaluated from its dense output and scattered into the (n, n_state) buffer.
    """

    ts: Array
    per_step: int = eqx.field(static=True)

    def init(self, closed_loop, t0, y0):
        ys = jnp.full((self.ts.shape[0], y0.shape[0]), jnp.inf, dtype=y0.dtype)
        return ys.at[0].set(y0)

    def buffers(self, state):
        return state

    def update(self, closed_loop, ys, step, accept):
        n = self.ts.shape[0]
        # First grid index strictly after t0 (index 0 = t0 is written at init).
        k0 = jnp.searchsorted(self.ts, step.t0, side="right")
        h = step.t1 - step.t0

        def write(j, ys):
            k = k0 + j
            kc = jnp.minimum(k, n - 1)
            t_k = self.ts[kc]
            inside = (k < n) & (t_k <= step.t1) & accept
            s = jnp.clip((t_k - step.t0) / jnp.where(h > 0, h, 1.0), 0.0, 1.0)
            return eqxi.buffer_at_set(ys, kc, step.at(s), pred=inside)

        if self.per_step <= UNROLL:
            for j in range(self.per_step):
                ys = write(j, ys)
            return ys
        return lax.fori_loop(0, self.per_step, write, ys)


UNROLL = 32  # save points per step written unrolled; more: a fori_loop (fine grids)
