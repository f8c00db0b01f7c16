"""The comparison figure of `jaxfin compare`: several adaptive laws on one scenario."""

from __future__ import annotations

import warnings

import matplotlib as mpl
import numpy as np
from matplotlib.figure import Figure

from .._io import write_figure
from .style import STYLE


def plot_compare(sols: dict, path, *, title: str) -> None:
    """θ(t) with the command (and α(t) when it varies), u(t) with ±u_max, ν̂₁ and ν̂₂, ν̂₃:
    one colour per law of `jaxfin compare`."""
    with mpl.rc_context(STYLE), warnings.catch_warnings(), np.errstate(all="ignore"):
        warnings.simplefilter("ignore", RuntimeWarning)
        fig = Figure(figsize=(10.0, 6.6), constrained_layout=True)
        axes = fig.subplots(2, 2, sharex=True)
        first = next(iter(sols.values()))
        t = np.asarray(first.t)
        ax = axes[0, 0]
        ax.plot(t, np.rad2deg(np.asarray(first.theta_cmd_t)), color="0.3", lw=1.0, ls=":", label="command θ_cmd(t)")
        for i, (name, s) in enumerate(sols.items()):
            ax.plot(t, np.rad2deg(np.asarray(s.theta)), color=f"C{i}", lw=1.4, label=name)
        alpha = np.asarray(first.alpha_deg)
        if np.all(np.isfinite(alpha)):
            tw = ax.twinx()
            tw.plot(t, alpha, color="0.6", lw=0.9, ls="-.")
            tw.set_ylabel("angle of attack α(t) [deg] (grey dash-dot)", color="0.45")
            tw.grid(False)
        ax.set_ylabel("fin angle θ [deg]")
        ax.set_title("(a) fin angle")
        ax.legend(loc="lower left", fontsize=7)

        ax = axes[0, 1]
        u_max = float(np.asarray(first.u_max))
        for i, (name, s) in enumerate(sols.items()):
            ax.plot(t, np.asarray(s.u), color=f"C{i}", lw=1.3)
        if np.isfinite(u_max):
            for sgn in (1, -1):
                ax.axhline(sgn * u_max, color="k", lw=0.8, ls="--")
            ax.text(t[-1], u_max, " ±u_max", va="bottom", ha="right", fontsize=7)
        ax.set_ylabel("applied voltage u [V]")
        ax.set_title("(b) control input (saturated)")

        ax = axes[1, 0]
        for i, (name, s) in enumerate(sols.items()):
            ax.plot(t, np.asarray(s.nu)[:, 0], color=f"C{i}", lw=1.3)
        ax.set_ylabel("ν̂₁ (output-feedback gain)")
        ax.set_xlabel("time [s]")
        ax.set_title("(c) adaptive parameter ν̂₁")

        ax = axes[1, 1]
        for i, (name, s) in enumerate(sols.items()):
            nu = np.asarray(s.nu)
            ax.plot(t, nu[:, 1], color=f"C{i}", lw=1.3)
            ax.plot(t, nu[:, 2], color=f"C{i}", lw=1.0, ls="--")
        ax.set_ylabel("ν̂₂ (solid), ν̂₃ (dashed)")
        ax.set_xlabel("time [s]")
        ax.set_title("(d) feed-forward gains ν̂₂, ν̂₃")
        fig.suptitle(title)
        write_figure(path, fig)
