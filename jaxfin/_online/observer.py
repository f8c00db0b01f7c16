"""The metrics observer: what one accepted step adds to every metric (the package's docstring
says how), and where the crossings and the peak |u| are located after the loop."""

from __future__ import annotations

import math

import equinox as eqx
import equinox.internal as eqxi
import jax
import jax.numpy as jnp
from jax.flatten_util import ravel_pytree as _ravel
from jaxtyping import Array, Float

from .._closed_loop import ClosedLoop
from .._metrics import Metrics
from .._small import msum as _msum
from .._solver import AbstractObserver
from .._solver.loop import UNROLL, ScalarStep, Step

# Gauss–Lobatto 5-point rule on [0, 1].
_R = math.sqrt(3.0 / 7.0)
_NODES = (0.0, 0.5 * (1.0 - _R), 0.5, 0.5 * (1.0 + _R), 1.0)
_WEIGHTS = (1.0 / 20.0, 49.0 / 180.0, 16.0 / 45.0, 49.0 / 180.0, 1.0 / 20.0)
_BISECTIONS = 16  # bracket / 2¹⁶ (≤ 4e-6 s for a 0.25-s step), then a secant step
# The integrals (Metrics fields) and their integrands at a node, in the order of `_Running.integrals`.
_INTEGRALS = ("ise_theta", "iae_theta", "ise_ref", "ise_y", "iae_y", "ise_u", "time_saturated")
BAND = 0.02  # settling band, fraction of |θ_cmd|
T_THETA_6S = 6.0  # [s] the paper's "converges in less than 6 s"


class _Node(eqx.Module):
    """The integrands at one instant."""

    e: Array  # θ − θ_cmd(t) [rad]
    e_ref: Array  # θ − θ_ref [rad]
    y_tilde: Array  # [rad/s]
    u: Array  # [V]
    sat: Array  # 1 if |u_cmd| ≥ u_max
    frac: Array  # sgn(θ_cmd,f)·θ/|θ_cmd,f|, progress toward the final command
    eta_abs: Array  # |η| (2n,)


def _node(cl: ClosedLoop, frac_scale, t, y) -> _Node:
    sig = cl.signals(t, y)
    eta, _, z = cl.split(y)
    theta = _msum(eta * cl.plant.c0)
    return _Node(
        e=theta - sig.theta_cmd,
        e_ref=theta - cl.reference_angle(z),
        y_tilde=sig.y_tilde,
        u=sig.u,
        sat=(jnp.abs(sig.u_cmd) >= cl.controller.u_max).astype(y.dtype),
        frac=frac_scale * theta,
        eta_abs=jnp.abs(eta),
    )


class _Bracket(eqx.Module):
    """A step's cubic θ(s) and the node interval [lo, hi] in which a crossing was detected:
    located after the loop (`located`)."""

    t0: Array  # [s]
    h: Array  # [s]
    lo: Array  # node fraction s
    hi: Array
    theta: ScalarStep  # θ's dense output over the step [rad]

    @staticmethod
    def empty(dtype):
        z = jnp.zeros((), dtype=dtype)
        return _Bracket(t0=z, h=z, lo=z, hi=z + 1.0, theta=ScalarStep(z, z, z, z))

    def located(self, g):
        """t of the root of g(θ) in [lo, hi] (g(θ(lo)) > 0 ≥ g(θ(hi)))."""
        return self.t0 + _bisect(lambda s: g(self.theta(s)), self.lo, self.hi) * self.h


class _PeakCandidate(eqx.Module):
    """A step kept whole for the final |u| refinement: the estimate it was ranked by [V], the
    step, and u at its five nodes [V]."""

    est: Array
    step: Step
    u_nodes: Array  # (5,)


def _integrands(nd: _Node):
    """The `_INTEGRALS`' integrands at one node, (7,)."""
    return jnp.stack([nd.e**2, jnp.abs(nd.e), nd.e_ref**2, nd.y_tilde**2, jnp.abs(nd.y_tilde), nd.u**2, nd.sat])


class _Running(eqx.Module):
    """The running metrics (see the module docs)."""

    first: _Node  # the integrands at the current step's start
    integrals: Array  # (7,) the `_INTEGRALS` so far
    peak_voltage: Array
    frac_max: Array
    peak_modal: Array
    outside_end: Array  # θ outside the band at the current time
    t_exit: Array  # last exit from the band so far [s], when not `exit_pending`
    exit_pending: Array  # the last exit is inside `exit_at` (located after the loop)
    exit_at: _Bracket
    t_rise10: Array  # NaN until reached [s] (or pending)
    rise10_pending: Array
    rise10_at: _Bracket
    t_rise90: Array
    rise90_pending: Array
    rise90_at: _Bracket
    peak_best: _PeakCandidate  # the step with the largest peak estimate so far
    peak_second: _PeakCandidate  # the runner-up
    theta_6s: Array
    k_next: Array  # the next coarse-grid index to write (int32)

    @staticmethod
    def zeros(n_modal: int, n_state: int, dtype) -> "_Running":
        """A `_Running` of zeros: the layout of `MetricsState.packed`."""
        z = jnp.zeros((), dtype)
        no = jnp.zeros((), bool)
        zy = jnp.zeros((n_state,), dtype)
        node = _Node(e=z, e_ref=z, y_tilde=z, u=z, sat=z, frac=z, eta_abs=jnp.zeros((n_modal,), dtype))
        br = _Bracket.empty(dtype)
        cand = _PeakCandidate(est=z, step=Step(t0=z, t1=z, y0=zy, y1=zy, k2=zy, k3=zy, at_break=no),
                              u_nodes=jnp.zeros((len(_NODES),), dtype))
        return _Running(first=node, integrals=jnp.zeros((len(_INTEGRALS),), dtype), peak_voltage=z, frac_max=z, peak_modal=node.eta_abs, outside_end=no, t_exit=z, exit_pending=no,
                        exit_at=br, t_rise10=z, rise10_pending=no, rise10_at=br, t_rise90=z, rise90_pending=no,
                        rise90_at=br, peak_best=cand, peak_second=cand, theta_6s=z, k_next=jnp.zeros((), jnp.int32))


class MetricsState(eqx.Module):
    """The observer's state: the running metrics packed into ONE vector (`running` unpacks
    them), and the coarse-grid buffers. Packed, a step's masked update (`jnp.where(accept,
    new, old)`) is one select instead of one per metric: each leaf of a loop's carry is a
    kernel of its own in the compiled step."""

    packed: Array  # `_Running`, raveled (float64; booleans and the index as 0/1 and integers)
    theta_c: Array  # buffer (n_traj,)
    u_c: Array  # buffer (n_traj,)
    n_modal: int = eqx.field(static=True)
    n_state: int = eqx.field(static=True)

    @property
    def running(self) -> _Running:
        return _ravel(_Running.zeros(self.n_modal, self.n_state, self.packed.dtype))[1](self.packed)

    @staticmethod
    def of(running: _Running, theta_c, u_c) -> "MetricsState":
        return MetricsState(packed=_ravel(running)[0], theta_c=theta_c, u_c=u_c, n_modal=running.first.eta_abs.shape[0],
                            n_state=running.peak_best.step.y0.shape[0])


def _gap(lo):
    """The distance from Lobatto node `lo` to the next one (lo may be traced)."""
    gap = _NODES[1] - _NODES[0]
    for a in range(1, 4):
        gap = jnp.where(lo == _NODES[a], _NODES[a + 1] - _NODES[a], gap)
    return gap


def _bisect(g, lo, hi):
    """A root of g in [lo, hi] with g(lo) > 0 ≥ g(hi): bisection (a `fori_loop`, traced
    once), then one secant step on the final bracket."""

    def halve(_, c):
        lo, hi, g_lo, g_hi = c
        mid = 0.5 * (lo + hi)
        g_mid = g(mid)
        pos = g_mid > 0
        return jnp.where(pos, mid, lo), jnp.where(pos, hi, mid), jnp.where(pos, g_mid, g_lo), jnp.where(pos, g_hi, g_mid)

    lo, hi = jnp.asarray(lo, dtype=float), jnp.asarray(hi, dtype=float)
    lo, hi, g_lo, g_hi = jax.lax.fori_loop(0, _BISECTIONS, halve, (lo, hi, g(lo), g(hi)))
    w = g_lo / jnp.where(g_lo != g_hi, g_lo - g_hi, 1.0)
    return lo + jnp.clip(w, 0.0, 1.0) * (hi - lo)


class MetricsObserver(AbstractObserver):
    """Accumulates `Metrics` and the coarse θ, u grid over the accepted steps.

    **Fields:** `cmd_final` θ_cmd,f [rad] (the final command, that settling, rise and
    overshoot refer to), `t_end` T [s], `ts` (n_traj,) the coarse grid [s], `closed_loop` the
    closed loop being integrated (the final peak refinement evaluates its controller),
    `per_step` the most coarse points one step can cover (static).
    """

    cmd_final: Float[Array, ""]
    t_end: Float[Array, ""]
    ts: Float[Array, " n_traj"]
    closed_loop: ClosedLoop
    per_step: int = eqx.field(static=True)

    @property
    def _frac_scale(self):
        c = self.cmd_final
        return jnp.where(c >= 0, 1.0, -1.0) / jnp.where(c != 0, jnp.abs(c), 1.0)

    def _err_band(self, theta):
        return jnp.abs(theta - self.cmd_final) - BAND * jnp.abs(self.cmd_final)

    def init(self, cl, t0, y0):
        nd = _node(cl, self._frac_scale, t0, y0)
        z = jnp.zeros((), dtype=y0.dtype)
        nan = jnp.full((), jnp.nan, dtype=y0.dtype)
        no = jnp.zeros((), dtype=bool)
        theta0 = _msum(cl.split(y0)[0] * cl.plant.c0)
        zy = jnp.zeros_like(y0)
        empty_step = Step(t0=z, t1=z, y0=zy, y1=zy, k2=zy, k3=zy, at_break=no)
        cand = _PeakCandidate(est=jnp.full((), -jnp.inf, dtype=y0.dtype), step=empty_step,
                              u_nodes=jnp.zeros(len(_NODES), dtype=y0.dtype))
        br = _Bracket.empty(y0.dtype)
        running = _Running(
            first=nd,
            integrals=jnp.zeros((len(_INTEGRALS),), dtype=y0.dtype),
            peak_voltage=jnp.abs(nd.u),
            frac_max=nd.frac,
            peak_modal=nd.eta_abs,
            outside_end=self._err_band(theta0) > 0,
            t_exit=t0 + z,
            exit_pending=no,
            exit_at=br,
            t_rise10=jnp.where(nd.frac >= 0.1, t0, nan),
            rise10_pending=no,
            rise10_at=br,
            t_rise90=jnp.where(nd.frac >= 0.9, t0, nan),
            rise90_pending=no,
            rise90_at=br,
            peak_best=cand,
            peak_second=cand,
            theta_6s=jnp.where(t0 >= T_THETA_6S, theta0, nan),  # NaN until t = 6 s is reached
            k_next=jnp.ones((), dtype=jnp.int32),  # index 0 (t0) is written here
        )
        return MetricsState.of(running, jnp.full(self.ts.shape, jnp.nan, dtype=y0.dtype).at[0].set(theta0),
                               jnp.full(self.ts.shape, jnp.nan, dtype=y0.dtype).at[0].set(nd.u))

    def buffers(self, state):
        return (state.theta_c, state.u_c)

    def update(self, cl, state: MetricsState, step, accept):
        # Steps with RODAS4's dense-output form are kept for the after-the-loop location;
        # others (a diffrax interpolant) are located in the step.
        keep = isinstance(step, Step)
        st = state.running
        h = step.t1 - step.t0
        # The three interior nodes in one batched evaluation (one copy of the controller in
        # the compiled step instead of three).
        inner = jax.vmap(lambda s: _node(cl, self._frac_scale, step.t0 + s * h, step.at(s)))(
            jnp.asarray(_NODES[1:-1], dtype=step.y0.dtype))
        nodes = [st.first] + [jax.tree.map(lambda x: x[i], inner) for i in range(3)]
        last = _node(cl, self._frac_scale, step.t1_left, step.y1)
        nodes.append(last)
        # After a breakpoint the next step starts from the inputs' right value.
        start_next = jax.tree.map(
            lambda a, b: jnp.where(step.at_break, a, b), _node(cl, self._frac_scale, step.t1, step.y1), last
        ) if cl.breakpoints().shape[0] else last
        quad = lambda fn: h * sum(w * fn(nd) for w, nd in zip(_WEIGHTS, nodes))
        peak = lambda fn: jnp.max(jnp.stack([fn(nd) for nd in nodes]), axis=0)
        theta = step.linear(jnp.concatenate([cl.plant.c0, jnp.zeros(step.y0.shape[0] - cl.plant.c0.shape[0])]))
        s_n = jnp.asarray(_NODES, dtype=step.y0.dtype)

        # Settling: the last exit from the band, between the last node outside and the next one.
        out = [st.outside_end] + [self._err_band(theta(s)) > 0 for s in _NODES[1:]]
        lo, exits = _NODES[0], out[0]
        for a in range(1, 4):
            lo = jnp.where(out[a], _NODES[a], lo)
            exits = exits | out[a]
        hi = lo + _gap(lo)
        if keep:
            exit_at = _select(exits, _Bracket(t0=step.t0, h=h, lo=jnp.asarray(lo, h.dtype), hi=hi, theta=theta), st.exit_at)
            exit_pending = (st.exit_pending | exits) & ~out[4]
            t_exit = st.t_exit
        else:
            exit_at, exit_pending = st.exit_at, st.exit_pending
            t_exit = jnp.where(exits, step.t0 + _bisect(lambda s: self._err_band(theta(s)), lo, hi) * h, st.t_exit)
        t_exit = jnp.where(out[4], step.t1, t_exit)

        # Rise: first crossings of 10 % and 90 % of the final command, between the first
        # node at or above the level and the node before it.
        def crossing(t_prev, pending, bracket, level):
            lo, hit = _NODES[3], jnp.zeros((), dtype=bool)
            for b in range(4, 0, -1):
                at_b = (nodes[b].frac >= level) & (nodes[b - 1].frac < level)
                lo = jnp.where(at_b, _NODES[b - 1], lo)
                hit = hit | at_b
            first = hit & jnp.isnan(t_prev) & ~pending
            hi = lo + _gap(lo)
            if keep:
                new = _Bracket(t0=step.t0, h=h, lo=jnp.asarray(lo, h.dtype), hi=hi, theta=theta)
                return t_prev, pending | first, _select(first, new, bracket)
            g = lambda s: level - self._frac_scale * theta(s)  # > 0 below the level
            return jnp.where(first, step.t0 + _bisect(g, lo, hi) * h, t_prev), pending, bracket

        t_rise10, rise10_pending, rise10_at = crossing(st.t_rise10, st.rise10_pending, st.rise10_at, 0.1)
        t_rise90, rise90_pending, rise90_at = crossing(st.t_rise90, st.rise90_pending, st.rise90_at, 0.9)

        # θ(6 s), when this step contains it.
        s6 = jnp.clip((T_THETA_6S - step.t0) / jnp.where(h > 0, h, 1.0), 0.0, 1.0)
        has6 = (step.t0 < T_THETA_6S) & (T_THETA_6S <= step.t1)
        theta_6s = jnp.where(has6, theta(s6), st.theta_6s)

        # Peak |u|: the nodes' running max; the step kept whole if its estimate ranks in the top two.
        u_nodes = jnp.stack([nd.u for nd in nodes])
        node_peak = jnp.max(jnp.abs(u_nodes))
        best, second = st.peak_best, st.peak_second
        if keep:
            est = _peak_estimate(jnp.abs(u_nodes), s_n)
            cand = _PeakCandidate(est=est, step=step, u_nodes=u_nodes)
            b1 = est > best.est
            b2 = ~b1 & (est > second.est)
            second = _select(b1, best, _select(b2, cand, second))
            best = _select(b1, cand, best)
            peak_now = node_peak
        else:
            peak_now = jnp.maximum(node_peak, _peak_between_nodes(cl, step, [n.u for n in nodes]))

        new = _Running(
            first=start_next,
            integrals=st.integrals + quad(_integrands),
            peak_voltage=jnp.maximum(st.peak_voltage, peak_now),
            frac_max=jnp.maximum(st.frac_max, peak(lambda n: n.frac)),
            peak_modal=jnp.maximum(st.peak_modal, peak(lambda n: n.eta_abs)),
            outside_end=out[4],
            t_exit=t_exit,
            exit_pending=exit_pending,
            exit_at=exit_at,
            t_rise10=t_rise10,
            rise10_pending=rise10_pending,
            rise10_at=rise10_at,
            t_rise90=t_rise90,
            rise90_pending=rise90_pending,
            rise90_at=rise90_at,
            peak_best=best,
            peak_second=second,
            theta_6s=theta_6s,
            k_next=st.k_next,
        )

        # The coarse grid: θ exactly (cubic), u by the quartic through the node values, from
        # the carried index on (the points in (t0, t1]; a step covers at most per_step).
        n = self.ts.shape[0]
        def write(j, carry):
            theta_c, u_c, count = carry
            k = st.k_next + j
            kc = jnp.minimum(k, n - 1)
            inside = (k < n) & (self.ts[kc] <= step.t1) & accept
            s = jnp.clip((self.ts[kc] - step.t0) / jnp.where(h > 0, h, 1.0), 0.0, 1.0)
            u_s = sum(_lagrange(i, s) * nd.u for i, nd in enumerate(nodes))
            return (eqxi.buffer_at_set(theta_c, kc, theta(s), pred=inside),
                    eqxi.buffer_at_set(u_c, kc, u_s, pred=inside), count + inside.astype(jnp.int32))

        carry = (state.theta_c, state.u_c, jnp.zeros((), jnp.int32))
        if self.per_step <= UNROLL:  # a few points per step: unrolled; more: one loop (a smaller program)
            for j in range(self.per_step):
                carry = write(j, carry)
        else:
            carry = jax.lax.fori_loop(0, self.per_step, write, carry)
        theta_c, u_c, count = carry
        new = eqx.tree_at(lambda m: m.k_next, new, new.k_next + count)
        packed = MetricsState.of(new, theta_c, u_c).packed
        return MetricsState(packed=jnp.where(accept, packed, state.packed), theta_c=theta_c, u_c=u_c,
                            n_modal=state.n_modal, n_state=state.n_state)

    def metrics(self, state: MetricsState, theta_final, done) -> Metrics:
        """The `Metrics` at the end of the run, the kept crossings and peak candidates located
        here; a failed solve (`done` False) has none: NaN everywhere, `settled` False (the
        result code says why)."""
        st = state.running
        settled = ~st.outside_end
        t_exit = jnp.where(st.exit_pending, st.exit_at.located(self._err_band), st.t_exit)
        rise = lambda t, pending, at, level: jnp.where(
            pending, at.located(lambda th: level - self._frac_scale * th), t)
        t_rise10 = rise(st.t_rise10, st.rise10_pending, st.rise10_at, 0.1)
        t_rise90 = rise(st.t_rise90, st.rise90_pending, st.rise90_at, 0.9)
        # The kept steps' times carry no tangent (the loop's times are never differentiated, and
        # nextafter has no JVP): their packed tangents are zero, stop_gradient says so.
        sg_times = lambda stp: eqx.tree_at(lambda q: (q.t0, q.t1), stp, (jax.lax.stop_gradient(stp.t0),
                                                                           jax.lax.stop_gradient(stp.t1)))
        refined = lambda c: jnp.where(c.est > -jnp.inf,
                                      _peak_between_nodes(self.closed_loop, sg_times(c.step), list(c.u_nodes)), 0.0)
        peak_voltage = jnp.maximum(st.peak_voltage, jnp.maximum(refined(st.peak_best), refined(st.peak_second)))
        m = Metrics(
            settling_time=jnp.where(settled, t_exit, jnp.nan),
            settled=settled,
            rise_time=t_rise90 - t_rise10,
            overshoot=jnp.maximum(st.frac_max - 1.0, 0.0) * 100.0,
            theta_6s_deg=jnp.rad2deg(st.theta_6s),
            theta_final_deg=jnp.rad2deg(theta_final),
            peak_voltage=peak_voltage,
            final_voltage=st.first.u,
            **{name: st.integrals[i] for i, name in enumerate(_INTEGRALS)},
            peak_modal=st.peak_modal,
        )
        m = jax.tree.map(lambda v: jnp.where(done, v, jnp.nan), eqx.tree_at(lambda q: q.settled, m, jnp.nan))
        return eqx.tree_at(lambda q: q.settled, m, settled & done)


def _select(m, a, b):
    """`a` where m else `b`, two pytrees of one structure, as ONE select of their raveled
    leaves (one kernel, not one per leaf)."""
    flat_a, unravel = _ravel(a)
    return unravel(jnp.where(m, flat_a, _ravel(b)[0]))


def _peak_estimate(a, s_n):
    """An estimate of max |u| over a step from its node values a (5,) alone: the vertex of the
    parabola through the largest interior-bracketed node and its neighbours (the first step of
    `_peak_between_nodes`, its vertex not evaluated), at least the node maximum."""
    j = jnp.clip(jnp.argmax(a), 1, 3)
    x0, x1, x2 = s_n[j - 1], s_n[j], s_n[j + 1]
    f0, f1, f2 = a[j - 1], a[j], a[j + 1]
    num = (x1 - x0) ** 2 * (f1 - f2) - (x1 - x2) ** 2 * (f1 - f0)
    den = (x1 - x0) * (f1 - f2) - (x1 - x2) * (f1 - f0)
    concave = (den != 0.0) & (f1 >= f0) & (f1 >= f2)
    xv = jnp.clip(x1 - 0.5 * num / jnp.where(den != 0.0, den, 1.0), x0, x2)
    fv = (f0 * (xv - x1) * (xv - x2) / ((x0 - x1) * (x0 - x2)) + f1 * (xv - x0) * (xv - x2) / ((x1 - x0) * (x1 - x2))
          + f2 * (xv - x0) * (xv - x1) / ((x2 - x0) * (x2 - x1)))
    return jnp.maximum(jnp.max(a), jnp.where(concave, fv, f1))


def _peak_between_nodes(cl: ClosedLoop, step, u_nodes):
    """max |u| inside the step between the nodes: two steps of successive parabolic
    interpolation of |u(s)| from the best interior node and its neighbours, each vertex
    evaluated exactly (the controller on the dense state). The nodes alone sample |u| every
    ~h/4 and miss a sharp peak by ~|u''|(h/4)²/8 (1.3 V at a 34-µs peak, tests/test_peaks.py). A vertex that
    is not new (not concave: the vertex is x1) is not evaluated again: its value is f1 (the
    re-evaluation of the collapsed bracket x1 = x2 was mis-compiled by XLA:CPU's fusion
    emitters in multi-lane programs, 0.2 % above the solution's peak:
    tests/test_peaks.py::test_peak_voltage_of_a_sample_does_not_depend_on_its_batch)."""
    a = jnp.abs(jnp.stack(u_nodes))
    s_n = jnp.asarray(_NODES, dtype=a.dtype)
    j = jnp.clip(jnp.argmax(a), 1, 3)
    xs = [s_n[j - 1], s_n[j], s_n[j + 1]]
    fs = [a[j - 1], a[j], a[j + 1]]
    h = step.t1 - step.t0
    best = fs[1]
    for _ in range(2):
        (x0, x1, x2), (f0, f1, f2) = xs, fs
        num = (x1 - x0) ** 2 * (f1 - f2) - (x1 - x2) ** 2 * (f1 - f0)
        den = (x1 - x0) * (f1 - f2) - (x1 - x2) * (f1 - f0)
        concave = (den != 0.0) & (f1 >= f0) & (f1 >= f2)
        xv = jnp.clip(x1 - 0.5 * num / jnp.where(den != 0.0, den, 1.0), x0, x2)
        xv = jnp.where(concave, xv, x1)
        t_v = jnp.minimum(step.t0 + xv * h, step.t1_left)
        # Not concave: the vertex is x1 itself, whose value is known (f1).
        fv = jnp.where(concave, jnp.abs(cl.signals(t_v, step.at(xv)).u), f1)
        best = jnp.maximum(best, fv)
        # Keep the bracket around the better of (x1, xv).
        left = xv < x1
        better = fv > f1
        nx0 = jnp.where(better, jnp.where(left, x0, x1), jnp.where(left, xv, x0))
        nf0 = jnp.where(better, jnp.where(left, f0, f1), jnp.where(left, fv, f0))
        nx1 = jnp.where(better, xv, x1)
        nf1 = jnp.where(better, fv, f1)
        nx2 = jnp.where(better, jnp.where(left, x1, x2), jnp.where(left, x2, xv))
        nf2 = jnp.where(better, jnp.where(left, f1, f2), jnp.where(left, f2, fv))
        xs, fs = [nx0, nx1, nx2], [nf0, nf1, nf2]
    return best


def _lagrange(i, s):
    """The i-th Lagrange basis polynomial of the Lobatto nodes, at s."""
    out = 1.0
    for m, xm in enumerate(_NODES):
        if m != i:
            out = out * (s - xm) / (_NODES[i] - xm)
    return out
