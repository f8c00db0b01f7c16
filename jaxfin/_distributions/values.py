"""The uncertain parameters' values in a `Scenario` (`jaxfin._distributions`): read them
(`parameter_value`, `nominal_parameters`), check them against their declared ranges
(`parameters_valid`) and substitute them (`apply_parameters`). The parameters, their units,
ranges, field paths and random-stream indices are declared once, in `_params.UNCERTAIN`."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from .._params import UNCERTAIN, get, valid
from .._validate import did_you_mean

# The uncertain parameters in their declared order (that of `_params.UNCERTAIN`).
PARAMETER_NAMES: tuple[str, ...] = tuple(UNCERTAIN)


def parameter_value(scenario, name: str):
    """The value of the uncertain parameter `name` in `scenario` (at its declared field path;
    a per-mode ζ is the whole array)."""
    return get(scenario, UNCERTAIN[name].path)


def nominal_parameters(scenario, names) -> dict[str, Float[Array, ""]]:
    """The scenario's own values of `names` (a per-mode ζ gives its first mode's value)."""
    return {n: jnp.asarray(parameter_value(scenario, n), dtype=jnp.float64).reshape(-1)[0] for n in names}


def parameters_valid(params: dict[str, Array]) -> Bool[Array, "..."]:
    """True where every sampled value is finite and inside its parameter's declared range
    (`_params.valid`; traceable)."""
    return valid(params)


def apply_parameters(scenario, params: dict[str, Array]):
    """Return `scenario` with the parameter values in `params` substituted at their declared
    field paths (unbatched: scalar values; `vmap` it for a batch). Works under `jit`/`vmap`
    (uses `eqx.tree_at`, so no validation runs: check samples with `parameters_valid`).

    A sampled `zeta` replaces every mode's ζ. A sampled `alpha_deg` recomputes `p_a` and
    `m_a0` from `scenario.aero_poly` unless they are in `params` too.
    """
    for n in params:
        if n not in UNCERTAIN:
            raise ValueError(f"unknown parameter {n!r}{did_you_mean(n, UNCERTAIN)}; valid: {', '.join(PARAMETER_NAMES)}")
    f64 = lambda v: jnp.asarray(v, dtype=jnp.float64)
    values = {UNCERTAIN[n].path: f64(v) for n, v in params.items()}
    if "alpha_deg" in params:  # the aerodynamic point follows α, unless p_a / m_a0 are drawn too
        point = scenario.aero_poly(values["alpha_deg"])
        values.setdefault("aero.p_a", f64(point.p_a))
        values.setdefault("aero.m_a0", f64(point.m_a0))
    paths = list(values)
    where = lambda s: [get(s, path) for path in paths]
    return eqx.tree_at(where, scenario, [values[path] for path in paths])
