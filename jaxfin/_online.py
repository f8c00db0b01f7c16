"""Metrics computed inside the time loop, from each accepted step's dense output.

`simulate_metrics(scenario)` is the path of sweeps and tuning: it returns the `Metrics` of
`compute_metrics` (same definitions, see `_metrics.py`) and θ(t), u(t) on a coarse grid,
without ever storing the trajectory, so its cost and memory do not depend on the step count.

Per accepted step [t₀, t₁] (`MetricsObserver.update`), with s ∈ [0, 1] the step's fraction:
- θ(s) = c₀·η(s) is RODAS4's cubic dense output (exact within the method's interpolant);
- the controller signals (u, ỹ, u_cmd, θ_cmd(t), θ_ref) are evaluated at the 5 Gauss–Lobatto
  nodes s = 0, (1 ∓ √(3/7))/2, 1/2, 1 (the s = 0 values are the previous step's s = 1);
- integrals (ISE, IAE, ∫u², time saturated) use the 5-point Lobatto rule (exact for
  polynomials of degree 7, so ∫(θ − θ_cmd)² is exact for a constant command);
- peaks (|u|, overshoot, |η_i|) are maxima over the nodes;
- the settling time is the last exit from the band |θ − θ_cmd,f| ≤ 0.02|θ_cmd,f|, the
  rise-time crossings the first times θ reaches 10 % / 90 % of θ_cmd,f, each located inside
  its step by bisection of the cubic θ(s) between the bracketing nodes;
- θ(6 s) is read from the step that contains t = 6 s (NaN when T < 6 s: not reached); the coarse θ, u grid from the steps
  that contain its times (θ exactly, u by the quartic through the 5 node values).
"""

from __future__ import annotations

import math

import diffrax
import equinox as eqx
import equinox.internal as eqxi
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from ._closed_loop import ClosedLoop, Solution, make_solution
from ._metrics import Metrics
from ._scenario import Scenario
from ._solver import AbstractObserver
from ._solver.base import Outcome
from ._solver.loop import UNROLL, SaveGrid
from ._solver.rodas4 import _msum
from ._solver.rosenbrock import points_per_step

# Gauss–Lobatto 5-point rule on [0, 1].
_R = math.sqrt(3.0 / 7.0)
_NODES = (0.0, 0.5 * (1.0 - _R), 0.5, 0.5 * (1.0 + _R), 1.0)
_WEIGHTS = (1.0 / 20.0, 49.0 / 180.0, 16.0 / 45.0, 49.0 / 180.0, 1.0 / 20.0)
_BISECTIONS = 16  # bracket / 2¹⁶ (≤ 4e-6 s for a 0.25-s step), then a secant step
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


class MetricsState(eqx.Module):
    """The running metrics (see the module docs), plus the coarse-grid buffers."""

    first: _Node  # the integrands at the current step's start
    ise_theta: Array
    iae_theta: Array
    ise_ref: Array
    ise_y: Array
    iae_y: Array
    ise_u: Array
    time_saturated: Array
    peak_voltage: Array
    frac_max: Array
    peak_modal: Array
    outside_end: Array  # θ outside the band at the current time
    t_exit: Array  # last exit from the band so far [s]
    t_rise10: Array  # NaN until reached [s]
    t_rise90: Array
    theta_6s: Array
    theta_c: Array  # buffer (n_traj,)
    u_c: Array  # buffer (n_traj,)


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
    overshoot refer to), `t_end` T [s], `ts` (n_traj,) the coarse grid [s], `per_step` the
    most coarse points one step can cover (static).
    """

    cmd_final: Float[Array, ""]
    t_end: Float[Array, ""]
    ts: Float[Array, " n_traj"]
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
        theta0 = _msum(cl.split(y0)[0] * cl.plant.c0)
        return MetricsState(
            first=nd,
            ise_theta=z,
            iae_theta=z,
            ise_ref=z,
            ise_y=z,
            iae_y=z,
            ise_u=z,
            time_saturated=z,
            peak_voltage=jnp.abs(nd.u),
            frac_max=nd.frac,
            peak_modal=nd.eta_abs,
            outside_end=self._err_band(theta0) > 0,
            t_exit=t0,
            t_rise10=jnp.where(nd.frac >= 0.1, t0, nan),
            t_rise90=jnp.where(nd.frac >= 0.9, t0, nan),
            theta_6s=jnp.where(t0 >= T_THETA_6S, theta0, nan),  # NaN until t = 6 s is reached
            theta_c=jnp.full(self.ts.shape, jnp.nan, dtype=y0.dtype).at[0].set(theta0),
            u_c=jnp.full(self.ts.shape, jnp.nan, dtype=y0.dtype).at[0].set(nd.u),
        )

    def buffers(self, state):
        return (state.theta_c, state.u_c)

    def update(self, cl, st: MetricsState, step, accept):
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

        # Settling: the last exit from the band (MetricsState.t_exit), located in this step
        # between the last node outside and the next one.
        g_band = lambda s: self._err_band(theta(s))
        out = [st.outside_end] + [self._err_band(theta(s)) > 0 for s in _NODES[1:]]
        lo, exits = _NODES[0], out[0]
        for a in range(1, 4):
            lo = jnp.where(out[a], _NODES[a], lo)
            exits = exits | out[a]
        t_exit = jnp.where(exits, step.t0 + _bisect(g_band, lo, lo + _gap(lo)) * h, st.t_exit)
        t_exit = jnp.where(out[4], step.t1, t_exit)

        # Rise: first crossings of 10 % and 90 % of the final command, between the first
        # node at or above the level and the node before it.
        def crossing(t_prev, level):
            lo, hit = _NODES[3], jnp.zeros((), dtype=bool)
            for b in range(4, 0, -1):
                at_b = (nodes[b].frac >= level) & (nodes[b - 1].frac < level)
                lo = jnp.where(at_b, _NODES[b - 1], lo)
                hit = hit | at_b
            g = lambda s: level - self._frac_scale * theta(s)  # > 0 below the level
            t_new = jnp.where(hit, step.t0 + _bisect(g, lo, lo + _gap(lo)) * h, t_prev)
            return jnp.where(jnp.isnan(t_prev), t_new, t_prev)

        # θ(6 s), when this step contains it.
        s6 = jnp.clip((T_THETA_6S - step.t0) / jnp.where(h > 0, h, 1.0), 0.0, 1.0)
        has6 = (step.t0 < T_THETA_6S) & (T_THETA_6S <= step.t1)
        theta_6s = jnp.where(has6, theta(s6), st.theta_6s)

        new = MetricsState(
            first=start_next,
            ise_theta=st.ise_theta + quad(lambda n: n.e**2),
            iae_theta=st.iae_theta + quad(lambda n: jnp.abs(n.e)),
            ise_ref=st.ise_ref + quad(lambda n: n.e_ref**2),
            ise_y=st.ise_y + quad(lambda n: n.y_tilde**2),
            iae_y=st.iae_y + quad(lambda n: jnp.abs(n.y_tilde)),
            ise_u=st.ise_u + quad(lambda n: n.u**2),
            time_saturated=st.time_saturated + quad(lambda n: n.sat),
            peak_voltage=jnp.maximum(st.peak_voltage, jnp.maximum(peak(lambda n: jnp.abs(n.u)),
                                                                   _peak_between_nodes(cl, step, [n.u for n in nodes]))),
            frac_max=jnp.maximum(st.frac_max, peak(lambda n: n.frac)),
            peak_modal=jnp.maximum(st.peak_modal, peak(lambda n: n.eta_abs)),
            outside_end=out[4],
            t_exit=t_exit,
            t_rise10=crossing(st.t_rise10, 0.1),
            t_rise90=crossing(st.t_rise90, 0.9),
            theta_6s=theta_6s,
            theta_c=st.theta_c,
            u_c=st.u_c,
        )
        new = jax.tree.map(lambda a, b: jnp.where(accept, a, b), new, st)

        # The coarse grid: θ exactly (cubic), u by the quartic through the node values.
        n = self.ts.shape[0]
        k0 = jnp.searchsorted(self.ts, step.t0, side="right")
        def write(j, bufs):
            theta_c, u_c = bufs
            k = k0 + j
            kc = jnp.minimum(k, n - 1)
            inside = (k < n) & (self.ts[kc] <= step.t1) & accept
            s = jnp.clip((self.ts[kc] - step.t0) / jnp.where(h > 0, h, 1.0), 0.0, 1.0)
            u_s = sum(_lagrange(i, s) * nd.u for i, nd in enumerate(nodes))
            return eqxi.buffer_at_set(theta_c, kc, theta(s), pred=inside), eqxi.buffer_at_set(u_c, kc, u_s, pred=inside)

        bufs = (st.theta_c, st.u_c)
        if self.per_step <= UNROLL:  # a few points per step: unrolled; more: one loop (a smaller program)
            for j in range(self.per_step):
                bufs = write(j, bufs)
        else:
            bufs = jax.lax.fori_loop(0, self.per_step, write, bufs)
        return eqx.tree_at(lambda m: (m.theta_c, m.u_c), new, bufs)

    def metrics(self, st: MetricsState, theta_final, done) -> Metrics:
        """The `Metrics` at the end of the run; a failed solve (`done` False) has none: NaN
        everywhere, `settled` False (the result code says why)."""
        settled = ~st.outside_end
        m = Metrics(
            settling_time=jnp.where(settled, st.t_exit, jnp.nan),
            settled=settled,
            rise_time=st.t_rise90 - st.t_rise10,
            overshoot=jnp.maximum(st.frac_max - 1.0, 0.0) * 100.0,
            theta_6s_deg=jnp.rad2deg(st.theta_6s),
            theta_final_deg=jnp.rad2deg(theta_final),
            peak_voltage=st.peak_voltage,
            final_voltage=st.first.u,
            ise_theta=st.ise_theta,
            iae_theta=st.iae_theta,
            ise_ref=st.ise_ref,
            ise_y=st.ise_y,
            iae_y=st.iae_y,
            ise_u=st.ise_u,
            time_saturated=st.time_saturated,
            peak_modal=st.peak_modal,
        )
        m = jax.tree.map(lambda v: jnp.where(done, v, jnp.nan), eqx.tree_at(lambda q: q.settled, m, jnp.nan))
        return eqx.tree_at(lambda q: q.settled, m, settled & done)


def _peak_between_nodes(cl: ClosedLoop, step, u_nodes):
    """max |u| inside the step between the nodes: two steps of successive parabolic
    interpolation of |u(s)| from the best interior node and its neighbours, each vertex
    evaluated exactly (the controller on the dense state). The nodes alone sample |u| every
    ~h/4 and miss a sharp peak by ~|u''|(h/4)²/8 (issue: 1.3 V at a 34-µs peak). A vertex that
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


class OnlineResult(Outcome):
    """`simulate_metrics`' output.

    **Fields:** `metrics` (`Metrics`), `t` (n_traj,) [s], `theta` [rad] and `u` [V] on it,
    `result` (`diffrax.RESULTS`; its word: `outcome`), `num_steps`, `num_rejected`, and
    `t_stop` [s], `y_stop` where the integration ended (see `Solution`); `peak_nu` max |ν̂ᵢ|
    over the continuous solution (`GainPeaks`; filled by `simulate_with_metrics` only).
    """

    metrics: Metrics
    t: Float[Array, " n_traj"]
    theta: Float[Array, " n_traj"]
    u: Float[Array, " n_traj"]
    result: object
    num_steps: Int[Array, ""]
    num_rejected: Int[Array, ""]
    t_stop: Float[Array, ""] = None
    y_stop: Float[Array, " n_state"] = None
    peak_nu: Float[Array, "3"] | None = None  # max |ν̂ᵢ| (simulate_with_metrics only)


def forward_mode(scenario: Scenario) -> Scenario:
    """The scenario with its solver in forward mode (`AbstractSolver.forward_mode`): what sweeps
    (no derivatives) and forward-mode derivatives (`jvp`, `jacfwd`) run."""
    return eqx.tree_at(lambda s: s.options.solver, scenario, scenario.options.solver.forward_mode())


def no_derivatives(scenario: Scenario) -> Scenario:
    """The scenario with its solver set up for runs that are never differentiated
    (`AbstractSolver.no_derivatives`): `RosenbrockSolver`'s batch rule hands a `vmap` of
    solves whole to the batch-first lane loop. What the sweep and the single runs use."""
    return eqx.tree_at(lambda s: s.options.solver, scenario, scenario.options.solver.no_derivatives())


def _metrics_observer(scenario: Scenario, cl: ClosedLoop, n_traj: int) -> MetricsObserver:
    solver = scenario.options.solver
    if not solver.supports_observers:
        raise TypeError(f"simulate_metrics: the solver {type(solver).__name__} cannot feed observers (no `observe`); "
                        "use RosenbrockSolver or DiffraxSolver")
    T = float(scenario.options.T)
    ts_c = np.linspace(0.0, T, n_traj)
    return MetricsObserver(cmd_final=cl.controller.final_command, t_end=jnp.asarray(T), ts=jnp.asarray(ts_c),
                           per_step=points_per_step(solver.h_max, ts_c))


def _online_result(obs: MetricsObserver, st: MetricsState, result, n_acc, n_rej, t_stop, y_stop) -> OnlineResult:
    done = result == diffrax.RESULTS.successful
    return OnlineResult(
        metrics=obs.metrics(st, st.theta_c[-1], done),
        t=obs.ts,
        theta=jnp.where(done, st.theta_c, jnp.nan),
        u=jnp.where(done, st.u_c, jnp.nan),
        result=result,
        num_steps=n_acc,
        num_rejected=n_rej,
        t_stop=t_stop,
        y_stop=y_stop,
    )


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
    obs = _metrics_observer(scenario, cl, n_traj)
    rtol, atol = opts.tolerances
    st, *outcome = opts.solver.observe(cl, cl.init(), 0.0, float(opts.T), obs, rtol=rtol, atol=atol,
                                       max_steps=opts.max_steps)
    return _online_result(obs, st, *outcome)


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
                online=_metrics_observer(scenario, cl, 2), gains=GainPeaks())
    rtol, atol = opts.tolerances
    (ys, st, nu_peak), *outcome = opts.solver.observe(cl, cl.init(), 0.0, float(opts.T), obs, rtol=rtol, atol=atol,
                                                      max_steps=opts.max_steps)
    sol = make_solution(cl, jnp.asarray(ts), ys, *outcome)
    return sol, eqx.tree_at(lambda r: r.peak_nu, _online_result(obs.online, st, *outcome), nu_peak,
                            is_leaf=lambda x: x is None)
