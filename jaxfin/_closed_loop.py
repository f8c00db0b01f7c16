"""The closed loop: modal plant (eq 19, with the disturbance d) + CGT controller (eqs 20-41).

Flat ODE state y = (η ∈ R^{2n}, η̇ ∈ R^{2n}, z ∈ R^{n_z}), z = (ν̂, x_m) for the paper's law:
4n + 4 = 24 states for n = 5 (MODEL.md §6).
"""

from __future__ import annotations

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, Int

from ._control import CGTController, ControlSignals
from ._modal import ModalModel


class ClosedLoop(eqx.Module):
    """Vector field of plant + controller.

    The plant couples to the controller only through (θ, θ̇) = (c₀·η, c₀·η̇), and the
    controller to the plant only through the scalar voltage u (times b₁). Structured
    solvers exploit exactly this (see `jaxfin/_solver/README.md`).

    **Fields:** `plant` (a `ModalModel`), `controller` (a `CGTController`).
    """

    plant: ModalModel
    controller: CGTController

    @property
    def n_modes(self) -> int:
        return self.plant.omega_sq.shape[0]

    def init(self) -> Float[Array, " n_state"]:
        """Plant at rest (η = η̇ = 0), controller at its initial state."""
        return jnp.concatenate([jnp.zeros(2 * self.n_modes), self.controller.init()])

    def split(self, y):
        """(η, η̇, z) views of a flat state (works on a leading time axis too)."""
        n = self.n_modes
        return y[..., :n], y[..., n : 2 * n], y[..., 2 * n :]

    def measure(self, y):
        """(θ, θ̇) = (C₀η, C₀η̇), eq (19) and below."""
        eta, eta_dot, _ = self.split(y)
        return eta @ self.plant.c0, eta_dot @ self.plant.c0

    def signals(self, t, y) -> ControlSignals:
        theta, theta_dot = self.measure(y)
        return self.controller(t, theta, theta_dot, self.split(y)[2])

    def modal_acceleration(self, eta, eta_dot, u):
        """η̈ = −2ζω η̇ − ω² η + b₁ u + d, eq (19) with the disturbance d of eq (18)."""
        p = self.plant
        return -2.0 * p.zeta * p.omega * eta_dot - p.omega_sq * eta + p.b1 * u + p.d

    def __call__(self, t, y):
        eta, eta_dot, _ = self.split(y)
        sig = self.signals(t, y)
        return jnp.concatenate([eta_dot, self.modal_acceleration(eta, eta_dot, sig.u), sig.z_dot])


class Solution(eqx.Module):
    """A closed-loop trajectory on the save grid (fixed shapes, no flags).

    **Fields:**
    - `t` (n_t,) [s]; `theta`, `theta_dot` (n_t,) [rad, rad/s]; `u` (n_t,) [V].
    - `nu` (n_t, 3): ν̂(t); `x_m` (n_t,); `y_m`, `y_tilde` (n_t,) [rad/s].
    - `eta`, `eta_dot` (n_t, 2n): modal coordinates.
    - `theta_cmd` [rad]: the command; `theta_ref` (n_t,): the reference angle trajectory
      (C_m x_m/μ-scaled in the "paper" reading, C_m x_m in the "angle" reading).
    - `result`: the solver outcome (`diffrax.RESULTS`); `num_steps`, `num_rejected`.
    """

    t: Float[Array, " n_t"]
    theta: Float[Array, " n_t"]
    theta_dot: Float[Array, " n_t"]
    u: Float[Array, " n_t"]
    nu: Float[Array, "n_t 3"]
    eta: Float[Array, "n_t 2n"]
    eta_dot: Float[Array, "n_t 2n"]
    x_m: Float[Array, " n_t"]
    y_m: Float[Array, " n_t"]
    y_tilde: Float[Array, " n_t"]
    theta_cmd: Float[Array, ""]
    theta_ref: Float[Array, " n_t"]
    result: diffrax.RESULTS
    num_steps: Int[Array, ""]
    num_rejected: Int[Array, ""]

    @property
    def ok(self):
        return self.result == diffrax.RESULTS.successful

    @property
    def theta_atan(self):
        """Diagnostic only: atan(w_{n+1}/L) = atan(θ) of eq (13); the design uses θ."""
        return jnp.arctan(self.theta)


def make_solution(closed_loop: ClosedLoop, ts, ys, result, num_steps, num_rejected) -> Solution:
    eta, eta_dot, z = closed_loop.split(ys)
    sig = jax.vmap(closed_loop.signals)(ts, ys)
    theta, theta_dot = closed_loop.measure(ys)
    ctrl = closed_loop.controller
    x_m = z[:, 3]
    if ctrl.reference == "paper":
        # y_m = C_m x_m → μθ at steady state, so the angle it asks for is C_m x_m / μ.
        theta_ref = ctrl.ref.C_m * x_m / ctrl.mu
    else:
        theta_ref = ctrl.ref.C_m * x_m
    return Solution(
        t=ts,
        theta=theta,
        theta_dot=theta_dot,
        u=sig.u,
        nu=z[:, :3],
        eta=eta,
        eta_dot=eta_dot,
        x_m=x_m,
        y_m=sig.y_m,
        y_tilde=sig.y_tilde,
        theta_cmd=ctrl.theta_cmd,
        theta_ref=theta_ref,
        result=result,
        num_steps=num_steps,
        num_rejected=num_rejected,
    )
