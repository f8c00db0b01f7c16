"""Every file jaxfin writes goes through here: one atomic writer and one writer per format.

- **Atomic**: a temporary file in the target's folder, fsync, rename, then an fsync of the
  folder, so a reader (or a resumed run after a kill) sees the old file or the new one.
- **Mode 0644** (less under a stricter umask), never mkstemp's 0600.
- **Strict JSON** (RFC 8259): a non-finite number is written as `null`. It means "not
  reached" for `settling_time` / `rise_time` (see `jaxfin.Metrics`: then `settled` is false),
  "no limit" for an infinite bound such as `controller.u_max`, "infinite" for a stability
  margin without a crossover (`modal.json`'s `loop.gain_margin`, `gain_margin_db`,
  `phase_margin_deg`; the crossover frequency is then null too), and "not a number" (a failed
  solve, an empty set of samples) elsewhere.
- **Deterministic** NPZ (sorted names, fixed zip timestamps, no pickles), CSV (floats as
  `repr`) and PNG (no software/date metadata): the same results give the same bytes.
- **Output directories** carry a job marker (`.jaxfin-job.json`: the command and its
  config) and are never overwritten by another job without `force` (`prepare_out_dir`).
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import tempfile
import warnings
import zipfile
from contextlib import contextmanager
from pathlib import Path
from typing import Any, BinaryIO, Iterator

import numpy as np

from .._version import __version__

JOB_MARKER = ".jaxfin-job.json"


# ------------------------------------------------------------------ values


def import_pandas():
    """pandas, the optional dependency of every `.to_pandas()`, with a one-line hint if missing."""
    try:
        import pandas
    except ImportError:
        raise ImportError('to_pandas() needs pandas, an optional dependency: pip install pandas (or pip install "jaxfin[pandas]")') from None
    return pandas


def to_jsonable(x: Any) -> Any:
    """Plain Python values for `json`: arrays → (nested) lists, numpy scalars → Python
    scalars, and every non-finite float → None (strict JSON; see the module doc)."""
    if isinstance(x, dict):
        return {k: to_jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [to_jsonable(v) for v in x]
    if hasattr(x, "shape") or isinstance(x, (np.floating, np.integer, np.bool_)):
        return to_jsonable(np.asarray(x).tolist())
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def json_float(v) -> float | None:
    """One number for JSON: a Python float, or None when it is not finite."""
    v = float(v)
    return v if math.isfinite(v) else None


# ------------------------------------------------------------------ bytes of each format


def json_bytes(obj: Any, *, sort_keys: bool = False) -> bytes:
    """Strict JSON (never NaN/Infinity), indented, with a final newline."""
    return (json.dumps(to_jsonable(obj), indent=2, sort_keys=sort_keys, allow_nan=False) + "\n").encode()


def npz_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    """A deterministic .npz (sorted names, fixed zip timestamps, no pickles); `np.load` reads it."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_STORED) as zf:
        for name in sorted(arrays):
            info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.create_system = 3
            info.external_attr = 0o644 << 16
            b = io.BytesIO()
            np.lib.format.write_array(b, np.ascontiguousarray(np.asarray(arrays[name])), allow_pickle=False)
            zf.writestr(info, b.getvalue())
    return buf.getvalue()


# MAT-file level 5 (MATLAB's "MAT-File Format", R2024a, ch. 1), the subset jaxfin writes:
# real double matrices and cell arrays of char row vectors, uncompressed, little-endian.
_MI_INT8, _MI_INT32, _MI_UINT16, _MI_UINT32, _MI_DOUBLE, _MI_MATRIX = 1, 5, 4, 6, 9, 14
_MX_CELL, _MX_CHAR, _MX_DOUBLE = 1, 4, 6


def _mat_element(mi_type: int, payload: bytes) -> bytes:
    """One data element: an 8-byte tag (type, byte count), the payload, zero padding to 8 bytes."""
    return np.array([mi_type, len(payload)], "<u4").tobytes() + payload + b"\0" * (-len(payload) % 8)


def _mat_matrix(name: str, value) -> bytes:
    """A miMATRIX element: a 2-D float array as mxDOUBLE, a str as a 1×n mxCHAR (UTF-16 code
    units), a list/tuple of str as an n×1 mxCELL of those."""
    if isinstance(value, str):
        cls, dims = _MX_CHAR, (1, len(value))
        data = _mat_element(_MI_UINT16, np.frombuffer(value.encode("utf-16-le"), "<u2").tobytes())
    elif isinstance(value, (list, tuple)):
        cls, dims = _MX_CELL, (len(value), 1)
        data = b"".join(_mat_matrix("", str(v)) for v in value)
    else:
        a = np.atleast_2d(np.asarray(value, dtype="<f8"))
        cls, dims = _MX_DOUBLE, a.shape
        data = _mat_element(_MI_DOUBLE, a.tobytes(order="F"))  # column-major
    body = (_mat_element(_MI_UINT32, np.array([cls, 0], "<u4").tobytes())
            + _mat_element(_MI_INT32, np.array(dims, "<i4").tobytes())
            + _mat_element(_MI_INT8, name.encode("ascii")) + data)
    return _mat_element(_MI_MATRIX, body)


def mat_bytes(variables: dict[str, Any]) -> bytes:
    """A MAT-file (level 5) of `variables`: 2-D float arrays, strings or sequences of strings
    (cell arrays), readable by MATLAB, Octave and `scipy.io.loadmat`; numpy only."""
    text = f"MATLAB 5.0 MAT-file, written by jaxfin {__version__}".encode("ascii").ljust(116, b" ")
    header = text + b"\0" * 8 + np.array([0x0100], "<u2").tobytes() + b"IM"
    return header + b"".join(_mat_matrix(k, v) for k, v in variables.items())


def _csv_cell(v) -> str:
    if isinstance(v, (np.bool_, bool)):
        return "True" if v else "False"
    if isinstance(v, (np.integer, int)):
        return str(int(v))
    if isinstance(v, (np.floating, float)):
        return repr(float(v))
    return str(v)


def csv_bytes(columns: dict[str, np.ndarray]) -> bytes:
    """A CSV table with a header row, one row per element of the (equal-length) columns;
    floats as `repr` (round-trip exact, `nan` for NaN), booleans as True/False."""
    names = list(columns)
    arrays = [columns[k] for k in names]
    n = len(arrays[0]) if arrays else 0
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(names)
    for i in range(n):
        w.writerow([_csv_cell(a[i]) for a in arrays])
    return buf.getvalue().encode()


def figure_bytes(fig) -> bytes:
    """A `matplotlib.figure.Figure` as PNG, without the software/date metadata. Matplotlib's
    warnings about degenerate data (the all-NaN panels of a failed run) are kept off the
    console: the command reports the failure itself."""
    buf = io.BytesIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        warnings.simplefilter("ignore", UserWarning)
        fig.savefig(buf, format="png", metadata={"Software": None})
    return buf.getvalue()


# ------------------------------------------------------------------ writing


def _file_mode() -> int:
    """0644 under the usual umask 022 (what `open` would give), never the 0600 of mkstemp."""
    umask = os.umask(0)
    os.umask(umask)
    return 0o666 & ~umask & 0o777 if umask & 0o022 else 0o644


@contextmanager
def atomic_file(path: str | os.PathLike) -> Iterator[BinaryIO]:
    """A binary file written in pieces through a temporary file, fsynced and renamed into
    place, then the folder fsynced (the rename itself is durable): readers see the old or the
    complete new file; on an exception the temporary is removed. Mode 0644 (`_file_mode`)."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.fchmod(fd, _file_mode())
        with os.fdopen(fd, "w+b") as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    try:
        dfd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)
    except OSError:
        pass


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write `data` to `path` atomically and durably (`atomic_file`)."""
    with atomic_file(path) as f:
        f.write(data)


def write_json(path: str | os.PathLike, obj: Any, *, sort_keys: bool = False) -> None:
    """Strict JSON (non-finite → null, see the module doc), atomically, mode 0644."""
    atomic_write_bytes(path, json_bytes(obj, sort_keys=sort_keys))


def write_npz(path: str | os.PathLike, arrays: dict[str, np.ndarray]) -> None:
    """A deterministic numpy .npz archive (`npz_bytes`), atomically, mode 0644."""
    atomic_write_bytes(path, npz_bytes(arrays))


def write_csv(path: str | os.PathLike, columns: dict[str, np.ndarray]) -> None:
    """A CSV table (`csv_bytes`), atomically, mode 0644."""
    atomic_write_bytes(path, csv_bytes(columns))


def write_figure(path: str | os.PathLike, fig) -> None:
    """A figure as PNG (`figure_bytes`), atomically, mode 0644."""
    atomic_write_bytes(path, figure_bytes(fig))


def write_run_files(out: str | os.PathLike, run, *, json_name: str, figure_name: str, plot) -> list[Path]:
    """The two files of a study's run (`jaxfin tune`, `jaxfin codesign`): `run.to_dict()` as
    `out/json_name` and `plot(run, out/figure_name)`; **returns** their paths."""
    out = Path(out)
    write_json(out / json_name, run.to_dict())
    plot(run, out / figure_name)
    return [out / json_name, out / figure_name]


# ------------------------------------------------------------------ output directories


def ensure_writable_dir(path: str | os.PathLike) -> Path:
    """Create `path` if needed and check that files can be written in it."""
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise NotADirectoryError(f"output directory {str(p)!r} cannot be written: it exists and is not a directory")
    try:
        p.mkdir(parents=True, exist_ok=True)
        probe = tempfile.NamedTemporaryFile(dir=p, prefix=".jaxfin-probe-", delete=True)
        probe.close()
    except OSError as e:
        raise PermissionError(f"output directory {str(p)!r} cannot be written: {e.strerror or e}") from None
    return p


def read_job_marker(path: str | os.PathLike) -> dict | None:
    """The job marker of an output directory (`{"command", "config", "jaxfin"}`), or None."""
    try:
        data = json.loads((Path(path) / JOB_MARKER).read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def write_job_marker(path: str | os.PathLike, command: str, config: str | None) -> None:
    """Mark `path` as the output directory of `jaxfin <command> --config <config>`."""
    write_json(Path(path) / JOB_MARKER, {"command": command, "config": config, "jaxfin": __version__})


def _job_text(job: dict) -> str:
    cfg = job.get("config")
    return f"jaxfin {job.get('command')}" + (f" --config {cfg}" if cfg else " (no --config)")


def prepare_out_dir(path: str | os.PathLike, *, command: str, config: str | os.PathLike | None = None, force: bool = False) -> Path:
    """Make (or reuse) the output directory of one job and mark it.

    A job is a command and its config file (`config=None`: its defaults). The directory is
    used if it does not exist, is empty, or holds the marker of the same job (a rerun
    replaces its own files); any other non-empty directory is refused with a
    `FileExistsError` naming what it holds, unless `force` (which overwrites only the files
    this command writes). Then the marker `.jaxfin-job.json` is written.
    """
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise NotADirectoryError(f"output directory {str(p)!r} cannot be written: it exists and is not a directory")
    job = {"command": command, "config": str(Path(config).resolve()) if config is not None else None}
    if p.is_dir() and any(p.iterdir()) and not force:
        old = read_job_marker(p)
        same = old is not None and old.get("command") == job["command"] and old.get("config") == job["config"]
        if not same:
            held = f"the outputs of `{_job_text(old)}`" if old else "files that jaxfin did not make for this job"
            raise FileExistsError(
                f"output directory {str(p)!r} is not empty: it holds {held}; "
                "choose another --out or pass --force to overwrite"
            )
    p = ensure_writable_dir(p)
    write_job_marker(p, job["command"], job["config"])
    return p
