"""Scenario files: TOML (stdlib `tomllib`) in, and the same form out.

A scenario file has the tables `[beam]`, `[aero]`, `[controller]`, `[command]`,
`[measurement]` and `[simulation]`; every key is optional with the paper's value as default; SI units except the
`_deg` keys. Unknown tables or keys are errors that name them (with a did-you-mean).
Commands that take more (a sweep's `[uncertain]`, a tuning's `[tune]`) pass `extra_tables`;
`read_scenario` (the public `jaxfin.load_scenario`) reads the scenario part of any of these files.

Files out go through `jaxfin._io.files`; the scenario's TOML form is written here.
"""

from __future__ import annotations

import json
import math
import os
import re
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

from .._aero import AeroPoint, AeroPolynomial
from .._beam import Beam
from .._closed_loop import Maneuver
from .._control import CGTController, ReferenceModel
from .._measurement import Measurement
from .._scenario import Scenario, SimulationOptions
from .._solver import DiffraxSolver, RosenbrockSolver
from .._params import BY_TOML, PARAMS, default, get
from .._validate import check_choice, check_finite, did_you_mean, warn
from .files import atomic_write_bytes, to_jsonable

# table -> key -> the Python type(s) a TOML value may have, derived from the registry
# (`jaxfin._params`); the values themselves are checked by the modules.
_TYPES = {"number": (int, float), "int": int, "str": str, "list": list, "number|list": (int, float, list), "pairs": list}
SCHEMA: dict[str, dict[str, Any]] = {}
for _p in PARAMS:
    if _p.toml is not None:
        _table, _key = _p.toml.split(".")
        SCHEMA.setdefault(_table, {})[_key] = _TYPES[_p.kind]

# [simulation] solver names -> the time integrator (the seam of `jaxfin/_solver`).
SOLVERS = {"rosenbrock": RosenbrockSolver, "kvaerno5": DiffraxSolver}
# The tables of the other file kinds that `read_scenario` (`jaxfin.load_scenario`) skips (with a note).
OTHER_TABLES = ("uncertain", "tune", "compare", "design", "codesign", "pareto", "calibrate")


def solver_from_name(name: str):
    """`[simulation] solver` → a solver instance (`SOLVERS`)."""
    check_choice("simulation.solver", name, tuple(SOLVERS))
    return SOLVERS[name]()


def solver_name(solver) -> str:
    """The `[simulation] solver` name of a solver instance (its class name if it has none)."""
    if isinstance(solver, RosenbrockSolver):
        return "rosenbrock"
    if isinstance(solver, DiffraxSolver) and type(solver.solver).__name__ == "Kvaerno5":
        return "kvaerno5"
    return type(solver).__name__


def _check_keys(where: str, given: dict, allowed) -> None:
    for key in given:
        if key not in allowed:
            raise ValueError(
                f"unknown key {key!r} in {where}{did_you_mean(key, allowed)}; valid keys: {', '.join(sorted(allowed))}"
            )


def _check_type(name: str, value: Any, types) -> None:
    types = types if isinstance(types, tuple) else (types,)
    if isinstance(value, bool) or not isinstance(value, types):
        if types == (int,):
            raise TypeError(f"{name} = {value!r} has type {type(value).__name__}: must be an integer")
        names = "/".join("number" if t in (int, float) else t.__name__ for t in types)
        names = names.replace("number/number", "number")
        raise TypeError(f"{name} = {value!r} has type {type(value).__name__}: must be a {names}")
    decl = BY_TOML.get(name)
    if isinstance(value, list) and (decl is None or decl.kind != "pairs"):  # pairs: checked by `_schedule`
        _check_numeric_list(name, value)


def _check_numeric_list(name: str, value: list) -> None:
    """Every leaf of a (nested) list is a number, so the converters never see a string."""
    for i, v in enumerate(value):
        if isinstance(v, list):
            _check_numeric_list(f"{name}[{i}]", v)
        elif isinstance(v, bool) or not isinstance(v, (int, float)):
            raise TypeError(f"{name}[{i}] = {v!r} has type {type(v).__name__}: must be a number (in {name} = {value!r})")


def _schedule(name: str, value) -> tuple[list[float], list[float]]:
    """[[t, v], ...] → (times, values), with errors that name the key."""
    if not isinstance(value, list) or not value:
        raise ValueError(f"{name} = {value!r} is invalid: must be a non-empty list of [t_s, value] pairs")
    for i, row in enumerate(value):
        if (
            not isinstance(row, list)
            or len(row) != 2
            or any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in row)
        ):
            raise ValueError(f"{name}[{i}] = {row!r} is invalid: must be a pair [t_s, value] of numbers")
    return [float(r[0]) for r in value], [float(r[1]) for r in value]


def _to_field(p, value):
    """A file value in the field's unit (`Param.scale`: the `_deg` keys)."""
    return math.radians(value) if p.scale != 1.0 else value


def _to_file(p, value):
    """A field value in the file's unit (the inverse of `_to_field`)."""
    return math.degrees(value) if p.scale != 1.0 else value


def in_file_terms(message: str, source: str) -> str:
    """A core error message with its field paths (e.g. `controller.ref.A_m`) rewritten as
    the file's `table.key` (`command.A_m`), and the file named."""
    for p in sorted(PARAMS, key=lambda p: -len(p.path)):
        if p.toml is not None and p.toml != p.path:
            # A path where the core names a field: before " = value", ":", " has shape", "[i]".
            message = re.sub(rf"(?<![\w.]){re.escape(p.path)}(?= =|:| has |\[)", p.toml, message)
    return f"{message} (in {source})"


def scenario_from_dict(data: dict, *, extra_tables: tuple[str, ...] = (), source: str = "scenario") -> tuple[Scenario, dict]:
    """Build a validated `Scenario` from a nested dict (as parsed from TOML).

    Each key is the registry's (`jaxfin._params`): it names the field it sets and its unit.
    **Returns:** `(scenario, extras)` where `extras` holds the `extra_tables` given.

    **Raises:** `ValueError` / `TypeError` naming the key, its value and what is valid.
    """
    if not isinstance(data, dict):
        raise TypeError(f"{source}: expected a table of tables, got {type(data).__name__}")
    allowed_tables = tuple(SCHEMA) + tuple(extra_tables)
    for table, content in data.items():
        if table not in allowed_tables:
            raise ValueError(
                f"unknown table [{table}] in {source}{did_you_mean(table, allowed_tables)}; "
                f"valid tables: {', '.join(f'[{t}]' for t in allowed_tables)}"
            )
        if not isinstance(content, dict):
            raise TypeError(f"[{table}] in {source} must be a table, got {content!r}")
    sec = {t: dict(data.get(t, {})) for t in SCHEMA}
    for table, keys in SCHEMA.items():
        _check_keys(f"[{table}] of {source}", sec[table], keys)
        for key, value in sec[table].items():
            try:
                _check_type(f"{table}.{key}", value, keys[key])
            except TypeError as e:  # name the file, as every other message of this reader does
                raise TypeError(f"{e} (in {source})") from None
    try:
        scenario = _build(sec)
    except (ValueError, TypeError) as e:
        raise type(e)(in_file_terms(str(e), source)) from None
    extras = {t: data[t] for t in extra_tables if t in data}
    check_plausible(scenario)
    return scenario, extras


def _build(sec: dict[str, dict]) -> Scenario:
    """The scenario of type-checked tables: each key goes to its field (`Param.path`), in the
    field's unit; the aerodynamic point, the schedules and the amplifier switch are the
    file-level conveniences spelled out below."""
    owners = ("", "beam", "aero", "aero_poly", "controller", "controller.ref", "controller.measurement", "options")
    kw: dict[str, dict] = {owner: {} for owner in owners}
    for table, content in sec.items():
        for key, value in content.items():
            p = BY_TOML[f"{table}.{key}"]
            if p.owner in kw and p.kind != "pairs":
                # Numbers as floats: the static fields (options.T, measurement.dt) keep them as given.
                kw[p.owner][p.name] = _to_field(p, float(value) if p.kind == "number" else value)
    # [aero]: the polynomial, then the point at α; m_a0 / p_a given directly override it (docs/model.md §3).
    poly = AeroPolynomial(**kw["aero_poly"])
    alpha = float(kw[""].get("alpha_deg", default("alpha_deg")))
    check_finite("alpha_deg", alpha)  # before the polynomial, whose m_a0/p_a would be blamed
    at_alpha = poly(alpha)
    point = AeroPoint(**{"m_a0": at_alpha.m_a0, "p_a": at_alpha.p_a, **kw["aero"]})
    maneuver = None
    if "alpha_schedule_deg" in sec["aero"]:
        times, alphas = _schedule("aero.alpha_schedule_deg", sec["aero"]["alpha_schedule_deg"])
        maneuver = Maneuver(times=times, alpha_deg=alphas)
    ctrl = kw["controller"]
    if "schedule_deg" in sec["command"]:
        times, values = _schedule("command.schedule_deg", sec["command"]["schedule_deg"])
        ctrl.update(cmd_times=times, cmd_values=[math.radians(v) for v in values])
    if "amp_tau" in ctrl:  # the file's amp_tau = 0 means "no amplifier lag"
        tau = ctrl["amp_tau"]
        if not tau >= 0:
            raise ValueError(f"controller.amp_tau = {tau!r} is invalid: must be >= 0 (0: no amplifier lag)")
        ctrl["amp_lag"] = tau > 0
        if tau == 0:
            del ctrl["amp_tau"]
    opts = kw["options"]
    if "solver" in opts:
        opts["solver"] = solver_from_name(opts["solver"])
    options = SimulationOptions(**opts)
    if kw["controller.measurement"]:
        ctrl["measurement"] = Measurement(**kw["controller.measurement"], horizon=float(options.T))
    controller = CGTController(**ctrl, ref=ReferenceModel(**kw["controller.ref"]))
    return Scenario(
        beam=Beam(**kw["beam"]), alpha_deg=alpha, aero_poly=poly, aero=point, controller=controller, options=options,
        maneuver=maneuver,
    )


# Aerodynamic data: the two CFD points of the default polynomial (docs/model.md §3).
AERO_DATA_ALPHA_DEG = 10.0


def check_plausible(sc: Scenario) -> None:
    """Warn (one line each, with the numbers) about legal but suspicious inputs.

    - |α| (or a maneuver's α(t)) beyond the aerodynamic data (CFD points at ±10°): the
      moment line is extrapolated;
    - a length at or above its `Param.mm_hint` (L ≥ 1 m, b ≥ 0.25 m, h_b ≥ 5 mm, h_p ≥ 1 mm):
      most likely millimetres typed as metres;
    - a modulus or density below its `Param.unit_hint` (E_b, E_p < 1 MPa; ρ_b, ρ_p < 100
      kg/m³): most likely GPa or g/cm³ typed as Pa or kg/m³ (checked before the plant is
      built, whose instability would otherwise be blamed on the aerodynamics);
    - a beam layer (h_b or h_p) thicker than a tenth of the beam length L: Euler–Bernoulli
      theory assumes a slender beam (not repeated for a length already flagged above);
    - |θ_cmd| (or a schedule value) above 30°: the design's θ = w/L is a small-angle form.
    Only concrete values are checked (never inside jit/vmap).
    """
    b, c = sc.beam, sc.controller
    alphas = [("aero.alpha_deg", float(sc.alpha_deg))]
    if sc.maneuver is not None:
        alphas += [("aero.alpha_schedule_deg value", float(a)) for a in np.asarray(sc.maneuver.alpha_deg)]
    where, worst = max(alphas, key=lambda kv: abs(kv[1]))
    if abs(worst) > AERO_DATA_ALPHA_DEG:
        p_a = float(np.polyval(np.asarray(sc.aero_poly.p_coeffs)[::-1], worst))
        warn(
            f"{where} = {worst:g}° is beyond the aerodynamic data (CFD points at ±{AERO_DATA_ALPHA_DEG:g}°): "
            f"m_a0 and p_a are extrapolated from them (p_a({worst:g}°) = {p_a:.4g} N·m/rad)"
        )
    # Lengths (`Param.mm_hint`): millimetres typed as metres.
    mm = set()
    for p in PARAMS:
        if p.mm_hint is not None and (v := get(sc, p.path)) is not None and float(v) >= p.mm_hint:
            mm.add(p.name)
            warn(f"{p.toml} = {float(v):g} m ({float(v) * 1e3:g} mm) is implausible for the {p.doc} (≥ {p.mm_hint:g} m; the paper's is "
                 f"{p.default:g} m = {p.default * 1e3:g} mm): entered in mm? {float(v):g} mm is {float(v) / 1e3:g} m")
    # Moduli and densities (`Param.unit_hint`): GPa typed as Pa, g/cm³ typed as kg/m³.
    for p in PARAMS:
        if p.unit_hint is not None and (v := get(sc, p.path)) is not None and 0 < float(v) < p.unit_hint[0]:
            lim, unit, factor = p.unit_hint
            warn(f"{p.toml} = {float(v):g} {p.unit} is implausible for the {p.doc} (< {lim:g} {p.unit}; the paper's is "
                 f"{p.default:g} {p.unit}): entered in {unit}? {float(v):g} {unit} is {float(v) * factor:g} {p.unit}")
    L = float(b.L)
    for name in ("h_b", "h_p"):
        h = float(getattr(b, name))
        if h > L / 10 and not {name, "L"} & mm:
            warn(
                f"beam.{name} = {h:g} m is thicker than a tenth of the beam length L = {L:g} m (h/L = {h / L:.3g}): "
                f"the Euler–Bernoulli beam assumes a slender beam"
            )
    cmds = [math.degrees(float(c.theta_cmd))]
    if c.cmd_values.size:
        cmds += [math.degrees(float(v)) for v in np.asarray(c.cmd_values)]
    big = max(cmds, key=abs)
    if abs(big) > 30.0:
        warn(f"command θ_cmd = {big:g}° is beyond the small-angle range of the design (θ = w/L, docs/model.md §6; ~30° at most)")


def read_toml(path: str | os.PathLike) -> dict:
    """Parse a TOML file; errors name the file (and the line, for syntax errors)."""
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"config file {str(p)!r} does not exist")
    if p.is_dir():
        raise IsADirectoryError(f"config file {str(p)!r} is a directory, not a TOML file")
    try:
        with open(p, "rb") as f:
            return tomllib.load(f)
    except tomllib.TOMLDecodeError as e:
        raise ValueError(f"TOML syntax error in {str(p)!r}: {e}") from None
    except PermissionError:
        raise PermissionError(f"config file {str(p)!r} is not readable (permission denied)") from None


def read_scenario_tables(path: str | os.PathLike, *, extra_tables: tuple[str, ...] = ()) -> tuple[Scenario, dict]:
    """Read and validate a scenario TOML file (the commands' reader: tables other than the
    scenario's and `extra_tables` are errors). See `scenario_from_dict`; the public
    `jaxfin.load_scenario` is `read_scenario`."""
    return scenario_from_dict(read_toml(path), extra_tables=extra_tables, source=str(path))


def read_scenario(path: str | os.PathLike, *, note=None, uses: tuple[str, ...] = ()) -> Scenario:
    """The scenario of any jaxfin TOML file: a scenario, a sweep (`[uncertain]`), a tuning
    (`[tune]`, `[uncertain]`) or a comparison (`[compare]`) file.

    The other kinds' tables are validated by their own commands, not here: reading the
    scenario part is this function's purpose, so it skips them silently. `note(msg)`, if
    given, is called with one line naming the skipped tables (the commands pass one that
    issues a `jaxfin.IgnoredTablesWarning`); the tables in `uses` (which the caller reads
    itself, e.g. `modal --n-samples` the `[uncertain]` table) are not named.

    **Raises:** `ValueError` / `TypeError` naming the key, its value and what is valid;
    `FileNotFoundError` / `IsADirectoryError` / `PermissionError` for the path.
    """
    data = read_toml(path)
    sc, extras = scenario_from_dict(data, extra_tables=OTHER_TABLES, source=str(path))
    skipped = [t for t in extras if t not in uses]
    if skipped and note is not None:
        note(f"{path}: ignoring {', '.join(f'[{t}]' for t in skipped)} (the scenario part is read)")
    return sc


def scenario_to_dict(sc: Scenario) -> dict:
    """The scenario as a TOML-shaped dict (round-trips through `scenario_from_dict`): every
    registry key in its file unit, but the [measurement] table only with a measurement model,
    rtol/atol only when set, `beam.field_max` only when finite, and the schedules only when present."""
    c = sc.controller
    out: dict[str, dict] = {}
    for p in PARAMS:
        table, key = p.toml.split(".")
        if table == "measurement" and c.measurement is None:
            continue
        if p.kind == "pairs":
            continue  # below
        v = get(sc, p.path)
        if p.path in ("options.rtol", "options.atol") and v is None:
            continue
        if p.path == "beam.field_max" and math.isinf(v):
            continue  # no design limit: left out, so the forms (and sweep hashes) of older scenarios stay as they were
        if p.path == "options.solver":
            v = solver_name(v)
        elif p.path == "controller.amp_tau" and not c.amp_lag:
            v = 0.0
        elif p.scale != 1.0:
            v = _to_file(p, float(v))
        out.setdefault(table, {})[key] = to_jsonable(v)
    if c.cmd_values.size:
        deg = np.degrees(np.asarray(c.cmd_values))
        out["command"]["schedule_deg"] = [[float(t), float(v)] for t, v in zip(np.asarray(c.cmd_times), deg)]
    if sc.maneuver is not None:
        mv = sc.maneuver
        out["aero"]["alpha_schedule_deg"] = [[float(t), float(a)] for t, a in zip(np.asarray(mv.times), np.asarray(mv.alpha_deg))]
    return out


# ------------------------------------------------------------------ TOML out


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {v!r} ({type(v).__name__}) to TOML")


def _finite_tree(v: Any) -> bool:
    if isinstance(v, (list, tuple)):
        return all(_finite_tree(x) for x in v)
    return not (isinstance(v, float) and not math.isfinite(v)) and v is not None


def scenario_to_toml(sc: Scenario) -> str:
    """The scenario as a TOML file that `read_scenario_tables` reads back to the same scenario.

    Keys whose value is not finite (`u_max = inf`: no limit) are left out, which means the
    same thing (their default)."""
    lines = []
    for table, content in scenario_to_dict(sc).items():
        lines.append(f"[{table}]")
        for k, v in content.items():
            v = to_jsonable(v)
            if table == "simulation" and k == "solver" and v not in SOLVERS:
                lines.append(f"# solver: {v} (not expressible in a scenario file)")
            elif _finite_tree(v):
                lines.append(f"{k} = {_toml_value(v)}")
        lines.append("")
    return "\n".join(lines)


def write_scenario_toml(path: str | os.PathLike, sc: Scenario, *, header: str = "") -> None:
    """`scenario_to_toml`, atomically, mode 0644 (`header`: comment lines on top)."""
    text = "".join(f"# {line}\n" for line in header.splitlines()) + scenario_to_toml(sc)
    atomic_write_bytes(path, text.encode())


