"""jaxfin's adaptive Rosenbrock loops (the batch-first lane loop and the one-lane reverse-mode
loop), with observers instead of a step buffer.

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
from typing import Any

import diffrax
import equinox as eqx
import equinox.internal as eqxi
import jax
import jax.numpy as jnp
from jax import lax
from jaxtyping import Array

from .._small import msum as _msum
from .batch import dense, error_norm, plant_arrays, propose, step, take, where_lanes
from .tableau import RODAS4, RosenbrockTableau

ADJOINTS = ("reverse", "forward", "none")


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


# Why a lane stopped before t_end (its `stop`).
RUNNING, DIVERGED, COLLAPSED = 0, 1, 2
# The step-size floor, relative to |t_end|: 1e3 ulps of t_end (2.2e-12 s for T = 10 s). A
# proposed step below it (after rejections shrank it by fac_min each) means the step size has
# collapsed: the loop stops with `dt_min_reached` instead of burning its budget on rejections.
H_FLOOR = 1e3 * 2.220446049250313e-16
# The outcome codes the loops return (`result_of` maps them to `diffrax.RESULTS`).
SUCCESSFUL, EVENT, DT_MIN, MAX_STEPS = 0, 1, 2, 3


def result_of(code) -> diffrax.RESULTS:
    """The `diffrax.RESULTS` of an outcome code of `integrate`/`integrate_lanes`."""
    R = diffrax.RESULTS
    return R.where(code == EVENT, R.event_occurred,
                   R.where(code == DT_MIN, R.dt_min_reached, R.where(code == MAX_STEPS, R.max_steps_reached, R.successful)))


class Controls(eqx.Module):
    """The loop's constants (static): tolerances (u's: atol_u [V] and rtol_u_factor·rtol), first and largest step [s], the controller's
    safety factor and step-ratio limits, the step budget per solve (accepted + rejected)."""

    rtol: float = eqx.field(static=True)
    atol: float = eqx.field(static=True)
    atol_u: float = eqx.field(static=True)
    rtol_u_factor: float = eqx.field(static=True)
    max_steps: int = eqx.field(static=True)
    dt0: float = eqx.field(static=True)
    h_max: float = eqx.field(static=True)
    safety: float = eqx.field(static=True)
    fac_min: float = eqx.field(static=True)
    fac_max: float = eqx.field(static=True)


class _Lanes(eqx.Module):
    """The state of L lanes (leading axis L everywhere)."""

    t: Array
    y: Array
    h: Array  # proposed next step [s]
    n_acc: Array
    n_rej: Array
    stop: Array  # RUNNING, DIVERGED or COLLAPSED
    obs: Any


def _attempt(tab, cl, plant, breaks, c: _Lanes, active, observer_update, t_end, k: Controls) -> _Lanes:
    """One step attempt on every lane (`active` lanes; the others take a harmless masked step,
    since h = 0 would put 1/h = inf into the derivatives)."""
    h_floor = H_FLOOR * jnp.abs(t_end)
    c = eqx.tree_at(lambda x: (x.t, x.h), c, (lax.stop_gradient(c.t), lax.stop_gradient(c.h)))
    has_breaks = breaks.shape[-1] > 0
    # Step onto the next breakpoint of a schedule, never across it (as diffrax's jump_ts).
    t_break = jnp.min(jnp.where(breaks > c.t[:, None], breaks, jnp.inf), axis=-1) if has_breaks else jnp.inf
    t1 = jnp.minimum(c.t + c.h, t_end)
    at_break = t_break <= t1
    t1 = jnp.where(at_break, t_break, t1)
    h = jnp.where(active, t1 - c.t, k.dt0)
    t1 = jnp.where(active, t1, c.t + h)
    t_last = jnp.where(at_break, jnp.nextafter(t1, c.t), t1)
    out = step(tab, cl, c.t, h, c.y, t_last if has_breaks else None, plant=plant)
    en = error_norm(out, c.y, k.rtol, k.atol, k.atol_u, k.rtol_u_factor * k.rtol)
    accept = active & jnp.isfinite(en) & (en <= 1.0)
    h_new = propose(en, h, accept, order=tab.order, safety=k.safety, fac_min=k.fac_min, fac_max=k.fac_max, h_max=k.h_max)
    # A rejected (possibly non-finite) attempt must not poison the derivatives: 0·inf = nan.
    y1 = where_lanes(accept, out.y1, c.y)
    k2 = where_lanes(accept, out.k2, 0.0 * c.y)
    k3 = where_lanes(accept, out.k3, 0.0 * c.y)
    stp = Step(t0=c.t, t1=t1, y0=c.y, y1=y1, k2=k2, k3=k3, at_break=at_break & active)
    obs = observer_update(cl, c.obs, stp, accept)
    # Stop on the first accepted state beyond the divergence bound (the model blew up), or when
    # the next step would be below the floor (the step size collapsed).
    diverged = accept & lax.stop_gradient(eqx.filter_vmap(lambda cc, tt, yy: cc.diverged(tt, yy))(cl, t1, y1))
    collapsed = active & ~accept & (h_new < h_floor)
    stop = jnp.where(diverged, DIVERGED, jnp.where(collapsed, COLLAPSED, c.stop))
    return _Lanes(
        t=jnp.where(accept, t1, c.t),
        y=y1,
        h=h_new,
        n_acc=c.n_acc + accept.astype(c.n_acc.dtype),
        n_rej=c.n_rej + (active & ~accept).astype(c.n_rej.dtype),
        stop=jnp.where(active, stop, c.stop),
        obs=obs,
    )


def _running(c: _Lanes, t_end, max_steps):
    return (c.t < t_end) & (c.stop == RUNNING) & (c.n_acc + c.n_rej < max_steps)


def _code(c: _Lanes, t_end):
    return jnp.where(c.stop == DIVERGED, EVENT, jnp.where(c.stop == COLLAPSED, DT_MIN,
                                                         jnp.where(c.t >= t_end, SUCCESSFUL, MAX_STEPS))).astype(jnp.int32)


def _fresh(t0, y0, obs, k: Controls) -> _Lanes:
    L = y0.shape[0]
    return _Lanes(t=jnp.full((L,), t0, dtype=y0.dtype), y=y0, h=jnp.full((L,), k.dt0, dtype=y0.dtype),
                  n_acc=jnp.zeros((L,), dtype=jnp.int32), n_rej=jnp.zeros((L,), dtype=jnp.int32),
                  stop=jnp.full((L,), RUNNING, dtype=jnp.int32), obs=obs)


class _Queue(eqx.Module):
    """The lane loop's carry: the lanes, their inputs, which sample each holds (`idx`), whether
    it holds one not yet written out (`live`), the next sample to start (`nxt`) and the written
    outputs (leading axis Q, the samples)."""

    lanes: _Lanes
    inputs: Any  # the lanes' (closed loop, plant arrays, breakpoints, observer), gathered at refills
    idx: Array
    live: Array
    nxt: Array
    out: Any  # (obs state, code, n_acc, n_rej, t_stop, y_stop), each (Q, ...)


def integrate_lanes(tab: RosenbrockTableau, cl_q, y0_q, t0, t_end, observer_q: "AbstractObserver", k: Controls, *,
                    n_lanes: int, refill_fraction: float = 0.125):
    """Integrate Q closed loops (`cl_q`, `y0_q`, `observer_q`: batched pytrees, every array
    leaf with a leading axis Q) on L = min(n_lanes, Q) lanes, written for the batch.

    With Q > L, a lane whose sample ends (reached t_end, diverged, collapsed, or used its
    budget) writes its outputs at its sample's index, and the lanes are refilled with the next
    samples of the queue once a `refill_fraction` of them wait (or none runs), so the batch
    waits for its slowest sample only at the queue's end. Each sample's arithmetic is
    elementwise in its lane, so its result does not depend on the lane, L or Q.

    **Returns:** `(observer_state, code, n_accepted, n_rejected, t_stop, y_stop)`, each with the
    leading axis Q (`code`: `result_of`).
    """
    Q = y0_q.shape[0]
    L = min(n_lanes, Q)
    dtype = y0_q.dtype
    # The time grid is never differentiated (and nextafter has no JVP): no tangent enters t.
    t0 = lax.stop_gradient(jnp.asarray(t0, dtype=dtype))
    t_end = lax.stop_gradient(jnp.asarray(t_end, dtype=dtype))
    breaks_q = eqx.filter_vmap(lambda c: c.breakpoints())(cl_q)  # (Q, k)
    plant_q = plant_arrays(cl_q)
    init_obs = lambda ob, cl, y: eqx.filter_vmap(lambda o, c, yy: o.init(c, t0, yy))(ob, cl, y)
    update_obs = lambda ob: (lambda cl, st, stp, acc: eqx.filter_vmap(
        lambda o, c, s, p, a: o.update(c, s, p, a))(ob, cl, st, stp, acc))

    if L == Q:  # every sample has its lane: no queue
        def cond(c: _Lanes):
            return jnp.any(_running(c, t_end, k.max_steps))

        def body(c: _Lanes) -> _Lanes:
            return _attempt(tab, cl_q, plant_q, breaks_q, c, _running(c, t_end, k.max_steps), update_obs(observer_q),
                            t_end, k)

        c = lax.while_loop(cond, body, _fresh(t0, y0_q, init_obs(observer_q, cl_q, y0_q), k))
        return c.obs, _code(c, t_end), c.n_acc, c.n_rej, c.t, c.y

    def lane_inputs(idx):  # what a lane needs of its sample, gathered only when it changes
        return take((cl_q, plant_q, breaks_q, observer_q), idx)

    idx0 = jnp.arange(L)
    inputs0 = lane_inputs(idx0)
    lanes0 = _fresh(t0, y0_q[:L], init_obs(inputs0[3], inputs0[0], y0_q[:L]), k)
    zeros_q = lambda a: jnp.zeros((Q,) + a.shape[1:], dtype=a.dtype)
    out0 = (jax.tree.map(zeros_q, lanes0.obs), jnp.zeros((Q,), jnp.int32), jnp.zeros((Q,), jnp.int32),
            jnp.zeros((Q,), jnp.int32), jnp.zeros((Q,), dtype), jnp.zeros((Q,) + y0_q.shape[1:], dtype))
    init = _Queue(lanes=lanes0, inputs=inputs0, idx=idx0, live=jnp.ones((L,), bool), nxt=jnp.asarray(L), out=out0)
    threshold = max(1, int(refill_fraction * L))

    def refill(q: _Queue) -> _Queue:
        c = q.lanes
        finished = q.live & ~_running(c, t_end, k.max_steps)
        where_to = jnp.where(finished, q.idx, Q)  # Q: dropped
        vals = (c.obs, _code(c, t_end), c.n_acc, c.n_rej, c.t, c.y)
        out = jax.tree.map(lambda o, v: o.at[where_to].set(v, mode="drop"), q.out, vals)
        new = q.nxt + jnp.cumsum(finished) - 1
        has_new = finished & (new < Q)
        idx = jnp.where(has_new, new, q.idx)
        inputs = where_lanes(has_new, lane_inputs(jnp.minimum(idx, Q - 1)), q.inputs)
        y_new = y0_q[jnp.minimum(idx, Q - 1)]
        fresh = _fresh(t0, y_new, init_obs(inputs[3], inputs[0], y_new), k)
        return _Queue(lanes=where_lanes(has_new, fresh, c), inputs=inputs, idx=idx,
                      live=(q.live & ~finished) | has_new, nxt=jnp.minimum(q.nxt + jnp.sum(finished), Q), out=out)

    def cond(q: _Queue):
        return jnp.any(q.live)

    def body(q: _Queue) -> _Queue:
        running = q.live & _running(q.lanes, t_end, k.max_steps)
        waiting = jnp.sum(q.live & ~running)
        q = lax.cond((waiting >= threshold) | ~jnp.any(running), refill, lambda q: q, q)
        running = q.live & _running(q.lanes, t_end, k.max_steps)
        cl, plant, breaks, obs = q.inputs
        lanes = _attempt(tab, cl, plant, breaks, q.lanes, running, update_obs(obs), t_end, k)
        return eqx.tree_at(lambda x: x.lanes, q, lanes)

    return lax.while_loop(cond, body, init).out


def integrate(closed_loop, y0, t0, t_end, observer: "AbstractObserver", k: Controls, *, tab: RosenbrockTableau = RODAS4,
              checkpoints: int | None = None):
    """One solve (unbatched `closed_loop`, `y0`, `observer`) in a reverse-mode differentiable
    loop: `equinox.internal.while_loop(kind="checkpointed")`, so `jax.grad` through `simulate`
    works; the save grids are eqxi buffers (not checkpointed). The step is the batch-first
    `step` on one lane (the same arithmetic as `integrate_lanes`). Step-size decisions are
    `stop_gradient`-ed: the derivative is that of the discrete solution for its step sequence.

    **Returns:** `(observer_state, code, n_accepted, n_rejected, t_stop, y_stop)` (`code`:
    `result_of`).
    """
    dtype = y0.dtype
    t0 = lax.stop_gradient(jnp.asarray(t0, dtype=dtype))
    t_end = lax.stop_gradient(jnp.asarray(t_end, dtype=dtype))
    one = lambda tree: jax.tree.map(lambda a: a[None] if eqx.is_array(a) else a, tree)
    first = lambda tree: jax.tree.map(lambda a: a[0] if eqx.is_array(a) else a, tree)
    cl1 = one(closed_loop)
    breaks = closed_loop.breakpoints()[None]
    plant1 = plant_arrays(cl1)
    init = _fresh(t0, y0[None], observer.init(closed_loop, t0, y0), k)

    def update(cl, st, stp, accept):  # the observer on the lane, unbatched (its buffers stay eqxi buffers)
        return observer.update(closed_loop, st, first(stp), accept[0])

    def cond(c):
        return _running(c, t_end, k.max_steps)[0]

    def body(c):
        return _attempt(tab, cl1, plant1, breaks, c, _running(c, t_end, k.max_steps), update, t_end, k)

    final = eqxi.while_loop(cond, body, init, max_steps=k.max_steps, buffers=lambda c: observer.buffers(c.obs),
                            kind="checkpointed", checkpoints=min(checkpoints or 1024, k.max_steps))
    return final.obs, _code(final, t_end)[0], final.n_acc[0], final.n_rej[0], final.t[0], final.y[0]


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


UNROLL = 4  # save points per step written unrolled; more: a fori_loop (a smaller program: compile time)
