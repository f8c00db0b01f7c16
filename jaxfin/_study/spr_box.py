"""The SPR bound over the whole uncertainty box, not only over drawn samples: a drawn ensemble
can miss the box's worst corner, and the tuner's μ cap and the co-design's SPR constraint must
hold there too.

μ* = min_i 2ζ_iω_i (eq 28) over the box of the `[uncertain]` table (`box.uncertainty_box`:
a uniform's bounds, a truncnormal's truncation, ±3σ for unbounded distributions):

- **ζ, a monotone parameter, at its worst corner.** ω_i does not depend on ζ (the modal
  damping 2ζ_iω_i of eq 19 is added after the eigensolution), so μ* is proportional to a
  sampled ζ and smallest at the box's lowest ζ, exactly. The search below pins ζ there.
- **The other parameters** (α through p_a, J_f, E_b, ...), whose effect on ω_1 need not be
  monotone, by the worst-case search of `jaxfin worst-case` (`box.projected_ascent`:
  multi-start projected Adam descent in the box coordinates, every start and step evaluated
  with its exact gradient through the FE assembly and the eigensolution; no time integration).
  A search is not a proof: the result says `exact` only when every other dimension of the box is
  degenerate (no other uncertain parameter), where the corner is the answer.

`search_mu_star(scenario, spec)` is used by the tuner (its structure is fixed: one search sets
the cap of μ) and by the co-design (one search per multiplier update at
the current design, whose worst point enters the SPR constraint of the compiled step, and one at
the returned design for the certificate). Both share one compiled program per structure
(`_mu_star_value_and_grad`: the design enters as the scenario's array leaves).
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._distributions import UncertainSpec, apply_parameters
from .box import projected_ascent, uncertainty_box

# Parameters that μ* is monotone increasing in, set at their box's low end (module doc).
MONOTONE_LOW = ("zeta",)
STARTS, STEPS, LEARNING_RATE = 8, 30, 0.1  # the search's defaults (box coordinates)
METHOD = ("zeta at the box's lowest value (mu* is proportional to zeta), the other uncertain parameters by "
          "multi-start projected gradient descent of mu* over their box (jaxfin._study.spr_box)")


class BoxMuStar(NamedTuple):
    """The smallest μ* found over the box [1/s], the point {name: value (SI)} where it was
    found, whether that is exact (only monotone parameters vary), and the search's cost."""

    mu_star: float
    params: dict
    exact: bool
    n_evals: int

    def to_json(self) -> dict:
        return {"mu_star": self.mu_star, "params": self.params, "exact": self.exact, "n_evals": self.n_evals,
                "method": METHOD}


def spr_box(spec: UncertainSpec) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) of the box with the monotone parameters pinned at their low end."""
    lo, hi = uncertainty_box(spec)
    hi = np.where(np.isin(np.asarray(spec.names), MONOTONE_LOW), lo, hi)
    return lo, hi


def mu_star_at(scenario, names: tuple[str, ...], x):
    """μ* = min_i 2ζ_iω_i (eq 28) [1/s] of `scenario` with the parameters `names` at x (d,)."""
    return jnp.min(apply_parameters(scenario, {n: x[i] for i, n in enumerate(names)}).modal().damping)


@eqx.filter_jit
def _mu_star_value_and_grad(z, scenario, names: tuple[str, ...], lo, hi):
    """μ* and ∂μ*/∂z at K box points z (K, d), x = lo + z·(hi − lo)."""
    return jax.vmap(jax.value_and_grad(lambda zz: mu_star_at(scenario, names, lo + zz * (hi - lo))))(z)


def search_mu_star(scenario, spec: UncertainSpec, *, starts: int = STARTS, steps: int = STEPS, seed: int = 0,
                   extra_points: np.ndarray | None = None) -> BoxMuStar:
    """The smallest μ* over the box of `spec` for `scenario` (module doc). `extra_points`
    (m, d) [SI]: points of the box also tried as starts (e.g. the last search's answer)."""
    names = tuple(spec.names)
    lo, hi = spr_box(spec)
    free = hi > lo
    if not free.any():  # only monotone parameters: the corner is exact, no search
        v = float(mu_star_at(scenario, names, jnp.asarray(lo)))
        return BoxMuStar(v, {n: float(lo[i]) for i, n in enumerate(names)}, True, 1)
    z0 = np.asarray(jax.random.uniform(jax.random.key(seed), (starts, len(names)), dtype=jnp.float64))
    if extra_points is not None and len(extra_points):
        span = np.where(free, hi - lo, 1.0)
        z0 = np.concatenate([z0, np.clip((np.asarray(extra_points) - lo) / span, 0.0, 1.0)])
    lo_j, hi_j = jnp.asarray(lo), jnp.asarray(hi)
    vg = lambda z: _mu_star_value_and_grad(jnp.asarray(z), scenario, names, lo_j, hi_j)
    r = projected_ascent(vg, z0, steps=steps, learning_rate=LEARNING_RATE, maximize=False)
    x = lo + r["z"] * (hi - lo)
    return BoxMuStar(float(r["value"]), {n: float(x[i]) for i, n in enumerate(names)}, False, r["n_evals"])

