"""Stacked scenarios: an ensemble as one `Scenario` whose leaves carry a leading sample axis
(stacking, indexing, the sweep's sample stream drawn into it, the valid samples of a range)
and the disjoint index ranges of the training, validation and calibration sets.

(Not `points.run_points`, which runs a list of explicit parameter points through one scenario.)"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._distributions import apply_parameters, parameters_valid, sample_parameters
from .._scenario import Scenario


# The plant uncertainty a controller is tuned (or a fin co-designed) over when the config has no
# [uncertain] table: damping, angle of attack and fin inertia (the sweep's syntax; the sweep's own
# default, `jaxfin._sweep.DEFAULT_SWEEP_UNCERTAIN`, is a different, structural table).
DEFAULT_TUNING_UNCERTAIN = {
    "zeta": {"dist": "uniform", "rel_low": -0.2, "rel_high": 0.2},
    "alpha_deg": {"dist": "uniform", "low": -10.0, "high": 10.0},
    "J_f": {"dist": "uniform", "rel_low": -0.1, "rel_high": 0.1},
}
# Disjoint index ranges of the sweep's sample stream (jax.random.key(seed), sample i):
# training starts at 0 (the sweep's own first samples), validation and the μ_max
# calibration draw far away, so the held-out set never overlaps a training set.
VAL_OFFSET = 1 << 30
CALIB_OFFSET = 1 << 29


def stack_scenarios(scenarios) -> Scenario:
    """Stack scenarios with identical static structure into one batched `Scenario` (every
    array leaf gets a leading sample axis). **Raises:** `ValueError` if the static parts
    (n_elements, reference, solver, options) differ."""
    scenarios = list(scenarios)
    dyn, static = zip(*(eqx.partition(s, eqx.is_array) for s in scenarios))
    for s in static[1:]:
        if jax.tree.structure(s) != jax.tree.structure(static[0]) or s != static[0]:
            raise ValueError("cannot stack scenarios whose static fields (n_elements, reference, options) differ")
    return eqx.combine(jax.tree.map(lambda *xs: jnp.stack(xs), *dyn), static[0])


def batch_size(batch: Scenario) -> int:
    return int(jnp.shape(batch.alpha_deg)[0])


def index_batch(batch: Scenario, idx) -> Scenario:
    dyn, static = eqx.partition(batch, eqx.is_array)
    return eqx.combine(jax.tree.map(lambda x: x[idx], dyn), static)


def sample_ensemble(base: Scenario, spec, seed: int, indices) -> tuple[Scenario, np.ndarray]:
    """The samples `indices` of the sweep's ensemble (`jaxfin._distributions`: sample i
    depends only on the seed and i), as one batched `Scenario`, keeping only valid draws.

    **Returns:** `(batch, kept_indices)`.
    """
    idx = jnp.asarray(np.asarray(indices, dtype=np.int64))
    draws = sample_parameters(spec, jax.random.key(seed), idx)
    valid = np.asarray(parameters_valid(draws))
    keep = np.flatnonzero(valid)
    draws = {k: jnp.asarray(np.asarray(v)[keep]) for k, v in draws.items()}
    batch = eqx.filter_vmap(lambda p: apply_parameters(base, p))(draws)
    return batch, np.asarray(indices)[keep]


def valid_samples(base: Scenario, spec, seed: int, start: int, n: int) -> Scenario:
    """`n` valid samples of the sweep's stream from index `start` on, as one batched
    `Scenario` (invalid draws, e.g. a normal E_b < 0, are skipped deterministically): the
    training and validation sets of the tuner and of the co-design."""
    got, kept, k = [], 0, start
    while kept < n:
        want = 2 * (n - kept) + 4
        b, idx = sample_ensemble(base, spec, seed, range(k, k + want))
        got.append(b)
        kept += idx.size
        k += want
        if k - start > 100 * n + 100:
            raise ValueError("the [uncertain] distributions give almost no valid samples")
    dyn = [eqx.partition(b, eqx.is_array) for b in got]
    cat = jax.tree.map(lambda *xs: jnp.concatenate(xs)[:n], *[d for d, _ in dyn])
    return eqx.combine(cat, dyn[0][1])
