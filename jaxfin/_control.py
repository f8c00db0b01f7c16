"""Reference model and the CGT model reference adaptive law (eqs 20-41, MODEL.md §6).

The controller sees only the measured fin angle θ and rate θ̇ (paper, Section II). Its state
is z = (ν̂ ∈ R³, x_m ∈ R): the adaptive gains and the reference-model state.
"""

from __future__ import annotations

import math
from typing import Literal, NamedTuple

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from ._validate import as_float, check_choice, check_finite, check_range, check_shape

REFERENCES = ("paper", "angle")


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


class ControlSignals(NamedTuple):
    """Everything the controller computes at one instant (scalars unless noted)."""

    u: Array  # applied voltage [V]
    y: Array  # controlled output θ̇ + μθ [rad/s] (eq 26)
    y_m: Array  # reference output [rad/s]
    y_tilde: Array  # ỹ = y_m − y [rad/s]
    u_m: Array  # command-generator input
    z_dot: Array  # controller state derivative, shape (4,)


def _as_gain_matrix(x) -> Array:
    g = as_float(x)
    return g * jnp.eye(3) if g.ndim == 0 else g


class CGTController(eqx.Module):
    """u = ν̂ᵀΦ + ν_pᵀΦ, ν_p = Γ_p Φ ỹ, ν̂̇ = Γ Φ ỹ (eqs 34, 38, 39, with Γ as gain: MODEL.md §6).

    Φ = (ỹ, x_m, u_m), ỹ = y_m − y, y = θ̇ + μθ. The dead-zone of eq (41) freezes ν̂ when
    |ỹ| ≤ δ; `deadzone_width > 0` replaces the hard switch by a smooth one,
    σ((|ỹ| − δ)/w), so gradients exist.

    Two readings of the reference output (MODEL.md §6):
    - `"paper"`: y_m = C_m x_m with u_m = μ·θ_cmd; θ → θ_cmd with time constant ≈ 1/μ.
    - `"angle"`: θ_m = C_m x_m is the angle trajectory, y_m = θ̇_m + μθ_m with u_m = θ_cmd.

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
    """

    mu: Float[Array, ""] = eqx.field(default=0.5, converter=as_float)
    Gamma: Float[Array, "3 3"] = eqx.field(default=5e6, converter=_as_gain_matrix)
    Gamma_p: Float[Array, "3 3"] = eqx.field(default=0.0, converter=_as_gain_matrix)
    nu0: Float[Array, " 3"] = eqx.field(default=(-10.0, 0.0, 0.0), converter=as_float)
    deadzone: Float[Array, ""] = eqx.field(default=0.0, converter=as_float)
    deadzone_width: Float[Array, ""] = eqx.field(default=0.0, converter=as_float)
    theta_cmd: Float[Array, ""] = eqx.field(default=math.radians(10.0), converter=as_float)
    ref: ReferenceModel = ReferenceModel()
    reference: Literal["paper", "angle"] = eqx.field(default="paper", static=True)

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

    @property
    def n_state(self) -> int:
        return 4

    def init(self) -> Float[Array, " 4"]:
        """z(0) = (ν̂(0), x_m(0) = 0)."""
        return jnp.concatenate([self.nu0, jnp.zeros(1)])

    def _deadzone_gate(self, y_tilde):
        # Eq (41): adaptation off inside |ỹ| ≤ δ. With δ = 0 the gate is 1 everywhere.
        a = jnp.abs(y_tilde) - self.deadzone
        hard = jnp.where(a > 0, 1.0, jnp.where(self.deadzone > 0, 0.0, 1.0))
        w = jnp.where(self.deadzone_width > 0, self.deadzone_width, 1.0)
        smooth = jax_sigmoid(a / w)
        return jnp.where(self.deadzone_width > 0, smooth, hard)

    def __call__(self, t, theta, theta_dot, z) -> ControlSignals:
        nu_hat, x_m = z[:3], z[3]
        A_m, B_m, C_m = self.ref.A_m, self.ref.B_m, self.ref.C_m
        if self.reference == "paper":
            u_m = self.mu * self.theta_cmd
            y_m = C_m * x_m
        else:  # "angle": θ_m = C_m x_m, y_m = θ̇_m + μθ_m
            u_m = self.theta_cmd
            y_m = C_m * (A_m * x_m + B_m * u_m) + self.mu * C_m * x_m
        y = theta_dot + self.mu * theta  # eq (26)
        y_tilde = y_m - y
        phi = jnp.stack([y_tilde, x_m, u_m])
        nu_p = self.Gamma_p @ phi * y_tilde  # eq (39)
        u = (nu_hat + nu_p) @ phi  # eq (34)
        nu_hat_dot = self._deadzone_gate(y_tilde) * (self.Gamma @ phi) * y_tilde  # eq (38) with Γ as the gain
        x_m_dot = A_m * x_m + B_m * u_m  # eq (20)
        z_dot = jnp.concatenate([nu_hat_dot, x_m_dot[None]])
        return ControlSignals(u=u, y=y, y_m=y_m, y_tilde=y_tilde, u_m=u_m, z_dot=z_dot)


def jax_sigmoid(x):
    return 0.5 * (1.0 + jnp.tanh(0.5 * x))
