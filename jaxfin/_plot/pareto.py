"""The figure of a co-design Pareto study (`jaxfin codesign --pareto`): the best objective
against the swept limit, and the design that gives it."""

from __future__ import annotations

import math
import warnings

import matplotlib as mpl
import numpy as np
from matplotlib.figure import Figure

from .._io import write_figure
from .style import STYLE

# Limits drawn in a friendlier unit: (factor, unit) — a field in kV/mm rather than V/m.
_DISPLAY = {"V/m": (1e-6, "kV/mm")}


def pareto_figure(run) -> Figure:
    """`run`: a `jaxfin._codesign.ParetoRun` (complete or partial). (a) the objective of
    each point's returned design against the limit: validation (the held-out estimate; ●
    feasible on every validation sample, joined: the front; ✕ not) and training (the
    selection criterion, dashed), each point labelled with its limiting constraints; (b) the design variables in
    their boxes (box coordinate z ∈ [0, 1], so that every variable shares the axis)."""
    pts = sorted(run.points, key=lambda p: p.limit)
    factor, unit = _DISPLAY.get(run.unit, (1.0, run.unit))
    x = np.asarray([p.limit for p in pts]) * factor
    feas = np.asarray([p.feasible for p in pts], dtype=bool)
    with mpl.rc_context(STYLE), warnings.catch_warnings(), np.errstate(all="ignore"):
        warnings.simplefilter("ignore", RuntimeWarning)
        fig = Figure(figsize=(11.0, 4.4), constrained_layout=True)
        ax = fig.subplots(1, 2)
        obj = run.objective
        f_val = np.asarray([p.objective["val"] for p in pts], dtype=float)
        f_tr = np.asarray([p.objective["train"] for p in pts], dtype=float)
        ax[0].plot(x, f_tr, "--", color="0.5", lw=1.0, marker=".", label="training (selection criterion)")
        ax[0].plot(x[feas], f_val[feas], "-", color="C0", lw=1.2)  # the front: feasible points only
        ax[0].plot(x[feas], f_val[feas], "o", color="C0", ms=6, label="validation, feasible")
        ax[0].plot(x[~feas], f_val[~feas], "x", color="C3", ms=8, mew=2, label="validation, NOT feasible")
        for xi, fi, p in zip(x, f_val, pts):
            if math.isfinite(fi):
                ax[0].annotate(", ".join(p.limiting) or "none", (xi, fi), textcoords="offset points", xytext=(4, 6),
                               fontsize=7, color="0.3")
        ax[0].set_xlabel(f"{run.limit} [{unit}]")
        ax[0].set_ylabel(f"{obj['statistic']} {obj['name']}")
        ax[0].set_title(f"(a) best objective ({obj['direction']}) vs the {run.limit} limit; labels: limiting constraints")
        ax[0].legend()
        for key, box in run.design_vars.items():
            v = np.asarray([p.design[key] for p in pts], dtype=float)
            if box["scale"] == "log":
                z = np.log(v / box["low"]) / math.log(box["high"] / box["low"])
            else:
                z = (v - box["low"]) / (box["high"] - box["low"])
            log = ", log" if box["scale"] == "log" else ""
            ax[1].plot(x, z, "o-", ms=4, label=f"{key} ∈ [{box['low']:.3g}, {box['high']:.3g}] {box['unit']}{log}")
        ax[1].set_ylim(-0.05, 1.05)
        ax[1].set_xlabel(f"{run.limit} [{unit}]")
        ax[1].set_ylabel("box coordinate z ∈ [0, 1]")
        ax[1].set_title("(b) the design of each point")
        ax[1].legend()
        if not run.complete:
            fig.suptitle(f"{len(run.points)} of {run.pareto['n']} points (study not finished)")
    return fig


def plot_pareto(run, path) -> None:
    """Write `pareto_figure(run)` as a PNG at `path`."""
    write_figure(path, pareto_figure(run))
