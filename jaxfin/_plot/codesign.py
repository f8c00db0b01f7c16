"""The co-design figure of `jaxfin codesign`: the objective, the constraints and the design
per iteration, and the nominal response (θ, u, field) of the initial and the returned design."""

from __future__ import annotations

import math
import warnings

import matplotlib as mpl
import numpy as np
from matplotlib.figure import Figure
from matplotlib.ticker import MaxNLocator

from .._io import write_figure
from .labels import OBJECTIVE_UNITS, quantity
from .style import STYLE, legend_below


def plot_codesign(run, path) -> None:
    """`codesign_figure(run)` written to `path` (PNG)."""
    write_figure(path, codesign_figure(run))


def codesign_figure(run) -> Figure:
    """`run`: a `jaxfin._codesign.CodesignRun`. (a) objective per step (its unit), (b)
    normalized constraints g_j = ±(value − limit)/scale per step (dimensionless, ≤ 0: holds),
    (c) design trajectory in box coordinates, (d) nominal fin angle, (e) nominal voltage, (f)
    nominal field |u|/h_p [MV/m], the field that holds the command at rest (dotted) and the
    limit. The initial design is dashed and drawn over the returned one (never hidden);
    every legend names the design and the unit, below its panel. Units as in the text
    output (SI, with a prefix)."""
    h = run.history
    steps = np.arange(len(h))
    tr = run.trajectories
    obj = run.objective
    unit = OBJECTIVE_UNITS.get(obj["name"], "")
    initial = dict(color="0.3", lw=1.3, ls="--", zorder=3)  # over the returned design's line
    final = dict(lw=1.8, zorder=2)
    with mpl.rc_context(STYLE), warnings.catch_warnings(), np.errstate(all="ignore"):
        warnings.simplefilter("ignore", RuntimeWarning)
        fig = Figure(figsize=(12.0, 8.4), constrained_layout=True)
        ax = fig.subplots(2, 3).ravel()
        ax[0].plot(steps, [e["objective"] for e in h], "o-", ms=3, color="C0", label="training, per step")
        sel = getattr(run, "selection", None)
        if sel and sel["step"] < len(h):  # the returned design is one of the plotted iterates
            k = sel["step"]
            ax[0].plot([k], [h[k]["objective"]], marker="*", ms=13, ls="none", color="C2", zorder=4,
                       label=f"returned design: {sel['what']} (training)")
        ax[0].axhline(obj["final_val"], color="C2", ls="-", lw=1.2, label=f"validation, returned design {quantity(obj['final_val'], unit, 4)}")
        ax[0].axhline(obj["initial_val"], color="0.3", ls="--", lw=1.2, label=f"validation, initial design {quantity(obj['initial_val'], unit, 4)}")
        ax[0].set_title(f"(a) objective: {obj['statistic']} {obj['name']} ({obj['direction']})")
        ax[0].set_xlabel("step")
        ax[0].set_ylabel(f"{obj['name']} [{unit or '-'}]")
        for name, c in run.constraints_train.items():
            g = [_normalized(e["constraints"][name], c) for e in h]
            ax[1].plot(steps, g, "o-", ms=3, label=f"{name}: (value − limit)/{quantity(c['scale'], c['unit'])}, "
                       f"limit {c['sense']} {quantity(c['limit'], c['unit'])}")
        ax[1].axhline(0.0, color="k", lw=0.8)
        if run.config.get("backoff", 0.0) > 0:
            ax[1].axhline(-run.config["backoff"], color="k", lw=0.8, ls=":", label=f"training back-off −{run.config['backoff']:g}")
        ax[1].set_title("(b) constraints g (≤ 0: holds), worst sample")
        ax[1].set_xlabel("step")
        ax[1].set_ylabel("g [-] (normalized)")
        for key, box in run.design_vars.items():
            x = np.asarray([e["design"][key] for e in h])
            z = np.log(x / box["low"]) / math.log(box["high"] / box["low"]) if box["scale"] == "log" else (x - box["low"]) / (box["high"] - box["low"])
            log = " (log)" if box["scale"] == "log" else ""
            ax[2].plot(steps, z, "o-", ms=3, label=f"{key}{log}: {quantity(run.initial[key], box['unit'], 4)} → "
                       f"{quantity(run.design[key], box['unit'], 4)}")
        ax[2].set_ylim(-0.05, 1.05)
        ax[2].set_title("(c) design in its box (box coordinate z)")
        ax[2].set_xlabel("step")
        ax[2].set_ylabel("z ∈ [0, 1]")
        for a in ax[:3]:
            a.xaxis.set_major_locator(MaxNLocator(integer=True))
        t = np.asarray(tr.t)
        ax[3].plot(t, np.rad2deg(tr.theta_final), color="C0", **final, label="returned design")
        ax[3].plot(t, np.rad2deg(tr.theta_initial), **initial, label="initial design")
        ax[3].axhline(np.rad2deg(tr.theta_cmd), color="0.4", lw=0.8, ls=":", label=f"command {quantity(np.rad2deg(tr.theta_cmd), 'deg')}")
        ax[3].set_title("(d) nominal fin angle")
        ax[3].set_ylabel("θ [deg]")
        ax[4].plot(t, tr.u_final, color="C3", **final, label="returned design")
        ax[4].plot(t, tr.u_initial, **initial, label="initial design")
        ax[4].set_title("(e) nominal voltage")
        ax[4].set_ylabel("u [V]")
        mvm = 1e-6  # V/m → MV/m
        ax[5].plot(t, np.abs(tr.u_final) / tr.h_p_final * mvm, color="C3", **final,
                   label=f"returned design (h_p = {quantity(tr.h_p_final, 'm')})")
        ax[5].plot(t, np.abs(tr.u_initial) / tr.h_p_initial * mvm, **initial,
                   label=f"initial design (h_p = {quantity(tr.h_p_initial, 'm')})")
        for which, u_s, hp, color in (("returned", tr.u_static_final, tr.h_p_final, "C3"),
                                      ("initial", tr.u_static_initial, tr.h_p_initial, "0.3")):
            ax[5].axhline(abs(u_s) / hp * mvm, color=color, lw=0.9, ls=":",
                          label=f"{which} design: static hold of the command {quantity(abs(u_s) / hp, 'V/m')}")
        if math.isfinite(tr.field_max):
            ax[5].axhline(tr.field_max * mvm, color="k", lw=0.8, ls="-.", label=f"limit {quantity(tr.field_max, 'V/m')}")
        ax[5].set_title("(f) nominal field |u|/h_p")
        ax[5].set_ylabel("field [MV/m]")
        for a in ax[3:]:
            a.set_xlabel("time [s]")
        for a in ax:
            legend_below(a)
    return fig


def _normalized(value: float, c: dict) -> float:
    """g = ±(value − limit)/scale (≤ 0: holds), as `jaxfin._codesign.problem.normalized`."""
    d = (value - c["limit"]) if c["sense"] == "<=" else (c["limit"] - value)
    return d / c["scale"]
