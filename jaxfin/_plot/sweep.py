"""The sweep's figures: θ(t), u(t) percentile envelopes and metric histograms.

Each takes a `jaxfin.SweepResult` or a sweep directory's `SweepView`: the envelope is fed
the percentiles per time point (`r.envelope()`, computed in streaming passes over the
chunks for a view), the histograms the three metric columns. `*_figure` builds the `matplotlib.figure.Figure`;
`plot_*` renders it as PNG bytes (`jaxfin._io.figure_bytes`) under the house `STYLE`, for
`jaxfin._sweep.write_outputs` to write atomically.
"""

from __future__ import annotations

import math

import matplotlib as mpl
import numpy as np
from matplotlib.figure import Figure
from matplotlib.ticker import MaxNLocator

from .._io import figure_bytes
from .._metrics import NOT_REACHED_NAN
from .style import STYLE

HIST_METRICS = ("settling_time", "peak_voltage", "ise_theta")
_HIST_LABELS = {"settling_time": "settling time [s]", "peak_voltage": "peak |u| [V]",
                "ise_theta": "ISE ∫(θ−θ_cmd)² dt [rad²·s]"}


def envelope_figure(r, title: str = "") -> Figure:
    # `r`: a `jaxfin.SweepResult` (duck-typed: the figures sit below the sweep).
    """θ(t) and u(t) percentile bands over the finished samples, the nominal on top (call
    under `matplotlib.rc_context(STYLE)`, as `plot_envelope` does)."""
    sel = r.finished
    t = r.t
    env = r.envelope()  # the 1, 5, 25, 50, 75, 95, 99th percentiles per time point (streamed)
    fig = Figure(figsize=(10.0, 4.0), constrained_layout=True)
    axes = fig.subplots(1, 2)
    for ax, q, nom, scale, label in (
        (axes[0], env["theta"], r.nominal["theta"], 180.0 / math.pi, "fin angle θ [deg]"),
        (axes[1], env["u"], r.nominal["u"], 1.0, "control voltage u [V]"),
    ):
        if np.any(sel):
            q = q * scale
            ax.fill_between(t, q[0], q[6], color="C0", alpha=0.15, lw=0, label="1–99 %")
            ax.fill_between(t, q[1], q[5], color="C0", alpha=0.25, lw=0, label="5–95 %")
            ax.fill_between(t, q[2], q[4], color="C0", alpha=0.4, lw=0, label="25–75 %")
            ax.plot(t, q[3], color="C0", lw=1.2, label="median")
        ax.plot(t, np.asarray(nom) * scale, color="k", lw=1.4, ls="--", label="nominal")
        ax.set_xlabel("time [s]")
        ax.set_ylabel(label)
        ax.legend(loc="best")
    axes[0].set_title(f"fin angle: {int(sel.sum())} of {r.n_samples} samples finished")
    axes[1].set_title("control input")
    if title:
        fig.suptitle(title)
    return fig


def histograms_figure(r, title: str = "") -> Figure:
    """Histograms of settling time, peak voltage and ISE; SPR-violating samples stacked in
    red (call under `matplotlib.rc_context(STYLE)`, as `plot_histograms` does)."""
    sel = r.finished
    fig = Figure(figsize=(12.0, 3.8), constrained_layout=True)
    axes = fig.subplots(1, len(HIST_METRICS))
    for ax, k in zip(axes, HIST_METRICS):
        x = r.metrics[k]
        fin = sel & np.isfinite(x)  # settling/rise: NaN when never reached (counted in the title)
        a, b = x[fin & r.spr_ok], x[fin & ~r.spr_ok]
        both = np.concatenate([a, b])
        if both.size:
            lo, hi = float(both.min()), float(both.max())
            edges = np.linspace(lo, hi if hi > lo else lo + 1.0, 41)
            ax.hist([a, b], bins=edges, stacked=True, color=["C0", "C3"],
                    label=[f"SPR ok ({a.size})", f"SPR violated ({b.size})"])
        nom = float(r.nominal["metrics"][k])
        if math.isfinite(nom):
            ax.axvline(nom, color="k", ls="--", lw=1.2, label="nominal")
        ax.set_xlabel(_HIST_LABELS.get(k, k))
        ax.set_ylabel("samples")
        ax.yaxis.set_major_locator(MaxNLocator(integer=True))
        if k in NOT_REACHED_NAN:
            n_nr = int(np.sum(sel & np.isnan(x)))
            if n_nr:
                ax.set_title(f"{n_nr} finished sample(s) never reach it within T (not shown)", fontsize=8)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(loc="best")
    n_bad = int(np.sum(~sel))
    fig.suptitle((title + ": " if title else "") + f"{int(sel.sum())} finished samples ({n_bad} excluded: unstable/failed/invalid)")
    return fig


def plot_envelope(r, title: str = "") -> bytes:
    """`envelope_figure` as PNG bytes, in the house style."""
    with mpl.rc_context(STYLE):
        return figure_bytes(envelope_figure(r, title))


def plot_histograms(r, title: str = "") -> bytes:
    """`histograms_figure` as PNG bytes, in the house style."""
    with mpl.rc_context(STYLE):
        return figure_bytes(histograms_figure(r, title))
