"""What the controller measures: noise and delay on θ and θ̇ (beyond the paper).

The delay is a diagonal Padé approximant of e^{−sτ} (its coefficients, a realization, its phase
error and the order that keeps the error ≤ 1° up to the plant's highest mode are here, the one
declaration of the approximant that the simulation and the frozen loop's state space share).
"""

from __future__ import annotations

import functools
import math

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._params import BY_PATH, check_fields, default
from ._validate import as_float, check_int, check_range, is_tracer, warn

# The largest Padé order offered (the registry's range of `[measurement] pade_order`): up to it
# the roots of Q_n (below) are accurate to ~1e-15 relative (the phase from the roots matches
# the phase of Q_n(jx) to 1e-9 rad at n = 32), and the order that the auto rule needs grows
# like ωτ/2 (order 26 at ωτ = 42).
PADE_ORDER_MAX = int(BY_PATH["controller.measurement.pade_order"].high)
# The auto rule's bound: the approximant's phase error on [0, ω_max] [deg].
PADE_PHASE_ERROR_DEG = 1.0


def pade_coefficients(order: int) -> np.ndarray:
    """c_k, k = 0 … n, of Q_n(x) = Σ c_k x^k, the denominator of the diagonal [n/n] Padé
    approximant of e^{−x}: e^{−x} ≈ Q_n(−x)/Q_n(x), c_k = (2n − k)! n! / ((2n)! k! (n − k)!)
    (Padé 1892; Baker & Graves-Morris, *Padé Approximants*, eq 1.2.7; python-control's `pade`)."""
    n = order
    f = math.factorial
    return np.array([f(2 * n - k) * f(n) / (f(2 * n) * f(k) * f(n - k)) for k in range(n + 1)])


@functools.lru_cache(maxsize=None)
def _pade_roots(order: int) -> tuple[complex, ...]:
    """The roots of Q_n (all in the open left half plane), sorted by imaginary part."""
    return tuple(sorted(np.roots(pade_coefficients(order)[::-1]), key=lambda r: (r.imag, r.real)))


def pade_phase_error(order: int, x) -> np.ndarray:
    """ε(x) = ∠R_n(jx) − (−x) [rad] at x = ωτ ≥ 0, R_n = Q_n(−x)/Q_n(x): how far the
    approximant's phase lags less than the delay's. |R_n(jx)| = 1 exactly (an all-pass: Q_n has
    real coefficients), so the phase is the whole error: ∠R_n(jx) = −2 ∠Q_n(jx) =
    −2 Σ_i atan2(x − Im p_i, −Re p_i) over the roots p_i (each term continuous in x: no
    unwrapping). For small x, ε ≈ (n!)² x^{2n+1} / ((2n)! (2n+1)!) (the first term of the
    approximant's remainder), and ε grows without bound (∠R_n → −nπ while −x → −∞)."""
    x = np.asarray(x, dtype=float)
    r = np.asarray(_pade_roots(order))
    return x - 2.0 * np.sum(np.arctan2(x[..., None] - r.imag, -r.real), axis=-1)


def pade_order_for(delay: float, omega_max: float, *, max_error_deg: float = PADE_PHASE_ERROR_DEG) -> int:
    """The smallest Padé order n ≤ `PADE_ORDER_MAX` whose phase error ε(ωτ) stays ≤
    `max_error_deg` for ω ∈ [0, `omega_max`] [rad/s] (τ = `delay` [s]); `PADE_ORDER_MAX` when
    none does (`Measurement` then warns). The plant's highest modal frequency is the bound: above
    it |G_y| rolls off, so the loop has no gain left for the phase error to matter."""
    x = np.linspace(0.0, float(delay) * float(omega_max), 257)
    for n in range(1, PADE_ORDER_MAX + 1):
        if np.degrees(pade_phase_error(n, x).max()) <= max_error_deg:
            return n
    return PADE_ORDER_MAX


@functools.lru_cache(maxsize=None)
def _pade_realization(order: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(Â, B̂, Ĉ, D̂) of R_n in the normalized time σ = t/τ (d/dσ = τ d/dt), as a cascade of
    all-pass sections, one per real root and one per complex pair of Q_n (p = −α ± jβ,
    r² = α² + β²):

    - real root, (α − x)/(α + x): w' = α(v − w), out = 2w − v;
    - pair, (x² − 2αx + r²)/(x² + 2αx + r²) = 1 − 4αx/(x² + 2αx + r²): q'' + 2αq' + r²q = r²v
      with the states w₁ = q, w₂ = q'/r (both of the order of v): w₁' = r w₂,
      w₂' = r(v − w₁) − 2α w₂, out = v − (4α/r) w₂.

    The product is R_n exactly up to the roots' rounding; its entries are O(r) ≤ O(n), where the
    companion form of Q_n would hold c_k/c_n up to (2n)!/n! (6.7e11 at n = 10). Order 1 is
    (τ/2)ẇ = v − w, out = 2w − v. Read-only arrays (cached)."""
    blocks = []  # (a, b, c, d) per section
    roots = [r for r in _pade_roots(order) if r.imag >= 0.0]
    for p in roots:
        alpha = -p.real
        if p.imag == 0.0:
            blocks.append((np.array([[-alpha]]), np.array([[alpha]]), np.array([[2.0]]), np.array([[-1.0]])))
        else:
            r = abs(p)
            blocks.append((np.array([[0.0, r], [-r, -2.0 * alpha]]), np.array([[0.0], [r]]),
                           np.array([[0.0, -4.0 * alpha / r]]), np.array([[1.0]])))
    A, B, C, D = blocks[0]
    for a, b, c, d in blocks[1:]:  # v → (A, B, C, D) → (a, b, c, d): the cascade's state space
        n1, n2 = A.shape[0], a.shape[0]
        A = np.block([[A, np.zeros((n1, n2))], [b @ C, a]])
        B = np.concatenate([B, b @ D])
        C = np.concatenate([d @ C, c], axis=1)
        D = d @ D
    for m in (A, B, C, D):
        m.setflags(write=False)
    return A, B, C, D


def pade_realization(order: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(Â, B̂, Ĉ, D̂) of the [n/n] Padé approximant of e^{−x} in the normalized time t/τ: the
    delay τ is ẇ = (Â w + B̂ v)/τ, D[v] = Ĉ w + D̂ v (n states; see `_pade_realization`)."""
    check_int("pade order", order, low=1, high=PADE_ORDER_MAX)
    return _pade_realization(int(order))


class Measurement(eqx.Module):
    """What the controller measures: θ_meas = D[θ] + σ_θ n_θ(t), θ̇_meas = D[θ̇] + σ_θ̇ n_θ̇(t).

    **Noise.** n_θ, n_θ̇ are unit-variance Gaussian sequences drawn once from `seed` on the grid
    t_k = k·`dt` (k = 0 … ⌈`horizon`/dt⌉), independent per channel, and *linearly interpolated*
    in t (band-limited to about 1/(2 dt); held at the last value past the horizon). The noise
    is a deterministic, continuous function of t: the ODE stays deterministic and any
    adaptive solver can integrate it (resolve it with steps ≲ dt). Same seed → same noise.

    **Delay.** D is the diagonal Padé approximant of order n = `pade_order` of a pure delay
    τ = `delay`, e^{−sτ} ≈ Q_n(−sτ)/Q_n(sτ) (`pade_coefficients`), realized per channel x as
    ẇ = (Â w + B̂ x)/τ, D[x] = Ĉ w + D̂ x (`pade_realization`; n = 1 is (τ/2)ẇ = x − w,
    D[x] = 2w − x). Its phase lags e^{−jωτ}'s by less, by ε(ωτ) (`pade_phase_error`: 39° at
    ωτ = 2.5 for n = 1), so n is chosen where the loop has gain: given, or, with `omega_max`
    (the plant's highest modal frequency; the scenario file reader passes it), the smallest
    order with ε ≤ 1° on [0, ω_max] (`pade_order_for`). Without either (or with a traced τ) it
    is 1. It adds 2n controller states (only when `delay_states` is True, a static switch so
    that τ itself can be swept or differentiated). τ = 0 with the states on gives D[x] = x.

    **Fields:** `noise_theta` [rad], `noise_theta_dot` [rad/s] (standard deviations ≥ 0),
    `delay` τ [s] ≥ 0, `seed` (static int), `dt` (static, s > 0), `horizon` (static, s > 0),
    `delay_states` (static bool), `pade_order` (static int in [1, `PADE_ORDER_MAX`], None
    without delay states), `unit_noise` (n_k, 2) the drawn sequence (derived).
    """

    noise_theta: Float[Array, ""]
    noise_theta_dot: Float[Array, ""]
    delay: Float[Array, ""]
    unit_noise: Float[Array, "n_k 2"]
    seed: int = eqx.field(static=True)
    dt: float = eqx.field(static=True)
    horizon: float = eqx.field(static=True)
    delay_states: bool = eqx.field(static=True)
    pade_order: int | None = eqx.field(static=True, default=None)

    def __init__(
        self,
        *,
        noise_theta=default("controller.measurement.noise_theta"),
        noise_theta_dot=default("controller.measurement.noise_theta_dot"),
        delay=default("controller.measurement.delay"),
        seed: int = default("controller.measurement.seed"),
        dt: float = default("controller.measurement.dt"),
        horizon: float = default("options.T"),
        delay_states: bool | None = None,
        pade_order: int | None = default("controller.measurement.pade_order"),
        omega_max: float | None = None,
    ):
        self.noise_theta = as_float(noise_theta)
        self.noise_theta_dot = as_float(noise_theta_dot)
        self.delay = as_float(delay)
        # The static settings are checked here, before the noise is drawn from them.
        check_int("controller.measurement.seed", seed, low=0)
        for name, v in (("controller.measurement.dt", dt), ("controller.measurement.horizon", horizon)):
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise TypeError(f"{name} = {v!r} is invalid: must be a number")
            check_range(name, v, low=0.0)
        n_k = int(math.ceil(horizon / dt)) + 1
        if n_k > 2_000_001:
            raise ValueError(f"controller.measurement.dt = {dt:g} is invalid: horizon/dt = {n_k} samples > 2e6")
        self.seed, self.dt, self.horizon = int(seed), float(dt), float(horizon)
        if delay_states is None:
            # The static switch follows the concrete value; a traced delay needs it given.
            delay_states = (not is_tracer(delay)) and bool(np.any(np.asarray(delay, dtype=float) > 0))
        self.delay_states = bool(delay_states)
        if pade_order is not None:
            check_int("controller.measurement.pade_order", pade_order, low=1, high=PADE_ORDER_MAX)
        if omega_max is not None:
            check_range("controller.measurement.omega_max", omega_max, low=0.0)
        if not self.delay_states:
            pade_order = None
        elif pade_order is None:
            tau = None if is_tracer(delay) else float(np.max(np.asarray(delay, dtype=float)))
            pade_order = 1 if omega_max is None or tau is None else pade_order_for(tau, float(omega_max))
            if omega_max is not None and tau is not None:
                err = math.degrees(float(pade_phase_error(pade_order, tau * float(omega_max))))
                if err > PADE_PHASE_ERROR_DEG:
                    warn(f"controller.measurement: the delay τ = {tau:g} s up to the plant's highest mode "
                         f"{float(omega_max):.5g} rad/s (ωτ = {tau * float(omega_max):.3g}) needs a Padé order above "
                         f"{PADE_ORDER_MAX}: order {pade_order} is {err:.3g}° short there")
        self.pade_order = None if pade_order is None else int(pade_order)
        self.unit_noise = jnp.asarray(np.random.default_rng(self.seed).standard_normal((n_k, 2)))

    def __check_init__(self):
        check_fields(self, "controller.measurement")

    @property
    def n_state(self) -> int:
        return 2 * self.pade_order if self.delay_states else 0

    def noise(self, t):
        """(n_θ(t), n_θ̇(t)) scaled by the standard deviations: linear interpolation."""
        n_k = self.unit_noise.shape[0]
        s = jnp.clip(t / self.dt, 0.0, n_k - 1.0)
        k = jnp.clip(jnp.floor(s), 0, n_k - 2).astype(int)
        frac = s - k
        n = self.unit_noise[k] * (1.0 - frac) + self.unit_noise[k + 1] * frac
        return self.noise_theta * n[0], self.noise_theta_dot * n[1]

    def __call__(self, t, theta, theta_dot, w):
        """Measured (θ, θ̇) and the delay states' derivative (shape (n_state,): the θ
        channel's n states, then the θ̇ channel's)."""
        if self.delay_states:
            tau = self.delay
            A, B, C, D = (jnp.asarray(m) for m in pade_realization(self.pade_order))
            x = jnp.stack([theta, theta_dot])
            w2 = w.reshape(2, -1)  # (channel, state)
            has = tau > 0
            # ẇ = (Â w + B̂ x)/τ per channel (the realization in normalized time t/τ).
            w_dot = (w2 @ A.T + x[:, None] * B[None, :, 0]) / jnp.where(has, tau, 1.0)
            w_dot = jnp.where(has, w_dot.reshape(-1), jnp.zeros_like(w))
            out = jnp.where(has, w2 @ C[0] + D[0, 0] * x, x)
            theta, theta_dot = out[0], out[1]
        else:
            w_dot = jnp.zeros(0)
        n_th, n_thd = self.noise(t)
        return theta + n_th, theta_dot + n_thd, w_dot
