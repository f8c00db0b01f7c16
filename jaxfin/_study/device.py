"""Device batching: rows padded to whole microbatches, one compiled single-device program
dispatched per device, the outputs gathered (every batched study runs through `DeviceBatches`)."""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

import equinox as eqx
import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from .. import _distributed as _dist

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

