"""The closed loop: modal plant (eq 19, with the disturbance d) + CGT controller (eqs 20-41).

Flat ODE state y = (η ∈ R^{2n}, η̇ ∈ R^{2n}, z ∈ R^{n_z}), z = (ν̂, x_m) for the paper's law:
4n + 4 = 24 states for n = 5 (docs/model.md §6).
"""

from __future__ import annotations

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, Int

from ._aero import AeroPolynomial
from ._control import CGTController, ControlSignals
from ._schedule import check_schedule, piecewise_linear
from ._modal import ModalModel
from ._small import msum
from ._solver.base import Outcome
from ._validate import as_float


class Maneuver(eqx.Module):
    """A time-varying angle of attack α(t), piecewise linear through (`times`, `alpha_deg`).

    The plant is simulated in the modal basis of the scenario's own α₀ (`Scenario.alpha_deg`).
    The aerodynamic change along the run is a modal force, eq (14)-(15) with K_m held at α₀:

        Δm_a(t, θ) = [m_a0(α(t)) − m_a0(α₀)] + [p_a(α(t)) − p_a(α₀)]·θ,   η̈ += b_a·Δm_a,

    with θ = c₀·η the true fin angle and m_a0, p_a from the scenario's `aero_poly`. It is
    exact (not a linearization): the modes of α₀ are a basis, and the stiffness change is the
    rank-1 coupling b_a (p_a(α(t)) − p_a(α₀)) c₀ᵀ. The differences are taken of the
    polynomial, so a scenario's m_a0 / p_a given directly at α₀ keep their offsets from it.
    α₀ and the polynomial are the scenario's (stored once there); the closed loop passes them.

    **Fields:** `times` [s], `alpha_deg` [deg] (equal lengths, times non-decreasing; equal
    consecutive times make a step).
    """

    times: Float[Array, " k"] = eqx.field(converter=as_float)
    alpha_deg: Float[Array, " k"] = eqx.field(converter=as_float)

    def __check_init__(self):
        check_schedule("maneuver", self.times, self.alpha_deg)

    def alpha(self, t):
        """α(t) [deg]."""
        return piecewise_linear(t, self.times, self.alpha_deg)

    def delta(self, t, alpha_nominal_deg, poly: AeroPolynomial):
        """(Δm_a0(t) [N·m], Δp_a(t) [N·m/rad]) relative to the nominal α₀ [deg]."""
        now, nom = poly(self.alpha(t)), poly(alpha_nominal_deg)
        return now.m_a0 - nom.m_a0, now.p_a - nom.p_a


# The divergence bound (`ClosedLoop.diverged`): far outside anything the model describes or a
# run of the paper's design reaches (|θ| ≲ 0.2 rad, |u| ≲ 2.5 kV), so a run that crosses it
# has blown up. An unstable loop grows exponentially (or faster, as ν̂ feeds back), so the
# crossing time is within a few growth times of the onset that the solver resolved.
THETA_DIVERGED = 1.0  # |θ| [rad] (57°; the small-angle model of eq (13) is meaningless beyond)
U_DIVERGED = 1e6  # |u_cmd| [V] (the law's voltage before saturation; 400× the paper's peak)


class ClosedLoop(eqx.Module):
    """Vector field of plant + controller.

    The plant couples to the controller only through (θ, θ̇) = (c₀·η, c₀·η̇), and the
    controller to the plant only through the scalar voltage u (times b₁). Structured
    solvers exploit exactly this (see `jaxfin/_solver/README.md`).

    A maneuver α(t) adds one more scalar coupling, the aerodynamic force `aero_force(t, θ)`
    along the fixed vector b_a (see `Maneuver`); it depends on the plant only through θ.

    **Fields:** `plant` (a `ModalModel`), `controller` (a `CGTController`), `maneuver`
    (a `Maneuver`, or None for the paper's constant α); with a maneuver, the nominal
    `alpha_deg` [deg] of the plant's modal basis and the `aero_poly` it is differenced in.
    """

    plant: ModalModel
    controller: CGTController
    maneuver: Maneuver | None = None
    alpha_deg: Float[Array, ""] | None = None
    aero_poly: AeroPolynomial | None = None

    def __check_init__(self):
        if self.maneuver is not None and (self.alpha_deg is None or self.aero_poly is None):
            raise ValueError("ClosedLoop: a maneuver needs the nominal alpha_deg and the aero_poly")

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
        c0 = self.plant.c0
        c0 = jnp.broadcast_to(c0, eta.shape)
        return msum(jnp.moveaxis(eta * c0, -1, 0)), msum(jnp.moveaxis(eta_dot * c0, -1, 0))

    def breakpoints(self) -> Float[Array, " k"]:
        """The knots of the command schedule and of the maneuver [s] (possibly empty): where
        θ_cmd(t) or α(t) may jump or kink. The solver steps onto them, never across."""
        parts = [self.controller.cmd_times]
        if self.maneuver is not None:
            parts.append(self.maneuver.times)
        return jnp.sort(jnp.concatenate([jnp.ravel(jnp.asarray(p, dtype=float)) for p in parts]))

    def reference_angle(self, z):
        """θ_ref, the angle the reference model asks for, from the controller state z: C_m x_m/μ
        in the "paper" reading (y_m = C_m x_m → μθ at steady state), C_m x_m in "angle"."""
        ctrl = self.controller
        x_m = z[..., 3]
        if ctrl.reference == "paper":
            return ctrl.ref.C_m * x_m / ctrl.mu
        return ctrl.ref.C_m * x_m

    def signals(self, t, y) -> ControlSignals:
        theta, theta_dot = self.measure(y)
        return self.controller(t, theta, theta_dot, self.split(y)[2])

    def diverged(self, t, y):
        """Whether the state y at t is beyond the divergence bound: |θ| > `THETA_DIVERGED`
        (1 rad) or |u_cmd| > `U_DIVERGED` (1e6 V), or not finite. The solver stops there with
        the outcome "diverged" (`jaxfin._solver.outcome_word`): the model blew up."""
        theta, _ = self.measure(y)
        u_cmd = self.signals(t, y).u_cmd
        return ~(jnp.abs(theta) <= THETA_DIVERGED) | ~(jnp.abs(u_cmd) <= U_DIVERGED)

    def aero_force(self, t, theta):
        """Scalar aerodynamic moment change Δm_a(t, θ) [N·m] of a maneuver (0 without one).

        It enters the plant as b_a·Δm_a (`modal_acceleration`); θ = c₀·η is the true angle.
        """
        if self.maneuver is None:
            return jnp.zeros(())
        dm, dp = self.maneuver.delta(t, self.alpha_deg, self.aero_poly)
        return dm + dp * theta

    def modal_acceleration(self, eta, eta_dot, u, t=None):
        """η̈ = −2ζω η̇ − ω² η + b₁ u + d + b_a·Δm_a(t, c₀η), eq (19) with the disturbance d of
        eq (18) and, for a maneuver, the aerodynamic change (`aero_force`)."""
        p = self.plant
        acc = -p.damping * eta_dot - p.omega_sq * eta + p.b1 * u + p.d
        if self.maneuver is not None:
            if t is None:
                raise ValueError("modal_acceleration needs t when the closed loop has a maneuver")
            acc = acc + p.ba * self.aero_force(t, msum(eta * p.c0))
        return acc

    def inputs(self, t, theta, theta_dot, z):
        """(u, Δm_a, ż): all that the plant's modal force and the controller's dynamics depend
        on, as a function of (t, θ, θ̇, z) only. The plant force is b₁u + d + b_a·Δm_a
        (`modal_acceleration`); the structured solver linearizes this function, not the whole
        vector field (`jaxfin/_solver/README.md`)."""
        sig = self.controller(t, theta, theta_dot, z)
        return sig.u, self.aero_force(t, theta), sig.z_dot

    def assemble(self, eta, eta_dot, u, dm, z_dot):
        """The vector field from the plant state and `inputs`: (η̇, η̈, ż), eq (19)."""
        p = self.plant
        acc = -p.damping * eta_dot - p.omega_sq * eta + p.b1 * u + p.d
        if self.maneuver is not None:
            acc = acc + p.ba * dm
        return jnp.concatenate([eta_dot, acc, z_dot])

    def __call__(self, t, y):
        eta, eta_dot, z = self.split(y)
        theta, theta_dot = msum(eta * self.plant.c0), msum(eta_dot * self.plant.c0)
        u, dm, z_dot = self.inputs(t, theta, theta_dot, z)
        return self.assemble(eta, eta_dot, u, dm, z_dot)


class Solution(Outcome):
    """A closed-loop trajectory on the save grid (fixed shapes, no flags).

    **Fields:**
    - `t` (n_t,) [s]; `theta`, `theta_dot` (n_t,) [rad, rad/s] (true, not measured);
      `u` (n_t,) [V] applied to the plant; `u_cmd` (n_t,) [V] the law's unsaturated voltage;
      `u_max` [V] the limit (inf: none); `theta_cmd_t` (n_t,) [rad] the command θ_cmd(t);
      `alpha_deg` (n_t,) [deg] the maneuver's α(t) (NaN without a maneuver: α is constant).
    - `nu` (n_t, 3): ν̂(t); `x_m` (n_t,); `y_m`, `y_tilde` (n_t,) [rad/s].
    - `eta`, `eta_dot` (n_t, 2n): modal coordinates.
    - `theta_cmd` [rad]: the command (its final value for a schedule); `theta_ref` (n_t,): the reference angle trajectory
      (C_m x_m/μ-scaled in the "paper" reading, C_m x_m in the "angle" reading).
    - `result`: the solver outcome (`diffrax.RESULTS`; its word: `outcome`); `num_steps`,
      `num_rejected` (accepted and rejected steps).
    - `t_stop` [s], `y_stop` (n_state,): where the integration ended, T on success; for a run
      that diverged, the first state beyond the bound (`ClosedLoop.diverged`). Save times
      after `t_stop` hold inf.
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
    u_cmd: Float[Array, " n_t"] = None
    u_max: Float[Array, ""] = None
    theta_cmd_t: Float[Array, " n_t"] = None
    alpha_deg: Float[Array, " n_t"] = None
    t_stop: Float[Array, ""] = None
    y_stop: Float[Array, " n_state"] = None

    @property
    def theta_atan(self):
        """Diagnostic only: atan(w_{n+1}/L) = atan(θ) of eq (13); the design uses θ."""
        return jnp.arctan(self.theta)


def make_solution(closed_loop: ClosedLoop, ts, ys, result, num_steps, num_rejected, t_stop=None, y_stop=None) -> Solution:
    eta, eta_dot, z = closed_loop.split(ys)
    sig = jax.vmap(closed_loop.signals)(ts, ys)
    theta, theta_dot = closed_loop.measure(ys)
    ctrl = closed_loop.controller
    x_m = z[:, 3]
    theta_ref = closed_loop.reference_angle(z)
    if closed_loop.maneuver is None:
        alpha = jnp.full(ts.shape, jnp.nan)
    else:
        alpha = jax.vmap(closed_loop.maneuver.alpha)(ts)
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
        theta_cmd=ctrl.final_command,
        theta_ref=theta_ref,
        result=result,
        num_steps=num_steps,
        num_rejected=num_rejected,
        u_cmd=sig.u_cmd,
        u_max=ctrl.u_max,
        theta_cmd_t=sig.theta_cmd,
        alpha_deg=alpha,
        t_stop=t_stop,
        y_stop=y_stop,
    )
