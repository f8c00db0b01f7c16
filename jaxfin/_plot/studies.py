"""The figures of the sensitivity and worst-case studies (`jaxfin sensitivity`, `jaxfin worst-case`)."""

from __future__ import annotations

import math

import matplotlib as mpl
import numpy as np
from matplotlib.figure import Figure

from .style import STYLE


def sensitivity_figure(r: SensitivityResult) -> Figure:
    """Bar charts of S1 and ST with their 95 % CIs (and the DGSM bound), one panel per metric ."""
    with mpl.rc_context(STYLE):
        fig = Figure(figsize=(3.2 * len(r.metrics) + 0.5, 3.4), constrained_layout=True)
        axes = fig.subplots(1, len(r.metrics), squeeze=False)[0]
        pos = np.arange(len(r.names))
        for ax, m in zip(axes, r.metrics):
            for off, key, color in ((-0.2, "S1", "C0"), (0.2, "ST", "C1")):
                e = [r.indices[m][n] for n in r.names]
                v = np.array([np.nan if x[key] is None else x[key] for x in e])
                lo = np.array([np.nan if x[key + "_ci"][0] is None else x[key + "_ci"][0] for x in e])
                hi = np.array([np.nan if x[key + "_ci"][1] is None else x[key + "_ci"][1] for x in e])
                err = np.abs(np.stack([v - lo, hi - v]))
                ax.bar(pos + off, v, 0.4, yerr=err, color=color, capsize=3, label=key)
            b = np.array([np.nan if r.indices[m][n]["st_bound"] is None else r.indices[m][n]["st_bound"] for n in r.names])
            if np.isfinite(b).any():
                ax.plot(pos + 0.2, np.minimum(b, 1.05), "k_", ms=14, mew=2, label="DGSM bound on ST")
            ax.set_xticks(pos, r.names)
            ax.set_ylim(-0.05, 1.1)
            ax.set_title(f"{m} ({r.dropped[m]} rows dropped)" if r.dropped[m] else m)
        axes[0].set_ylabel("Sobol index")
        axes[0].legend(loc="upper right")
        fig.suptitle(f"Sobol indices, N = {r.n_base} ({r.n_runs} runs), bars: 95 % bootstrap CI")
        return fig


def worst_case_figure(r: WorstCaseResult) -> Figure:
    """θ(t) and u(t) of the worst point against the nominal ."""
    with mpl.rc_context(STYLE):
        fig = Figure(figsize=(10.0, 3.8), constrained_layout=True)
        axes = fig.subplots(1, 2)
        for ax, worst, nom, scale, label in ((axes[0], r.theta, r.nominal_theta, 180 / math.pi, "fin angle θ [deg]"),
                                             (axes[1], r.u, r.nominal_u, 1.0, "control voltage u [V]")):
            ax.plot(r.t, nom * scale, "k--", lw=1.3, label="nominal")
            ax.plot(r.t, worst * scale, "C3", lw=1.3, label=f"worst {r.metric} ({r.status})")
            ax.set_xlabel("time [s]")
            ax.set_ylabel(label)
            ax.legend(loc="best")
        pars = ", ".join(f"{k} = {v:.4g}" for k, v in r.params.items())
        fig.suptitle(f"{r.direction} {r.metric} = {r.value:.4g} (Monte Carlo best {r.mc_best:.4g}); {pars}", fontsize=9)
        return fig
