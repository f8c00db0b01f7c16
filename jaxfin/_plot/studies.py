"""The figures of the sensitivity and worst-case studies (`jaxfin sensitivity`, `jaxfin worst-case`)."""

from __future__ import annotations

import math

import matplotlib as mpl
import numpy as np
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch

from .._metrics import CERTIFICATE_METRICS
from .labels import METRIC_UNITS, metric_text, param_text, quantity
from .style import STYLE


def _column(entries, key) -> np.ndarray:
    return np.array([np.nan if v is None else v for v in (e[key] for e in entries)], dtype=float)


def same_indices(r) -> dict[str, str]:
    """{metric: the earlier metric whose S1, ST and CIs it repeats exactly}: `spr_margin` =
    μ* − μ with μ fixed has the indices of `mu_star` (a shift changes no variance)."""
    key = lambda m: tuple((e["S1"], tuple(e["S1_ci"]), e["ST"], tuple(e["ST_ci"])) for e in r.indices[m].values())
    first, alias = {}, {}
    for m in r.metrics:
        k = key(m)
        if k in first:
            alias[m] = first[k]
        else:
            first[k] = m
    return alias


def sensitivity_figure(r: SensitivityResult) -> Figure:
    """Bar charts of S1 and ST with their 95 % CIs and the DGSM upper bound on ST (diamonds),
    one panel per metric, at most three per row; a metric whose indices repeat an earlier
    one's (`same_indices`: `spr_margin` = `mu_star` − μ) shares its panel, named in the title.
    Each panel's y-range holds [0, 1] and every bar and interval; a DGSM bound above it is
    drawn as a triangle on the top edge with its value."""
    alias = same_indices(r)
    metrics = [x for x in r.metrics if x not in alias]
    m = len(metrics)
    ncols = min(m, 3)
    nrows = math.ceil(m / ncols)
    with mpl.rc_context(STYLE):
        fig = Figure(figsize=(3.9 * ncols + 0.4, 2.9 * nrows + 0.7), constrained_layout=True)
        axes = fig.subplots(nrows, ncols, squeeze=False).ravel()
        pos = np.arange(len(r.names))
        n_inside = n_above = 0
        for ax, name in zip(axes, metrics):
            e = [r.indices[name][n] for n in r.names]
            shown = [0.0, 1.0]
            for off, key, color in ((-0.2, "S1", "C0"), (0.2, "ST", "C1")):
                v = _column(e, key)
                lo = np.array([np.nan if x[key + "_ci"][0] is None else x[key + "_ci"][0] for x in e], dtype=float)
                hi = np.array([np.nan if x[key + "_ci"][1] is None else x[key + "_ci"][1] for x in e], dtype=float)
                err = np.abs(np.stack([v - lo, hi - v]))
                ax.bar(pos + off, v, 0.4, yerr=err, color=color, capsize=3, error_kw={"lw": 1.0}, label=key)
                shown += [x for x in (*v, *lo, *hi) if np.isfinite(x)]
            y0, y1 = min(shown), max(shown)
            pad = 0.05 * (y1 - y0)
            ax.set_ylim(y0 - pad, y1 + pad)
            b = _column(e, "st_bound")
            inside = np.isfinite(b) & (b <= y1 + pad)
            above = np.isfinite(b) & ~inside
            n_inside, n_above = n_inside + int(inside.sum()), n_above + int(above.sum())
            if inside.any():
                ax.plot(pos[inside] + 0.2, b[inside], "D", ms=6, mfc="white", mec="k", mew=1.3, ls="none",
                        label="DGSM bound on ST", gid="dgsm")
            for i in np.flatnonzero(above):
                ax.plot(pos[i] + 0.2, y1 + pad, "^", ms=7, mfc="white", mec="k", mew=1.3, clip_on=False, gid="dgsm_above")
                ax.annotate(f"{b[i]:.3g}", (pos[i] + 0.2, y1 + pad), xytext=(0, 6), textcoords="offset points",
                            ha="center", va="bottom", fontsize=7, annotation_clip=False)
            ax.axhline(0.0, color="0.3", lw=0.6)
            ax.set_xticks(pos, r.names, rotation=30 if len(r.names) > 4 else 0, ha="right" if len(r.names) > 4 else "center")
            also = [a for a, b in alias.items() if b == name]
            label = name + "".join(f" = {a}" + (" (μ* − μ, μ fixed)" if a == "spr_margin" else "") for a in also)
            ax.set_title(f"{label} ({r.dropped[name]} rows dropped)" if r.dropped[name] else label, pad=14)
        for ax in axes[m:]:
            ax.set_visible(False)
        for ax in axes[::ncols]:
            ax.set_ylabel("Sobol index [-]")
        handles = [
            Patch(color="C0", label="S1 (first order)"),
            Patch(color="C1", label="ST (total)"),
            Line2D([], [], color="k", lw=1.0, label="95 % bootstrap CI"),
        ]
        if n_inside:  # the DGSM entries only where drawn (`--no-dgsm`: none)
            handles.append(Line2D([], [], marker="D", ms=6, mfc="white", mec="k", mew=1.3, ls="none",
                                  label="DGSM bound on ST"))
        if n_above:
            handles.append(Line2D([], [], marker="^", ms=7, mfc="white", mec="k", mew=1.3, ls="none",
                                  label="DGSM bound above the axis (value)"))
        fig.legend(handles=handles, loc="outside lower center", ncol=len(handles), fontsize=8)
        fig.suptitle(f"Sobol indices, N = {r.n_base} ({r.n_runs} runs)")
        return fig


def worst_case_figure(r: WorstCaseResult) -> Figure:
    """What the metric is about, for the worst point (found by the search or the Monte Carlo,
    `found_by`) against the nominal. For `mu_star` / `spr_margin` (a property of the modal
    model): (a) each mode's damping rate 2ζᵢωᵢ [1/s] at the worst point and the nominal, with
    the controller's μ (SPR needs every bar above it: eq 28), and (b) the metric along the
    search, one line per start, with the Monte Carlo's best. For the other metrics: θ(t) and
    u(t). The title gives the metric and the worst point's parameters with their units."""
    with mpl.rc_context(STYLE):
        fig = Figure(figsize=(10.0, 4.2), constrained_layout=True)
        axes = fig.subplots(1, 2)
        unit = METRIC_UNITS.get(r.metric, "-")
        if r.metric in CERTIFICATE_METRICS and np.size(r.damping):
            ax = axes[0]
            modes = np.arange(1, np.size(r.damping) + 1)
            ax.bar(modes - 0.2, r.nominal_damping, width=0.4, color="0.6", label="nominal: 2ζᵢωᵢ")
            ax.bar(modes + 0.2, r.damping, width=0.4, color="C3", label=f"worst point ({r.found_by}): 2ζᵢωᵢ")
            ax.axhline(r.mu, color="k", ls="--", lw=1.0, label=f"μ = {r.mu:.4g} 1/s (SPR needs every bar above it)")
            ax.set_yscale("log")
            ax.set_xlabel("mode i")
            ax.set_ylabel("modal damping rate 2ζᵢωᵢ [1/s]")
            ax.set_xticks(modes)
            ax = axes[1]
            h = np.asarray(r.history)
            steps = np.arange(h.shape[0])
            for j in range(h.shape[1]):
                ax.plot(steps, h[:, j], color="C0", lw=1.0, alpha=0.7, label="search, one line per start" if j == 0 else None)
            if np.isfinite(r.mc_best):
                ax.axhline(r.mc_best, color="C1", ls=":", lw=1.3, label=f"Monte Carlo best ({r.n_evals} runs)")
            ax.set_xlabel("ascent step")
            ax.set_ylabel(f"{r.metric} [{unit}]")
            handles, labels = [], []
            for a in axes:
                hh, ll = a.get_legend_handles_labels()
                handles, labels = handles + hh, labels + ll
            fig.legend(handles, labels, loc="outside lower center", ncol=3)
        else:
            for ax, worst, nom, scale, label in ((axes[0], r.theta, r.nominal_theta, 180 / math.pi, "fin angle θ [deg]"),
                                                 (axes[1], r.u, r.nominal_u, 1.0, "control voltage u [V]")):
                ax.plot(r.t, nom * scale, "k--", lw=1.3, label="nominal")
                ax.plot(r.t, worst * scale, "C3", lw=1.3,
                        label=f"worst {r.metric} ({r.status}), found by the {getattr(r, 'found_by', 'search')}")
                ax.set_xlabel("time [s]")
                ax.set_ylabel(label)
            fig.legend(*axes[0].get_legend_handles_labels(), loc="outside lower center", ncol=2)
        pars = ", ".join(param_text(k, v) for k, v in r.params.items())
        fig.suptitle(f"{r.direction} {metric_text(r.metric, r.value, 4)} (Monte Carlo best {quantity(r.mc_best, unit, 4)})\n"
                     f"at {pars}", fontsize=9)
        return fig
