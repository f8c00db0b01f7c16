"""Scenario files (TOML, stdlib `tomllib`) in; results (JSON, NPZ, CSV) out.

A scenario file has the tables `[beam]`, `[aero]`, `[controller]`, `[command]`,
`[measurement]` and `[simulation]`; every key is optional with the paper's value as default; SI units except the
`_deg` keys. Unknown tables or keys are errors that name them (with a did-you-mean).
Commands that take more (a sweep's `[uncertain]`, a tuning's `[tune]`) pass `extra_tables`.
"""

from __future__ import annotations

import difflib
import json
import math
import os
import tempfile
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

from ._aero import AeroPolynomial
from ._beam import Beam
from ._closed_loop import Maneuver
from ._control import CGTController, Measurement, ReferenceModel
from ._scenario import Scenario, SimulationOptions
from ._validate import check_finite

# table -> key -> expected python type(s) (validation of values happens in the modules).
_NUM = (int, float)
SCHEMA: dict[str, dict[str, Any]] = {
    "beam": {
        **{k: _NUM for k in ("rho_b", "rho_p", "E_b", "E_p", "L", "b", "h_b", "h_p", "d31", "J_f")},
        "n_elements": int,
        "zeta": (int, float, list),
    },
    # alpha_schedule_deg: [[t_s, alpha_deg], ...], a maneuver α(t) (piecewise linear).
    "aero": {"alpha_deg": _NUM, "m_a0": _NUM, "p_a": _NUM, "p_coeffs": list, "m_coeffs": list, "alpha_schedule_deg": list},
    "controller": {
        "mu": _NUM,
        "Gamma": (int, float, list),
        "Gamma_p": (int, float, list),
        "nu0": list,
        "deadzone": _NUM,
        "deadzone_width": _NUM,
        "reference": str,
        # Beyond the paper (CGTController docstring): adaptive-law modification, projection,
        # voltage limit + anti-windup, amplifier lag (amp_tau > 0 switches it on).
        "modification": str,
        "sigma": _NUM,
        "projection": str,
        "proj_center": (int, float, list),
        "proj_radius": (int, float, list),
        "proj_eps": _NUM,
        "u_max": _NUM,
        "anti_windup": str,
        "aw_gain": _NUM,
        "amp_tau": _NUM,
    },
    # schedule_deg: [[t_s, theta_cmd_deg], ...], θ_cmd(t) piecewise linear (replaces theta_cmd_deg).
    "command": {"theta_cmd_deg": _NUM, "A_m": _NUM, "B_m": _NUM, "C_m": _NUM, "schedule_deg": list},
    # Measurement noise (standard deviations, SI) and delay on the measured θ, θ̇ (`Measurement`).
    "measurement": {"noise_theta": _NUM, "noise_theta_dot": _NUM, "noise_seed": int, "noise_dt": _NUM, "delay": _NUM},
    "simulation": {"T": _NUM, "n_save": int, "rtol": _NUM, "atol": _NUM, "max_steps": int},
}


def _did_you_mean(word: str, options) -> str:
    close = difflib.get_close_matches(word, list(options), n=1, cutoff=0.6)
    return f" (did you mean {close[0]!r}?)" if close else ""


def _check_keys(where: str, given: dict, allowed) -> None:
    for key in given:
        if key not in allowed:
            raise ValueError(
                f"unknown key {key!r} in {where}{_did_you_mean(key, allowed)}; valid keys: {', '.join(sorted(allowed))}"
            )


def _check_type(name: str, value: Any, types) -> None:
    types = types if isinstance(types, tuple) else (types,)
    if isinstance(value, bool) or not isinstance(value, types):
        if types == (int,):
            raise TypeError(f"{name} = {value!r} has type {type(value).__name__}: must be an integer")
        names = "/".join("number" if t in (int, float) else t.__name__ for t in types)
        names = names.replace("number/number", "number")
        raise TypeError(f"{name} = {value!r} has type {type(value).__name__}: must be a {names}")
    if isinstance(value, list) and name.split(".")[-1] not in _PAIR_LISTS:
        _check_numeric_list(name, value)


# Lists of [t, value] pairs, checked (with their own messages) by `_schedule`.
_PAIR_LISTS = ("alpha_schedule_deg", "schedule_deg")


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


def scenario_from_dict(data: dict, *, extra_tables: tuple[str, ...] = (), source: str = "scenario") -> tuple[Scenario, dict]:
    """Build a validated `Scenario` from a nested dict (as parsed from TOML).

    **Returns:** `(scenario, extras)` where `extras` holds the `extra_tables` given.

    **Raises:** `ValueError` / `TypeError` naming the key, its value and what is valid.
    """
    if not isinstance(data, dict):
        raise TypeError(f"{source}: expected a table of tables, got {type(data).__name__}")
    allowed_tables = tuple(SCHEMA) + tuple(extra_tables)
    for table, content in data.items():
        if table not in allowed_tables:
            raise ValueError(
                f"unknown table [{table}] in {source}{_did_you_mean(table, allowed_tables)}; "
                f"valid tables: {', '.join(f'[{t}]' for t in allowed_tables)}"
            )
        if not isinstance(content, dict):
            raise TypeError(f"[{table}] in {source} must be a table, got {content!r}")
    sec = {t: dict(data.get(t, {})) for t in SCHEMA}
    for table, keys in SCHEMA.items():
        _check_keys(f"[{table}] of {source}", sec[table], keys)
        for key, value in sec[table].items():
            _check_type(f"{table}.{key}", value, keys[key])

    beam = Beam(**sec["beam"])
    aero_t = sec["aero"]
    poly_kw = {k: aero_t[k] for k in ("p_coeffs", "m_coeffs") if k in aero_t}
    poly = AeroPolynomial(**poly_kw)
    alpha = float(aero_t.get("alpha_deg", -10.0))
    check_finite("aero.alpha_deg", alpha)  # before the polynomial, whose m_a0/p_a would be blamed
    point = poly(alpha)
    # m_a0 / p_a given directly override the polynomial's value at alpha (MODEL.md §3).
    point = type(point)(m_a0=aero_t.get("m_a0", point.m_a0), p_a=aero_t.get("p_a", point.p_a))

    maneuver = None
    if "alpha_schedule_deg" in aero_t:
        times, alphas = _schedule("aero.alpha_schedule_deg", aero_t["alpha_schedule_deg"])
        maneuver = Maneuver(times=times, alpha_deg=alphas, alpha_nominal_deg=alpha, poly=poly)

    ctrl_t = dict(sec["controller"])
    cmd_t = sec["command"]
    ref = ReferenceModel(**{k: cmd_t[k] for k in ("A_m", "B_m", "C_m") if k in cmd_t})
    theta_cmd = math.radians(cmd_t.get("theta_cmd_deg", 10.0))
    if "schedule_deg" in cmd_t:
        times, values = _schedule("command.schedule_deg", cmd_t["schedule_deg"])
        ctrl_t.update(cmd_times=times, cmd_values=[math.radians(v) for v in values])
    if "amp_tau" in ctrl_t:
        tau = ctrl_t["amp_tau"]
        if not tau >= 0:
            raise ValueError(f"controller.amp_tau = {tau!r} is invalid: must be >= 0 (0: no amplifier lag)")
        ctrl_t["amp_lag"] = tau > 0
        if tau == 0:
            del ctrl_t["amp_tau"]
    options = SimulationOptions(**{k: (float(v) if k in ("T", "rtol", "atol") else v) for k, v in sec["simulation"].items()})
    meas_t = sec["measurement"]
    if meas_t:
        kw = {k: meas_t[k] for k in ("noise_theta", "noise_theta_dot", "delay") if k in meas_t}
        if "noise_seed" in meas_t:
            kw["seed"] = meas_t["noise_seed"]
        if "noise_dt" in meas_t:
            kw["dt"] = float(meas_t["noise_dt"])
        ctrl_t["measurement"] = Measurement(**kw, horizon=float(options.T))
    controller = CGTController(**ctrl_t, theta_cmd=theta_cmd, ref=ref)
    scenario = Scenario(
        beam=beam, alpha_deg=alpha, aero_poly=poly, aero=point, controller=controller, options=options, maneuver=maneuver
    )
    extras = {t: data[t] for t in extra_tables if t in data}
    return scenario, extras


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


def load_scenario(path: str | os.PathLike, *, extra_tables: tuple[str, ...] = ()) -> tuple[Scenario, dict]:
    """Read and validate a scenario TOML file. See `scenario_from_dict`."""
    return scenario_from_dict(read_toml(path), extra_tables=extra_tables, source=str(path))


def to_jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: to_jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [to_jsonable(v) for v in x]
    if hasattr(x, "shape") or isinstance(x, (np.floating, np.integer, np.bool_)):
        a = np.asarray(x)
        v = a.tolist()
        return v
    return x


def scenario_to_dict(sc: Scenario) -> dict:
    """The scenario as a TOML-shaped dict (round-trips through `scenario_from_dict`)."""
    b, c, o = sc.beam, sc.controller, sc.options
    f = lambda a: to_jsonable(a)
    out = {
        "beam": {**{k: f(getattr(b, k)) for k in SCHEMA["beam"] if k != "n_elements"}, "n_elements": b.n_elements},
        "aero": {
            "alpha_deg": f(sc.alpha_deg),
            "m_a0": f(sc.aero.m_a0),
            "p_a": f(sc.aero.p_a),
            "p_coeffs": f(sc.aero_poly.p_coeffs),
            "m_coeffs": f(sc.aero_poly.m_coeffs),
        },
        "controller": {
            "mu": f(c.mu),
            "Gamma": f(c.Gamma),
            "Gamma_p": f(c.Gamma_p),
            "nu0": f(c.nu0),
            "deadzone": f(c.deadzone),
            "deadzone_width": f(c.deadzone_width),
            "reference": c.reference,
            "modification": c.modification,
            "sigma": f(c.sigma),
            "projection": c.projection,
            "proj_center": f(c.proj_center),
            "proj_radius": f(c.proj_radius),
            "proj_eps": f(c.proj_eps),
            "u_max": f(c.u_max),
            "anti_windup": c.anti_windup,
            "aw_gain": f(c.aw_gain),
            "amp_tau": f(c.amp_tau) if c.amp_lag else 0.0,
        },
        "command": {
            "theta_cmd_deg": math.degrees(float(c.theta_cmd)),
            "A_m": f(c.ref.A_m),
            "B_m": f(c.ref.B_m),
            "C_m": f(c.ref.C_m),
        },
        "simulation": {
            "T": o.T,
            "n_save": o.n_save,
            **({"rtol": o.rtol} if o.rtol is not None else {}),
            **({"atol": o.atol} if o.atol is not None else {}),
            "max_steps": o.max_steps,
        },
    }
    if c.cmd_values.size:
        deg = np.degrees(np.asarray(c.cmd_values))
        out["command"]["schedule_deg"] = [[float(t), float(v)] for t, v in zip(np.asarray(c.cmd_times), deg)]
    if sc.maneuver is not None:
        mv = sc.maneuver
        out["aero"]["alpha_schedule_deg"] = [[float(t), float(a)] for t, a in zip(np.asarray(mv.times), np.asarray(mv.alpha_deg))]
    if c.measurement is not None:
        m = c.measurement
        out["measurement"] = {
            "noise_theta": f(m.noise_theta),
            "noise_theta_dot": f(m.noise_theta_dot),
            "noise_seed": m.seed,
            "noise_dt": m.dt,
            "delay": f(m.delay),
        }
    return out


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


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write via a temporary file, fsync and rename: readers see the old or the new file."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_json(path: str | os.PathLike, obj: Any) -> None:
    atomic_write_bytes(path, (json.dumps(to_jsonable(obj), indent=2, allow_nan=True) + "\n").encode())
