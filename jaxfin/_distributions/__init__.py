"""Uncertain parameters: distributions, deterministic sampling, and mapping into a `Scenario`.

A sweep file is a scenario TOML plus an `[uncertain]` table with one entry per uncertain
parameter. Each entry is an inline table with a `dist` key and the distribution's
parameters, given **absolutely** (in the parameter's own unit) or **relative to the
nominal** value x₀ that the scenario's other tables give:

| `dist` | keys (absolute)            | keys (relative)                  | notes |
|---|---|---|---|
| `"uniform"`     | `low`, `high`                  | `rel_low`, `rel_high`            | both bounds required, low < high |
| `"normal"`      | `mean` (optional), `std`       | `rel_mean`, `rel_std`            | mean defaults to x₀ |
| `"lognormal"`   | `median` (optional), `sigma`   | `rel_median`                     | X = median·exp(σ·Z); median defaults to x₀; σ is the std of ln X (≈ the relative std for small σ) |
| `"truncnormal"` | `mean`, `std`, `low`, `high`   | `rel_mean`, `rel_std`, `rel_low`, `rel_high` | a normal restricted to [low, high]; a missing bound is ±∞; mean defaults to x₀ |

**Correlated normals.** An `[uncertain.correlation]` table makes some `normal` entries jointly
normal: `names` (two or more of the table's `normal` parameters) and `matrix`, their
correlation matrix (symmetric, unit diagonal, positive definite). Sample i draws the
standard normals z of those parameters from their own streams (below) and uses
x = mean + std·(C z), C the Cholesky factor of the matrix, so the marginals are the
entries' normals and corr(x_j, x_k) = matrix[j][k]. `jaxfin calibrate` writes one into
`posterior.toml`. The sweep, tuning and co-design ensembles accept it (they draw through
`sample_parameters`); the sensitivity and worst-case studies, which assume independent
inputs, refuse it with a one-line error.

```toml
[uncertain]
E_b = { dist = "normal", mean = 7.1e10, std = 1.2e9 }
d31 = { dist = "normal", mean = 1.75e-10, std = 4e-12 }

[uncertain.correlation]
names = ["E_b", "d31"]
matrix = [[1.0, -0.8], [-0.8, 1.0]]
```

Relative keys are fractions of |x₀|: a location `rel_low = r` means x₀ + r·|x₀| (so
`rel_low = -0.2, rel_high = 0.2` is x₀ ± 20 %, also for a negative x₀ such as α = −10°),
and `rel_std = s` means std = s·|x₀|. A key and its `rel_` twin are exclusive. Examples:

```toml
[uncertain]
zeta = { dist = "uniform", low = 0.003, high = 0.008 }
p_a  = { dist = "normal", rel_std = 0.2 }
E_b  = { dist = "truncnormal", rel_std = 0.05, rel_low = -0.15, rel_high = 0.15 }
J_f  = { dist = "lognormal", sigma = 0.1 }
```

**Parameters** (`PARAMETER_NAMES`; units and ranges in `_params.UNCERTAIN`): `zeta` (all
modes get the sampled value), `p_a`, `m_a0`, `alpha_deg`, `E_b`, `E_p`, `rho_b`, `rho_p`,
`h_b`, `h_p`, `b`, `L`, `d31`, `J_f` (beam/aero tables) and `mu` (controller). Sampling `alpha_deg` recomputes `p_a` and
`m_a0` from the scenario's `aero_poly` at the sampled α, unless those are sampled too.
Samples outside a parameter's valid range (e.g. a normal E_b < 0) are not clipped: the
sweep marks them `invalid_sample`. Bounded distributions must lie inside the valid range
(checked when the table is read); unbounded ones warn if more than 1e-6 of their mass is
outside it.

**Determinism.** Sample i, parameter p is drawn from
`fold_in(fold_in(key, i), UNCERTAIN[p].uncertain)` (the parameter's stream index in the
registry, `_params.py`): a sample depends only on the seed, its index and its own
distribution, never on the chunk size, the device count, the batch composition or which
other parameters are uncertain. (A new parameter takes a new stream index; reusing or
renumbering one would change every sweep.)

The public pieces, for the sweep and for the tuning's training ensembles, one room each:

- `distribution.py`, the types: `Distribution` (one resolved distribution), `UncertainSpec`
  (the validated table), `DISTRIBUTIONS`;
- `parse.py`, the parser of the table: `parse_uncertain(table, scenario) -> UncertainSpec`,
  `parse_distribution` (one entry), `parse_correlation`;
- `sampling.py`: `sample_parameters(spec, key, indices) -> dict[str, Array]`, `draw_sample`
  (one index);
- `values.py`, the parameters in a scenario: `apply_parameters(scenario, params) -> Scenario`,
  `nominal_parameters(scenario, names) -> dict[str, Array]`,
  `parameters_valid(params) -> Bool[Array, "..."]`, `parameter_value`, `PARAMETER_NAMES`.
"""

from .distribution import DISTRIBUTIONS as DISTRIBUTIONS, Distribution as Distribution, UncertainSpec as UncertainSpec
from .parse import (
    parse_correlation as parse_correlation,
    parse_distribution as parse_distribution,
    parse_uncertain as parse_uncertain,
)
from .sampling import draw_sample as draw_sample, sample_parameters as sample_parameters
from .values import (
    PARAMETER_NAMES as PARAMETER_NAMES,
    apply_parameters as apply_parameters,
    nominal_parameters as nominal_parameters,
    parameter_value as parameter_value,
    parameters_valid as parameters_valid,
)
