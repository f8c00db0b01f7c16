"""Bench data: the CSV file of one calibration experiment (a header row naming t and any of
theta / theta_deg, theta_dot, u, or the experiment's `columns` map), read and checked into the
measured time series, each refusal one line naming the file, the column and the value."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .._closed_loop import THETA_DIVERGED
from .._validate import did_you_mean

# The measured signals (the CSV columns besides t) and their units; `theta_deg` is θ in degrees.
SIGNALS = ("theta", "theta_dot", "u")
SIGNAL_UNITS = {"theta": "rad", "theta_dot": "rad/s", "u": "V"}
COLUMNS = ("t", "theta", "theta_deg", "theta_dot", "u")

# A header name "name [unit]" is the column `name` when the unit is the column's (t [s], theta [rad],
# theta [deg] = theta_deg, theta_dot [rad/s], u [V]); another unit is refused, naming the one read.
_UNIT_NAMES = {("t", "s"): "t", ("time", "s"): "t", ("theta", "rad"): "theta", ("theta", "deg"): "theta_deg",
               ("theta_dot", "rad/s"): "theta_dot", ("theta_dot", "deg/s"): None, ("u", "v"): "u"}
COLUMN_UNITS = {"t": "s", "theta": "rad", "theta_deg": "deg", "theta_dot": "rad/s", "u": "V"}
_SEPARATORS = ((";", "semicolon"), ("\t", "tab"), (",", "comma"))


@dataclass(frozen=True)
class DataFormat:
    """How to read one experiment's CSV (the experiment's keys besides `data`).

    **Fields:** `columns` {column: header name in the file} (the names the file uses for t,
    theta, theta_deg, theta_dot, u; unmapped columns keep their own names); `skip_nan` (drop
    the rows with an empty or NaN cell in a column read, with a note, instead of refusing
    them); `t0` (the time subtracted from the file's clock: None, a number [s], or "first":
    the first row's time)."""

    columns: dict = field(default_factory=dict)
    skip_nan: bool = False
    t0: object = None


def _sniff(line: str) -> tuple[str | None, str]:
    """The separator of a header line: `;`, tab, `,` (in this order: a `;` file may hold decimal
    commas), else runs of whitespace (None)."""
    for sep, name in _SEPARATORS:
        if sep in line:
            return sep, name
    return None, "whitespace"


def _split(line: str, sep: str | None) -> list[str]:
    return [c.strip() for c in (line.split(sep) if sep is not None else line.split())]


def _number(cell: str, sep: str | None) -> float:
    """A cell as a float; a decimal comma is read where the separator is not a comma."""
    c = cell.strip()
    if c == "":
        return math.nan
    try:
        return float(c)
    except ValueError:
        if sep != "," and c.count(",") == 1:
            return float(c.replace(",", "."))
        raise


def _header_column(h: str, path_name: str, where: str) -> str | None:
    """The column a header name stands for (`t [s]` → t), or None (an extra column)."""
    if h in COLUMNS:
        return h
    if h == "time":
        return "t"
    if h.endswith("]") and "[" in h:
        name, unit = h[:-1].split("[", 1)
        name, unit = name.strip(), unit.strip()
        key = (name, unit.lower() if name == "u" else unit)
        if key in _UNIT_NAMES and _UNIT_NAMES[key] is not None:
            return _UNIT_NAMES[key]
        if name in COLUMNS or name == "time":
            col = "t" if name == "time" else name
            raise ValueError(f"{where}: {path_name} column {h!r}: {col} is read in {COLUMN_UNITS[col]}, not {unit}: convert "
                             "it (or for theta name it theta [deg] / theta_deg)")
    return None


def read_data(path: Path, where: str, T: float, fmt: DataFormat | None = None) -> tuple[np.ndarray, dict, list[str]]:
    """A measurement CSV: a header row naming t [s] and any of theta [rad] / theta_deg [deg],
    theta_dot [rad/s], u [V] (or the names `fmt.columns` maps them to; `t [s]`-style names with
    the column's unit are recognized), separated by `;`, tab, `,` or whitespace (sniffed from
    the header). Other columns are ignored, with a note. **Returns** (t, {signal: values in SI
    units}, notes). **Raises** one-line `ValueError`s naming the file, row and column: a
    missing file, header or column, a non-number, an empty or NaN cell (unless
    `fmt.skip_nan`), t not strictly increasing (unsorted or repeated), t < 0 (after the offset
    `fmt.t0`), θ in degrees under `theta`, data ending before the horizon T or beyond it."""
    fmt = fmt or DataFormat()
    if not path.exists():
        raise FileNotFoundError(f"{where}: data file {str(path)!r} does not exist (paths are relative to the config's folder)")
    with open(path, newline="") as f:
        lines = [ln.rstrip("\r\n") for ln in f]
    rows = [(i + 1, ln) for i, ln in enumerate(lines) if ln.strip() and not ln.lstrip().startswith("#")]
    if not rows:
        raise ValueError(f"{where}: data file {str(path)!r} is empty: needs a header row t, theta, ... and data rows")
    sep, sep_name = _sniff(rows[0][1])
    header = _split(rows[0][1], sep)
    numeric = 0
    for h in header:
        try:
            _number(h, sep)
            numeric += 1
        except ValueError:
            pass
    if numeric == len(header):
        raise ValueError(f"{where}: data file {str(path)!r} has no header row: its first row ({', '.join(header[:4])}"
                         f"{', ...' if len(header) > 4 else ''}) is numbers; add a header naming the columns, e.g. t,theta,u "
                         "(t [s], theta [rad] or theta_deg, theta_dot [rad/s], u [V])")
    if len(set(header)) != len(header):
        raise ValueError(f"{where}: data file {str(path)!r} repeats a column in its header ({', '.join(header)})")
    # Column → index in the file: the map first, then the header's own names.
    index: dict[str, int] = {}
    for col, name in fmt.columns.items():
        if name not in header:
            raise ValueError(f"{where}.columns.{col} = {name!r}: {path.name} has no column {name!r}"
                             f"{did_you_mean(name, header)}; its columns: {', '.join(header)}")
        index[col] = header.index(name)
    mapped = set(index.values())
    for j, h in enumerate(header):
        if j in mapped:
            continue
        col = _header_column(h, path.name, where)
        if col is None:
            continue
        if col in index:
            raise ValueError(f"{where}: {path.name} has two columns for {col}: {header[index[col]]!r} and {h!r}")
        index[col] = j
    extra = [h for j, h in enumerate(header) if j not in index.values()]
    notes = []
    if "t" not in index:
        raise ValueError(f"{where}: data file {str(path)!r} has no time column (t [s]; its columns: {', '.join(header)}): "
                         f"name it t or map it, e.g. columns = {{ t = \"{header[0]}\" }}")
    signals = [c for c in ("theta", "theta_deg", "theta_dot", "u") if c in index]
    if not signals:
        raise ValueError(f"{where}: data file {str(path)!r} has no measured column (its columns: {', '.join(header)}): give "
                         "any of theta [rad], theta_deg, theta_dot [rad/s], u [V] besides t, or map the file's names with "
                         "columns = { theta = \"...\", u = \"...\" }")
    if "theta" in index and "theta_deg" in index:
        raise ValueError(f"{where}: data file {str(path)!r} has both theta and theta_deg: give one")
    if extra:
        notes.append(f"{where}: {path.name}: ignored the column{'s' * (len(extra) > 1)} {', '.join(extra)} (reading "
                     f"{', '.join(f'{c} = {header[index[c]]}' if header[index[c]] != c else c for c in ['t'] + signals)})")
    used = ["t"] + signals
    vals, dropped = [], []
    for lineno, ln in rows[1:]:
        r = _split(ln, sep)
        if len(r) != len(header):
            raise ValueError(f"{where}: {path.name} line {lineno} has {len(r)} fields, the header {len(header)} "
                             f"(separator: {sep_name})")
        row = []
        for c in used:
            cell = r[index[c]]
            try:
                v = _number(cell, sep)
            except ValueError:
                raise ValueError(f"{where}: {path.name} line {lineno}, column {header[index[c]]} = {cell!r} is not a "
                                 "number") from None
            if not math.isfinite(v):
                if fmt.skip_nan and not math.isinf(v):
                    row = None
                    break
                raise ValueError(f"{where}: {path.name} line {lineno}, column {header[index[c]]} = {cell!r} is not finite"
                                 + ("" if math.isinf(v) else " (set skip_nan = true in the experiment to drop such rows)"))
            row.append(v)
        if row is None:
            dropped.append(lineno)
        else:
            vals.append(row)
    if dropped:
        notes.append(f"{where}: {path.name}: skipped {len(dropped)} row{'s' * (len(dropped) > 1)} with an empty or NaN cell "
                     f"(line{'s' * (len(dropped) > 1)} {', '.join(map(str, dropped[:5]))}{', ...' if len(dropped) > 5 else ''})")
    if len(vals) < 2:
        raise ValueError(f"{where}: data file {str(path)!r} has {len(vals)} data rows: needs at least 2")
    vals = np.asarray(vals, dtype=np.float64)
    cols = {c: vals[:, j] for j, c in enumerate(used)}
    t = cols.pop("t")
    if fmt.t0 is not None:
        offset = float(t[0]) if fmt.t0 == "first" else float(fmt.t0)
        t = t - offset
        if offset:
            notes.append(f"{where}: {path.name}: t shifted by {-offset:g} s (t0 = {fmt.t0 if fmt.t0 == 'first' else f'{offset:g}'})")
    hint = '' if fmt.t0 is not None else ' (a logger clock that does not start at 0? set t0 = "first" in the experiment)'
    if t[0] < 0:
        raise ValueError(f"{where}: {path.name}: the first time t = {t[0]:g} s is negative: the run starts at t = 0")
    dt = np.diff(t)
    if np.any(dt <= 0):
        i = int(np.argmax(dt <= 0))
        what = "repeated" if dt[i] == 0 else "not increasing (unsorted)"
        raise ValueError(f"{where}: {path.name} data row {i + 2}: t = {t[i + 1]:.10g} s after {t[i]:.10g} s is {what}: "
                         "t must be strictly increasing")
    tol = 1e-9 * T
    if t[-1] < T - tol:
        raise ValueError(f"{where}: {path.name} ends at t = {t[-1]:g} s, before the horizon T = {T:g} s: the data are "
                         "shorter than the run (shorten [simulation] T or supply the rest)")
    if t[-1] > T + tol:
        if t[0] > T:
            raise ValueError(f"{where}: {path.name} runs from t = {t[0]:g} s to {t[-1]:g} s, all beyond the horizon T = "
                             f"{T:g} s{hint}")
        raise ValueError(f"{where}: {path.name} goes to t = {t[-1]:g} s, beyond the horizon T = {T:g} s: set [simulation] "
                         f"T = {t[-1]:g} (or cut the data at T){hint if t[0] > 0.1 * (t[-1] - t[0]) else ''}")
    if "theta" in cols and np.max(np.abs(cols["theta"])) > THETA_DIVERGED:
        big = float(np.max(np.abs(cols["theta"])))
        raise ValueError(f"{where}: {path.name} column {header[index['theta']]} reaches |theta| = {big:g}, which as radians "
                         f"is {math.degrees(big):.0f} deg: the column holds degrees? name it theta_deg (theta is in rad)")
    data = {}
    if "theta_deg" in cols:
        data["theta"] = np.radians(cols.pop("theta_deg"))
    data.update({k: cols[k] for k in SIGNALS if k in cols})
    return np.minimum(t, T), data, notes


def data_format(e: dict, where: str) -> DataFormat:
    """An experiment's `columns`, `skip_nan` and `t0` (module doc of `DataFormat`)."""
    cols = e.get("columns", {})
    if not isinstance(cols, dict):
        raise TypeError(f"{where}.columns = {cols!r}: must be a table {{ t = \"time [s]\", theta = \"angle\", ... }}")
    for k, v in cols.items():
        if k not in COLUMNS:
            raise ValueError(f"unknown column {k!r} in {where}.columns{did_you_mean(k, COLUMNS)}; valid: "
                             f"{', '.join(f'{c} [{COLUMN_UNITS[c]}]' for c in COLUMNS)}")
        if not isinstance(v, str) or not v.strip():
            raise TypeError(f"{where}.columns.{k} = {v!r}: must be the column's name in the file (a string)")
    if len(set(cols.values())) != len(cols):
        raise ValueError(f"{where}.columns maps two columns to one name: {cols}")
    skip = e.get("skip_nan", False)
    if not isinstance(skip, bool):
        raise TypeError(f"{where}.skip_nan = {skip!r}: must be true or false")
    t0 = e.get("t0")
    if t0 is not None and t0 != "first" and (isinstance(t0, bool) or not isinstance(t0, (int, float))
                                             or not math.isfinite(t0)):
        raise ValueError(f"{where}.t0 = {t0!r}: must be \"first\" (the first row's time) or a number [s] subtracted "
                         "from the file's clock")
    if ("columns" in e or "skip_nan" in e or "t0" in e) and "data" not in e:
        raise ValueError(f"{where}: columns, skip_nan and t0 describe a data file, and the experiment has no data")
    return DataFormat(columns={k: v.strip() for k, v in cols.items()}, skip_nan=skip, t0=t0)
