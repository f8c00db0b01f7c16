"""The loop of the frozen controller: k·G_y·A·e^{−sτ}, its state space with the simulator's
Padé delay, and the margins of both (docs/frequency.md)."""

from __future__ import annotations

import math

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .._control import CGTController
from .._measurement import pade_realization
from .._modal import ModalModel
from .._state_space import StateSpace
from .._validate import is_tracer
from .margins import Margins, _loop_response, stability_margins

def _series(first: StateSpace, then: StateSpace, *, outputs: tuple[str, ...], output_units: tuple[str, ...]) -> StateSpace:
    """The SISO cascade v → `first` → `then` → z: ẋ₁ = A₁x₁ + B₁v, ẋ₂ = A₂x₂ + B₂(C₁x₁ + D₁v),
    z = D₂C₁x₁ + C₂x₂ + D₂D₁v (states: `first`'s, then `then`'s)."""
    n1, n2 = first.A.shape[0], then.A.shape[0]
    A = jnp.block([[first.A, jnp.zeros((n1, n2))], [then.B @ first.C, then.A]])
    B = jnp.concatenate([first.B, then.B @ first.D])
    C = jnp.concatenate([then.D @ first.C, then.C], axis=1)
    return StateSpace(A=A, B=B, C=C, D=then.D @ first.D, states=first.states + then.states, inputs=first.inputs,
                      outputs=outputs, input_units=first.input_units, output_units=output_units, mu=first.mu)


def pade_delay(tau, *, order: int = 1, name: str = "w") -> StateSpace:
    """A state-space Padé approximant of e^{−sτ} (τ = `tau` [s] > 0), SISO, of `order` ≥ 1:
    Q_n(−sτ)/Q_n(sτ), c_k = (2n − k)! n! / ((2n)! k! (n − k)!) (`jaxfin._measurement.
    pade_coefficients`), in the simulator's own realization (`Measurement`, `pade_realization`):
    A = Â/τ, B = B̂/τ, C = Ĉ, D = D̂. Order 1 is (τ/2)ẇ = x − w, D[x] = 2w − x (state `name`;
    higher orders: `name`1 … `name`n). Jittable and differentiable in `tau` for a fixed `order`.
    """
    if not (isinstance(order, int) and not isinstance(order, bool) and order >= 1):
        raise ValueError(f"pade_delay: order = {order!r} is invalid: must be an integer >= 1")
    tau = jnp.asarray(tau, dtype=jnp.float64)
    A, B, C, D = (jnp.asarray(m) for m in pade_realization(order))
    states = (name,) if order == 1 else tuple(f"{name}{i + 1}" for i in range(order))
    return StateSpace(A=A / tau, B=B / tau, C=C, D=D, states=states, inputs=("x",), outputs=("x_delayed",),
                      input_units=("-",), output_units=("-",))


# A crossover above the geometric midpoint of the last converged mode and the first top mode
# lies at the mesh's top modes: a cantilever's cubic Hermite elements resolve about the lower
# half of their 2n modes (the upper half are discretization, their frequency and residue c₀ᵢb₁ᵢ
# still moving with the mesh), so a margin set there moves with n_elements.
MESH_CONVERGED_FRACTION = 0.5


class FrozenLoop(eqx.Module):
    """The loop of the adaptive controller with its gains frozen (a linear diagnostic).

    With ν̂ held fixed, u = ν̂ᵀΦ + ν_pᵀΦ (eq 34) feeds y back through ∂u/∂ỹ = −∂u/∂y = k,
    k = ν̂₁ + Φ₀ᵀΓ_pΦ₀ at ỹ = 0 (Φ₀ = (0, x_m, u_m) at the reference model's steady state; the
    paper's Γ_p = 0 gives k = ν̂₁). Breaking the loop at the plant input gives

        L(s) = k·G_y(s)·A(s)·e^{−sτ}   in negative feedback,

    with G_y = y/u of the plant, A(s) = 1/(τ_a s + 1) the amplifier lag when the controller
    has one, and e^{−sτ} the measurement delay τ on θ and θ̇ when it has one (y = θ̇ + μθ is
    linear, so delaying both delays y). Two loops carry the delay: `margins` and `response`
    take it exactly on the jω axis (the physical loop); the state space `loop` has it as the
    simulator's Padé approximant of order `pade_order` (`Measurement`: the system `jaxfin
    simulate` integrates), whose margins are `simulated_margins`. The order is chosen so that
    the two agree where the plant has modes (phase error ≤ 1°); they differ where the loop
    crosses over above them. Saturation, the dead-zone, the measurement noise and the adaptation
    itself are left out (`left_out`): the adaptive loop is nonlinear and time-varying, so these
    margins describe the linear loop that remains once ν̂ has converged, not a guarantee for
    the adaptive one.

    **Fields:** `rational` (a SISO `StateSpace` k·G_y·A, input `e` [V], output `u_fb` [V]:
    the loop without the delay); `loop` (the same with the delay's Padé states `w_delay…`,
    what the simulation integrates; equal to `rational` without a delay); `delay` τ [s] (0:
    none); `pade_order` (static; 0 without delay states); `amp_tau` τ_a [s] (0: no lag);
    `gain` k [V·s/rad]; `nu_hat` (3,) the frozen gains; `omega` (2n,) the plant's modal
    frequencies [rad/s] (for `mesh_notes`).
    """

    rational: StateSpace
    loop: StateSpace
    delay: Float[Array, ""]
    amp_tau: Float[Array, ""]
    gain: Float[Array, ""]
    nu_hat: Float[Array, " 3"]
    omega: Float[Array, " 2n"]
    pade_order: int = eqx.field(static=True, default=0)

    @property
    def included(self) -> tuple[str, ...]:
        """The modelled elements in L besides k·G_y, in words (concrete values)."""
        out = []
        if float(self.amp_tau) > 0:
            out.append(f"amplifier lag τ_a = {float(self.amp_tau):g} s")
        if float(self.delay) > 0:
            pade = (f"a Padé approximant of order {self.pade_order} in the state space and the simulation"
                    if self.pade_order else "no delay states in the state space")
            out.append(f"measurement delay τ = {float(self.delay):g} s (exact e^(−jωτ) in the margins and figure; {pade})")
        return tuple(out)

    @property
    def left_out(self) -> tuple[str, ...]:
        """What the linear loop cannot hold (the adaptive loop's nonlinear parts)."""
        return ("saturation", "dead-zone", "measurement noise", "the adaptation of ν̂ (frozen)")

    def response(self, w) -> np.ndarray:
        """L(jω) at `w` [rad/s], the delay exact: k·G_y(jω)·A(jω)·e^{−jωτ} (NumPy, concrete)."""
        A, B, C, D = (np.asarray(x, dtype=float) for x in (self.rational.A, self.rational.B, self.rational.C,
                                                           self.rational.D))
        return _loop_response(A, B, C, D, np.asarray(w, dtype=float), float(self.delay))

    def margins(self, w: np.ndarray | None = None, *, delay: bool = True) -> Margins:
        """`stability_margins` of L with the delay exact (`delay=False`: of k·G_y·A alone,
        the loop as if there were no measurement delay)."""
        return stability_margins(self.rational, w, delay=float(self.delay) if delay else 0.0)

    def simulated_margins(self, w: np.ndarray | None = None) -> Margins:
        """`stability_margins` of the state space `loop`: the delay as the simulator's Padé
        approximant (the loop of `loop_state_space.npz` and of `jaxfin simulate`)."""
        return stability_margins(self.loop, w)

    def mesh_notes(self, m: Margins) -> tuple[str, ...]:
        """One phrase per crossover of `m` that sets a margin and lies at the mesh's top modes
        (above the geometric midpoint of mode k = ⌈N/2⌉ and the next, N = 2·n_elements modes;
        `MESH_CONVERGED_FRACTION`): a margin that moves with the mesh (empty: none does)."""
        om = np.sort(np.asarray(self.omega, dtype=float).ravel())
        om = om[np.isfinite(om) & (om > 0)]
        if om.size < 2:
            return ()
        k = max(1, int(math.ceil(MESH_CONVERGED_FRACTION * om.size)))  # modes 1 … k converged
        edge = math.sqrt(om[k - 1] * om[min(k, om.size - 1)])
        out = []
        for what, wc in (("gain margin", m.wcg), ("phase margin", m.wcp)):
            if math.isfinite(wc) and wc > edge:
                i = int(np.argmin(np.abs(np.log(om / wc))))
                where = f"above mode {om.size}" if wc > om[-1] * 1.1 else f"at mode {i + 1}"
                out.append(f"{what} at {wc:.5g} rad/s ({where} of {om.size}; the mesh resolves modes 1-{k}, "
                           f"to {om[k - 1]:.5g} rad/s)")
        return tuple(out)


def frozen_loop(modal: ModalModel, controller: CGTController, nu_hat) -> FrozenLoop:
    """The loop of `controller` with ν̂ = `nu_hat` (3,) frozen, around the plant `modal`,
    with the controller's amplifier lag and measurement delay (see `FrozenLoop`). Jittable
    (the delay's Padé states follow `Measurement.delay_states` and `pade_order`, static)."""
    nu_hat = jnp.asarray(nu_hat, dtype=jnp.float64)
    if nu_hat.shape != (3,):
        raise ValueError(f"nu_hat has shape {nu_hat.shape}: must be (3,) (ν̂₁, ν̂₂, ν̂₃)")
    ref = controller.ref
    theta_cmd = controller.final_command
    u_m = controller.mu * theta_cmd if controller.reference == "paper" else theta_cmd
    x_m = -ref.B_m * u_m / ref.A_m  # ẋ_m = 0 (eq 20)
    phi0 = jnp.stack([jnp.zeros(()), x_m, u_m])
    k = nu_hat[0] + phi0 @ controller.Gamma_p @ phi0
    plant = modal.state_space(controller.mu).select("y", "u")
    A, B, C = plant.A, plant.B, k * plant.C
    states = plant.states
    if controller.amp_lag:
        # ẋ = A x + B u_a, τ_a u̇_a = e − u_a: the lag in series before the plant.
        n = A.shape[0]
        tau = controller.amp_tau
        A = jnp.block([[A, B], [jnp.zeros((1, n)), -jnp.ones((1, 1)) / tau]])
        B = jnp.concatenate([jnp.zeros((n, 1)), jnp.ones((1, 1)) / tau])
        C = jnp.concatenate([C, jnp.zeros((1, 1))], axis=1)
        states = states + ("u_a",)
    rational = StateSpace(A=A, B=B, C=C, D=jnp.zeros((1, 1)), states=states, inputs=("e",), outputs=("u_fb",),
                          input_units=("V",), output_units=("V",), mu=plant.mu)
    meas = controller.measurement
    delay = jnp.zeros(()) if meas is None else jnp.asarray(meas.delay, dtype=jnp.float64)
    loop, order = rational, 0
    if meas is not None and meas.delay_states and (is_tracer(delay) or float(delay) > 0):
        # The simulator's Padé approximant on the measured y (`Measurement`: the same
        # realization per channel; y = θ̇ + μθ is linear, so one copy delays y), after the
        # gain k (a scalar: it commutes).
        order = meas.pade_order
        loop = _series(rational, pade_delay(delay, order=order, name="w_delay"), outputs=("u_fb",),
                       output_units=("V",))
    amp_tau = controller.amp_tau if controller.amp_lag else jnp.zeros(())
    return FrozenLoop(rational=rational, loop=loop, delay=delay, amp_tau=jnp.asarray(amp_tau, dtype=jnp.float64),
                      gain=k, nu_hat=nu_hat, omega=jnp.asarray(modal.omega, dtype=jnp.float64), pade_order=order)
