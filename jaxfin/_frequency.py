"""The plant in the frequency domain: responses, the SPR condition on the jω axis, the loop of
the frozen controller with its margins, the mode shapes and the state-space files
(docs/model.md §11).

Data flow: modal model (`ModalModel.state_space`) → here → figures (`jaxfin._plot.frequency`)
→ `jaxfin modal`. The responses are JAX (jittable, differentiable, `vmap` for ensembles); the
frequency grid, the margins' root finding and the files are concrete NumPy.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Complex, Float

from ._beam import FEModel
from ._control import CGTController
from ._distributions import UncertainSpec, apply_parameters, parameters_valid, sample_parameters
from ._io import atomic_write_bytes, mat_bytes, npz_bytes
from ._modal import ModalModel, spr_certificate
from ._scenario import Scenario
from ._state_space import StateSpace
from ._validate import is_tracer

# ------------------------------------------------------------------ grid and responses


def frequency_grid(
    modal: ModalModel, *, w_min: float | None = None, w_max: float | None = None, per_decade: int = 100,
    per_mode: int = 41, half_width: float = 6.0,
) -> np.ndarray:
    """A log-spaced grid [rad/s] with points placed around every resonance.

    `per_decade` log-spaced points from `w_min` (default ω_min/1000: below μ and the first
    mode) to `w_max` (default 10·ω_max), plus `per_mode` points ω_i(1 + ζ_i x), x uniform in
    [−`half_width`, `half_width`], around each ω_i: the half-power band ω_i(1 ± ζ_i) of a
    lightly damped mode is ~1 % wide, narrower than the log grid's spacing (2.3 % at 100 per
    decade), so without them a peak would be cut off. A batched `modal` (a leading sample
    axis, as `ensemble_response` makes) places points around every sample's modes. Sorted,
    unique, concrete NumPy (its length fixes the shapes of what is computed on it).
    """
    om = np.asarray(modal.omega, dtype=float).ravel()
    ze = np.broadcast_to(np.asarray(modal.zeta, dtype=float), np.shape(modal.omega)).ravel()
    keep = om > 0
    om, ze = om[keep], ze[keep]
    if om.size == 0:
        raise ValueError("frequency_grid: the plant has no mode with omega^2 > 0 (every mode is unstable)")
    lo = om.min() / 1e3 if w_min is None else float(w_min)
    hi = om.max() * 10.0 if w_max is None else float(w_max)
    if not (0 < lo < hi and math.isfinite(hi)):
        raise ValueError(f"frequency_grid: w_min = {lo:.6g}, w_max = {hi:.6g} rad/s are invalid: need 0 < w_min < w_max < inf")
    n_log = max(2, int(math.ceil(per_decade * math.log10(hi / lo))) + 1)
    x = np.linspace(-half_width, half_width, per_mode)
    around = (om[:, None] * (1.0 + np.clip(ze, 0.0, 0.5 / half_width)[:, None] * x[None, :])).ravel()
    w = np.concatenate([np.logspace(math.log10(lo), math.log10(hi), n_log), around])
    return np.unique(w[(w >= lo) & (w <= hi)])


def frequency_response(sys: StateSpace, w: Float[Array, " n_w"]) -> Complex[Array, "n_w nz nv"]:
    """G(jω) = C (jωI − A)⁻¹ B + D at each ω of `w` [rad/s] (one LU solve per frequency).

    Jittable and differentiable in the system's arrays (and in `w`). For the plant the
    solve agrees with the modal sum Σ c₀ᵢb₁ᵢ/(ω_i² − ω² + 2jζ_iω_iω) to ~1e-11 relative
    (tests/test_frequency.py), the conditioning of jωI − A permitting.
    """
    A = sys.A.astype(jnp.complex128)
    B = sys.B.astype(jnp.complex128)
    eye = jnp.eye(A.shape[0], dtype=jnp.complex128)

    def at(wk):
        return sys.C @ jnp.linalg.solve(1j * wk * eye - A, B) + sys.D

    return jax.vmap(at)(jnp.asarray(w, dtype=jnp.float64))


class PlantResponse(eqx.Module):
    """The plant's frequency response from u, on a grid (one scenario, or a leading sample
    axis `...` for an ensemble).

    **Fields:**
    - `w` (n_w,) [rad/s]; `theta_u` (..., n_w): θ/u [rad/V]; `y_u` (..., n_w): y/u = (s + μ)θ/u
      [rad/(s·V)], the transfer function whose positive realness the adaptive law needs (eq 26).
    - `mu` (...) [1/s]; `mu_star` (...) [1/s] and `spr_ok` (...): the mode-wise certificate
      (`spr_certificate`, eqs 24-28); `omega` (..., 2n) [rad/s], `zeta` (..., 2n) the modes.
    """

    w: Float[Array, " n_w"]
    theta_u: Complex[Array, "... n_w"]
    y_u: Complex[Array, "... n_w"]
    mu: Float[Array, "..."]
    mu_star: Float[Array, "..."]
    spr_ok: Bool[Array, "..."]
    omega: Float[Array, "... 2n"]
    zeta: Float[Array, "... 2n"]

    @property
    def spr_violated(self) -> Bool[Array, "... n_w"]:
        """Where the frequency-domain SPR condition Re{G_y(jω)} > 0 fails on the grid."""
        return jnp.real(self.y_u) <= 0

    @property
    def frequency_hz(self) -> Float[Array, " n_w"]:
        return self.w / (2.0 * jnp.pi)


@eqx.filter_jit
def plant_response(modal: ModalModel, mu, w: Float[Array, " n_w"]) -> PlantResponse:
    """θ/u and y/u of the plant at `w` [rad/s], from the modal sum of eq (19) (docs/model.md §11):

        G_θ(jω) = Σ_i c₀ᵢb₁ᵢ / (ω_i² − ω² + 2jζ_iω_iω),   G_y(jω) = (jω + μ)·G_θ(jω),

    which is `frequency_response(modal.state_space(mu))` in closed form (the state matrix is
    block diagonal per mode): O(n_w·n) instead of one LU solve per frequency, so ensembles on
    fine grids are cheap. The two agree to ~1e-11 relative (tests/test_frequency.py).
    Jitted (pass `mu` as an array so that a new value does not recompile); `vmap` it over a
    batch of modal models (as `ensemble_response` does).
    """
    w = jnp.asarray(w, dtype=jnp.float64)
    mu = jnp.asarray(mu, dtype=jnp.float64)
    den = modal.omega_sq[None, :] - w[:, None] ** 2 + 1j * (modal.damping[None, :] * w[:, None])
    theta_u = jnp.sum((modal.c0 * modal.b1)[None, :] / den, axis=1)
    cert = spr_certificate(modal, mu)
    return PlantResponse(w=w, theta_u=theta_u, y_u=(1j * w + mu) * theta_u, mu=cert.mu, mu_star=cert.mu_star,
                         spr_ok=cert.ok, omega=modal.omega, zeta=jnp.broadcast_to(modal.zeta, modal.omega.shape))


class EnsembleResponse(eqx.Module):
    """`PlantResponse`s of a sweep's samples (`response`, leading axis over the samples kept).

    **Fields:** `response`; `index` (n_kept,) the samples' indices in the sweep's stream
    (sample i here is sample i of `jaxfin sweep` with the same file and seed); `n_drawn`;
    `n_invalid`: samples left out because a value is outside its declared range (the sweep
    marks them `invalid` too) or the plant is unstable (ω_i² ≤ 0: no frequency response).
    """

    response: PlantResponse
    index: np.ndarray
    n_drawn: int
    n_invalid: int


def ensemble_response(scenario: Scenario, spec: UncertainSpec, *, n_samples: int, seed: int = 0,
                      w: np.ndarray | None = None) -> tuple[PlantResponse, EnsembleResponse]:
    """The nominal response and those of the first `n_samples` samples of a sweep's
    `[uncertain]` table (drawn exactly as `jaxfin.sweep(..., seed=seed)` draws them), on one
    grid (`frequency_grid` over every kept sample's modes and the nominal's, when `w` is None).

    **Returns:** `(nominal, ensemble)`.
    """
    if not (isinstance(n_samples, int) and n_samples >= 1):
        raise ValueError(f"n_samples = {n_samples!r} is invalid: must be an integer >= 1")
    params = sample_parameters(spec, jax.random.key(seed), jnp.arange(n_samples))
    ok = np.array(parameters_valid(params))

    def one(p):
        sc = apply_parameters(scenario, p)
        return sc.modal(), sc.controller.mu

    modals, mus = jax.vmap(one)(params)
    ok &= np.asarray(jnp.all(modals.omega_sq > 0, axis=-1))
    index = np.flatnonzero(ok)
    if index.size == 0:
        raise ValueError(f"ensemble_response: none of the {n_samples} samples is valid with a stable plant")
    modals = jax.tree_util.tree_map(lambda x: x[index], modals)
    mus = mus[index]
    nominal_modal = scenario.modal()
    if w is None:
        w = np.union1d(frequency_grid(modals), frequency_grid(nominal_modal))
    resp = jax.vmap(plant_response, in_axes=(0, 0, None))(modals, mus, jnp.asarray(w))
    nominal = plant_response(nominal_modal, jnp.asarray(scenario.controller.mu, dtype=jnp.float64), jnp.asarray(w))
    return nominal, EnsembleResponse(response=resp, index=index, n_drawn=n_samples, n_invalid=n_samples - index.size)


def magnitude_phase(G) -> tuple[np.ndarray, np.ndarray]:
    """(|G|, ∠G in degrees, unwrapped along the last axis from the first frequency)."""
    G = np.asarray(G)
    return np.abs(G), np.degrees(np.unwrap(np.angle(G), axis=-1))


# ------------------------------------------------------------------ the loop and its margins


class Margins(eqx.Module):
    """Gain and phase margins of a loop transfer function L(s) in negative feedback, with
    python-control's `margin` semantics.

    **Fields:**
    - `gm`: gain margin 1/|L(jω_pc)| at the phase crossover ω_pc (L real and negative) whose
      margin is nearest 1 (smallest |log gm|); inf when L never crosses the negative real axis.
    - `pm`: phase margin ∠L(jω_gc) + 180° [deg] (mapped to (−180, 180]) at the gain crossover
      |L(jω_gc)| = 1 with the smallest |pm|; inf when |L| never crosses 1.
    - `wcg`: ω_pc [rad/s] (nan when none); `wcp`: ω_gc [rad/s] (nan when none).
    - `gm_all`, `pm_all`, `wcg_all`, `wcp_all`: every crossover found on the grid.
    """

    gm: float
    pm: float
    wcg: float
    wcp: float
    gm_all: np.ndarray
    pm_all: np.ndarray
    wcg_all: np.ndarray
    wcp_all: np.ndarray


def _bisect(f, lo: np.ndarray, hi: np.ndarray, iters: int = 60) -> np.ndarray:
    """Vectorized bisection of f on brackets [lo, hi] with a sign change (log-spaced midpoints)."""
    flo = f(lo)
    for _ in range(iters):
        mid = np.sqrt(lo * hi)
        fm = f(mid)
        left = np.sign(fm) == np.sign(flo)
        lo, flo = np.where(left, mid, lo), np.where(left, fm, flo)
        hi = np.where(left, hi, mid)
    return np.sqrt(lo * hi)


def _loop_response(A: np.ndarray, B: np.ndarray, C: np.ndarray, D: np.ndarray, w: np.ndarray, delay: float) -> np.ndarray:
    """(C (jωI − A)⁻¹ B + D)[0, 0] · e^{−jωτ} at each ω of `w` (NumPy, batched LU solves)."""
    w = np.atleast_1d(np.asarray(w, dtype=float))
    eye = np.eye(A.shape[0])
    out = np.empty(w.shape, dtype=complex)
    for i in range(0, w.size, 2048):  # chunks: (2048, n, n) complex matrices at a time
        wk = w[i:i + 2048]
        M = 1j * wk[:, None, None] * eye[None] - A[None]
        x = np.linalg.solve(M, np.broadcast_to(B[:, :1], (wk.size, *B[:, :1].shape)))
        out[i:i + 2048] = (x[:, :, 0] @ C[0]) + D[0, 0]
    return out * np.exp(-1j * w * delay)


def stability_margins(loop: StateSpace, w: np.ndarray | None = None, *, delay: float = 0.0) -> Margins:
    """Margins of the SISO loop L(s) = `loop`(s)·e^{−sτ}, τ = `delay` [s] ≥ 0 (negative
    feedback), python-control's `margin` semantics (see `Margins`). The delay is exact on the
    jω axis (|e^{−jωτ}| = 1, phase −ωτ), not a Padé approximant. Crossovers are bracketed on
    the grid `w` [rad/s] (default: a `frequency_grid`-like grid over the loop's poles, plus,
    with a delay, points every π/(8τ) rad/s so that the delay's phase moves by at most 22.5°
    between two of them, up to 4000 such points: 500 turns of the delay) and refined by bisection to machine
    precision; a crossover between two grid points that cancel out (two crossings in one
    interval) is missed, as in any frequency-data method. Concrete values (not jittable).
    """
    if len(loop.inputs) != 1 or len(loop.outputs) != 1:
        raise ValueError(f"stability_margins needs a SISO loop, got {len(loop.outputs)} outputs x {len(loop.inputs)} inputs")
    delay = float(delay)
    if not (math.isfinite(delay) and delay >= 0):
        raise ValueError(f"stability_margins: delay = {delay:g} s is invalid: must be finite and >= 0")
    A, B, C, D = (np.asarray(x, dtype=float) for x in (loop.A, loop.B, loop.C, loop.D))
    if w is None:
        lam = np.linalg.eigvals(A)
        wn = np.abs(lam)
        wn = wn[wn > 0]
        zeta = np.clip(-lam.real[np.abs(lam) > 0] / wn, 1e-6, 1.0)
        lo, hi = (wn.min() / 1e3, wn.max() * 1e3) if wn.size else (1e-3, 1e3)
        x = np.linspace(-6.0, 6.0, 41)
        w = np.concatenate([np.logspace(np.log10(lo), np.log10(hi), int(100 * np.log10(hi / lo)) + 1),
                            (wn[:, None] * (1 + np.minimum(zeta, 1 / 12)[:, None] * x)).ravel()])
        if delay > 0:
            step = math.pi / (8.0 * delay)
            w = np.concatenate([w, step * np.arange(1, min(4000, int(hi / step)) + 1)])
        w = np.unique(w[w > 0])

    def L(x):
        return _loop_response(A, B, C, D, x, delay)

    G = L(w)
    # Gain crossovers: |L| − 1 changes sign.
    fmag = lambda x: np.abs(L(x)) - 1.0
    i = np.flatnonzero(np.diff(np.sign(np.abs(G) - 1.0)) != 0)
    wc = _bisect(fmag, w[i], w[i + 1]) if i.size else np.zeros(0)
    # Phase crossovers: L crosses the negative real axis (Im L changes sign where Re L < 0).
    fim = lambda x: L(x).imag
    j = np.flatnonzero((np.diff(np.sign(G.imag)) != 0) & ((G.real[:-1] < 0) | (G.real[1:] < 0)))
    w180 = _bisect(fim, w[j], w[j + 1]) if j.size else np.zeros(0)
    w180 = w180[L(w180).real < 0] if w180.size else w180
    with np.errstate(divide="ignore"):
        gm_all = 1.0 / np.abs(L(w180)) if w180.size else np.zeros(0)
    pm_all = np.remainder(np.angle(L(wc), deg=True), 360.0) - 180.0 if wc.size else np.zeros(0)
    if gm_all.size:
        k = int(np.argmin(np.abs(np.log(gm_all))))
        gm, wcg = float(gm_all[k]), float(w180[k])
    else:
        gm, wcg = math.inf, math.nan
    if pm_all.size:
        k = int(np.argmin(np.abs(pm_all)))
        pm, wcp = float(pm_all[k]), float(wc[k])
    else:
        pm, wcp = math.inf, math.nan
    return Margins(gm=gm, pm=pm, wcg=wcg, wcp=wcp, gm_all=gm_all, pm_all=pm_all, wcg_all=w180, wcp_all=wc)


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
    """A state-space Padé approximant of e^{−sτ} (τ = `tau` [s] > 0), SISO, of `order` ≥ 1.

    `order` = 1 is the simulator's model of the measurement delay (`Measurement`):
    (τ/2)ẇ = x − w, D[x] = 2w − x, i.e. (1 − sτ/2)/(1 + sτ/2). Higher orders use the
    coefficients of the diagonal [n/n] approximant, c_k = (2n − k)! n! / ((2n)! k! (n − k)!)
    (−sτ)^k in the numerator and (sτ)^k in the denominator, in controllable canonical form.
    Jittable in `tau` for a fixed `order`.
    """
    if not (isinstance(order, int) and not isinstance(order, bool) and order >= 1):
        raise ValueError(f"pade_delay: order = {order!r} is invalid: must be an integer >= 1")
    tau = jnp.asarray(tau, dtype=jnp.float64)
    n = order
    c = np.array([math.factorial(2 * n - k) * math.factorial(n) / (math.factorial(2 * n) * math.factorial(k)
                                                                 * math.factorial(n - k)) for k in range(n + 1)])
    # den(s) = Σ c_k τ^k s^k, num(s) = Σ c_k (−τ)^k s^k; monic in s^n: divide by c_n τ^n.
    k = jnp.arange(n + 1)
    den = jnp.asarray(c) * tau ** k
    num = jnp.asarray(c) * (-tau) ** k
    a = den[:n] / den[n]  # s^n + a_{n−1}s^{n−1} + … + a_0
    b = num / den[n]
    d = b[n]
    if n == 1:  # the simulator's own realization (Measurement): (τ/2)ẇ = x − w, D[x] = 2w − x
        return StateSpace(A=(-2.0 / tau)[None, None], B=(2.0 / tau)[None, None], C=jnp.full((1, 1), 2.0),
                          D=-jnp.ones((1, 1)), states=(name,), inputs=("x",), outputs=("x_delayed",),
                          input_units=("-",), output_units=("-",))
    A = jnp.zeros((n, n)).at[n - 1, :].set(-a)
    if n > 1:
        A = A.at[jnp.arange(n - 1), jnp.arange(1, n)].set(1.0)
    B = jnp.zeros((n, 1)).at[n - 1, 0].set(1.0)
    C = (b[:n] - d * a)[None, :]
    return StateSpace(A=A, B=B, C=C, D=d[None, None], states=tuple(f"{name}{i + 1}" for i in range(n)),
                      inputs=("x",), outputs=("x_delayed",), input_units=("-",), output_units=("-",))


class FrozenLoop(eqx.Module):
    """The loop of the adaptive controller with its gains frozen (a linear diagnostic).

    With ν̂ held fixed, u = ν̂ᵀΦ + ν_pᵀΦ (eq 34) feeds y back through ∂u/∂ỹ = −∂u/∂y = k,
    k = ν̂₁ + Φ₀ᵀΓ_pΦ₀ at ỹ = 0 (Φ₀ = (0, x_m, u_m) at the reference model's steady state; the
    paper's Γ_p = 0 gives k = ν̂₁). Breaking the loop at the plant input gives

        L(s) = k·G_y(s)·A(s)·e^{−sτ}   in negative feedback,

    with G_y = y/u of the plant, A(s) = 1/(τ_a s + 1) the amplifier lag when the controller
    has one, and e^{−sτ} the measurement delay τ on θ and θ̇ when it has one (y = θ̇ + μθ is
    linear, so delaying both delays y). The margins and `response` use the delay exactly on
    the jω axis; the state space `loop` has it in the simulator's first-order Padé form (the
    system `jaxfin simulate` integrates). Saturation, the dead-zone, the measurement noise and
    the adaptation itself are left out (`left_out`): the adaptive loop is nonlinear and
    time-varying, so these margins describe the linear loop that remains once ν̂ has
    converged, not a guarantee for the adaptive one.

    **Fields:** `rational` (a SISO `StateSpace` k·G_y·A, input `e` [V], output `u_fb` [V]:
    the loop without the delay); `loop` (the same with the delay's Padé states `w`, what the
    simulation integrates; equal to `rational` without a delay); `delay` τ [s] (0: none);
    `amp_tau` τ_a [s] (0: no lag); `gain` k [V·s/rad]; `nu_hat` (3,) the frozen gains.
    """

    rational: StateSpace
    loop: StateSpace
    delay: Float[Array, ""]
    amp_tau: Float[Array, ""]
    gain: Float[Array, ""]
    nu_hat: Float[Array, " 3"]

    @property
    def included(self) -> tuple[str, ...]:
        """The modelled elements in L besides k·G_y, in words (concrete values)."""
        out = []
        if float(self.amp_tau) > 0:
            out.append(f"amplifier lag τ_a = {float(self.amp_tau):g} s")
        if float(self.delay) > 0:
            out.append(f"measurement delay τ = {float(self.delay):g} s (exact e^(−jωτ) in the margins and figure; "
                       "first-order Padé in the state space)")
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


def frozen_loop(modal: ModalModel, controller: CGTController, nu_hat) -> FrozenLoop:
    """The loop of `controller` with ν̂ = `nu_hat` (3,) frozen, around the plant `modal`,
    with the controller's amplifier lag and measurement delay (see `FrozenLoop`). Jittable
    (the delay's Padé states follow `Measurement.delay_states`, a static switch)."""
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
    loop = rational
    if meas is not None and meas.delay_states and (is_tracer(delay) or float(delay) > 0):
        # The simulator's Padé(1) on the measured y (Measurement: (τ/2)ẇ = y − w, D[y] = 2w − y),
        # after the gain k (a scalar: it commutes).
        loop = _series(rational, pade_delay(delay, order=1, name="w_delay"), outputs=("u_fb",), output_units=("V",))
    amp_tau = controller.amp_tau if controller.amp_lag else jnp.zeros(())
    return FrozenLoop(rational=rational, loop=loop, delay=delay, amp_tau=jnp.asarray(amp_tau, dtype=jnp.float64),
                      gain=k, nu_hat=nu_hat)


# ------------------------------------------------------------------ mode shapes


class ModeShapes(eqx.Module):
    """The modes along the beam, from the FE eigenvectors (Hermite interpolation, eq 4).

    **Fields:** `x` (n_x,) [m] from the clamp (0) to the tip (L); `w` (2n, n_x) the transverse
    displacement of each mass-normalized mode [m per modal unit]; `tip_rotation` (2n,): the
    beam's slope φ_{n+1} at the tip [rad per modal unit]; `fin_angle` (2n,): θ = w_{n+1}/L,
    the fin's angle (eq 13) [rad per modal unit]; `frequency_hz` (2n,).
    """

    x: Float[Array, " n_x"]
    w: Float[Array, "2n n_x"]
    tip_rotation: Float[Array, " 2n"]
    fin_angle: Float[Array, " 2n"]
    frequency_hz: Float[Array, " 2n"]


def mode_shapes(fe: FEModel, modal: ModalModel, *, points_per_element: int = 16) -> ModeShapes:
    """Interpolate each eigenvector (w, φ at the nodes, q = V η) with the Hermite cubics of
    eq (4) on every element: w(ξ) = N₁w_a + N₂φ_a + N₃w_b + N₄φ_b, ξ ∈ [0, 1]."""
    n_dof = fe.M.shape[0]
    n_el = n_dof // 2
    Le = fe.L / n_el
    q = jnp.concatenate([jnp.zeros((2, n_dof)), modal.V], axis=0)  # the clamped node: w = φ = 0
    xi = jnp.linspace(0.0, 1.0, points_per_element + 1)[:-1]
    N = jnp.stack([1 - 3 * xi**2 + 2 * xi**3, Le * (xi - 2 * xi**2 + xi**3), 3 * xi**2 - 2 * xi**3,
                   Le * (-(xi**2) + xi**3)])  # (4, n_xi)
    idx = 2 * jnp.arange(n_el)[:, None] + jnp.arange(4)[None, :]  # (n_el, 4) element DOFs
    w_el = jnp.einsum("ekm,kx->mex", q[idx], N)  # (2n modes, n_el, n_xi)
    w = jnp.concatenate([w_el.reshape(n_dof, -1), q[-2][:, None]], axis=1)
    x = jnp.concatenate([(jnp.arange(n_el)[:, None] + xi[None, :]).ravel() * Le, fe.L[None]])
    return ModeShapes(x=x, w=w, tip_rotation=q[-1], fin_angle=q[-2] / fe.L, frequency_hz=modal.frequency_hz)


# ------------------------------------------------------------------ files


def state_space_arrays(sys: StateSpace) -> dict[str, np.ndarray]:
    """A, B, C, D and the names and units as NumPy arrays (strings as unicode arrays)."""
    out = {k: np.asarray(getattr(sys, k), dtype=float) for k in ("A", "B", "C", "D")}
    for k in ("states", "inputs", "outputs", "input_units", "output_units"):
        out[k] = np.asarray(getattr(sys, k), dtype=str)
    if sys.mu is not None:  # y = θ̇ + μθ depends on it [1/s]
        out["mu"] = np.asarray(sys.mu, dtype=float).reshape(1, 1)
    return out


def write_state_space(path: str | os.PathLike, sys: StateSpace) -> None:
    """Write `sys` as `.npz` (`np.load`) or `.mat` (MATLAB / `scipy.io.loadmat`: A, B, C, D,
    `mu` [1/s] (1×1) when the system records it, and the names as cell arrays of strings; written with numpy, `jaxfin._io.mat_bytes`), chosen
    by the suffix; atomically.

    **Raises:** `ValueError` for another suffix.
    """
    path = Path(path)
    arrays = state_space_arrays(sys)
    if path.suffix == ".npz":
        atomic_write_bytes(path, npz_bytes(arrays))
        return
    if path.suffix != ".mat":
        raise ValueError(f"state-space file {str(path)!r}: the suffix must be .npz or .mat, got {path.suffix!r}")
    mat = {k: (v if v.dtype.kind == "f" else [str(x) for x in v]) for k, v in arrays.items()}
    atomic_write_bytes(path, mat_bytes(mat))
