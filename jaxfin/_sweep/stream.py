"""A finished sweep directory as the result: lazy columns, streamed statistics and final files.

The chunks on disk are the sweep's result (`store`). Nothing here holds all N rows of the
trajectories at once; the scalar columns are read **one column at a time** across the
chunks (8 bytes × N each: 8 MB at N = 10⁶), so every statistic is the exact in-memory one:

- **Summary** (`summary.json`): the same `result._summary` as the in-memory `SweepResult`,
  fed columns one at a time (`SweepView.metrics` and friends are lazy mappings).
- **Envelope** (the θ/u percentile bands of `envelope.png`): exact percentiles per time
  point, computed for a block of time points at a time: one pass over the chunks gathers
  the finished rows of `block` time points of θ and u (at most `ENVELOPE_BLOCK_BYTES`), so
  N = 10⁶ with 101 points takes 13 passes; np.percentile is columnwise, so the blocks give
  the values of one (N, n_traj) call bit for bit.
- **Histograms**: the three metric columns the figure bins.
- **Tables**: `samples.csv` and/or `samples.parquet` (one row group per chunk) and
  `trajectories.npz` are written chunk by chunk, each through one atomic temporary file.

`SweepView` is what `sweep(..., out=DIR)` and `jaxfin.load(DIR)` return: opening it reads
the manifest only (no trajectory, no chunk); `.to_pandas(columns=[...])` reads only the
asked columns (from `samples.parquet` or `samples.csv`, else the chunks).
"""

from __future__ import annotations

import collections
import io
import json
import os
import zipfile
from collections.abc import Mapping
from functools import cached_property
from pathlib import Path
from typing import Iterator

import numpy as np

from .._io import csv_bytes, import_pandas as _pandas
from .._io.files import atomic_file
from .._metrics import SCALAR_METRICS
from .._params import UNCERTAIN
from .result import (ENVELOPE_PERCENTILES, FLAG_COLUMNS, RunStats, SweepRows, _envelope_quantiles, _summary, flag_cells,
                     table_columns, table_frame)
from .._study.status import INVALID
from .._study.chunks import chunk_indices, chunk_path, read_chunk

# The memory of one envelope pass (θ and u of the finished rows, a block of time points).
ENVELOPE_BLOCK_BYTES = 128 * 2**20
# The lazy columns kept in memory at once (least recently used dropped first).
COLUMN_CACHE_BYTES = 64 * 2**20
# Table formats: "auto" is CSV up to `CSV_MAX_SAMPLES` samples, Parquet above.
TABLE_FORMATS = ("auto", "csv", "parquet", "both")
CSV_MAX_SAMPLES = 100_000


def table_files(table: str, n_samples: int) -> tuple[str, ...]:
    """The per-sample table files of a sweep of `n_samples` written with `table`."""
    if table not in TABLE_FORMATS:
        raise ValueError(f"table = {table!r} is invalid: must be one of {', '.join(TABLE_FORMATS)}")
    if table == "auto":
        table = "csv" if n_samples <= CSV_MAX_SAMPLES else "parquet"
    return {"csv": ("samples.csv",), "parquet": ("samples.parquet",), "both": ("samples.csv", "samples.parquet")}[table]


def import_pyarrow():
    """pyarrow (the optional extra `jaxfin[parquet]`), with a one-line hint if missing."""
    try:
        import pyarrow
        import pyarrow.parquet  # noqa: F401
    except ImportError:
        raise ImportError(
            'samples.parquet needs pyarrow, an optional dependency: pip install "jaxfin[parquet]" '
            "(or write the table as CSV: table=\"csv\", --table csv)"
        ) from None
    return pyarrow


# ---------------------------------------------------------------------------------------
# Reading the chunks.


class ChunkStore:
    """The chunk files of a sweep directory (`manifest`: its manifest.json)."""

    def __init__(self, path: Path, manifest: dict):
        self.path = Path(path)
        self.config_hash = manifest["config_hash"]
        self.n_samples, self.chunk_size = int(manifest["n_samples"]), int(manifest["chunk_size"])
        self.n_chunks = int(manifest["n_chunks"])

    def missing(self) -> list[int]:
        """The chunks whose files are absent (a stat each; nothing is read)."""
        return [k for k in range(self.n_chunks) if not chunk_path(self.path, k).is_file()]

    def read(self, k: int) -> dict[str, np.ndarray]:
        """Chunk k, verified (checksum, config, indices); its first row is the nominal for k = 0."""
        arrays = read_chunk(chunk_path(self.path, k), self.config_hash, chunk_indices(k, self.chunk_size, self.n_samples))
        if arrays is None:
            raise ValueError(f"{str(chunk_path(self.path, k))!r} is missing or corrupt: finish the sweep with "
                             f"`jaxfin sweep --resume --out {self.path}`")
        return arrays

    def members(self, k: int, names) -> dict[str, np.ndarray]:
        """Only the members `names` of chunk k (the others are not read), nominal row dropped.

        The chunk's checksum covers the whole file, so this partial read trusts the file:
        the sweep verified it when it wrote or resumed it, and `read` verifies."""
        with open(chunk_path(self.path, k), "rb") as f:
            f.readline()  # the magic and checksum line; zipfile finds the archive after it
            with np.load(f, allow_pickle=False) as z:
                out = {n: z[n] for n in names}
        return {n: v[1:] for n, v in out.items()} if k == 0 else out

    def column(self, name: str) -> np.ndarray:
        """One stored column over all samples, in index order."""
        return np.concatenate([self.members(k, [name])[name] for k in range(self.n_chunks)])

    def iter_members(self, names) -> Iterator[dict[str, np.ndarray]]:
        for k in range(self.n_chunks):
            yield self.members(k, names)


class _LazyColumns(Mapping):
    """{name: (N,) column} read on access through `get(key)` (kept in the view's cache)."""

    def __init__(self, view: "SweepView", keys: dict[str, str]):
        self._view, self._keys = view, keys

    def __getitem__(self, name):
        return self._view._column(self._keys[name])

    def __iter__(self):
        return iter(self._keys)

    def __len__(self):
        return len(self._keys)


class SweepView(SweepRows):
    """A finished (or, for its chunks, running) sweep directory, read lazily.

    The same attributes as `SweepResult` (`index`, `params`, `metrics`, `mu_star`,
    `spr_margin`, `spr_ok`, `status`, `num_steps`, `t`, `theta`, `u`, `nominal`,
    `config_hash`, `seed`, `run_stats`, `finished`, `status_names`, `table()`,
    `summary()`, `to_pandas()`), but each is read when asked: a column reads 8 bytes per
    sample (the last few are cached, `COLUMN_CACHE_BYTES`); `theta` / `u` read every
    chunk and hold (N, n_traj) floats, so for a large sweep use `iter_chunks()` or
    `envelope()`. Opening the view reads manifest.json only.
    """

    def __init__(self, path: str | os.PathLike, *, run_stats: RunStats | None = None, manifest: dict | None = None):
        self.path = Path(path)
        self.manifest = manifest if manifest is not None else json.loads((self.path / "manifest.json").read_text())
        self.store = ChunkStore(self.path, self.manifest)
        self.run_stats = run_stats
        self.config_hash = self.manifest["config_hash"]
        self.seed = int(self.manifest["seed"])
        self.n_samples = int(self.manifest["n_samples"])
        config = self.manifest["config"]
        # The parameters in stream order (the chunk archives sort their member names).
        self.names = tuple(sorted(config["uncertain"], key=lambda n: UNCERTAIN[n].uncertain))
        self.t = np.linspace(0.0, float(config["scenario"]["simulation"]["T"]), int(self.manifest["n_traj"]))
        self._cache: collections.OrderedDict[str, np.ndarray] = collections.OrderedDict()
        self.params = _LazyColumns(self, {n: f"p:{n}" for n in self.names})
        self.metrics = _LazyColumns(self, {k: f"m:{k}" for k in SCALAR_METRICS})

    def __repr__(self) -> str:
        return f"SweepView({str(self.path)!r}, n_samples={self.n_samples})"

    # -- columns ------------------------------------------------------------------------

    def _column(self, key: str) -> np.ndarray:
        if key in self._cache:
            self._cache.move_to_end(key)
            return self._cache[key]
        if key == "index":
            v = np.arange(self.n_samples, dtype=np.int64)
        else:
            v = self.store.column(key)
            if key in ("mu_star", "spr_margin"):  # no meaningful certificate for an invalid draw
                v = np.where(self.status == INVALID, np.nan, v)
            elif key == "status":
                v = v.astype(np.int8)
            elif key == "spr_ok":
                v = v.astype(bool)
        self._cache[key] = v
        while sum(a.nbytes for a in self._cache.values()) > COLUMN_CACHE_BYTES and len(self._cache) > 1:
            self._cache.popitem(last=False)
        return v

    index = property(lambda self: self._column("index"))
    status = property(lambda self: self._column("status"))
    spr_ok = property(lambda self: self._column("spr_ok"))
    mu_star = property(lambda self: self._column("mu_star"))
    spr_margin = property(lambda self: self._column("spr_margin"))
    num_steps = property(lambda self: self._column("num_steps"))

    @cached_property
    def nominal(self) -> dict:
        row = {k: v[0] for k, v in self.store.read(0).items()}
        return {
            "params": {n: row[f"p:{n}"] for n in self.names},
            "metrics": {k: row[f"m:{k}"] for k in SCALAR_METRICS},
            **{k: row[k] for k in ("mu_star", "spr_margin", "spr_ok", "status", "theta", "u")},
        }

    # -- trajectories -------------------------------------------------------------------

    def iter_chunks(self) -> Iterator[dict[str, np.ndarray]]:
        """Every chunk's arrays in order, verified (chunk 0 without its nominal row)."""
        for k in range(self.store.n_chunks):
            arrays = self.store.read(k)
            yield {n: v[1:] for n, v in arrays.items()} if k == 0 else arrays

    @property
    def theta(self) -> np.ndarray:
        """(N, n_traj) [rad]: every chunk read (N × n_traj × 8 bytes)."""
        return np.concatenate([c["theta"] for c in self.iter_chunks()])

    @property
    def u(self) -> np.ndarray:
        """(N, n_traj) [V]: every chunk read (N × n_traj × 8 bytes)."""
        return np.concatenate([c["u"] for c in self.iter_chunks()])

    def envelope(self, block_bytes: int = ENVELOPE_BLOCK_BYTES) -> dict[str, np.ndarray]:
        """The exact `ENVELOPE_PERCENTILES` of θ [rad] and u [V] over the finished samples,
        per time point: {"theta": (7, n_traj), "u": (7, n_traj)}, in passes of a block of
        time points (`block_bytes` of θ and u per pass)."""
        sel = self.finished
        n_fin, n_t = int(sel.sum()), self.t.shape[0]
        block = max(1, min(n_t, block_bytes // max(1, 2 * 8 * n_fin)))
        out = {"theta": np.empty((len(ENVELOPE_PERCENTILES), n_t)), "u": np.empty((len(ENVELOPE_PERCENTILES), n_t))}
        rows = np.split(sel, np.cumsum([c.size for c in self._chunk_row_counts()])[:-1])
        for j0 in range(0, n_t, block):
            j1 = min(n_t, j0 + block)
            # Filled in place, and partitioned in place by the percentile: one block in memory.
            blk = {name: np.empty((n_fin, j1 - j0)) for name in out}
            r0 = 0
            for mask, c in zip(rows, self.store.iter_members(("theta", "u"))):
                m = int(mask.sum())
                for name in out:
                    blk[name][r0 : r0 + m] = c[name][mask, j0:j1]
                r0 += m
            for name in out:
                out[name][:, j0:j1] = _envelope_quantiles(blk.pop(name), overwrite=True)
        return out

    def _chunk_row_counts(self):
        for k in range(self.store.n_chunks):
            idx = chunk_indices(k, self.store.chunk_size, self.n_samples)
            yield idx[idx >= 0]

    # -- tables -------------------------------------------------------------------------

    def summary(self) -> dict:
        """summary.json (computed from the chunks, a column at a time, if not written yet)."""
        p = self.path / "summary.json"
        if p.exists():
            return json.loads(p.read_text())
        return _summary(self)

    def to_pandas(self, columns: list[str] | None = None):
        """The samples table as a `pandas.DataFrame`, only `columns` if given (read from
        samples.parquet or samples.csv when present, else from the chunks)."""
        pd = _pandas()
        if (self.path / "samples.parquet").exists():
            df = pd.read_parquet(self.path / "samples.parquet", columns=columns)
        elif (self.path / "samples.csv").exists():
            df = pd.read_csv(self.path / "samples.csv", usecols=columns)
        else:
            return table_frame(table_columns(self, columns))
        for c in FLAG_COLUMNS:
            if c in df.columns:
                df[c] = df[c].astype("boolean")
        return df


# ---------------------------------------------------------------------------------------
# Writing the final files chunk by chunk.


def _chunk_tables(view: SweepView) -> Iterator[dict[str, np.ndarray]]:
    """The samples table of each chunk in turn (all scalar members, no trajectories)."""
    keys = ["index", *[f"p:{n}" for n in view.names], *[f"m:{k}" for k in SCALAR_METRICS],
            "num_steps", "mu_star", "spr_margin", "spr_ok", "status"]
    for c in view.store.iter_members(keys):
        yield table_columns(_ChunkRows(c, view.names))


class _ChunkRows(SweepRows):
    """One chunk's members with the attribute names of a `SweepResult` (for `table_columns`)."""

    def __init__(self, c: dict, names):
        self.status = c["status"].astype(np.int8)
        self.index, self.num_steps, self.spr_ok = c["index"], c["num_steps"], c["spr_ok"].astype(bool)
        self.mu_star = np.where(self.status == INVALID, np.nan, c["mu_star"])
        self.spr_margin = np.where(self.status == INVALID, np.nan, c["spr_margin"])
        self.params = {n: c[f"p:{n}"] for n in names}
        self.metrics = {k: c[f"m:{k}"] for k in SCALAR_METRICS}


def write_csv(view: SweepView, path: Path) -> None:
    """samples.csv, a chunk at a time (the same bytes as `csv_bytes` of the whole table)."""
    with atomic_file(path) as f:
        for k, cols in enumerate(_chunk_tables(view)):
            data = csv_bytes({n: (flag_cells(v) if n in FLAG_COLUMNS else v) for n, v in cols.items()})
            f.write(data if k == 0 else data.partition(b"\n")[2])


def _arrow_table(pa, cols: dict[str, np.ndarray]):
    arrays = {}
    for n, v in cols.items():
        if n in FLAG_COLUMNS:  # True / False / null (a sample without metrics)
            v = np.asarray(v, dtype=np.float64)
            arrays[n] = pa.array(v == 1.0, mask=np.isnan(v), type=pa.bool_())
        elif n == "status":
            arrays[n] = pa.array(v.astype(str), type=pa.string())
        else:
            arrays[n] = pa.array(v)
    return pa.table(arrays)


def write_parquet(view: SweepView, path: Path) -> None:
    """samples.parquet, one row group per chunk (pyarrow, the optional extra `[parquet]`)."""
    pa = import_pyarrow()
    pq = pa.parquet
    writer = None
    with atomic_file(path) as f:
        try:
            for cols in _chunk_tables(view):
                t = _arrow_table(pa, cols)
                if writer is None:
                    writer = pq.ParquetWriter(f, t.schema, compression="zstd")
                writer.write_table(t, row_group_size=max(t.num_rows, 1))
        finally:
            if writer is not None:
                writer.close()


def write_trajectories(view: SweepView, path: Path) -> None:
    """trajectories.npz (index, t, θ, u, status, nominal θ/u), θ and u a chunk at a time;
    the same archive layout as `_io.npz_bytes`, so `np.load` reads it."""
    n, n_t = view.n_samples, view.t.shape[0]
    small = {"index": view.index, "nominal_theta": np.asarray(view.nominal["theta"]),
             "nominal_u": np.asarray(view.nominal["u"]), "status": view.status, "t": view.t}
    with atomic_file(path) as f, zipfile.ZipFile(f, "w", compression=zipfile.ZIP_STORED) as zf:
        for name in ("index", "nominal_theta", "nominal_u", "status", "t", "theta", "u"):
            info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.create_system, info.external_attr = 3, 0o644 << 16
            if name in small:
                b = io.BytesIO()
                np.lib.format.write_array(b, np.ascontiguousarray(small[name]), allow_pickle=False)
                zf.writestr(info, b.getvalue())
                continue
            header = io.BytesIO()
            np.lib.format.write_array_header_1_0(header, {"descr": "<f8", "fortran_order": False, "shape": (n, n_t)})
            size = len(header.getvalue()) + 8 * n * n_t
            with zf.open(info, "w", force_zip64=size >= zipfile.ZIP64_LIMIT) as w:
                w.write(header.getvalue())
                for c in view.store.iter_members((name,)):
                    w.write(np.ascontiguousarray(c[name], dtype="<f8").tobytes())
