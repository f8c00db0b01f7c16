"""Reference model and the CGT model reference adaptive law (eqs 20-41, docs/model.md §6), and the
robust modifications beyond the paper (σ/e-modification, projection, saturation with
anti-windup, amplifier lag, command schedules, measurement noise and delay). The schedules
live in `_schedule`, the measurement model in `_measurement`; every parameter's default and
range is declared in `_params`.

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

from typing import Literal, NamedTuple

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._measurement import Measurement
from ._params import BY_PATH, check_fields, field
from ._schedule import check_schedule, piecewise_linear
from ._small import dot, matvec
from ._validate import as_float, check_shape, is_tracer as _is_tracer

REFERENCES = BY_PATH["controller.reference"].choices
MODIFICATIONS = BY_PATH["controller.modification"].choices
PROJECTIONS = BY_PATH["controller.projection"].choices
ANTI_WINDUPS = BY_PATH["controller.anti_windup"].choices




class ReferenceModel(eqx.Module):
    """First-order command generator ẋ_m = A_m x_m + B_m u_m, y_m = C_m x_m (eqs 20-21).

    **Fields:** `A_m` [1/s] (must be < 0: Hurwitz), `B_m` [1/s], `C_m` [-]. Paper: −6, 6, 1.
    """

    A_m: Float[Array, ""] = field("controller.ref.A_m")
    B_m: Float[Array, ""] = field("controller.ref.B_m")
    C_m: Float[Array, ""] = field("controller.ref.C_m")

    def __check_init__(self):
        check_fields(self, "controller.ref")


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

    mu: Float[Array, ""] = field("controller.mu")
    Gamma: Float[Array, "3 3"] = field("controller.Gamma", converter=_as_gain_matrix)
    Gamma_p: Float[Array, "3 3"] = field("controller.Gamma_p", converter=_as_gain_matrix)
    nu0: Float[Array, " 3"] = field("controller.nu0")
    deadzone: Float[Array, ""] = field("controller.deadzone")
    deadzone_width: Float[Array, ""] = field("controller.deadzone_width")
    theta_cmd: Float[Array, ""] = field("controller.theta_cmd")
    ref: ReferenceModel = eqx.field(default_factory=ReferenceModel)
    reference: Literal["paper", "angle"] = field("controller.reference", static=True)
    modification: Literal["none", "sigma", "e"] = field("controller.modification", static=True)
    sigma: Float[Array, ""] = field("controller.sigma")
    projection: Literal["none", "box", "ellipsoid"] = field("controller.projection", static=True)
    proj_center: Float[Array, " 3"] = field("controller.proj_center", converter=_as_vec3)
    proj_radius: Float[Array, " 3"] = field("controller.proj_radius", converter=_as_vec3)
    proj_eps: Float[Array, ""] = field("controller.proj_eps")
    u_max: Float[Array, ""] = field("controller.u_max")
    anti_windup: Literal["none", "augmented"] = field("controller.anti_windup", static=True)
    aw_gain: Float[Array, ""] = field("controller.aw_gain")
    amp_lag: bool = eqx.field(default=False, static=True)
    amp_tau: Float[Array, ""] = field("controller.amp_tau")
    cmd_times: Float[Array, " k"] = eqx.field(default=(), converter=as_float)
    cmd_values: Float[Array, " k"] = field("controller.cmd_values")
    measurement: Measurement | None = None

    def __check_init__(self):
        # The declared ranges and choices (_params); then what a range cannot say.
        if not isinstance(self.amp_lag, bool):
            raise TypeError(f"controller.amp_lag = {self.amp_lag!r} is invalid: must be a boolean")
        check_shape("controller.Gamma", self.Gamma, ((3, 3),))
        check_shape("controller.Gamma_p", self.Gamma_p, ((3, 3),))
        check_shape("controller.nu0", self.nu0, ((3,),))
        check_shape("controller.proj_center", self.proj_center, ((3,),))
        check_shape("controller.proj_radius", self.proj_radius, ((3,),))
        check_fields(self, "controller")
        _check_positive_or_inf("controller.u_max", self.u_max)
        if self.cmd_times.size or self.cmd_values.size:
            check_schedule("controller.cmd_values", self.cmd_times, self.cmd_values)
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
