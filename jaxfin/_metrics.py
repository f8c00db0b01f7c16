"""Closed-loop performance metrics: their definitions (`Metrics`) and an offline reference.

Every metric a command reports (`simulate`, `reproduce`, `compare`, sweeps, sensitivity,
worst-case, tuning) comes from the continuous solution: `jaxfin.simulate_metrics`
(`jaxfin._online`) accumulates them inside the time loop from each step's dense output.
`compute_metrics(solution)` evaluates the same definitions on a save grid (trapezoidal
integrals, maxima over the saved instants): it is **the test reference only**, exact for
the quantities a grid resolves (θ(T), u(T)) and converging to the online values as the grid
is refined (`tests/test_online.py`); its peaks under-report a spike between saved instants.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from ._closed_loop import Solution

_S = Float[Array, ""]


class Metrics(eqx.Module):
    """**Fields** (angles in degrees where the name says `_deg`, else SI):
    - `settling_time`: the last exit from the 2 % band |θ − θ_cmd| ≤ 0.02|θ_cmd| [s],
      linearly interpolated between saved instants; 0 if θ is never outside the band.
      **NaN when θ never settles**: θ is outside the band at the last saved instant t = T
      (as MATLAB's `stepinfo` and python-control's `step_info` report it). Then
      `settled` is False.
    - `settled`: θ is inside the band at t = T (the rule above; always a boolean).
    - `rise_time`: the first time θ reaches 90 % of θ_cmd minus the first time it reaches
      10 % (each linearly interpolated) [s]; **NaN when 90 % is never reached** within T.
    - `overshoot`: max(θ − θ_cmd)/|θ_cmd| ·100, floored at 0 [%].
    - `theta_6s_deg`, `theta_final_deg`: θ at 6 s and at T [deg]; **θ(6 s) is NaN when
      T < 6 s** (not reached, like the settling time).
    - `peak_voltage`: max |u| [V]; `final_voltage`: u(T) [V].
    - `ise_theta`, `iae_theta`: ∫(θ − θ_cmd(t))² dt [rad²·s], ∫|θ − θ_cmd(t)| dt [rad·s]
      (against the command at each instant; settling, rise and overshoot refer to the final
      command θ_cmd,f).
    - `ise_ref`: ∫(θ − θ_ref)² dt [rad²·s], tracking error of the reference angle trajectory.
    - `ise_y`, `iae_y`: ∫ỹ² dt [rad²/s], ∫|ỹ| dt [rad].
    - `ise_u`: ∫u² dt [V²·s].
    - `time_saturated`: time the law's voltage is at or past the limit, ∫ 1[|u_cmd| ≥ u_max] dt
      on the save grid (trapezoidal) [s]; 0 without a limit.
    - `peak_modal` (2n,): max_t |η_i(t)| per mode [modal units].
    """

    settling_time: _S
    settled: Bool[Array, ""]
    rise_time: _S
    overshoot: _S
    theta_6s_deg: _S
    theta_final_deg: _S
    peak_voltage: _S
    final_voltage: _S
    ise_theta: _S
    iae_theta: _S
    ise_ref: _S
    ise_y: _S
    iae_y: _S
    ise_u: _S
    time_saturated: _S
    peak_modal: Float[Array, " 2n"]


SCALAR_METRICS = tuple(f for f in Metrics.__dataclass_fields__ if f != "peak_modal")
# Metrics that are NaN by definition when their event is not reached within T (not a failure).
NOT_REACHED_NAN = ("settling_time", "rise_time", "theta_6s_deg")
# The unit of each scalar metric, as the `Metrics` docstring gives it ("" for a boolean): what
# the commands print after a metric's value.
UNITS = {
    "settling_time": "s", "settled": "", "rise_time": "s", "overshoot": "%", "theta_6s_deg": "deg",
    "theta_final_deg": "deg", "peak_voltage": "V", "final_voltage": "V", "ise_theta": "rad²·s", "iae_theta": "rad·s",
    "ise_ref": "rad²·s", "ise_y": "rad²/s", "iae_y": "rad", "ise_u": "V²·s", "time_saturated": "s",
}
# The same, with the SPR certificate's μ* and margin [1/s]: every metric a study or figure names.
# The metrics of the modal model's SPR certificate alone (eq 28: no time integration).
CERTIFICATE_METRICS = ("mu_star", "spr_margin")
METRIC_UNITS = {**UNITS, "mu_star": "1/s", "spr_margin": "1/s"}


def _trapz(f, t):
    return jnp.sum(0.5 * (f[1:] + f[:-1]) * jnp.diff(t))


def _first_crossing(t, x, level):
    """First time x(t) ≥ level, linearly interpolated; NaN if never."""
    above = x >= level
    i = jnp.argmax(above)
    i0 = jnp.maximum(i - 1, 0)
    frac = jnp.clip((level - x[i0]) / jnp.where(x[i] != x[i0], x[i] - x[i0], 1.0), 0.0, 1.0)
    t_cross = jnp.where(i > 0, t[i0] + frac * (t[i] - t[i0]), t[0])
    return jnp.where(jnp.any(above), t_cross, jnp.nan)


def settling_time(t, theta, theta_cmd, band: float = 0.02):
    """Last exit from the band |θ − θ_cmd| ≤ band·|θ_cmd|, linearly interpolated; NaN if
    θ is outside the band at the last instant (never settles within the horizon)."""
    err = jnp.abs(theta - theta_cmd) - band * jnp.abs(theta_cmd)
    outside = err > 0
    # Index of the last sample outside the band.
    idx = jnp.arange(t.shape[0])
    last = jnp.max(jnp.where(outside, idx, -1))
    nxt = jnp.minimum(last + 1, t.shape[0] - 1)
    frac = jnp.clip(err[last] / jnp.where(err[last] != err[nxt], err[last] - err[nxt], 1.0), 0.0, 1.0)
    t_exit = t[last] + frac * (t[nxt] - t[last])
    return jnp.where(last < 0, t[0], jnp.where(last == t.shape[0] - 1, jnp.nan, t_exit))


def time_saturated(sol: Solution):
    """∫ 1[|u_cmd| ≥ u_max] dt [s] on the save grid (0 when u_max = inf or u_cmd is absent)."""
    if sol.u_cmd is None or sol.u_max is None:
        return jnp.zeros(())
    sat = (jnp.abs(sol.u_cmd) >= sol.u_max).astype(sol.t.dtype)
    return _trapz(sat, sol.t)


def compute_metrics(sol: Solution) -> Metrics:
    """The `Metrics` of `sol` evaluated on its save grid: the offline **test reference** of
    `simulate_metrics` (module doc), not what the commands report."""
    t, th, cmd = sol.t, sol.theta, sol.theta_cmd
    # The tracking error is against the command θ_cmd(t); settling, rise and overshoot refer
    # to its final value θ_cmd,f (the same for a constant command).
    e = th - (cmd if sol.theta_cmd_t is None else sol.theta_cmd_t)
    sgn = jnp.where(cmd >= 0, 1.0, -1.0)
    frac = sgn * th / jnp.where(cmd != 0, jnp.abs(cmd), 1.0)  # progress toward the command
    rise = _first_crossing(t, frac, 0.9) - _first_crossing(t, frac, 0.1)
    band = 0.02 * jnp.abs(cmd)
    return Metrics(
        settling_time=settling_time(t, th, cmd),
        settled=jnp.abs(th[-1] - cmd) <= band,
        rise_time=rise,
        overshoot=jnp.maximum(jnp.max(frac) - 1.0, 0.0) * 100.0,
        theta_6s_deg=jnp.where(t[-1] >= 6.0, jnp.rad2deg(jnp.interp(6.0, t, th)), jnp.nan),
        theta_final_deg=jnp.rad2deg(th[-1]),
        peak_voltage=jnp.max(jnp.abs(sol.u)),
        final_voltage=sol.u[-1],
        ise_theta=_trapz(e**2, t),
        iae_theta=_trapz(jnp.abs(e), t),
        ise_ref=_trapz((th - sol.theta_ref) ** 2, t),
        ise_y=_trapz(sol.y_tilde**2, t),
        iae_y=_trapz(jnp.abs(sol.y_tilde), t),
        ise_u=_trapz(sol.u**2, t),
        time_saturated=time_saturated(sol),
        peak_modal=jnp.max(jnp.abs(sol.eta), axis=0),
    )


def metrics_to_dict(m: Metrics) -> dict:
    """Plain floats (a bool for `settled`, a list for `peak_modal`), for JSON; NaN stays NaN
    here and is written as null (`jaxfin._io`)."""
    out = {k: float(np.asarray(getattr(m, k))) for k in SCALAR_METRICS}
    out["settled"] = bool(np.asarray(m.settled))
    out["peak_modal"] = np.asarray(m.peak_modal).tolist()
    return out
