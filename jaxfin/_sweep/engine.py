"""The per-sample computation and the per-device dispatch.

`evaluate_params` is the per-sample unit of every ensemble (the sweep, the sensitivity and
worst-case studies). `DeviceBatches` is the one "pad, dispatch per device, gather" helper:
the sweep's `_Engine` runs sample indices through it, `jaxfin._study.points.run_points`
explicit parameter points.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._distributions import UncertainSpec, _draw_one, nominal_parameters
from .._scenario import Scenario
from .._study.device import DeviceBatches, pad_with
from .._study.evaluate import evaluate_params

# Samples per device call (the microbatch Q): they run on min(Q, RosenbrockSolver.n_lanes)
# lanes of the batch-first loop. CPU: 256 = the default chunk, on 256 lanes (benchmarks/README.md,
# "Microbatch and lanes": 5.8 ms per sample against 8.2 for the previous engine at 64, single
# thread side by side; 64 lanes refilling from a queue of 256 measured 11.0).
DEFAULT_BATCH_SIZE = 256
# The default microbatch per device by platform (`jax.Device.platform`). CPU: the measured
# optimum (benchmarks/README.md, "Microbatch size"). GPU/TPU: enough lanes to fill the device
# (an H100 runs ~2·10⁵ threads; one lane is one solver loop); not measured here (no GPU).
BATCH_SIZE_BY_PLATFORM = {"cpu": DEFAULT_BATCH_SIZE, "gpu": 2048, "cuda": 2048, "rocm": 2048, "tpu": 2048}


def _one_sample(scenario: Scenario, spec: UncertainSpec, key, n_traj: int, index) -> dict:
    """Sample `index` of the sweep (`index < 0`: the nominal scenario), evaluated."""
    nominal = nominal_parameters(scenario, spec.names)
    drawn = _draw_one(spec, key, jnp.maximum(index, 0))
    is_nominal = index < 0
    params = {n: jnp.where(is_nominal, nominal[n], drawn[n]) for n in spec.names}
    return evaluate_params(scenario, params, n_traj, derivatives=False)


@eqx.filter_jit
def _run_on_one_device(scenario, spec, seed, indices, n_traj):
    """One microbatch of `batch_size` samples on one device: jit(vmap(_one_sample))."""
    key = jax.random.key(seed)
    return jax.vmap(lambda i: _one_sample(scenario, spec, key, n_traj, i))(indices)



class _Engine:
    """Runs lists of sample indices (−1: the nominal) through the compiled microbatch,
    padding with the nominal (`DeviceBatches`)."""

    def __init__(self, scenario, spec, seed, n_traj, batch_size, devices):
        self.spec, self.n_traj = spec, n_traj
        operands = (scenario, jnp.asarray(seed, dtype=jnp.int64))
        self.batches = DeviceBatches(self._call, operands, batch_size, devices)

    def _call(self, operands, indices):
        scenario, seed = operands
        return _run_on_one_device(scenario, self.spec, seed, indices, self.n_traj)

    def run(self, indices: np.ndarray) -> dict:
        return _flatten(self.batches.run(np.asarray(indices, dtype=np.int64), pad_with(-1)))


def _flatten(out: dict) -> dict[str, np.ndarray]:
    flat = {f"p:{k}": v for k, v in out["params"].items()}
    flat.update({f"m:{k}": v for k, v in out["metrics"].items()})
    flat.update({k: out[k] for k in ("mu_star", "spr_margin", "spr_ok", "status", "num_steps", "theta", "u")})
    return flat
