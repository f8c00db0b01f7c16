"""The chunk format of resumable studies (a checksummed npz per chunk, tagged with the hash of
the configuration it belongs to) and that configuration hash."""

from __future__ import annotations

import hashlib
import io
import json
from pathlib import Path

import equinox as eqx
import jax
import numpy as np

from .._distributions import UncertainSpec
from .._io import atomic_write_bytes, npz_bytes, scenario_to_dict, to_jsonable
from .._metrics import SCALAR_METRICS
from .._scenario import Scenario
from .._version import __version__

FORMAT = "jaxfin-sweep/1"
_MAGIC = b"JAXFIN-CHUNK 1 "

# ---------------------------------------------------------------------------------------
# Chunks.


def chunk_path(out: Path, k: int) -> Path:
    return out / "chunks" / f"chunk_{k:06d}.bin"


def chunk_indices(k: int, chunk_size: int, n_samples: int) -> np.ndarray:
    """The indices chunk k holds (chunk 0 also the nominal scenario, index −1)."""
    idx = np.arange(k * chunk_size, min((k + 1) * chunk_size, n_samples), dtype=np.int64)
    return np.concatenate([[-1], idx]) if k == 0 else idx


def write_chunk(path: Path, arrays: dict[str, np.ndarray], config_hash: str) -> None:
    payload = npz_bytes({**arrays, "config_hash": np.asarray(config_hash)})
    atomic_write_bytes(path, _MAGIC + hashlib.sha256(payload).hexdigest().encode() + b"\n" + payload)


def read_chunk(path: Path, config_hash: str, expected_index: np.ndarray) -> dict[str, np.ndarray] | None:
    """The chunk's arrays if the file is complete, uncorrupted and belongs to this config."""
    try:
        data = path.read_bytes()
    except OSError:
        return None
    head, sep, payload = data.partition(b"\n")
    if not sep or not head.startswith(_MAGIC) or hashlib.sha256(payload).hexdigest().encode() != head[len(_MAGIC) :]:
        return None
    try:
        with np.load(io.BytesIO(payload), allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except Exception:  # a valid checksum over a broken archive: treat as corrupt
        return None
    stored = np.asarray(arrays.pop("config_hash", np.asarray(""))).reshape(-1)
    if stored.size != 1 or str(stored[0]) != config_hash:
        return None
    if not np.array_equal(arrays.get("index"), expected_index):
        return None
    return arrays


# ---------------------------------------------------------------------------------------
# Configuration.


def config_hash(scenario: Scenario, spec: UncertainSpec, *, seed, n_samples, batch_size, n_traj) -> tuple[str, dict]:
    h = hashlib.sha256()
    for leaf in jax.tree.leaves(eqx.filter(scenario, eqx.is_array)):
        a = np.asarray(leaf)
        h.update(f"{a.dtype.str}{a.shape}".encode())
        h.update(np.ascontiguousarray(a).tobytes())
    try:
        scen = to_jsonable(scenario_to_dict(scenario))
    except Exception:  # the dict form is informative only; the leaves above are hashed
        scen = None
    solver = scenario.options.solver
    config = {
        "format": FORMAT,
        "jaxfin": __version__,
        "scenario": scen,
        "scenario_leaves_sha256": h.hexdigest(),
        "solver": type(solver).__name__ + ":" + type(getattr(solver, "solver", solver)).__name__,
        "uncertain": spec.describe(),
        "seed": seed,
        "n_samples": n_samples,
        "batch_size": batch_size,
        "n_traj": n_traj,
        "metrics": list(SCALAR_METRICS),
    }
    text = json.dumps(config, sort_keys=True, allow_nan=True)
    return hashlib.sha256(text.encode()).hexdigest(), config

