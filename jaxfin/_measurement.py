"""What the controller measures: noise and delay on θ and θ̇ (beyond the paper)."""

from __future__ import annotations

import math

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._params import check_fields, default
from ._validate import as_float, check_int, check_range, is_tracer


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
        noise_theta=default("controller.measurement.noise_theta"),
        noise_theta_dot=default("controller.measurement.noise_theta_dot"),
        delay=default("controller.measurement.delay"),
        seed: int = default("controller.measurement.seed"),
        dt: float = default("controller.measurement.dt"),
        horizon: float = default("options.T"),
        delay_states: bool | None = None,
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
        self.unit_noise = jnp.asarray(np.random.default_rng(self.seed).standard_normal((n_k, 2)))

    def __check_init__(self):
        check_fields(self, "controller.measurement")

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


