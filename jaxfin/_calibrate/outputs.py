"""The files of `jaxfin calibrate`: `calibrate.json` (`CalibrationRun.to_dict()`),
`calibrate.png` and `posterior.toml` (the scenario at the estimate with the fitted
distribution as an `[uncertain]` table: `jaxfin sweep --config DIR/posterior.toml` is the
calibrated robustness study). Not imported by `jaxfin._calibrate` itself: it draws."""

from __future__ import annotations

import math
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from .._study.param_box import apply_values
from .._io import atomic_write_bytes, scenario_to_toml, write_run_files
from .._plot.calibrate import plot_calibration
from .._version import __version__
from .problem import CalibrationSpec
from .result import CalibrationRun

CALIBRATE_JSON = "calibrate.json"
CALIBRATE_FIGURE = "calibrate.png"
POSTERIOR_TOML = "posterior.toml"


def posterior_scenario(run: CalibrationRun):
    """The base scenario (the file's tables, without the experiments' overrides) at the estimate."""
    cal = run.calibration
    spec = CalibrationSpec(paths=tuple(v.path for v in cal.params), scales=tuple(v.scale for v in cal.params), metrics=(),
                has_data=False, has_targets=False, final_only=False, rtol=1.0, atol=1.0, max_steps=1)
    return apply_values(cal.base, jnp.asarray([run.estimate[n] for n in run.estimate]), spec)


def posterior_uncertain(run: CalibrationRun) -> tuple[dict, list[str]]:
    """The `[uncertain]` table of the fitted distribution: a normal per identifiable parameter
    (mean x̂, std σ̂) and their `[uncertain.correlation]`; **returns** (table, the parameters
    left out: not identifiable or on a bound, fixed at the estimate)."""
    names = [n for n in run.estimate if run.std_error[n] is not None and run.std_error[n] > 0]
    out = [n for n in run.estimate if n not in names]
    table = {n: {"dist": "normal", "mean": run.estimate[n], "std": run.std_error[n]} for n in names}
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


def posterior_text(run: CalibrationRun, source: str) -> str:
    table, left = posterior_uncertain(run)
    est = ", ".join(f"{n} = {v:.6g} {run.units[n]}" for n, v in run.estimate.items())
    head = [f"Written by jaxfin {__version__} calibrate from {source}: the scenario at the estimate ({est})",
            "(the file's scenario tables; the experiments' own overrides are not applied) and the fitted",
            "Gauss-Newton distribution as [uncertain] (normal, correlated). Run: jaxfin sweep --config THIS_FILE."]
    if left:
        head.append(f"Fixed at the estimate, not drawn (not identifiable or on a bound): {', '.join(left)}.")
    if not table:
        head.append("No parameter is identifiable: there is no [uncertain] table.")
    lines = [f"# {h}" for h in head] + [scenario_to_toml(posterior_scenario(run))]
    names = [n for n in table if n != "correlation"]
    if names:
        lines.append("[uncertain]")
        for n in names:
            d = table[n]
            lines.append(f'{n} = {{ dist = "normal", mean = {d["mean"]!r}, std = {d["std"]!r} }}')
        if "correlation" in table:
            c = table["correlation"]
            lines += ["", "[uncertain.correlation]", "names = [" + ", ".join(f'"{n}"' for n in c["names"]) + "]",
                      "matrix = [" + ", ".join("[" + ", ".join(repr(v) for v in row) + "]" for row in c["matrix"]) + "]"]
        lines.append("")
    return "\n".join(lines)


def write_outputs(run: CalibrationRun, out, source: str) -> list[Path]:
    """Write `calibrate.json`, `calibrate.png` and `posterior.toml` into `out`; **returns** their paths."""
    paths = write_run_files(out, run, json_name=CALIBRATE_JSON, figure_name=CALIBRATE_FIGURE, plot=plot_calibration)
    p = Path(out) / POSTERIOR_TOML
    atomic_write_bytes(p, posterior_text(run, source).encode())
    return paths + [p]
