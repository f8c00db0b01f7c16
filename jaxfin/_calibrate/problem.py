"""The calibration's least-squares problem and its compiled Levenberg–Marquardt solve.

**Residuals** (docs/calibration.md): for experiment e, signal s (θ [rad], θ̇ [rad/s], u
[V]) and measurement time t_k, r = (y_s(t_k; x) − ỹ_{e,s,k}) / σ_s, the model's value read
from the dense output at t_k (`SampleObserver`, no save grid); for a target metric m of
experiment e, r = (m_e(x) − value) / std (the online metrics, `MetricsObserver`); for a
normal prior, r = (x_j − mean_j) / std_j. The cost is ½‖r‖².

**Coordinates.** The parameters x live in the box [low, high]; the optimizer works in
unbounded coordinates w: z = 1/(1 + e^{−w}) ∈ (0, 1), x = low + (high − low)·z (linear) or
x = low·(high/low)^z (log) (`jaxfin._study.param_box.from_unit_box`, the co-design's mapping).

**Derivatives.** The residual function carries a `custom_jvp` whose rule is J(w)·ẇ, with
J = ∂r/∂w computed by forward mode through the closed loop (`jax.jacfwd`: one batched
`jvp` per parameter through the FE assembly, the eigenproblem and the RODAS4 loop in
`adjoint="forward"`). Optimistix's Levenberg–Marquardt linearizes the residuals: with this
rule its linear operator is the materialized Jacobian, which it can transpose (the loop
itself, a `while_loop`, cannot be transposed).

The experiments are one batch (`vmap` over the stacked scenarios, so any number of them
shares one compiled program); data are arguments (`Arrays`), so new data, weights, starts
or pinned parameters never recompile.
"""

from __future__ import annotations

from typing import NamedTuple

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import optimistix as optx

from .._study.param_box import Box, apply_values, from_unit_box
from .._online import metrics_observer
from .._solver import AbstractObserver
from .observe import SampleObserver

# Targets that are a signal's value at T: read by the SampleObserver at one more time, T (the
# same value as `Metrics.final_voltage` / `theta_final_deg`: the signals at the end of the last
# step), without the full online metrics (a much smaller program). (row of the table, factor).
FINAL_VALUES = {"final_voltage": (2, 1.0), "theta_final_deg": (0, 180.0 / 3.141592653589793)}
FAILED_RESIDUAL = 1e4  # the residual of every entry of a failed solve (finite: LM rejects the step)


class CalibrationSpec(eqx.Module):
    """What fixes the compiled program (all static): the parameters' field paths and scales
    (`from_unit_box`, `apply_values`), the target metrics' names, whether any experiment has data
    or targets, and the optimizer's tolerances and step cap."""

    paths: tuple[str, ...] = eqx.field(static=True)
    scales: tuple[str, ...] = eqx.field(static=True)
    metrics: tuple[str, ...] = eqx.field(static=True)
    has_data: bool = eqx.field(static=True)
    has_targets: bool = eqx.field(static=True)
    final_only: bool = eqx.field(static=True)  # every target is in FINAL_VALUES
    rtol: float = eqx.field(static=True)
    atol: float = eqx.field(static=True)
    max_steps: int = eqx.field(static=True)


class Arrays(eqx.Module):
    """The data of one problem (all arrays: changing them never recompiles).

    `batch` the stacked experiment scenarios (E); `ts` (E, m) measurement times [s] (padded
    with T); `y` (E, 3, m) measured θ, θ̇, u (0 where absent); `w` (E, 3, m) weights 1/σ
    (0 where absent or padded); `tv`, `tw` (E, K) target values and 1/std (0: none);
    `pm`, `pw` (p,) prior means and 1/std (0: none); `box`; `pinned` (p,) bool and `w_pinned`
    (p,): parameters held at w_pinned (the profile likelihood: their Jacobian columns are
    zero, and LM's damping keeps the step defined)."""

    batch: object
    ts: jax.Array
    y: jax.Array
    w: jax.Array
    tv: jax.Array
    tw: jax.Array
    pm: jax.Array
    pw: jax.Array
    box: Box
    pinned: jax.Array
    w_pinned: jax.Array


class _Pair(AbstractObserver):
    """The samples and the online metrics from the same accepted steps."""

    samples: SampleObserver
    online: AbstractObserver

    def init(self, cl, t0, y0):
        return (self.samples.init(cl, t0, y0), self.online.init(cl, t0, y0))

    def buffers(self, state):
        return self.online.buffers(state[1])

    def update(self, cl, state, step, accept):
        return (self.samples.update(cl, state[0], step, accept), self.online.update(cl, state[1], step, accept))


def to_x(w, spec: CalibrationSpec, box: Box):
    """Unbounded w → the parameters x in their box (module doc)."""
    return from_unit_box(jax.nn.sigmoid(w), spec, box)


def dx_dw(w, spec: CalibrationSpec, box: Box):
    """∂x_j/∂w_j (p,) (the mapping is diagonal)."""
    return jax.vmap(lambda e: jax.jvp(lambda v: to_x(v, spec, box), (w,), (e,))[1])(jnp.eye(w.shape[0])).diagonal()


def experiment_outputs(x, sc, ts, spec: CalibrationSpec):
    """One experiment at parameters x: the (3, m) table of θ, θ̇, u at `ts`, the (K,) target
    metrics, and whether the solve succeeded."""
    s = apply_values(sc, x, spec)
    opts = s.options
    cl = s.closed_loop()
    rtol, atol = opts.tolerances
    if spec.final_only:  # the targets are the signals at T: one more sample time
        m = ts.shape[0]
        st, result, *_ = opts.solver.observe(cl, cl.init(), 0.0, float(opts.T),
                                             SampleObserver(ts=jnp.append(ts, float(opts.T))), rtol=rtol, atol=atol,
                                             max_steps=opts.max_steps)
        mv = jnp.stack([st[FINAL_VALUES[k][0], m] * FINAL_VALUES[k][1] for k in spec.metrics])
        return st[:, :m], mv, result == diffrax.RESULTS.successful
    samples = SampleObserver(ts=ts)
    online = metrics_observer(s, cl, 2) if spec.has_targets else None
    if spec.has_data and spec.has_targets:
        obs = _Pair(samples=samples, online=online)
    else:
        obs = samples if spec.has_data else online
    st, result, *_ = opts.solver.observe(cl, cl.init(), 0.0, float(opts.T), obs, rtol=rtol, atol=atol,
                                         max_steps=opts.max_steps)
    done = result == diffrax.RESULTS.successful
    if spec.has_data and spec.has_targets:
        tab, mst = st
    elif spec.has_data:
        tab, mst = st, None
    else:
        tab, mst = jnp.zeros((3, ts.shape[0])), st
    if spec.has_targets:
        m = online.metrics(mst, mst.theta_c[-1], done)
        mv = jnp.stack([getattr(m, k) for k in spec.metrics])
    else:
        mv = jnp.zeros((0,))
    return tab, mv, done


def model_outputs(x, arrays: Arrays, spec: CalibrationSpec):
    """All experiments (vmapped): tables (E, 3, m), metrics (E, K), ok (E,)."""
    return jax.vmap(lambda sc, ts: experiment_outputs(x, sc, ts, spec))(arrays.batch, arrays.ts)


def residuals_x(x, arrays: Arrays, spec: CalibrationSpec):
    """The weighted residual vector r(x) (module doc); a failed solve gives FAILED_RESIDUAL."""
    tab, mv, ok = model_outputs(x, arrays, spec)
    r_data = jnp.where(arrays.w > 0, (tab - arrays.y) * arrays.w, 0.0).reshape(-1)
    r_tg = jnp.where(arrays.tw > 0, (mv - arrays.tv) * arrays.tw, 0.0).reshape(-1)
    r_pr = (x - arrays.pm) * arrays.pw
    r = jnp.concatenate([r_data, r_tg, r_pr])
    good = jnp.all(ok) & jnp.all(jnp.isfinite(r))
    return jnp.where(good, r, FAILED_RESIDUAL)


def _residuals_w(w, arrays, spec):
    w = jnp.where(arrays.pinned, arrays.w_pinned, w)
    return residuals_x(to_x(w, spec, arrays.box), arrays, spec)


def value_and_jacobian(w, arrays: Arrays, spec: CalibrationSpec):
    """(r(w), ∂r/∂w) by forward mode (one jvp per parameter, batched)."""
    f = lambda v: _residuals_w(v, arrays, spec)
    J, r = jax.jacfwd(lambda v: (f(v), f(v)), has_aux=True)(w)
    return r, J


def _lm_residual(spec: CalibrationSpec):
    @jax.custom_jvp
    def fn(w, arrays):
        return _residuals_w(w, arrays, spec)

    @fn.defjvp
    def _jvp(primals, tangents):
        w, arrays = primals
        dw, _ = tangents
        r, J = value_and_jacobian(w, arrays, spec)
        return r, J @ dw

    return lambda w, arrays: (fn(w, arrays), None)


class Fit(NamedTuple):
    w: jax.Array  # (p,) the optimum in unbounded coordinates
    x: jax.Array  # (p,) in the parameters' units
    r: jax.Array  # (N,) weighted residuals there
    J: jax.Array  # (N, p) ∂r/∂w there
    steps: jax.Array  # LM steps taken
    ok: jax.Array  # optimistix reported success (converged before the step cap)
    r0: jax.Array  # (N,) weighted residuals at the start w0


@eqx.filter_jit
def solve(w0, arrays: Arrays, spec: CalibrationSpec) -> Fit:
    """Levenberg–Marquardt (optimistix) from w0; the residuals and Jacobian at the accepted
    optimum come from the solver's state (no extra solve)."""
    lm = optx.LevenbergMarquardt(rtol=spec.rtol, atol=spec.atol)
    sol = optx.least_squares(_lm_residual(spec), lm, w0, args=arrays, max_steps=spec.max_steps, throw=False,
                             has_aux=True)
    info = sol.state.f_info
    J = info.jac.as_matrix()
    w = jnp.where(arrays.pinned, arrays.w_pinned, sol.value)
    return Fit(w=w, x=to_x(w, spec, arrays.box), r=info.residual, J=J,
               steps=sol.stats["num_steps"], ok=sol.result == optx.RESULTS.successful,
               r0=_residuals_w(w0, arrays, spec))
