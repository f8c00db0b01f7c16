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
from matplotlib.ticker import MaxNLocator, ScalarFormatter

from .._io import figure_bytes
from .._metrics import NOT_REACHED_NAN
from .labels import param_unit, si_unit
from .style import STYLE

HIST_METRICS = ("settling_time", "peak_voltage", "ise_theta")
_HIST_LABELS = {"settling_time": "settling time [s]", "peak_voltage": "peak |u| [V]",
                "ise_theta": r"ISE ∫(θ − $\theta_\mathrm{cmd}$)² dt [rad²·s]"}


PERCENTILES = (1, 5, 25, 50, 75, 95, 99)


def set_xlabel_with_offset(ax, label: str) -> None:
    """`ax.set_xlabel(label)`, with the tick labels' common factor and offset (matplotlib's
    offset text, e.g. "1e−9+1.547e−4" for values that differ in the 9th digit) moved into the
    label's second line instead of being drawn over it at the axis' end. Call after the data
    (the ticks follow the view limits)."""
    fmt = ScalarFormatter(useMathText=True)
    ax.xaxis.set_major_formatter(fmt)
    fmt.set_locs(ax.xaxis.get_majorticklocs())
    if not fmt.get_offset():
        ax.set_xlabel(label)
        return
    ax.xaxis.offsetText.set_visible(False)
    parts = [rf"$\times 10^{{{fmt.orderOfMagnitude}}}$"] if fmt.orderOfMagnitude else []
    if fmt.offset:
        parts.append(f"{'+' if fmt.offset > 0 else '−'} {abs(fmt.offset):.10g}")
    ax.set_xlabel(f"{label}\nvalue = tick {' '.join(parts)}")


def _bands(ax, t, q) -> None:
    """The 1–99, 5–95, 25–75 % bands and the median from the percentiles `q` (7, n_t) of
    `jaxfin._sweep.ENVELOPE_PERCENTILES`, 1 … 99 % (nothing for None: no finished samples)."""
    if q is None:
        return
    ax.fill_between(t, q[0], q[6], color="C0", alpha=0.15, lw=0, label="1–99 %")
    ax.fill_between(t, q[1], q[5], color="C0", alpha=0.25, lw=0, label="5–95 %")
    ax.fill_between(t, q[2], q[4], color="C0", alpha=0.4, lw=0, label="25–75 %")
    ax.plot(t, q[3], color="C0", lw=1.2, label="median")


def envelope_figure(r, title: str = "") -> Figure:
    # `r`: a `jaxfin.SweepResult` (duck-typed: the figures sit below the sweep).
    """θ(t) and u(t) percentile bands over the finished samples with the nominal on top (top
    row), and the same bands of the deviations θ − θ_nom, u − u_nom from the nominal (bottom
    row), where a spread small against the signal stays visible. One legend, below. (Call
    under `matplotlib.rc_context(STYLE)`, as `plot_envelope` does.)"""
    sel = r.finished
    t = r.t
    env = r.envelope()  # the 1, 5, 25, 50, 75, 95, 99th percentiles per time point (streamed)
    fig = Figure(figsize=(10.0, 6.6), constrained_layout=True)
    axes = fig.subplots(2, 2, sharex=True)
    for j, (q, nom, scale, what, unit) in enumerate((
        (env["theta"], r.nominal["theta"], 180.0 / math.pi, "fin angle θ", "deg"),
        (env["u"], r.nominal["u"], 1.0, "control voltage u", "V"),
    )):
        q = np.asarray(q) * scale if np.any(sel) else None
        nom = np.asarray(nom) * scale
        ax = axes[0, j]
        _bands(ax, t, q)
        ax.plot(t, nom, color="k", lw=1.4, ls="--", label="nominal")
        ax.set_ylabel(f"{what} [{unit}]")
        ax = axes[1, j]
        # The percentiles of θ − θ_nom are those of θ less θ_nom (a shift at each time point).
        _bands(ax, t, None if q is None else q - nom)
        ax.axhline(0.0, color="k", lw=1.4, ls="--")
        sym = what.split()[-1]
        ax.set_ylabel(rf"{sym} − {sym}$_\mathrm{{nominal}}$ [{unit}]")
        ax.set_xlabel("time [s]")
    axes[0, 0].set_title(f"fin angle: {int(sel.sum())} of {r.n_samples} samples finished")
    axes[0, 1].set_title("control input")
    axes[1, 0].set_title("fin angle: deviation from the nominal")
    axes[1, 1].set_title("control input: deviation from the nominal")
    fig.legend(*axes[0, 0].get_legend_handles_labels(), loc="outside lower center", ncol=5)
    if title:
        fig.suptitle(title)
    return fig


HIST_MAX_BINS = 40


def hist_bins(x: np.ndarray) -> int:
    """The number of bins for the samples `x`: the Freedman–Diaconis width 2·IQR·n^(−1/3)
    (the square-root rule when the IQR is 0), capped at √n and at `HIST_MAX_BINS`."""
    x = np.asarray(x, dtype=float)
    n = x.size
    span = float(x.max() - x.min()) if n else 0.0
    if n < 2 or span == 0.0:
        return 1
    cap = min(math.ceil(math.sqrt(n)), HIST_MAX_BINS)
    q75, q25 = np.percentile(x, [75, 25])
    width = 2.0 * (q75 - q25) * n ** (-1.0 / 3.0)
    k = math.ceil(span / width) if width > 0 else cap
    return max(1, min(k, cap))


def histograms_figure(r, title: str = "") -> Figure:
    """Top row: histograms of settling time, peak voltage and ISE, SPR-violating samples
    stacked in red. Bottom row, the sweep's SPR verdict: (d) the histogram of the SPR margin
    μ* − μ [1/s] of every sample with a stable plant (left of 0: violated) and (e) the margin
    against ζ (μ* = min 2ζᵢωᵢ is proportional to ζ, eq 28), or against the first uncertain
    parameter when ζ is not one. Bins from the number of samples (`hist_bins`); each legend
    above its panel (call under `matplotlib.rc_context(STYLE)`, as `plot_histograms` does)."""
    sel = r.finished
    fig = Figure(figsize=(12.0, 7.6), constrained_layout=True)
    gs = fig.add_gridspec(2, len(HIST_METRICS))
    axes = [fig.add_subplot(gs[0, i]) for i in range(len(HIST_METRICS))]
    for ax, k in zip(axes, HIST_METRICS):
        x = r.metrics[k]
        fin = sel & np.isfinite(x)  # settling/rise: NaN when never reached (counted in the legend)
        a, b = x[fin & r.spr_ok], x[fin & ~r.spr_ok]
        both = np.concatenate([a, b])
        if both.size:
            lo, hi = float(both.min()), float(both.max())
            edges = np.linspace(lo, hi if hi > lo else lo + 1.0, hist_bins(both) + 1)
            ax.hist([a, b], bins=edges, stacked=True, color=["C0", "C3"],
                    label=[f"SPR ok ({a.size})", f"SPR violated ({b.size})"])
        nom = float(r.nominal["metrics"][k])
        if math.isfinite(nom):
            ax.axvline(nom, color="k", ls="--", lw=1.2, label="nominal")
        ax.set_ylabel("samples")
        ax.yaxis.set_major_locator(MaxNLocator(integer=True))
        ax.xaxis.set_major_locator(MaxNLocator(nbins=5))
        set_xlabel_with_offset(ax, _HIST_LABELS.get(k, k))
        n_nr = int(np.sum(sel & np.isnan(x))) if k in NOT_REACHED_NAN else 0
        if not both.size:  # nothing to draw: say why, in the empty panel
            ax.set_ylim(0.0, 1.0)
            ax.set_yticks([])
            ax.set_xticks([])
            ax.text(0.5, 0.5, f"none of the {int(sel.sum())} finished samples\nreaches it within T" if n_nr else
                    "no finished sample", transform=ax.transAxes, ha="center", va="center", fontsize=8)
            n_nr = 0
        if n_nr:
            ax.plot([], [], ls="none", label=f"{n_nr} never reach it within T (not shown)")
        if ax.get_legend_handles_labels()[0]:
            ax.legend(loc="lower left", bbox_to_anchor=(0.0, 1.02), borderaxespad=0.0, ncol=2, fontsize=7.5)
    _spr_panels(r, fig.add_subplot(gs[1, 0]), fig.add_subplot(gs[1, 1:]))
    n_bad = int(np.sum(~sel))
    fig.suptitle((title + ": " if title else "") + f"{int(sel.sum())} finished samples ({n_bad} excluded: unstable/failed/invalid)")
    return fig


SCATTER_MAX_POINTS = 20_000


def _spr_panels(r, ax_h, ax_s) -> None:
    """(d) the SPR margin's histogram and (e) the margin against ζ (see `histograms_figure`)."""
    margin, mu_star = np.asarray(r.spr_margin, dtype=float), np.asarray(r.mu_star, dtype=float)
    keep = np.isfinite(margin) & np.isfinite(mu_star) & (mu_star > 0)  # a stable plant (μ* > 0)
    m = margin[keep]
    bad = m <= 0
    nom = float(r.nominal["spr_margin"])
    if m.size:
        lo, hi = float(m.min()), float(m.max())
        edges = np.linspace(lo, hi if hi > lo else lo + 1.0, hist_bins(m) + 1)
        ax_h.hist([m[~bad], m[bad]], bins=edges, stacked=True, color=["C0", "C3"],
                  label=[f"SPR ok ({int((~bad).sum())})", f"SPR violated ({int(bad.sum())}, {100 * bad.mean():.1f} %)"])
    ax_h.axvline(0.0, color="C3", lw=1.0, label="μ* = μ")
    if math.isfinite(nom):
        ax_h.axvline(nom, color="k", ls="--", lw=1.2, label="nominal")
    ax_h.set_xlabel("SPR margin μ* − μ [1/s]")
    ax_h.set_ylabel("samples")
    ax_h.yaxis.set_major_locator(MaxNLocator(integer=True))
    ax_h.legend(loc="lower left", bbox_to_anchor=(0.0, 1.02), borderaxespad=0.0, ncol=2, fontsize=7.5)
    params = r.params  # a mapping (a SweepView's columns are read on access: only the one drawn)
    name = "zeta" if "zeta" in params else next(iter(params), None)
    if name is None:
        ax_s.set_axis_off()
        return
    x = np.asarray(params[name], dtype=float)[keep]
    try:
        unit = param_unit(name)
    except KeyError:  # not a declared parameter (a duck-typed result)
        unit = "-"
    scale, unit = si_unit(float(np.max(np.abs(x))) if x.size else 0.0, unit)
    x = x / scale  # E_b in GPa, not 7e10 Pa under an offset
    stride = max(1, math.ceil(m.size / SCATTER_MAX_POINTS))  # a fixed subsample of a large sweep
    xs, ms, bs = x[::stride], m[::stride], bad[::stride]
    ax_s.scatter(xs[~bs], ms[~bs], s=6, color="C0", alpha=0.6, lw=0, label="SPR ok")
    ax_s.scatter(xs[bs], ms[bs], s=6, color="C3", alpha=0.6, lw=0, label="SPR violated")
    ax_s.axhline(0.0, color="C3", lw=1.0, label="μ* = μ")
    shown = f" (every {stride}th of {m.size} samples)" if stride > 1 else ""
    set_xlabel_with_offset(ax_s, ("modal damping ratio ζ [-]" if name == "zeta" else f"{name} [{unit}]") + shown)
    ax_s.set_ylabel("SPR margin μ* − μ [1/s]")
    ax_s.legend(loc="lower left", bbox_to_anchor=(0.0, 1.02), borderaxespad=0.0, ncol=3, fontsize=7.5)


def plot_envelope(r, title: str = "") -> bytes:
    """`envelope_figure` as PNG bytes, in the house style."""
    with mpl.rc_context(STYLE):
        return figure_bytes(envelope_figure(r, title))


def plot_histograms(r, title: str = "") -> bytes:
    """`histograms_figure` as PNG bytes, in the house style."""
    with mpl.rc_context(STYLE):
        return figure_bytes(histograms_figure(r, title))
