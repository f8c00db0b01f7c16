"""The tuning figure of `jaxfin tune`: the loss per step against validation, and the nominal
θ(t) and u(t) before and after tuning."""

from __future__ import annotations

import warnings

import matplotlib as mpl
import numpy as np
from matplotlib.figure import Figure
from matplotlib.ticker import MaxNLocator

from .._io import write_figure
from .labels import quantity
from .style import STYLE, legend_below


def plot_tuning(run, path) -> None:
    """`run`: a `jaxfin.TuningRun`. (a) training loss per step with the validation loss before/after, (b) the nominal
    fin angle and (c) the nominal voltage at the initial and the tuned gains."""
    tr = run.trajectories
    t = np.asarray(tr.t)
    with mpl.rc_context(STYLE), warnings.catch_warnings(), np.errstate(all="ignore"):
        warnings.simplefilter("ignore", RuntimeWarning)
        fig = Figure(figsize=(12.0, 4.6), constrained_layout=True)
        axes = fig.subplots(1, 3)
        ax = axes[0]
        loss = np.asarray(run.loss_per_step, dtype=float)
        ax.plot(np.arange(loss.size), loss, "o-", ms=3, color="C0", label="training loss")
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        v0, v1 = run.validation["before"]["loss"], run.validation["after"]["loss"]
        ax.axhline(v0, color="0.5", ls=":", lw=1, label=f"validation before {v0:.4g}")
        ax.axhline(v1, color="C2", ls="--", lw=1, label=f"validation after {v1:.4g}")
        ax.set_xlabel("step")
        ax.set_ylabel("loss (normalized)")
        ax.set_title("(a) loss")
        legend_below(ax)
        ax = axes[1]
        mu0, mu1 = run.initial["mu"], run.tuned["mu"]
        ax.plot(t, np.rad2deg(tr.theta_before), color="0.4", lw=1.4, label=f"before (μ = {quantity(mu0, '1/s')})")
        ax.plot(t, np.rad2deg(tr.theta_after), color="C0", lw=1.6, label=f"tuned (μ = {quantity(mu1, '1/s')})")
        ax.axhline(np.rad2deg(tr.theta_cmd), color="0.4", lw=0.8, ls=":", label="command")
        ax.set_xlabel("time [s]")
        ax.set_ylabel("fin angle θ [deg]")
        ax.set_title("(b) nominal fin angle")
        legend_below(ax)
        ax = axes[2]
        ax.plot(t, tr.u_before, color="0.4", lw=1.4, label="before tuning")
        ax.plot(t, tr.u_after, color="C3", lw=1.6, label="tuned")
        ax.set_xlabel("time [s]")
        ax.set_ylabel("control voltage u [V]")
        ax.set_title("(c) nominal voltage")
        legend_below(ax)
        write_figure(path, fig)
