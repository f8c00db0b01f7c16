"""The `[calibrate]` table of a calibration file: the parameters to estimate, the experiments
(measured time series and scalar targets, each with its scenario overrides), the noise model
and the optimizer's settings. Everything is validated here, before anything is traced; each
error is one line naming the key, its value and what is valid."""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .._closed_loop import THETA_DIVERGED
from .._study.param_box import BoxedParameter, parse_param_box
from .._distributions import parse_distribution
from .._io import read_toml, scenario_from_dict
from .._io.scenario_file import SCHEMA
from .._metrics import METRIC_UNITS, SCALAR_METRICS
from .._params import BY_TOML, CALIBRATABLE, UNCERTAIN
from .._validate import check_table, did_you_mean

# The measured signals (the CSV columns besides t) and their units; `theta_deg` is θ in degrees.
SIGNALS = ("theta", "theta_dot", "u")
SIGNAL_UNITS = {"theta": "rad", "theta_dot": "rad/s", "u": "V"}
COLUMNS = ("t", "theta", "theta_deg", "theta_dot", "u")
TARGETS = tuple(k for k in SCALAR_METRICS if k != "settled")  # scalar metrics a target may name
# Keys of an experiment that are not scenario overrides.
_EXPERIMENT_KEYS = ("name", "data", "targets", "columns", "skip_nan", "t0")
# Structural keys an experiment may not override: every experiment shares one compiled program.
_SHARED = ("simulation", "beam.n_elements", "controller.reference", "controller.modification", "controller.projection",
           "controller.anti_windup", "controller.amp_tau")
# The default threshold on the singular values of the weighted, relatively scaled Jacobian
# (docs/calibration.md): a direction with s < 1 changes the cost by less than one unit (one
# standard deviation of the data) for a relative change of 100 % of its parameter combination.
IDENTIFIABILITY = 1.0
MAX_PARAMETERS = 10  # the Sobol generator's dimensions (quasi_random.py)


@dataclass(frozen=True)
class Prior:
    """A normal prior on one parameter (an extra residual (x − mean)/std): mean, std in its unit."""

    mean: float
    std: float


@dataclass(frozen=True)
class Experiment:
    """One `[[calibrate.experiment]]`.

    **Fields:** `name`; `overrides` (scenario keys → values, as the file gives them);
    `scenario` (the base scenario with the overrides); `data` {signal: values (m,) in SI
    units} with `t` (m,) [s] (empty: no data file); `source` (the data file's path);
    `targets` {metric: (value, std)} in the metric's unit."""

    name: str
    overrides: dict
    scenario: object
    t: np.ndarray
    data: dict
    source: str | None
    targets: dict


@dataclass(frozen=True)
class CalibrateConfig:
    """The `[calibrate]` settings.

    **Fields:** `noise` {signal: std in its unit} or "estimate" (per signal, the residual
    variance, iterated: `noise_iterations` rounds at most); `n_starts` (LM starts: the
    initial values, then Sobol points of the box); `max_steps` (LM steps per start);
    `rtol`, `atol` (LM's Cauchy termination, in the optimizer's unbounded coordinates);
    `identifiability` (the threshold on the singular values of the scaled Jacobian);
    `profile` (the profile likelihood of every identifiable parameter: refits with the
    parameter held at ±1, 2, 3 standard errors; docs/calibration.md); `accept_misfit` (write
    `posterior.toml` and exit 0 even where the fit fails its goodness-of-fit test);
    `mesh_check` (refit from the estimate at n_elements + 1 and report the shift in standard
    errors); `study` (the scenario file of the robustness study that `posterior.toml` is
    written over, relative to the config's folder; None: the file's scenario tables without
    `[simulation]`, i.e. the paper's horizon and solver settings)."""

    noise: object = "estimate"
    n_starts: int = 4
    max_steps: int = 100
    rtol: float = 1e-6
    atol: float = 1e-8
    identifiability: float = IDENTIFIABILITY
    noise_iterations: int = 6
    profile: bool = False
    accept_misfit: bool = False
    mesh_check: bool = True
    study: str | None = None


@dataclass(frozen=True)
class Calibration:
    """A parsed calibration file: base scenario, parameters, experiments, settings, the file's
    raw scenario tables, the robustness study's scenario tables and `[uncertain]` table (what
    `posterior.toml` is written over: `CalibrateConfig.study`) and the reader's notes (ignored
    columns, skipped rows, time offsets)."""

    base: object
    params: tuple[BoxedParameter, ...]
    priors: tuple[Prior | None, ...]
    experiments: tuple[Experiment, ...]
    config: CalibrateConfig
    source: str
    tables: dict = field(default_factory=dict)
    study_tables: dict = field(default_factory=dict)
    study_uncertain: dict = field(default_factory=dict)
    notes: tuple[str, ...] = ()


def _where(i: int, name: str) -> str:
    return f"calibrate.experiment[{i}] ({name})"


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


def _data_format(e: dict, where: str) -> DataFormat:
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


def _bare_key(key: str, where: str) -> str:
    """An experiment's override key: `alpha_deg`, `theta_cmd_deg`, `schedule_deg`, ... (a
    scenario key whose name is unique) or `table.key`; **returns** `table.key`."""
    full = key if key in BY_TOML else None
    if full is None:
        short = [k for k in BY_TOML if k.split(".")[-1] == key]
        if len(short) > 1:
            raise ValueError(f"{where}: {key!r} is ambiguous ({', '.join(short)}): write it as table.key")
        full = short[0] if short else None
    if full is None:
        names = list(_EXPERIMENT_KEYS) + [k.split(".")[-1] for k in BY_TOML]
        raise ValueError(f"unknown key {key!r} in {where}{did_you_mean(key, names)}; an experiment has data, targets, "
                         "name and scenario keys such as alpha_deg, theta_cmd_deg, schedule_deg")
    if full.split(".")[0] in _SHARED or full in _SHARED:
        raise ValueError(f"{where}: {key!r} cannot differ between experiments (they share one compiled program: "
                         f"[simulation], n_elements and the controller's options); set it in the scenario tables")
    return full


def _targets(table, where: str) -> dict:
    if not isinstance(table, dict) or not table:
        raise ValueError(f"{where}.targets = {table!r}: must be a table {{ metric = {{ value = ..., std = ... }} }}")
    out = {}
    for name, entry in table.items():
        if name not in TARGETS:
            raise ValueError(f"unknown metric {name!r} in {where}.targets{did_you_mean(name, TARGETS)}; valid: {', '.join(TARGETS)}")
        if not isinstance(entry, dict) or set(entry) != {"value", "std"}:
            raise ValueError(f"{where}.targets.{name} = {entry!r}: must be {{ value = ..., std = ... }} "
                             f"[{METRIC_UNITS.get(name, '')}]")
        v, s = entry["value"], entry["std"]
        for k, x in (("value", v), ("std", s)):
            if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
                raise ValueError(f"{where}.targets.{name}.{k} = {x!r}: must be a finite number")
        if not s > 0:
            raise ValueError(f"{where}.targets.{name}.std = {s!r}: must be > 0 [{METRIC_UNITS.get(name, '')}]")
        out[name] = (float(v), float(s))
    return out


def parse_config(table, **overrides) -> CalibrateConfig:
    """The `[calibrate]` settings (everything but `parameters` and `experiment`)."""
    data = {k: v for k, v in dict(table).items() if k not in ("parameters", "experiment")}
    data.update({k: v for k, v in overrides.items() if v is not None})
    noise = data.pop("noise", "estimate")
    keys = tuple(CalibrateConfig.__dataclass_fields__)
    data = check_table("calibrate", data, keys, ints=("n_starts", "max_steps", "noise_iterations"),
                       bools=("profile", "accept_misfit", "mesh_check"), strs=("study",))
    if isinstance(noise, str):
        if noise != "estimate":
            raise ValueError(f"calibrate.noise = {noise!r}: must be \"estimate\" or a table {{ theta = ..., u = ... }} "
                             "(a standard deviation per signal, in its unit)")
    elif isinstance(noise, dict):
        for k, v in noise.items():
            if k not in SIGNALS:
                raise ValueError(f"unknown signal {k!r} in calibrate.noise{did_you_mean(k, SIGNALS)}; valid: "
                                 f"{', '.join(f'{s} [{SIGNAL_UNITS[s]}]' for s in SIGNALS)}")
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and v > 0):
                raise ValueError(f"calibrate.noise.{k} = {v!r}: must be a finite number > 0 [{SIGNAL_UNITS[k]}]")
        noise = {k: float(v) for k, v in noise.items()}
    else:
        raise TypeError(f"calibrate.noise = {noise!r}: must be \"estimate\" or a table of standard deviations")
    cfg = CalibrateConfig(noise=noise, **data)
    for name, low in (("n_starts", 1), ("max_steps", 1), ("noise_iterations", 1)):
        if getattr(cfg, name) < low:
            raise ValueError(f"calibrate.{name} = {getattr(cfg, name)!r}: must be an integer ≥ {low}")
    for name in ("rtol", "atol", "identifiability"):
        v = getattr(cfg, name)
        if not (v > 0 and math.isfinite(v)):
            raise ValueError(f"calibrate.{name} = {v!r}: must be a finite number > 0")
    return cfg


def parse_calibration(data: dict, *, source: str = "calibration", folder: Path | None = None, **overrides) -> Calibration:
    """Validate a calibration file's parsed TOML (`data`): the scenario tables, then
    `[calibrate]` with `parameters` and `experiment`. Data paths are relative to `folder`
    (the config file's). **Returns:** a `Calibration`."""
    folder = Path(".") if folder is None else Path(folder)
    if "calibrate" not in data:
        raise ValueError(f"{source}: no [calibrate] table: name the parameters ([calibrate.parameters]) and the "
                         "experiments ([[calibrate.experiment]])")
    cal = data["calibrate"]
    if not isinstance(cal, dict):
        raise TypeError(f"[calibrate] in {source} must be a table, got {cal!r}")
    scen_tables = {k: v for k, v in data.items() if k != "calibrate"}
    base, _ = scenario_from_dict(scen_tables, source=source)
    cfg = parse_config(cal, **overrides)
    table = cal.get("parameters")
    if table is None:
        raise ValueError(f"{source}: [calibrate.parameters] is missing: name what to estimate, e.g. "
                         "d31 = { low = 1e-10, high = 3e-10 }")
    if not isinstance(table, dict):
        raise TypeError(f"[calibrate.parameters] in {source} must be a table, got {table!r}")
    params = parse_param_box(table, base, registry=CALIBRATABLE, where="calibrate.parameters", role="calibratable",
                          why="a controller gain, an option or a quantity the calibration does not estimate",
                          extra_keys=("prior",))
    if len(params) > MAX_PARAMETERS:
        raise ValueError(f"[calibrate.parameters] names {len(params)} parameters: at most {MAX_PARAMETERS}")
    priors = []
    for v, (key, entry) in zip(params, table.items()):
        if "prior" not in entry:
            priors.append(None)
            continue
        name = v.key.split(".")[-1]
        d = parse_distribution(name, entry["prior"], v.init, where=f"calibrate.parameters.{key}.prior")
        if d.kind != "normal":
            raise ValueError(f"calibrate.parameters.{key}.prior: dist = {d.kind!r}: only a normal prior enters the least "
                             "squares (as the residual (x − mean)/std)")
        priors.append(Prior(mean=d.loc, std=d.scale))
    exps = cal.get("experiment")
    if not isinstance(exps, list) or not exps:
        raise ValueError(f"{source}: no [[calibrate.experiment]]: give one or more, each with a data file and/or targets")
    T = float(base.options.T)
    experiments, notes = [], []
    for i, e in enumerate(exps):
        if not isinstance(e, dict):
            raise TypeError(f"calibrate.experiment[{i}] in {source} must be a table, got {e!r}")
        name = e.get("name", f"experiment_{i}")
        if not isinstance(name, str) or not name:
            raise ValueError(f"calibrate.experiment[{i}].name = {name!r}: must be a non-empty string")
        where = _where(i, name)
        if "data" not in e and "targets" not in e:
            raise ValueError(f"{where}: has neither data nor targets: give a data file (CSV) or targets, or both")
        overrides_e = {}
        tables = {k: dict(v) for k, v in scen_tables.items()}
        for key, value in e.items():
            if key in _EXPERIMENT_KEYS:
                continue
            full = _bare_key(key, where)
            tab, k = full.split(".")
            if not isinstance(value, SCHEMA[tab][k]) or isinstance(value, bool):
                raise TypeError(f"{where}: {key} = {value!r} has type {type(value).__name__}: wrong type")
            overrides_e[full] = value
            tables.setdefault(tab, {})[k] = value
            if full == "aero.alpha_deg":  # the aerodynamic point follows α, unless the file fixes it
                pass
        sc, _ = scenario_from_dict(tables, source=f"{source}, {where}")
        t, sig = np.zeros(0), {}
        src = None
        if "data" in e:
            if not isinstance(e["data"], str):
                raise TypeError(f"{where}.data = {e['data']!r}: must be a file path (CSV, relative to the config's folder)")
            path = (folder / e["data"]) if not os.path.isabs(e["data"]) else Path(e["data"])
            t, sig, got = read_data(path, where, T, _data_format(e, where))
            notes += got
            src = str(path)
        else:
            _data_format(e, where)
        tg = _targets(e["targets"], where) if "targets" in e else {}
        experiments.append(Experiment(name=name, overrides=overrides_e, scenario=sc, t=t, data=sig, source=src, targets=tg))
    names = [e.name for e in experiments]
    if len(set(names)) != len(names):
        raise ValueError(f"{source}: experiment names must be distinct, got {names}")
    # One value of m_a0 / p_a cannot hold at two angles of attack.
    alphas = {float(e.scenario.alpha_deg) for e in experiments}
    for v in params:
        if v.key in ("aero.m_a0", "aero.p_a") and len(alphas) > 1:
            raise ValueError(f"[calibrate.parameters] {v.key.split('.')[-1]}: the experiments run at different angles of "
                             f"attack ({', '.join(f'{a:g}' for a in sorted(alphas))} deg), where one value of {v.key} cannot "
                             "hold; calibrate it from experiments at one alpha_deg")
    if isinstance(cfg.noise, dict):
        for e in experiments:
            for s in e.data:
                if s not in cfg.noise:
                    raise ValueError(f"calibrate.noise has no {s!r} but {e.name}'s data measure it: give noise.{s} "
                                     f"[{SIGNAL_UNITS[s]}] or noise = \"estimate\"")
    study_tables, study_uncertain = _study(cfg, scen_tables, folder, source)
    return Calibration(base=base, params=params, priors=tuple(priors), experiments=tuple(experiments), config=cfg,
                       source=source, tables=scen_tables, study_tables=study_tables, study_uncertain=study_uncertain,
                       notes=tuple(notes))


def _study(cfg: CalibrateConfig, scen_tables: dict, folder: Path, source: str) -> tuple[dict, dict]:
    """The robustness study's scenario tables and `[uncertain]` table: `[calibrate] study`
    (a scenario or sweep file; its other tables are not read), else the calibration file's
    scenario tables without `[simulation]` (the bench test's horizon is not the study's)."""
    if cfg.study is None:
        tables = {k: v for k, v in scen_tables.items() if k != "simulation"}
        scenario_from_dict(tables, source=source)
        return tables, {}
    path = (folder / cfg.study) if not os.path.isabs(cfg.study) else Path(cfg.study)
    if not path.exists():
        raise FileNotFoundError(f"calibrate.study = {cfg.study!r}: {str(path)!r} does not exist (a scenario or sweep file, "
                                "relative to the config's folder)")
    data = read_toml(path)
    tables = {k: v for k, v in data.items() if k in SCHEMA}
    scenario_from_dict(tables, source=str(path))
    unc = data.get("uncertain", {})
    if not isinstance(unc, dict):
        raise TypeError(f"{path}: [uncertain] must be a table, got {unc!r}")
    return tables, dict(unc)


def read_calibration(path: str | os.PathLike, **overrides) -> Calibration:
    """Read and validate a calibration TOML file (data paths relative to its folder)."""
    p = Path(path)
    return parse_calibration(read_toml(p), source=str(p), folder=p.parent, **overrides)
