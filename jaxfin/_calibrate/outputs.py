"""The files of `jaxfin calibrate`: `calibrate.json` (`CalibrationRun.to_dict()`),
`calibrate.png` and `posterior.toml` (the robustness study's scenario at the estimate with the
fitted distribution as an `[uncertain]` table: `jaxfin sweep --config DIR/posterior.toml` is
the calibrated robustness study). Not imported by `jaxfin._calibrate` itself: it draws."""

from __future__ import annotations

from pathlib import Path

import jax.numpy as jnp
import numpy as np

from .._study.param_box import apply_values
from .._io import atomic_write_bytes, scenario_from_dict, scenario_to_toml, write_run_files
from .._plot.calibrate import plot_calibration
from .._version import __version__
from .problem import CalibrationSpec
from .result import CalibrationRun

CALIBRATE_JSON = "calibrate.json"
CALIBRATE_FIGURE = "calibrate.png"
POSTERIOR_TOML = "posterior.toml"


def _pinned(run: CalibrationRun) -> list[str]:
    """The parameters the data pin: an interval (identifiable, not on a bound)."""
    return [n for n in run.estimate if run.std_error[n] is not None and run.std_error[n] > 0]


def posterior_scenario(run: CalibrationRun):
    """The robustness study's scenario (`[calibrate] study`, or the calibration file's tables
    without `[simulation]`: the paper's horizon; the experiments' overrides are not applied)
    with the pinned parameters at their estimate; the others keep the study's values."""
    cal = run.calibration
    base, _ = scenario_from_dict(cal.study_tables, source=str(cal.config.study or cal.source))
    pinned = _pinned(run)
    params = [v for v in cal.params if v.name in pinned]
    if not params:
        return base
    spec = CalibrationSpec(paths=tuple(v.path for v in params), scales=tuple(v.scale for v in params), metrics=(),
                has_data=False, has_targets=False, final_only=False, rtol=1.0, atol=1.0, max_steps=1)
    return apply_values(base, jnp.asarray([run.estimate[v.name] for v in params]), spec)


def _prior_entry(run: CalibrationRun, name: str) -> tuple[dict, str]:
    """What a parameter the data cannot pin keeps: its normal prior from [calibrate.parameters],
    else the study's own [uncertain] entry, else a uniform over its box; (entry, why)."""
    par = run.parameters[name]
    if par["prior"] is not None:
        return {"dist": "normal", "mean": par["prior"]["mean"], "std": par["prior"]["std"]}, "its prior"
    study = run.calibration.study_uncertain
    if name in study and isinstance(study[name], dict):
        return dict(study[name]), "the study's distribution"
    return {"dist": "uniform", "low": par["low"], "high": par["high"]}, "uniform over its box"


def posterior_uncertain(run: CalibrationRun) -> tuple[dict, list[str]]:
    """The `[uncertain]` table: a normal per pinned parameter (mean x̂, std σ̂) with their
    `[uncertain.correlation]`; each parameter the data cannot pin (not identifiable, or on a
    bound) keeps its prior distribution (`_prior_entry`), independent of the others; the
    study's other `[uncertain]` entries are kept. **Returns** (table, the unpinned parameters)."""
    names = _pinned(run)
    out = [n for n in run.estimate if n not in names]
    study = {k: v for k, v in run.calibration.study_uncertain.items() if k != "correlation" and k not in run.estimate}
    table = {**study, **{n: {"dist": "normal", "mean": run.estimate[n], "std": run.std_error[n]} for n in names}}
    table.update({n: _prior_entry(run, n)[0] for n in out})
    if len(names) >= 2:
        R = np.array([[1.0 if a == b else float(run.correlation[a][b]) for b in names] for a in names])
        lam, V = np.linalg.eigh(0.5 * (R + R.T))
        if lam.min() < 1e-9:  # numerically singular (a near-null direction): the nearest valid matrix
            R = (V * np.maximum(lam, 1e-9)) @ V.T
            d = np.sqrt(np.diag(R))
            R = R / np.outer(d, d)
        np.fill_diagonal(R, 1.0)
        table["correlation"] = {"names": names, "matrix": [[float(v) for v in row] for row in 0.5 * (R + R.T)]}
    return table, out


def _toml_value(v) -> str:
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return repr(float(v)) if isinstance(v, float) else repr(v)


def posterior_text(run: CalibrationRun, source: str) -> str:
    table, left = posterior_uncertain(run)
    cal = run.calibration
    pinned = _pinned(run)
    est = ", ".join(f"{n} = {run.estimate[n]:.6g} {run.units[n]}" for n in pinned) or "none"
    study = (f"the study file {cal.config.study}" if cal.config.study else
             "the calibration file's scenario tables without its [simulation] (the paper's horizon and solver settings)")
    head = [f"Written by jaxfin {__version__} calibrate from {source}: the robustness study's scenario, {study},",
            f"at the estimate of the parameters the data pin ({est}), the experiments' own overrides not applied,",
            "and the fitted Gauss-Newton distribution as [uncertain] (normal, correlated). Run: jaxfin sweep --config THIS_FILE."]
    for n in left:
        why = "on its bound" if n in run.at_bound else "not identifiable from the data"
        head.append(f"{n} ({why}) keeps {_prior_entry(run, n)[1]}, not the estimate.")
    lines = [f"# {h}" for h in head] + [scenario_to_toml(posterior_scenario(run))]
    names = [n for n in table if n != "correlation"]
    if names:
        lines.append("[uncertain]")
        for n in names:
            d = table[n]
            lines.append(f"{n} = {{ " + ", ".join(f"{k} = {_toml_value(v)}" for k, v in d.items()) + " }")
        if "correlation" in table:
            c = table["correlation"]
            lines += ["", "[uncertain.correlation]", "names = [" + ", ".join(f'"{n}"' for n in c["names"]) + "]",
                      "matrix = [" + ", ".join("[" + ", ".join(repr(v) for v in row) + "]" for row in c["matrix"]) + "]"]
        lines.append("")
    return "\n".join(lines)


def write_outputs(run: CalibrationRun, out, source: str, *, posterior: bool = True) -> list[Path]:
    """Write `calibrate.json`, `calibrate.png` and (with `posterior`) `posterior.toml` into
    `out` (a stale `posterior.toml` there is removed otherwise); **returns** their paths."""
    paths = write_run_files(out, run, json_name=CALIBRATE_JSON, figure_name=CALIBRATE_FIGURE, plot=plot_calibration)
    p = Path(out) / POSTERIOR_TOML
    if not posterior:
        p.unlink(missing_ok=True)
        return paths
    atomic_write_bytes(p, posterior_text(run, source).encode())
    return paths + [p]
