"""Figures (matplotlib, Agg backend: no display needed)."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ._closed_loop import Solution  # noqa: E402

STYLE = {
    "figure.dpi": 110,
    "axes.grid": True,
    "grid.alpha": 0.3,
    "axes.spines.top": False,
    "axes.spines.right": False,
    "font.size": 9,
    "axes.titlesize": 10,
    "legend.fontsize": 8,
    "legend.frameon": False,
}


def plot_case(sol: Solution, path, *, title: str, n_modes_shown: int = 4) -> None:
    """The paper's Fig 2/3 layout: fin angle with reference, voltage, modal coordinates, ν̂."""
    t = np.asarray(sol.t)
    with plt.rc_context(STYLE):
        fig, axes = plt.subplots(2, 2, figsize=(9.0, 6.2), sharex=True, constrained_layout=True)
        ax = axes[0, 0]
        ax.plot(t, np.rad2deg(np.asarray(sol.theta)), color="C0", lw=1.8, label="fin angle θ")
        ax.plot(t, np.rad2deg(np.asarray(sol.theta_ref)), color="C1", lw=1.2, ls="--", label="reference")
        cmd = float(np.rad2deg(np.asarray(sol.theta_cmd)))
        ax.axhline(cmd, color="0.4", lw=0.8, ls=":", label=f"command {cmd:g}°")
        ax.fill_between(t, 0.98 * cmd, 1.02 * cmd, color="0.5", alpha=0.12, lw=0, label="±2 % band")
        ax.set_ylabel("fin angle θ [deg]")
        ax.set_title("(a) fin angle")
        ax.legend(loc="lower right")

        ax = axes[0, 1]
        ax.plot(t, np.asarray(sol.u), color="C3", lw=1.5)
        ax.set_ylabel("control voltage u [V]")
        ax.set_title("(b) control input")

        ax = axes[1, 0]
        eta = np.asarray(sol.eta)
        for i in range(min(n_modes_shown, eta.shape[1])):
            scale = np.max(np.abs(eta[:, i])) or 1.0
            ax.plot(t, eta[:, i] / scale, lw=1.2, label=f"η{i + 1} / {scale:.2g}")
        ax.set_ylabel("modal coordinate (normalized)")
        ax.set_xlabel("time [s]")
        ax.set_title("(c) elastic modes")
        ax.legend(loc="lower right", ncol=2)

        ax = axes[1, 1]
        nu = np.asarray(sol.nu)
        labels = ("ν̂₁ (output feedback K_e)", "ν̂₂ (x_m gain S₂₁)", "ν̂₃ (u_m gain S₂₂)")
        for i in range(3):
            ax.plot(t, nu[:, i], lw=1.3, label=labels[i])
        ax.set_yscale("symlog", linthresh=10.0)
        ax.set_ylabel("adaptive parameters ν̂")
        ax.set_xlabel("time [s]")
        ax.set_title("(d) adaptive parameters")
        ax.legend(loc="best")
        fig.suptitle(title)
        fig.savefig(path)
        plt.close(fig)
