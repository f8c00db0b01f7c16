"""The comparison figure of `jaxfin compare`: several adaptive laws on one scenario.

The command θ_cmd(t), its settling band, θ(t), u(t) and ±u_max are drawn by `run.py`, as
in the single-run figure (`case.py`).
"""

from __future__ import annotations

import warnings

import matplotlib as mpl
import numpy as np
from matplotlib.figure import Figure

from .._io import write_figure
from .run import draw_angle, draw_command, draw_limits, draw_voltage, legend_outside, saturates
from .style import STYLE


def plot_compare(sols: dict, path, *, title: str) -> None:
    """`compare_figure(sols, title=title)` written to `path`."""
    write_figure(path, compare_figure(sols, title=title))


def compare_figure(sols: dict, *, title: str) -> Figure:
    """θ(t) with the command (and α(t) when it varies), u(t) with ±u_max, ν̂₁ and ν̂₂, ν̂₃:
    one colour per law of `jaxfin compare` (`sols`: name -> `jaxfin.Solution`, one scenario)."""
    with mpl.rc_context(STYLE), warnings.catch_warnings(), np.errstate(all="ignore"):
        warnings.simplefilter("ignore", RuntimeWarning)
        fig = Figure(figsize=(12.0, 6.6), constrained_layout=True)
        axes = fig.subplots(2, 2, sharex=True)
        first = next(iter(sols.values()))
        t = np.asarray(first.t)
        ax = axes[0, 0]
        for i, (name, s) in enumerate(sols.items()):
            draw_angle(ax, s, color=f"C{i}", label=name, lw=1.4)
        draw_command(ax, first)
        alpha = np.asarray(first.alpha_deg)
        maneuver = bool(np.all(np.isfinite(alpha)))
        if maneuver:
            tw = ax.twinx()
            tw.plot(t, alpha, color="0.6", lw=0.9, ls="-.")
            tw.set_ylabel("α(t) [deg]", color="0.45")
            tw.grid(False)
            ax.plot([], [], color="0.6", lw=0.9, ls="-.", label="angle of attack α(t)\n(right axis)")
        ax.set_ylabel("fin angle θ [deg]")
        ax.set_title("(a) fin angle")
        # The legend beyond the twin axis' ticks and label, if any.
        ax.legend(loc="upper left", bbox_to_anchor=(1.2 if maneuver else 1.01, 1.0), borderaxespad=0.0, fontsize=7.5)

        ax = axes[0, 1]
        for i, (name, s) in enumerate(sols.items()):
            draw_voltage(ax, s, color=f"C{i}", label=name, lw=1.3, law=False)
        draw_limits(ax, next((s for s in sols.values() if saturates(s)), first))  # one scenario: one limit
        ax.set_ylabel("applied voltage u [V]")
        ax.set_title("(b) control input" + (" (saturated)" if any(saturates(s) for s in sols.values()) else ""))
        legend_outside(ax)

        ax = axes[1, 0]
        for i, (name, s) in enumerate(sols.items()):
            ax.plot(t, np.asarray(s.nu)[:, 0], color=f"C{i}", lw=1.3)
        ax.set_ylabel("ν̂₁ (output-feedback gain) [V·s/rad]")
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
    return fig
