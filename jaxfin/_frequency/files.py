"""State-space files: `.npz` and `.mat` (atomic writes)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from .._io import atomic_write_bytes, mat_bytes, npz_bytes
from .._state_space import StateSpace

def state_space_arrays(sys: StateSpace) -> dict[str, np.ndarray]:
    """A, B, C, D and the names and units as NumPy arrays (strings as unicode arrays)."""
    out = {k: np.asarray(getattr(sys, k), dtype=float) for k in ("A", "B", "C", "D")}
    for k in ("states", "inputs", "outputs", "input_units", "output_units"):
        out[k] = np.asarray(getattr(sys, k), dtype=str)
    if sys.mu is not None:  # y = θ̇ + μθ depends on it [1/s]
        out["mu"] = np.asarray(sys.mu, dtype=float).reshape(1, 1)
    return out


def write_state_space(path: str | os.PathLike, sys: StateSpace) -> None:
    """Write `sys` as `.npz` (`np.load`) or `.mat` (MATLAB / `scipy.io.loadmat`: A, B, C, D,
    `mu` [1/s] (1×1) when the system records it, and the names as cell arrays of strings; written with numpy, `jaxfin._io.mat_bytes`), chosen
    by the suffix; atomically.

    **Raises:** `ValueError` for another suffix.
    """
    path = Path(path)
    arrays = state_space_arrays(sys)
    if path.suffix == ".npz":
        atomic_write_bytes(path, npz_bytes(arrays))
        return
    if path.suffix != ".mat":
        raise ValueError(f"state-space file {str(path)!r}: the suffix must be .npz or .mat, got {path.suffix!r}")
    mat = {k: (v if v.dtype.kind == "f" else [str(x) for x in v]) for k, v in arrays.items()}
    atomic_write_bytes(path, mat_bytes(mat))
