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

from .._study.param_box import BoxedParameter, parse_param_box
from .._distributions import parse_distribution
from .._io import read_toml, scenario_from_dict
from .._io.scenario_file import SCHEMA
from .._metrics import METRIC_UNITS, SCALAR_METRICS
from .._params import BY_TOML, CALIBRATABLE
from .._validate import check_table, did_you_mean
from .data import SIGNAL_UNITS, SIGNALS, data_format, read_data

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
            t, sig, got = read_data(path, where, T, data_format(e, where))
            notes += got
            src = str(path)
        else:
            data_format(e, where)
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
