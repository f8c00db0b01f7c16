"""The co-design figure of `jaxfin codesign`: the objective, the constraints and the design
per iteration, and the nominal response (θ, u, field) of the initial and optimized designs."""

from __future__ import annotations

import math
import warnings

import matplotlib as mpl
import numpy as np
from matplotlib.figure import Figure
from matplotlib.ticker import MaxNLocator

from .._io import write_figure
from .style import STYLE


def plot_codesign(run, path) -> None:
    """`run`: a `jaxfin._codesign.CodesignRun`. (a) objective per step, (b) normalized
    constraints g_j per step (≤ 0: holds), (c) design trajectory in box coordinates,
    (d) nominal fin angle, (e) nominal voltage, (f) nominal field |u|/h_p, the field that
    holds the command at rest (dotted) and the limit."""
    h = run.history
    steps = np.arange(len(h))
    tr = run.trajectories
    with mpl.rc_context(STYLE), warnings.catch_warnings(), np.errstate(all="ignore"):
        warnings.simplefilter("ignore", RuntimeWarning)
        fig = Figure(figsize=(12.0, 6.4), constrained_layout=True)
        ax = fig.subplots(2, 3).ravel()
        obj = run.objective
        ax[0].plot(steps, [e["objective"] for e in h], "o-", ms=3, color="C0", label="training")
        ax[0].axhline(obj["final_val"], color="C2", ls="--", lw=1, label=f"validation, optimized {obj['final_val']:.4g}")
        ax[0].axhline(obj["initial_val"], color="0.5", ls=":", lw=1, label=f"validation, initial {obj['initial_val']:.4g}")
        ax[0].set_title(f"(a) objective: {obj['statistic']} {obj['name']} ({obj['direction']})")
        ax[0].set_xlabel("step")
        ax[0].legend()
        for name, c in run.constraints_train.items():
            g = [_normalized(e["constraints"][name], c) for e in h]
            ax[1].plot(steps, g, "o-", ms=3, label=f"{name} ({c['sense']} {c['limit']:.3g} {c['unit']})")
        ax[1].axhline(0.0, color="k", lw=0.8)
        if run.config.get("backoff", 0.0) > 0:
            ax[1].axhline(-run.config["backoff"], color="k", lw=0.8, ls=":", label=f"training back-off −{run.config['backoff']:g}")
        ax[1].set_title("(b) constraints g (≤ 0: holds), worst sample")
        ax[1].set_xlabel("step")
        ax[1].legend()
        for key, box in run.design_vars.items():
            x = np.asarray([e["design"][key] for e in h])
            z = np.log(x / box["low"]) / math.log(box["high"] / box["low"]) if box["scale"] == "log" else (x - box["low"]) / (box["high"] - box["low"])
            log = " (log)" if box["scale"] == "log" else ""
            ax[2].plot(steps, z, "o-", ms=3, label=f"{key}{log}: {run.initial[key]:.3g} → {run.design[key]:.3g} {box['unit']}")
        ax[2].set_ylim(-0.05, 1.05)
        ax[2].set_title("(c) design in its box (box coordinate z)")
        ax[2].set_xlabel("step")
        ax[2].set_ylabel("z ∈ [0, 1]")
        ax[2].legend()
        for a in ax[:3]:
            a.xaxis.set_major_locator(MaxNLocator(integer=True))
        t = np.asarray(tr.t)
        ax[3].plot(t, np.rad2deg(tr.theta_initial), color="0.4", lw=1.4, label="initial design")
        ax[3].plot(t, np.rad2deg(tr.theta_final), color="C0", lw=1.6, label="optimized design")
        ax[3].axhline(np.rad2deg(tr.theta_cmd), color="0.4", lw=0.8, ls=":", label="command")
        ax[3].set_title("(d) nominal fin angle")
        ax[3].set_ylabel("θ [deg]")
        ax[4].plot(t, tr.u_initial, color="0.4", lw=1.4, label="initial")
        ax[4].plot(t, tr.u_final, color="C3", lw=1.6, label="optimized")
        ax[4].set_title("(e) nominal voltage")
        ax[4].set_ylabel("u [V]")
        ax[5].plot(t, np.abs(tr.u_initial) / tr.h_p_initial / 1e6, color="0.4", lw=1.4, label=f"initial (h_p = {tr.h_p_initial * 1e3:.3g} mm)")
        ax[5].plot(t, np.abs(tr.u_final) / tr.h_p_final / 1e6, color="C3", lw=1.6, label=f"optimized (h_p = {tr.h_p_final * 1e3:.3g} mm)")
        for u_s, hp, color in ((tr.u_static_initial, tr.h_p_initial, "0.4"), (tr.u_static_final, tr.h_p_final, "C3")):
            ax[5].axhline(abs(u_s) / hp / 1e6, color=color, lw=0.9, ls=":", label=f"static hold of the command {abs(u_s) / hp / 1e6:.3g}")
        if math.isfinite(tr.field_max):
            ax[5].axhline(tr.field_max / 1e6, color="k", lw=0.8, ls="--", label=f"limit {tr.field_max / 1e6:.3g} kV/mm")
        ax[5].set_title("(f) nominal field |u|/h_p")
        ax[5].set_ylabel("field [kV/mm]")
        for a in ax[3:]:
            a.set_xlabel("time [s]")
            a.legend()
        write_figure(path, fig)


def _normalized(value: float, c: dict) -> float:
    """g = ±(value − limit)/scale (≤ 0: holds), as `jaxfin._codesign.problem.normalized`."""
    d = (value - c["limit"]) if c["sense"] == "<=" else (c["limit"] - value)
    return d / c["scale"]
