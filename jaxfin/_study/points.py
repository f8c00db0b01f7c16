"""Explicit points: a per-point function over a list of parameter points the study chose.

The sensitivity and worst-case studies evaluate points they chose themselves (Saltelli
matrices, ascent iterates, a Monte Carlo over a box), not the sweep's seeded draws. This
runs such a list through the device batching of the study layer (`device.DeviceBatches`): padded
to a multiple of `batch_size × n_devices` (the padding repeats the last point and is cut off
again), `vmap`ped over a microbatch per device, the same compiled program dispatched to every
device. Each device runs its own solver loop.

**The per-point function** `fn(scenario, params) -> dict[str, Array]` acts on one point
(`params`: {name: scalar}) and returns a flat dict of arrays. It is a static argument of the
compiled program, so pass the same object (or an equal `eqx.Module` with static fields) to
reuse the compilation.

**Resume.** With `store=DIR`, every finished chunk of `chunk_size` points is written to
`DIR/chunks/chunk_<k>.bin` atomically (the sweep's chunk format: SHA-256 of the payload in
the header, the run's key inside). A rerun with the same key and points reuses every intact
chunk and recomputes the missing or corrupt ones, so a killed run resumes where it stopped.
The key must identify everything the results depend on (the scenario, the point function);
`run_points` adds the points themselves.
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Callable

import equinox as eqx
import jax
import numpy as np

from .._progress import Progress, compile_notice
from .._validate import check_int
from .chunks import chunk_path, read_chunk, write_chunk
from .device import DeviceBatches, pad_with_last

PointFn = Callable[..., dict]


@eqx.filter_jit
def _run_plain(fn, scenario, points):
    return jax.vmap(lambda p: fn(scenario, p))(points)


class _Runner:
    """Every device runs the same single-device program on its slice (`DeviceBatches`, as
    the sweep: results do not depend on the device count)."""

    def __init__(self, fn, scenario, batch_size: int, devices):
        self.fn = fn
        self.batches = DeviceBatches(self._call, scenario, batch_size, devices)

    def _call(self, scenario, points):
        return _run_plain(self.fn, scenario, points)

    def run(self, points: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        return self.batches.run(points, pad_with_last)


def _points_key(key: str, points: dict[str, np.ndarray], batch_size: int) -> str:
    h = hashlib.sha256(f"{key}|batch_size={batch_size}".encode())
    for name in sorted(points):
        a = np.ascontiguousarray(points[name], dtype=np.float64)
        h.update(f"{name}{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def run_points(
    fn: PointFn,
    scenario,
    points: dict[str, np.ndarray],
    *,
    batch_size: int = 8,
    devices=None,
    store: str | Path | None = None,
    key: str = "",
    chunk_size: int = 256,
    progress: bool | None = None,
    label: str = "runs",
) -> dict[str, np.ndarray]:
    """Evaluate `fn(scenario, point)` at every point, batched and sharded over `devices`.

    **Arguments:** `points` {name: (n,) float64}; `batch_size` points vmapped per device;
    `devices` (default `jax.devices()`); `store` a directory for resumable chunks (None: in
    memory); `key` a string identifying the scenario and `fn` (see the module docs);
    `chunk_size` points per chunk; `progress` a bar on stderr (default: on a terminal).

    **Returns:** {output name: (n, ...) numpy array}, in the order of the points.
    """
    check_int("batch_size", batch_size, low=1)
    check_int("chunk_size", chunk_size, low=1)
    points = {k: np.asarray(v, dtype=np.float64).reshape(-1) for k, v in points.items()}
    sizes = {v.shape[0] for v in points.values()}
    if len(sizes) != 1 or 0 in sizes:
        raise ValueError(f"points must be non-empty arrays of one length, got lengths {sorted(sizes)}")
    n = sizes.pop()
    devices = list(jax.devices() if devices is None else devices)
    runner = _Runner(fn, scenario, batch_size, devices)
    run_key = _points_key(key, points, batch_size)
    chunks = []
    with Progress(n, label=label, unit="runs", enabled=progress) as bar:
        for k, start in enumerate(range(0, n, chunk_size)):
            index = np.arange(start, min(start + chunk_size, n), dtype=np.int64)
            path = chunk_path(Path(store), k) if store is not None else None
            arrays = read_chunk(path, run_key, index) if path is not None else None
            if arrays is not None:
                bar.skip(index.size)
            else:
                with compile_notice(f"the {label or 'ensemble'} runs"):  # the first batch compiles
                    arrays = {"index": index, **runner.run({p: v[index] for p, v in points.items()})}
                if path is not None and jax.process_index() == 0:
                    path.parent.mkdir(parents=True, exist_ok=True)
                    write_chunk(path, arrays, run_key)
                bar.update(index.size)
            chunks.append(arrays)
    return {k: np.concatenate([c[k] for c in chunks]) for k in chunks[0] if k != "index"}
