"""The plant's frequency response: the grid, G(jω) of a state space, the modal-sum response of
the plant, the ensemble of a sweep's samples (docs/model.md §11). JAX (jittable,
differentiable, `vmap` for ensembles); the grid is concrete NumPy."""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Complex, Float

from .._distributions import UncertainSpec, apply_parameters, parameters_valid, sample_parameters
from .._modal import ModalModel, spr_certificate
from .._scenario import Scenario
from .._state_space import StateSpace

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
