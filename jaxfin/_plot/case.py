"""The single-run figure: the paper's Fig 2/3 layout (`jaxfin simulate`, `reproduce`).

`case_figure` builds it, one function per panel (`_angle_panel`, `_voltage_panel`,
`_modes_panel`, `_gains_panel`, each drawing into its `Axes`: a marker for an event of the
run goes into the panel functions or on `fig.axes` afterwards); `plot_case` writes it. The
command, θ, u, u_cmd and ±u_max are drawn by `run.py`, as in `jaxfin compare`'s figure.
"""

from __future__ import annotations

import warnings

import matplotlib as mpl
import numpy as np
from matplotlib.figure import Figure

from .._closed_loop import Solution
from .._io import write_figure
from .._modal import ModalModel
from .run import draw_angle, draw_command, draw_limits, draw_voltage, legend_outside, saturates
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


def plot_case(sol: Solution, path, **kwargs) -> None:
    """`case_figure(sol, **kwargs)` written to `path`."""
    write_figure(path, case_figure(sol, **kwargs))


def case_figure(sol: Solution, *, title: str, n_modes_shown: int = 4, reference: str | None = None,
                mu: float | None = None, modal: ModalModel | None = None) -> Figure:
    """The paper's Fig 2/3 layout: (a) fin angle with the command θ_cmd(t) and the reference,
    (b) voltage (with u_cmd and ±u_max under a limit), (c) modal coordinates, (d) ν̂.

    In the "paper" reading (`reference="paper"`, with `mu`) panel (a) shows y_m/μ, the angle
    the reference model's output asks for, and the θ target θ̇ + μθ = y_m, which is what θ
    actually follows (time constant 1/μ); in the "angle" reading the reference angle θ_m.
    With `modal` (the scenario's `ModalModel`) panel (c) shows each mode's share of the fin
    angle, c₀ᵢηᵢ [deg]; without it ηᵢ in mass-normalized units [√kg·m]. A failed solve's NaN
    panels are drawn empty, without console warnings. A run that diverged
    (`Solution.diverged`) gets a vertical line "diverged at t = … s" in every panel, at
    `t_stop`, over the full horizon [0, T]."""
    with mpl.rc_context(STYLE), warnings.catch_warnings(), np.errstate(all="ignore"):
        warnings.simplefilter("ignore", RuntimeWarning)
        warnings.simplefilter("ignore", UserWarning)
        fig = Figure(figsize=(12.0, 6.6), constrained_layout=True)
        axes = fig.subplots(2, 2, sharex=True)
        _angle_panel(axes[0, 0], sol, reference, mu)
        _voltage_panel(axes[0, 1], sol)
        _modes_panel(axes[1, 0], sol, n_modes_shown, modal)
        _gains_panel(axes[1, 1], sol, reference)
        for ax in axes[1]:
            ax.set_xlabel("time [s]")
        if sol.t_stop is not None and bool(np.asarray(sol.diverged)):
            mark_divergence(axes.ravel(), float(sol.t_stop), float(np.asarray(sol.t)[-1]))
        fig.suptitle(title)
    return fig


def _angle_panel(ax, sol, reference, mu) -> None:
    t = np.asarray(sol.t)
    draw_angle(ax, sol)
    if reference == "paper" and mu is not None:
        ax.plot(t, np.rad2deg(np.asarray(sol.theta_ref)), color="C1", lw=1.0, ls="--", label=r"reference output $y_m$/μ")
        target = paper_reading_target(t, np.asarray(sol.y_m), float(mu), float(np.asarray(sol.theta)[0]))
        ax.plot(t, np.rad2deg(target), color="C2", lw=1.2, ls="-.", label=f"θ target: θ̇ + μθ = $y_m$\n(1/μ = {1 / mu:.3g} s)")
    else:
        ax.plot(t, np.rad2deg(np.asarray(sol.theta_ref)), color="C1", lw=1.2, ls="--", label=r"reference $\theta_m$")
    draw_command(ax, sol)
    ax.set_ylabel("fin angle θ [deg]")
    ax.set_title("(a) fin angle")
    legend_outside(ax)


def _voltage_panel(ax, sol) -> None:
    draw_voltage(ax, sol)
    draw_limits(ax, sol)
    ax.set_ylabel("control voltage u [V]")
    ax.set_title("(b) control input" + (" (saturated)" if saturates(sol) else ""))
    legend_outside(ax)


def _modes_panel(ax, sol, n_modes_shown, modal) -> None:
    """One strip per mode, each scaled to its own peak and offset so that none hides another;
    the tick label of a strip gives the mode, its ω and the peak the strip's ±0.45 spans."""
    eta = np.asarray(sol.eta)
    k = min(n_modes_shown, eta.shape[1])
    ticks, labels = [], []
    for i in range(k):
        if modal is not None:
            x, unit = np.rad2deg(np.asarray(modal.c0)[i] * eta[:, i]), "°"
        else:
            x, unit = eta[:, i], " √kg·m"
        peak = float(np.nanmax(np.abs(x))) if np.isfinite(x).any() else 0.0
        off = float(k - 1 - i)
        ax.plot(np.asarray(sol.t), off + 0.45 * x / (peak or 1.0), color=f"C{i}", lw=1.1)
        ax.axhline(off, color="0.7", lw=0.5)
        omega = "" if modal is None else f"\nω = {float(np.asarray(modal.omega)[i]):.4g} rad/s"
        ticks.append(off)
        labels.append(f"mode {i + 1}{omega}\npeak {peak:.3g}{unit}")
    ax.set_yticks(ticks, labels, fontsize=7)
    ax.set_ylim(-0.6, k - 0.4)
    ax.grid(False, axis="y")
    ax.set_ylabel("share of θ, c₀ᵢηᵢ (each to its peak)" if modal is not None else "ηᵢ (each to its peak)")
    ax.set_title("(c) elastic modes")


def _gains_panel(ax, sol, reference) -> None:
    """ν̂ with their units: u [V] = ν̂ᵀΦ, Φ = (ỹ [rad/s], x_m, u_m), with x_m, u_m in rad/s
    in the "paper" reading (u_m = μθ_cmd) and in rad in the "angle" reading (u_m = θ_cmd)."""
    ff = "V/rad" if reference == "angle" else "V·s/rad"
    labels = ("ν̂₁ (output feedback) [V·s/rad]", f"ν̂₂ ($x_m$ gain) [{ff}]", f"ν̂₃ ($u_m$ gain) [{ff}]")
    nu = np.asarray(sol.nu)
    for i in range(3):
        ax.plot(np.asarray(sol.t), nu[:, i], lw=1.3, label=labels[i])
    ax.set_yscale("symlog", linthresh=10.0)
    ax.set_ylabel(f"adaptive gains ν̂ [V·s/rad{', V/rad' if ff == 'V/rad' else ''}]")
    ax.set_title("(d) adaptive parameters")
    legend_outside(ax)


DIVERGED_LABEL = "diverged at t = {:.4g} s"


def mark_divergence(axes, t_stop: float, T: float) -> None:
    """The divergence time of a run (`Solution.t_stop`) as a red vertical line in each panel,
    labelled in the first (its legend redrawn outside the axes); the x-axis keeps the full
    horizon [0, T] [s]."""
    for i, ax in enumerate(axes):
        ax.axvline(t_stop, color="red", lw=1.2, ls="--", label=DIVERGED_LABEL.format(t_stop) if i == 0 else None)
        ax.set_xlim(0.0, T)
    legend_outside(axes[0])
