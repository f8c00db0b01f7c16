"""The per-sample computation and the per-device dispatch.

`evaluate_params` is the per-sample unit of every ensemble (the sweep, the sensitivity and
worst-case studies). `DeviceBatches` is the one "pad, dispatch per device, gather" helper:
the sweep's `_Engine` runs sample indices through it, `jaxfin._ensemble.run_points`
explicit parameter points.
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from .. import _distributed as _dist
from .._distributions import UncertainSpec, _draw_one, apply_parameters, nominal_parameters, parameters_valid
from .._metrics import NOT_REACHED_NAN, SCALAR_METRICS
from .._modal import spr_certificate
from .._online import forward_mode, no_derivatives, simulate_metrics
from .._scenario import Scenario
from .status import DIVERGED, INVALID, NONFINITE, OK, SOLVER_FAILED, SPR_VIOLATED, UNSTABLE

# Samples per device call (the microbatch Q): they run on min(Q, RosenbrockSolver.n_lanes)
# lanes of the batch-first loop. CPU: 256 = the default chunk, on 256 lanes (benchmarks/README.md,
# "Microbatch and lanes": 5.8 ms per sample against 8.2 for the previous engine at 64, single
# thread side by side; 64 lanes refilling from a queue of 256 measured 11.0).
DEFAULT_BATCH_SIZE = 256
# The default microbatch per device by platform (`jax.Device.platform`). CPU: the measured
# optimum (benchmarks/README.md, "Microbatch size"). GPU/TPU: enough lanes to fill the device
# (an H100 runs ~2·10⁵ threads; one lane is one solver loop); not measured here (no GPU).
BATCH_SIZE_BY_PLATFORM = {"cpu": DEFAULT_BATCH_SIZE, "gpu": 2048, "cuda": 2048, "rocm": 2048, "tpu": 2048}


# ---------------------------------------------------------------------------------------
# The batched computation.


def evaluate_params(scenario: Scenario, params: dict, n_traj: int, *, derivatives: bool = True) -> dict:
    """Everything kept of one parameter point (the per-sample unit of every ensemble).

    `params` maps uncertain-parameter names (`_distributions.PARAMETERS`) to scalars; the
    point is checked (`parameters_valid`), mapped into `scenario`, certified (SPR) and, when
    runnable, integrated; otherwise the nominal scenario is integrated in its place and the
    metrics are NaN. Jittable and vmappable; used by `sweep` and by the sensitivity and
    worst-case studies. **Returns** a dict: `params`, `metrics` {name: scalar},
    `mu_star`, `spr_margin`, `spr_ok`, `status` (int8, `STATUS`), `num_steps`, and the
    coarse `theta`, `u` on `n_traj` points.
    """
    names = tuple(params)
    nominal = nominal_parameters(scenario, names)
    valid = parameters_valid(params)
    plant = apply_parameters(scenario, params).modal()
    cert = spr_certificate(plant, apply_parameters(scenario, params).controller.mu)
    runnable = valid & cert.stable
    # Integrate the nominal plant in place of an invalid/unstable one: a diverging lane would
    # otherwise hold its whole microbatch until max_steps. The nominal plant does not depend
    # on the sample (one eigensolve per batch); the drawn one is reused (one per sample).
    safe = {n: jnp.where(runnable, params[n], nominal[n]) for n in names}
    nominal_plant = apply_parameters(scenario, nominal).modal()
    plant = jax.tree.map(lambda a, b: jnp.where(runnable, a, b), plant, nominal_plant)
    # The sweep's samples are never differentiated: `no_derivatives` hands the vmapped batch whole
    # to the batch-first lane loop; the studies that differentiate keep the forward-mode loop.
    mode = forward_mode if derivatives else no_derivatives
    run = simulate_metrics(mode(apply_parameters(scenario, safe)), n_traj, plant=plant)
    metrics = {k: jnp.asarray(getattr(run.metrics, k), dtype=jnp.float64) for k in SCALAR_METRICS}
    theta_c, u_c = run.theta, run.u
    # NaN settling/rise times mean "never reached" (`Metrics`), not a numerical failure.
    finite = jnp.all(jnp.stack([jnp.isfinite(v) for k, v in metrics.items() if k not in NOT_REACHED_NAN]))
    finite &= jnp.all(jnp.isfinite(theta_c)) & jnp.all(jnp.isfinite(u_c))
    status = jnp.where(
        ~valid,
        INVALID,
        jnp.where(
            ~cert.stable,
            UNSTABLE,
            jnp.where(
                run.diverged,
                DIVERGED,
                jnp.where(~run.ok, SOLVER_FAILED, jnp.where(~finite, NONFINITE, jnp.where(cert.ok, OK, SPR_VIOLATED))),
            ),
        ),
    ).astype(jnp.int8)
    good = status <= SPR_VIOLATED
    nan = jnp.asarray(jnp.nan, dtype=jnp.float64)
    return {
        "params": params,
        "metrics": {k: jnp.where(good, v, nan) for k, v in metrics.items()},
        "mu_star": cert.mu_star,
        "spr_margin": cert.margin,
        "spr_ok": cert.ok,
        "status": status,
        "num_steps": jnp.asarray(run.num_steps, dtype=jnp.int64),
        "theta": jnp.where(good, theta_c, nan),
        "u": jnp.where(good, u_c, nan),
    }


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


# ---------------------------------------------------------------------------------------
# Pad, dispatch per device, gather.


class _Stacked(NamedTuple):
    """Per-device microbatch outputs of all processes as one tree with a leading device axis."""

    tree: Any


def _to_host(tree):
    """The whole microbatch output on every process (an all-gather across processes)."""
    return _dist.gather(tree)


def pad_with(value) -> Callable:
    """A `DeviceBatches.run` padding: `n` more rows of the constant `value`."""
    return lambda rows, n: jax.tree.map(lambda v: np.concatenate([v, np.full(n, value, dtype=v.dtype)]), rows)


def pad_with_last(rows, n: int):
    """A `DeviceBatches.run` padding: the last row repeated `n` more times."""
    return jax.tree.map(lambda v: np.concatenate([v, np.repeat(v[-1:], n, axis=0)]), rows)


class DeviceBatches:
    """Runs rows through one compiled per-device program: pad, dispatch per device, gather.

    The rows (a pytree of numpy arrays with one leading axis) are padded to a multiple of
    `batch_size × len(devices)`, and every device runs `call(operands_on_that_device, slice)`
    on its own slice of `batch_size` rows: the *same* single-device program (one `jit`
    dispatch per device, all dispatched before any result is fetched, so the devices run
    concurrently). No SPMD program is built: XLA:CPU's code generation for a partitioned
    program can differ in the last bit (FMA contraction), and the results must not depend on
    the device count. `operands` (a pytree: the scenario, …) is placed once per device.
    Across processes, each process computes the slices of its own devices and the outputs are
    all-gathered, so every process gets the whole result.
    """

    def __init__(self, call: Callable, operands, batch_size: int, devices):
        self.call, self.operands = call, operands
        self.batch_size, self.devices = batch_size, list(devices)
        self.width = batch_size * len(self.devices)
        self._placed: dict = {}
        self._sharding = None

    def _on(self, d):
        if d not in self._placed:
            dyn, static = eqx.partition(self.operands, eqx.is_array)
            self._placed[d] = eqx.combine(jax.device_put(dyn, d), static)
        return self._placed[d]

    def _dispatch(self, part) -> list:
        outs, local = [], []
        b = self.batch_size
        for j, d in enumerate(self.devices):
            if d.process_index != jax.process_index():
                continue  # another process computes that slice
            local.append(d)
            sl = jax.tree.map(lambda v: jax.device_put(v[j * b : (j + 1) * b], d), part)
            outs.append(self.call(self._on(d), sl))
        if len(local) < len(self.devices):  # multi-process: one global (device, lane) array
            if self._sharding is None:
                # Only to gather the per-device outputs of several processes (`_dist.stack_over_mesh`).
                self._sharding = NamedSharding(Mesh(np.asarray(self.devices), ("s",)), P("s"))
            return [_Stacked(_dist.stack_over_mesh(outs, local, self._sharding))]
        return outs

    def run(self, rows, pad: Callable):
        """The outputs for every row (numpy, leading axis the rows); `pad(rows, n)` appends
        `n` filler rows (`pad_with(value)`, `pad_with_last`), whose outputs are cut off."""
        n = jax.tree.leaves(rows)[0].shape[0]
        n_pad = -(-n // self.width) * self.width
        padded = pad(rows, n_pad - n)
        outs = []
        for s in range(0, n_pad, self.width):  # dispatch all, then fetch (async dispatch)
            outs.extend(self._dispatch(jax.tree.map(lambda v: v[s : s + self.width], padded)))
        outs = [
            jax.tree.map(lambda x: x.reshape(-1, *x.shape[2:]), _to_host(o.tree)) if isinstance(o, _Stacked) else _to_host(o)
            for o in outs
        ]
        return jax.tree.map(lambda *xs: np.concatenate(xs)[:n], *outs)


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
