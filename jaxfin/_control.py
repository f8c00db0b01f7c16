"""Reference model and the CGT model reference adaptive law (eqs 20-41, docs/model.md §6), and the
robust modifications beyond the paper (σ/e-modification, projection, saturation with
anti-windup, amplifier lag, command schedules, measurement noise and delay).

The controller sees only the measured fin angle θ and rate θ̇ (paper, Section II), and it
acts on the plant only through the scalar voltage u. Its state is

    z = (ν̂ ∈ R³, x_m, [e_Δ], [u_a], [w_θ, w_θ̇])

the adaptive gains and the reference-model state (the paper's four states), then, only when
the option is on: the anti-windup filter state e_Δ, the amplifier output u_a, and the two
states of the measurement-delay approximation. `n_state` gives the length and `init()` z(0).
Every new dynamic lives in z, so the plant ↔ controller coupling stays (θ, θ̇) in, u out.

References:
- P. A. Ioannou, J. Sun, *Robust Adaptive Control*, Prentice Hall 1996, §8.5 (σ-modification,
  fixed σ) and §8.5.3 / Narendra & Annaswamy 1987 (e-modification).
- E. Lavretsky, K. A. Wise, *Robust and Adaptive Control*, Springer 2013, §11.4 (the smooth
  projection operator built on a convex function).
- S. P. Karason, A. M. Annaswamy, "Adaptive control in the presence of input constraints",
  IEEE TAC 39(11), 1994 (augmented error driven by Δu = u_sat − u_cmd).
"""

from __future__ import annotations

import math
from typing import Literal, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._small import dot, matvec
from ._validate import as_float, check_choice, check_finite, check_range, check_shape

REFERENCES = ("paper", "angle")


def _is_tracer(x) -> bool:
    return isinstance(x, jax.core.Tracer)

MODIFICATIONS = ("none", "sigma", "e")
PROJECTIONS = ("none", "box", "ellipsoid")
ANTI_WINDUPS = ("none", "augmented")


class ReferenceModel(eqx.Module):
    """First-order command generator ẋ_m = A_m x_m + B_m u_m, y_m = C_m x_m (eqs 20-21).

    **Fields:** `A_m` [1/s] (must be < 0: Hurwitz), `B_m` [1/s], `C_m` [-]. Paper: −6, 6, 1.
    """

    A_m: Float[Array, ""] = eqx.field(default=-6.0, converter=as_float)
    B_m: Float[Array, ""] = eqx.field(default=6.0, converter=as_float)
    C_m: Float[Array, ""] = eqx.field(default=1.0, converter=as_float)

    def __check_init__(self):
        check_range("command.A_m", self.A_m, high=0.0)
        check_finite("command.B_m", self.B_m)
        check_finite("command.C_m", self.C_m)


def piecewise_linear(t, times, values):
    """Piecewise-linear schedule through (times[i], values[i]), held constant outside.

    `times` must be non-decreasing; two equal consecutive times make a step (the value jumps
    to the second one at that instant). Differentiable in `values` (and in `times` away from
    the knots); works on a scalar `t`.
    """
    times = jnp.asarray(times)
    values = jnp.asarray(values)
    t0, t1 = times[:-1], times[1:]
    dv = values[1:] - values[:-1]
    dt = t1 - t0
    is_step = dt <= 0
    safe = jnp.where(is_step, 1.0, dt)
    ramp = dv / safe * (jnp.clip(t, t0, t1) - t0)
    step = jnp.where(t >= t0, dv, 0.0)
    return values[0] + jnp.sum(jnp.where(is_step, step, ramp))


def check_schedule(name: str, times, values) -> None:
    """Validate a piecewise-linear schedule (concrete values only)."""
    if _is_tracer(times) or _is_tracer(values):
        return
    tv, vv = np.asarray(times, dtype=float), np.asarray(values, dtype=float)
    if tv.ndim != 1 or vv.ndim != 1 or tv.shape != vv.shape or tv.size < 1:
        raise ValueError(
            f"{name}: times has shape {tv.shape} and values {vv.shape}: must be two equally long, non-empty 1-D lists"
        )
    check_finite(f"{name} times", tv)
    check_finite(f"{name} values", vv)
    if tv.size > 1 and np.any(np.diff(tv) < 0):
        i = int(np.flatnonzero(np.diff(tv) < 0)[0])
        raise ValueError(f"{name}: times must be non-decreasing, got {tv[i]:.6g} then {tv[i + 1]:.6g} (index {i + 1})")
    if tv.size > 2 and np.any((np.diff(tv)[1:] == 0) & (np.diff(tv)[:-1] == 0)):
        raise ValueError(f"{name}: at most two equal consecutive times (a step) are allowed")


class Measurement(eqx.Module):
    """What the controller measures: θ_meas = D[θ] + σ_θ n_θ(t), θ̇_meas = D[θ̇] + σ_θ̇ n_θ̇(t).

    **Noise.** n_θ, n_θ̇ are unit-variance Gaussian sequences drawn once from `seed` on the grid
    t_k = k·`dt` (k = 0 … ⌈`horizon`/dt⌉), independent per channel, and *linearly interpolated*
    in t (band-limited to about 1/(2 dt); held at the last value past the horizon). The noise
    is a deterministic, continuous function of t: the ODE stays deterministic and any
    adaptive solver can integrate it (resolve it with steps ≲ dt). Same seed → same noise.

    **Delay.** D is the first-order Padé approximation of a pure delay τ = `delay`,
    e^{−sτ} ≈ (1 − sτ/2)/(1 + sτ/2): for each channel x, (τ/2) ẇ = x − w and D[x] = 2w − x.
    It adds two controller states (only when `delay_states` is True, a static switch so that
    τ itself can be swept or differentiated). τ = 0 with the states on gives D[x] = x.

    **Fields:** `noise_theta` [rad], `noise_theta_dot` [rad/s] (standard deviations ≥ 0),
    `delay` τ [s] ≥ 0, `seed` (static int), `dt` (static, s > 0), `horizon` (static, s > 0),
    `delay_states` (static bool), `unit_noise` (n_k, 2) the drawn sequence (derived).
    """

    noise_theta: Float[Array, ""]
    noise_theta_dot: Float[Array, ""]
    delay: Float[Array, ""]
    unit_noise: Float[Array, "n_k 2"]
    seed: int = eqx.field(static=True)
    dt: float = eqx.field(static=True)
    horizon: float = eqx.field(static=True)
    delay_states: bool = eqx.field(static=True)

    def __init__(
        self,
        *,
        noise_theta=0.0,
        noise_theta_dot=0.0,
        delay=0.0,
        seed: int = 0,
        dt: float = 1e-3,
        horizon: float = 10.0,
        delay_states: bool | None = None,
    ):
        self.noise_theta = as_float(noise_theta)
        self.noise_theta_dot = as_float(noise_theta_dot)
        self.delay = as_float(delay)
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ValueError(f"measurement.noise_seed = {seed!r} is invalid: must be an integer >= 0")
        for name, v in (("measurement.noise_dt", dt), ("measurement.horizon", horizon)):
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} = {v!r} is invalid: must be a finite number in (0, inf)")
        n_k = int(math.ceil(horizon / dt)) + 1
        if n_k > 2_000_001:
            raise ValueError(f"measurement.noise_dt = {dt:g} is invalid: horizon/noise_dt = {n_k} samples > 2e6")
        self.seed, self.dt, self.horizon = int(seed), float(dt), float(horizon)
        if delay_states is None:
            # The static switch follows the concrete value; a traced delay needs it given.
            delay_states = (not _is_tracer(delay)) and bool(np.any(np.asarray(delay, dtype=float) > 0))
        self.delay_states = bool(delay_states)
        self.unit_noise = jnp.asarray(np.random.default_rng(self.seed).standard_normal((n_k, 2)))

    def __check_init__(self):
        check_range("measurement.noise_theta", self.noise_theta, low=0.0, low_open=False)
        check_range("measurement.noise_theta_dot", self.noise_theta_dot, low=0.0, low_open=False)
        check_range("measurement.delay", self.delay, low=0.0, low_open=False)

    @property
    def n_state(self) -> int:
        return 2 if self.delay_states else 0

    def noise(self, t):
        """(n_θ(t), n_θ̇(t)) scaled by the standard deviations: linear interpolation."""
        n_k = self.unit_noise.shape[0]
        s = jnp.clip(t / self.dt, 0.0, n_k - 1.0)
        k = jnp.clip(jnp.floor(s), 0, n_k - 2).astype(int)
        frac = s - k
        n = self.unit_noise[k] * (1.0 - frac) + self.unit_noise[k + 1] * frac
        return self.noise_theta * n[0], self.noise_theta_dot * n[1]

    def __call__(self, t, theta, theta_dot, w):
        """Measured (θ, θ̇) and the delay states' derivative (shape (n_state,))."""
        if self.delay_states:
            tau = self.delay
            x = jnp.stack([theta, theta_dot])
            has = tau > 0
            w_dot = jnp.where(has, 2.0 * (x - w) / jnp.where(has, tau, 1.0), jnp.zeros(2))
            out = jnp.where(has, 2.0 * w - x, x)
            theta, theta_dot = out[0], out[1]
        else:
            w_dot = jnp.zeros(0)
        n_th, n_thd = self.noise(t)
        return theta + n_th, theta_dot + n_thd, w_dot


class ControlSignals(NamedTuple):
    """Everything the controller computes at one instant (scalars unless noted)."""

    u: Array  # voltage applied to the plant [V] (after saturation and amplifier lag)
    y: Array  # controlled output θ̇ + μθ from the measurements [rad/s] (eq 26)
    y_m: Array  # reference output [rad/s]
    y_tilde: Array  # ỹ = y_m − y [rad/s]
    u_m: Array  # command-generator input
    z_dot: Array  # controller state derivative, shape (n_state,)
    u_cmd: Array  # the law's unsaturated voltage ν̂ᵀΦ + ν_pᵀΦ [V] (= u for the paper's law)
    theta_cmd: Array  # the command θ_cmd(t) [rad]


def _as_gain_matrix(x) -> Array:
    g = as_float(x)
    return g * jnp.eye(3) if g.ndim == 0 else g


def _as_vec3(x) -> Array:
    g = as_float(x)
    return g * jnp.ones(3) if g.ndim == 0 else g


def _check_positive_or_inf(name, x):
    if _is_tracer(x):
        return
    for v in np.asarray(x, dtype=float).ravel():
        if not (v > 0):  # also rejects NaN
            raise ValueError(f"{name} = {v:.6g} is invalid: must be in (0, inf] (inf: no limit)")


class CGTController(eqx.Module):
    """u = ν̂ᵀΦ + ν_pᵀΦ, ν_p = Γ_p Φ ỹ, ν̂̇ = Γ Φ ỹ (eqs 34, 38, 39, with Γ as gain: docs/model.md §6).

    Φ = (ỹ, x_m, u_m), ỹ = y_m − y, y = θ̇ + μθ. The dead-zone of eq (41) freezes ν̂ when
    |ỹ| ≤ δ; `deadzone_width > 0` replaces the hard switch by a smooth one, g = σ((|ỹ| − δ)/w)
    with σ the logistic function, so gradients exist.

    Two readings of the reference output (docs/model.md §6):
    - `"paper"`: y_m = C_m x_m with u_m = μ·θ_cmd; θ → θ_cmd with time constant ≈ 1/μ.
    - `"angle"`: θ_m = C_m x_m is the angle trajectory, y_m = θ̇_m + μθ_m with u_m = θ_cmd.

    **Beyond the paper** (every option off by default, which is the paper's law exactly).
    With ε = ỹ + e_Δ the adaptation error (ε = ỹ without anti-windup) the adaptive law is

        ν̂̇ = g(ε) · Proj(ν̂, Γ(Φ ε − ℓ)),   ℓ = 0 (`"none"`), σν̂ (`"sigma"`), σ|ε|ν̂ (`"e"`).

    - *σ-modification* (Ioannou & Sun §8.5): leakage σν̂ makes ν̂ bounded under bounded
      disturbances at the price of a bias ~σν̂ in ε. *e-modification* (Narendra & Annaswamy;
      Ioannou & Sun §8.5.3) scales the leakage by |ε|, so it vanishes as tracking improves.
      σ [same units as Φ ε / ν̂, i.e. rad²/s² per unit ν̂ for `"sigma"`, rad/s for `"e"`] is
      multiplied by Γ, so with the paper's Γ = 5e6 useful σ are small (1e-9 … 1e-6).
    - *Projection* (Lavretsky & Wise §11.4): with the convex function
      f(ν) = ((1 + ε_p)·s(ν) − 1)/ε_p, s(ν) = Σ ((ν_i − c_i)/r_i)² (`"ellipsoid"`, centre c =
      `proj_center`, semi-axes r = `proj_radius`), f ≤ 0 on the ellipsoid shrunk by
      1/√(1+ε_p) and f = 1 on its boundary. For v = Γ(Φε − ℓ):
      Proj = v − f·Γ∇f (∇fᵀv)/(∇fᵀΓ∇f) when f > 0 and ∇fᵀv > 0, else v. Then ḟ ≤ 0 on f = 1,
      so ν̂ stays inside s ≤ 1 for ν̂(0) inside. The operator is continuous (Lipschitz) in ν̂.
      `"box"` applies the scalar operator to each coordinate, f_i with s_i = ((ν_i − c_i)/r_i)²,
      so ν̂ stays in |ν_i − c_i| ≤ r_i; it needs a diagonal Γ (checked).
    - *Saturation*: the plant gets u_sat = clip(u_cmd, −u_max, u_max) with u_cmd = ν̂ᵀΦ + ν_pᵀΦ.
      The field in the piezo layer is u/h_p: the paper's ~2 kV over h_p = 0.127 mm is ~15.7
      kV/mm, far above a PZT's coercive field of ~1 kV/mm; u_max ≈ 0.127 kV keeps 1 kV/mm.
    - *Anti-windup* (`"augmented"`, after Karason & Annaswamy 1994): the error that saturation
      itself causes is removed from the adaptation with the filtered deficit
      ė_Δ = A_m e_Δ + k_Δ·Δu, Δu = u_sat − u_cmd, ε = ỹ + e_Δ. k_Δ = `aw_gain` [rad/(s²·V)]
      should approximate the plant's input gain seen through y: |A_m|·(DC gain u → y); for the
      paper's beam ≈ 6 · μ · 1.47e-4 rad/V ≈ 4.4e-4. With no saturation Δu = 0 and e_Δ ≡ 0.
    - *Amplifier lag*: τ_a u̇_a = u_sat − u_a (`amp_tau` = τ_a [s], state u_a); the plant gets u_a.
      Caution: with the paper's Γ = 5e6 the output feedback ν̂₁·Σc₀ᵢb₁ᵢ reaches ~1e4 1/s, so a
      lag (or a measurement delay) much above ~1e-4 s destabilizes the loop — a real limit of
      the paper's design that the ideal model hides; lower Γ or use projection on ν̂₁.
    - *Command schedule*: θ_cmd(t) piecewise linear through (`cmd_times`, `cmd_values`) [s, rad]
      (equal consecutive times make a step); empty → the constant `theta_cmd`.
    - *Measurement*: noise and delay on the measured θ, θ̇ (see `Measurement`).

    **Fields:**
    - `mu`: output weight μ of eq (26) [1/s].
    - `Gamma`: adaptation gain Γ, scalar (Γ·I₃) or (3, 3).
    - `Gamma_p`: proportional gain Γ_p ≥ 0, scalar or (3, 3).
    - `nu0`: ν̂(0), shape (3,).
    - `deadzone`: δ [rad/s] (0: off).
    - `deadzone_width`: smoothing width w [rad/s] (0: the hard dead-zone of eq 41).
    - `theta_cmd`: commanded fin angle [rad].
    - `ref`: the reference model.
    - `reference`: `"paper"` or `"angle"` (static).
    - `modification`: `"none"`, `"sigma"` or `"e"` (static); `sigma` ≥ 0.
    - `projection`: `"none"`, `"box"` or `"ellipsoid"` (static); `proj_center` (3,),
      `proj_radius` (3,) > 0, `proj_eps` ε_p > 0 (boundary-layer width, default 0.1).
    - `u_max`: voltage limit [V] in (0, inf] (inf: no saturation, the paper).
    - `anti_windup`: `"none"` or `"augmented"` (static); `aw_gain` k_Δ ≥ 0.
    - `amp_lag` (static bool), `amp_tau` τ_a [s] > 0 when `amp_lag`.
    - `cmd_times`, `cmd_values`: the command schedule [s], [rad] (empty: constant).
    - `measurement`: a `Measurement` or None (perfect measurements, the paper).
    """

    mu: Float[Array, ""] = eqx.field(default=0.5, converter=as_float)
    Gamma: Float[Array, "3 3"] = eqx.field(default=5e6, converter=_as_gain_matrix)
    Gamma_p: Float[Array, "3 3"] = eqx.field(default=0.0, converter=_as_gain_matrix)
    nu0: Float[Array, " 3"] = eqx.field(default=(-10.0, 0.0, 0.0), converter=as_float)
    deadzone: Float[Array, ""] = eqx.field(default=0.0, converter=as_float)
    deadzone_width: Float[Array, ""] = eqx.field(default=0.0, converter=as_float)
    theta_cmd: Float[Array, ""] = eqx.field(default=math.radians(10.0), converter=as_float)
    ref: ReferenceModel = eqx.field(default_factory=ReferenceModel)
    reference: Literal["paper", "angle"] = eqx.field(default="paper", static=True)
    modification: Literal["none", "sigma", "e"] = eqx.field(default="none", static=True)
    sigma: Float[Array, ""] = eqx.field(default=0.0, converter=as_float)
    projection: Literal["none", "box", "ellipsoid"] = eqx.field(default="none", static=True)
    proj_center: Float[Array, " 3"] = eqx.field(default=0.0, converter=_as_vec3)
    proj_radius: Float[Array, " 3"] = eqx.field(default=1e6, converter=_as_vec3)
    proj_eps: Float[Array, ""] = eqx.field(default=0.1, converter=as_float)
    u_max: Float[Array, ""] = eqx.field(default=math.inf, converter=as_float)
    anti_windup: Literal["none", "augmented"] = eqx.field(default="none", static=True)
    aw_gain: Float[Array, ""] = eqx.field(default=4.4e-4, converter=as_float)
    amp_lag: bool = eqx.field(default=False, static=True)
    amp_tau: Float[Array, ""] = eqx.field(default=1e-3, converter=as_float)
    cmd_times: Float[Array, " k"] = eqx.field(default=(), converter=as_float)
    cmd_values: Float[Array, " k"] = eqx.field(default=(), converter=as_float)
    measurement: Measurement | None = None

    def __check_init__(self):
        check_choice("controller.reference", self.reference, REFERENCES)
        check_range("controller.mu", self.mu, low=0.0)
        check_shape("controller.Gamma", self.Gamma, ((3, 3),))
        check_shape("controller.Gamma_p", self.Gamma_p, ((3, 3),))
        check_shape("controller.nu0", self.nu0, ((3,),))
        check_finite("controller.Gamma", self.Gamma)
        check_range("controller.Gamma_p", self.Gamma_p, low=0.0, low_open=False)
        check_finite("controller.nu0", self.nu0)
        check_range("controller.deadzone", self.deadzone, low=0.0, low_open=False)
        check_range("controller.deadzone_width", self.deadzone_width, low=0.0, low_open=False)
        check_finite("command.theta_cmd", self.theta_cmd)
        check_choice("controller.modification", self.modification, MODIFICATIONS)
        check_range("controller.sigma", self.sigma, low=0.0, low_open=False)
        check_choice("controller.projection", self.projection, PROJECTIONS)
        check_shape("controller.proj_center", self.proj_center, ((3,),))
        check_shape("controller.proj_radius", self.proj_radius, ((3,),))
        check_finite("controller.proj_center", self.proj_center)
        check_range("controller.proj_radius", self.proj_radius, low=0.0)
        check_range("controller.proj_eps", self.proj_eps, low=0.0)
        _check_positive_or_inf("controller.u_max", self.u_max)
        check_choice("controller.anti_windup", self.anti_windup, ANTI_WINDUPS)
        check_range("controller.aw_gain", self.aw_gain, low=0.0, low_open=False)
        if not isinstance(self.amp_lag, bool):
            raise TypeError(f"controller.amp_lag = {self.amp_lag!r} is invalid: must be a boolean")
        if self.amp_lag:
            check_range("controller.amp_tau", self.amp_tau, low=0.0)
        if self.cmd_times.size or self.cmd_values.size:
            check_schedule("command.schedule", self.cmd_times, self.cmd_values)
        if not _is_tracer(self.Gamma):
            # Γ is the adaptation gain (docs/model.md §6): a negative direction makes ν̂ climb the
            # error instead of descending it, so the stability proof (eq 38) needs Γ ⪰ 0.
            G = np.asarray(self.Gamma)
            lam_min = float(np.linalg.eigvalsh(0.5 * (G + G.T)).min())
            if lam_min < 0:
                raise ValueError(
                    f"controller.Gamma = {G.tolist()} is invalid: must be positive semi-definite "
                    f"(smallest eigenvalue of its symmetric part {lam_min:.6g} < 0)"
                )
        if self.projection == "box" and not _is_tracer(self.Gamma):
            G = np.asarray(self.Gamma)
            if np.any(G != np.diag(np.diag(G))):
                raise ValueError("controller.Gamma must be diagonal with projection = 'box' (use 'ellipsoid' otherwise)")
        if self.projection != "none" and not _is_tracer(self.nu0) and not _is_tracer(self.proj_radius):
            s = ((np.asarray(self.nu0) - np.asarray(self.proj_center)) / np.asarray(self.proj_radius)) ** 2
            s = s.max() if self.projection == "box" else s.sum()
            if s > 1.0:
                raise ValueError(
                    f"controller.nu0 = {np.asarray(self.nu0).tolist()} is outside the projection set "
                    f"({self.projection}, centre {np.asarray(self.proj_center).tolist()}, "
                    f"radius {np.asarray(self.proj_radius).tolist()}): projection needs ν̂(0) inside"
                )
        if self.measurement is not None and not isinstance(self.measurement, Measurement):
            raise TypeError(f"controller.measurement must be a Measurement or None, got {type(self.measurement).__name__}")

    # -- state layout --------------------------------------------------------------------
    @property
    def _n_aw(self) -> int:
        return 1 if self.anti_windup == "augmented" else 0

    @property
    def _n_amp(self) -> int:
        return 1 if self.amp_lag else 0

    @property
    def _n_meas(self) -> int:
        return 0 if self.measurement is None else self.measurement.n_state

    @property
    def n_state(self) -> int:
        """Length of z: 4 (ν̂, x_m) + anti-windup (1) + amplifier (1) + delay (2), as enabled."""
        return 4 + self._n_aw + self._n_amp + self._n_meas

    @property
    def i_amp(self) -> int:
        """Index of u_a in z (only meaningful when `amp_lag`)."""
        return 4 + self._n_aw

    def init(self) -> Float[Array, " n_state"]:
        """z(0) = (ν̂(0), x_m = 0, e_Δ = 0, u_a = 0, w = 0)."""
        return jnp.concatenate([self.nu0, jnp.zeros(self.n_state - 3)])

    def command(self, t):
        """θ_cmd(t) [rad]: the schedule, or the constant `theta_cmd` when none is given."""
        if self.cmd_times.size == 0:
            return self.theta_cmd
        return piecewise_linear(t, self.cmd_times, self.cmd_values)

    @property
    def final_command(self):
        """θ_cmd,f [rad]: the schedule's last value, or the constant `theta_cmd`."""
        return self.theta_cmd if self.cmd_values.size == 0 else self.cmd_values[-1]

    # -- pieces of the law ---------------------------------------------------------------
    def _deadzone_gate(self, y_tilde):
        # Eq (41): adaptation off inside |ỹ| ≤ δ. With δ = 0 the gate is 1 everywhere.
        a = jnp.abs(y_tilde) - self.deadzone
        hard = jnp.where(a > 0, 1.0, jnp.where(self.deadzone > 0, 0.0, 1.0))
        w = jnp.where(self.deadzone_width > 0, self.deadzone_width, 1.0)
        smooth = jax_sigmoid(a / w)
        return jnp.where(self.deadzone_width > 0, smooth, hard)

    def _leakage(self, nu_hat, eps):
        if self.modification == "sigma":
            return self.sigma * nu_hat
        if self.modification == "e":
            return self.sigma * jnp.abs(eps) * nu_hat
        return jnp.zeros(3)

    def _project(self, nu_hat, v):
        """Lavretsky & Wise smooth projection of the update v at ν̂ (see the class docstring)."""
        if self.projection == "none":
            return v
        e = self.proj_eps
        r = (nu_hat - self.proj_center) / self.proj_radius
        if self.projection == "ellipsoid":
            f = ((1.0 + e) * jnp.sum(r**2) - 1.0) / e
            grad = (1.0 + e) / e * 2.0 * r / self.proj_radius
            gv = dot(grad, v)
            Gg = matvec(self.Gamma, grad)
            denom = dot(grad, Gg)
            active = (f > 0) & (gv > 0)
            corr = f * Gg * gv / jnp.where(active, denom, 1.0)
            return jnp.where(active, v - corr, v)
        # box: scalar operator per coordinate (Γ diagonal, checked at construction)
        f = ((1.0 + e) * r**2 - 1.0) / e
        active = (f > 0) & (r * v > 0)
        return jnp.where(active, v * (1.0 - f), v)

    def __call__(self, t, theta, theta_dot, z) -> ControlSignals:
        nu_hat, x_m = z[:3], z[3]
        A_m, B_m, C_m = self.ref.A_m, self.ref.B_m, self.ref.C_m
        if self.measurement is not None:
            w = z[self.n_state - self._n_meas :]
            theta, theta_dot, w_dot = self.measurement(t, theta, theta_dot, w)
        else:
            w_dot = jnp.zeros(0)
        theta_cmd = self.command(t)
        if self.reference == "paper":
            u_m = self.mu * theta_cmd
            y_m = C_m * x_m
        else:  # "angle": θ_m = C_m x_m, y_m = θ̇_m + μθ_m
            u_m = theta_cmd
            y_m = C_m * (A_m * x_m + B_m * u_m) + self.mu * C_m * x_m
        y = theta_dot + self.mu * theta  # eq (26)
        y_tilde = y_m - y
        phi = jnp.stack([y_tilde, x_m, u_m])
        nu_p = matvec(self.Gamma_p, phi) * y_tilde  # eq (39)
        u_cmd = dot(nu_hat + nu_p, phi)  # eq (34)
        u_sat = jnp.clip(u_cmd, -self.u_max, self.u_max)
        extra = []
        if self.anti_windup == "augmented":
            e_delta = z[4]
            eps = y_tilde + e_delta
            extra.append((A_m * e_delta + self.aw_gain * (u_sat - u_cmd))[None])
        else:
            eps = y_tilde
        if self.amp_lag:
            u_a = z[self.i_amp]
            u = u_a
            extra.append(((u_sat - u_a) / self.amp_tau)[None])
        else:
            u = u_sat
        v = matvec(self.Gamma, phi * eps - self._leakage(nu_hat, eps))
        nu_hat_dot = self._deadzone_gate(eps) * self._project(nu_hat, v)  # eq (38) with Γ as the gain
        x_m_dot = A_m * x_m + B_m * u_m  # eq (20)
        z_dot = jnp.concatenate([nu_hat_dot, x_m_dot[None], *extra, w_dot])
        return ControlSignals(
            u=u, y=y, y_m=y_m, y_tilde=y_tilde, u_m=u_m, z_dot=z_dot, u_cmd=u_cmd, theta_cmd=theta_cmd
        )


def jax_sigmoid(x):
    return 0.5 * (1.0 + jnp.tanh(0.5 * x))
