"""The single-run figure: the paper's Fig 2/3 layout (`jaxfin simulate`, `reproduce`)."""

from __future__ import annotations

import warnings

import matplotlib as mpl
import numpy as np
from matplotlib.figure import Figure

from .._closed_loop import Solution
from .._io import write_figure
from .style import STYLE


def paper_reading_target(t: np.ndarray, y_m: np.ndarray, mu: float, theta0: float) -> np.ndarray:
    """What θ is meant to follow in the "paper" reading: the solution of θ̇ + μθ = y_m
    (the controlled output y = θ̇ + μθ tracks y_m), θ(0) = θ0, exact for y_m piecewise
    linear on the grid (first-order hold) [rad]."""
    out = np.empty_like(y_m, dtype=float)
    out[0] = theta0
    for k in range(1, t.size):
        h = t[k] - t[k - 1]
        a = np.exp(-mu * h)
        slope = (y_m[k] - y_m[k - 1]) / h if h > 0 else 0.0
        # x' = y0 + s·τ − μx over one step, exactly.
        out[k] = a * out[k - 1] + (1 - a) / mu * (y_m[k - 1] - slope / mu) + slope * h / mu
    return out


def plot_case(sol: Solution, path, *, title: str, n_modes_shown: int = 4, reference: str | None = None, mu: float | None = None) -> None:
    """The paper's Fig 2/3 layout: fin angle with reference, voltage, modal coordinates, ν̂.

    In the "paper" reading (`reference="paper"`, with `mu`) panel (a) shows y_m/μ, the angle
    the reference model's output asks for, and the θ target θ̇ + μθ = y_m, which is what θ
    actually follows (time constant 1/μ); in the "angle" reading the reference angle θ_m.
    A failed solve's NaN panels are drawn empty, without console warnings. A run that diverged
    (`Solution.diverged`) gets a vertical line "diverged at t = … s" in every panel, at
    `t_stop`, over the full horizon [0, T]."""
    with warnings.catch_warnings(), np.errstate(all="ignore"):
        warnings.simplefilter("ignore", RuntimeWarning)
        warnings.simplefilter("ignore", UserWarning)
        _plot_case(sol, path, title=title, n_modes_shown=n_modes_shown, reference=reference, mu=mu)


def _plot_case(sol, path, *, title, n_modes_shown, reference, mu) -> None:
    t = np.asarray(sol.t)
    with mpl.rc_context(STYLE):
        fig = Figure(figsize=(9.0, 6.2), constrained_layout=True)
        axes = fig.subplots(2, 2, sharex=True)
        ax = axes[0, 0]
        ax.plot(t, np.rad2deg(np.asarray(sol.theta)), color="C0", lw=1.8, label="fin angle θ")
        if reference == "paper" and mu is not None:
            ax.plot(t, np.rad2deg(np.asarray(sol.theta_ref)), color="C1", lw=1.0, ls="--",
                    label="reference model output y_m/μ")
            target = paper_reading_target(t, np.asarray(sol.y_m), float(mu), float(np.asarray(sol.theta)[0]))
            ax.plot(t, np.rad2deg(target), color="C2", lw=1.2, ls="-.", label=f"θ target: θ̇ + μθ = y_m (1/μ = {1 / mu:.3g} s)")
        else:
            ax.plot(t, np.rad2deg(np.asarray(sol.theta_ref)), color="C1", lw=1.2, ls="--", label="reference θ_m")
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
        if sol.t_stop is not None and bool(np.asarray(sol.diverged)):
            mark_divergence(axes.ravel(), float(sol.t_stop), float(t[-1]))
        fig.suptitle(title)
        write_figure(path, fig)


DIVERGED_LABEL = "diverged at t = {:.4g} s"


def mark_divergence(axes, t_stop: float, T: float) -> None:
    """The divergence time of a run (`Solution.t_stop`) as a red vertical line in each panel,
    labelled in the first; the x-axis keeps the full horizon [0, T] [s]."""
    for i, ax in enumerate(axes):
        ax.axvline(t_stop, color="red", lw=1.2, ls="--", label=DIVERGED_LABEL.format(t_stop) if i == 0 else None)
        ax.set_xlim(0.0, T)
    axes[0].legend(loc="lower right")
