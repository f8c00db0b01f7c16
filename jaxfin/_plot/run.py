"""One drawing of a run, shared by the case figure (`case.py`) and the comparison (`compare.py`).

Each function draws one element of a `jaxfin.Solution` into an `Axes` on the solution's save
grid: the command θ_cmd(t) as the closed loop evaluated it (`Solution.theta_cmd_t`, the
scenario's schedule at every saved instant: steps and ramps included), the settling band about
the final command, θ(t), the applied voltage u(t), the law's unsaturated u_cmd(t) and the
limits ±u_max. `legend_outside` places a legend beside its axes, where it covers no data.
"""

from __future__ import annotations

import numpy as np
from matplotlib.axes import Axes

BAND = 0.02  # the settling band |θ − θ_cmd,f| ≤ 2 % |θ_cmd,f| (`jaxfin.Metrics.settling_time`)


def final_command_start(t: np.ndarray, cmd: np.ndarray) -> float:
    """The first saved instant from which θ_cmd(t) stays at its final value [s] (t[0] for a
    constant command): where the settling band about θ_cmd,f applies. Only the finite part
    counts (a failed solve's grid ends in NaN/inf)."""
    ok = np.isfinite(t) & np.isfinite(cmd)
    t, cmd = t[ok], cmd[ok]
    moving = np.flatnonzero(cmd != cmd[-1])
    return float(t[0] if moving.size == 0 else t[min(moving[-1] + 1, t.size - 1)])


def draw_command(ax: Axes, sol, *, band: bool = True) -> None:
    """θ_cmd(t) [deg] and, with `band`, the ±2 % settling band about the final command,
    from the instant the command reaches it (`final_command_start`) to the last instant."""
    t = np.asarray(sol.t)
    cmd = np.rad2deg(np.asarray(sol.theta_cmd_t))
    ok = np.isfinite(t) & np.isfinite(cmd)
    f = cmd[ok][-1] if ok.any() else np.nan
    constant = bool(np.all(cmd[ok] == f))
    label = f"command θ_cmd = {f:g}°" if constant else "command θ_cmd(t)"
    ax.plot(t, cmd, color="0.3", lw=1.0, ls=":", label=label, gid="command")
    if band and ok.any():
        t0 = final_command_start(t, cmd)
        ax.fill_between([t0, t[ok][-1]], f - BAND * abs(f), f + BAND * abs(f), color="0.5", alpha=0.15, lw=0,
                        label=f"±2 % band about {f:g}°", gid="band")


def draw_angle(ax: Axes, sol, *, color: str = "C0", label: str = "fin angle θ", lw: float = 1.8) -> None:
    """θ(t) [deg]."""
    ax.plot(np.asarray(sol.t), np.rad2deg(np.asarray(sol.theta)), color=color, lw=lw, label=label)


def saturates(sol) -> bool:
    """The run has a voltage limit (a finite `u_max`)."""
    return sol.u_max is not None and bool(np.isfinite(np.asarray(sol.u_max)))


def draw_voltage(ax: Axes, sol, *, color: str = "C3", label: str = "applied u", lw: float = 1.5, law: bool = True) -> None:
    """u(t) [V] applied to the plant and, with `law` and a voltage limit, the law's
    unsaturated u_cmd(t) (dashed, same colour)."""
    t = np.asarray(sol.t)
    ax.plot(t, np.asarray(sol.u), color=color, lw=lw, label=label, gid="u")
    if law and saturates(sol) and sol.u_cmd is not None:
        ax.plot(t, np.asarray(sol.u_cmd), color=color, lw=0.9, ls="--", alpha=0.8,
                label="law's u_cmd (unsaturated)", gid="u_cmd")


def draw_limits(ax: Axes, sol) -> None:
    """±u_max [V] (nothing without a limit)."""
    if saturates(sol):
        u_max = float(np.asarray(sol.u_max))
        for sgn in (1, -1):
            ax.axhline(sgn * u_max, color="k", lw=0.8, ls="-.", label=f"±u_max = ±{u_max:g} V" if sgn > 0 else "_nolegend_",
                       gid="u_max")


def legend_outside(ax: Axes, **kw) -> None:
    """The legend to the right of `ax`, outside the plotting area (constrained layout makes
    room for it)."""
    kw.setdefault("fontsize", 7.5)
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0, **kw)
