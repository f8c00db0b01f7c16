"""The calibration figure of `jaxfin calibrate`: measured vs fitted signals of each experiment,
their residuals, the targets, and pairwise 95 % ellipses of the estimate's covariance."""

from __future__ import annotations

import math
import warnings

import matplotlib as mpl
import numpy as np
from matplotlib.figure import Figure

from .._io import write_figure
from .._metrics import METRIC_UNITS
from .style import STYLE

_SCALE = {"theta": (180.0 / math.pi, "θ [deg]"), "theta_dot": (180.0 / math.pi, "θ̇ [deg/s]"), "u": (1.0, "u [V]")}
_UNIT = {"theta": "deg", "theta_dot": "deg/s", "u": "V"}  # the units the panels draw in
_CHI2_95_2D = 5.991464547107979  # the 95 % quantile of χ² with 2 degrees of freedom


def plot_calibration(run, path) -> None:
    """`calibration_figure(run)` written to `path` (PNG)."""
    write_figure(path, calibration_figure(run))


def calibration_figure(run) -> Figure:
    """`run`: a `CalibrationRun`. One column per measured signal (θ in deg, θ̇ in deg/s, u in
    V): (top) data (dots) and the fitted model at the measurement times (line) per experiment,
    (middle) the residuals model − data; a targets panel (value ± std and the model) when
    there are targets; (bottom) the 95 % ellipses of each pair of identifiable parameters
    (relative to the estimate, in %). Drawn on a `Figure` (no pyplot: the backend is never
    switched)."""
    signals = [s for s in ("theta", "theta_dot", "u") if any(s in d for d in run.data)]
    names = list(run.estimate)
    ok = [n for n in names if run.std_error[n] is not None]
    pairs = [(a, b) for i, a in enumerate(ok) for b in ok[i + 1:]]
    has_t = bool(run.targets)
    ncol = max(len(signals) + has_t, min(len(pairs), 4), 1)
    nrow = (2 if signals else 0) + (1 if pairs or not signals else 0)
    nrow = max(nrow, 1 + has_t * 0)
    with mpl.rc_context(STYLE), warnings.catch_warnings(), np.errstate(all="ignore"):
        warnings.simplefilter("ignore")
        fig = Figure(figsize=(4.2 * ncol, 3.2 * nrow), layout="constrained")
        axes = np.atleast_2d(fig.subplots(nrow, ncol, squeeze=False))
        for ax in axes.ravel():
            ax.set_visible(False)
        for j, s in enumerate(signals):
            f, label = _SCALE[s]
            top, mid = axes[0, j], axes[1, j]
            top.set_visible(True)
            mid.set_visible(True)
            for i, (e, d) in enumerate(zip(run.experiments, run.data)):
                if s not in d:
                    continue
                k = ("theta", "theta_dot", "u").index(s)
                t = np.asarray(d["t"])
                model = np.asarray(run.trajectories["model"][i][k][: len(t)])
                line = top.plot(t * 1e3, model * f, lw=1.5, color=f"C{i}", label=f"{e['name']} (fit)")[0]
                top.plot(t * 1e3, np.asarray(d[s]) * f, ".", ms=2.5, color=line.get_color(), alpha=0.6,
                         label=f"{e['name']} (data)")
                mid.plot(t * 1e3, (model - np.asarray(d[s])) * f, ".", ms=2.5, color=line.get_color())
            top.set(xlabel="t [ms]", ylabel=label, title=f"measured vs fitted: {s}")
            mid.axhline(0.0, color="0.5", lw=0.8)
            mid.set(xlabel="t [ms]", ylabel=f"residual {label}", title=f"residual model − data (RMS "
                    f"{run.residual_rms.get(s, float('nan')) * f:.3g} {_UNIT[s]})")
            top.legend(fontsize="x-small")
        if has_t:
            ax = axes[0, len(signals)] if signals else axes[0, 0]
            ax.set_visible(True)
            labels, vals, stds, models = [], [], [], []
            for e, per in run.targets.items():
                for m, v in per.items():
                    labels.append(f"{e}\n{m}")
                    vals.append(v["value"])
                    stds.append(v["std"])
                    models.append(v["model"])
            x = np.arange(len(labels))
            ax.errorbar(x, vals, yerr=stds, fmt="o", capsize=4, label="target ± std")
            ax.plot(x, models, "x", ms=9, mew=2, label="model at the estimate")
            ax.set_xticks(x, labels, fontsize="x-small")
            kinds = sorted({m for per in run.targets.values() for m in per})
            ax.set(title="targets", ylabel=" / ".join(f"{m} [{METRIC_UNITS.get(m, '-')}]" for m in kinds))
            ax.legend(fontsize="x-small")
        row = nrow - 1
        cov = np.asarray(run.covariance)
        if pairs:
            for c, (a, b) in enumerate(pairs[:ncol]):
                ax = axes[row, c]
                ax.set_visible(True)
                ia, ib = names.index(a), names.index(b)
                xa, xb = run.estimate[a], run.estimate[b]
                sub = cov[np.ix_([ia, ib], [ia, ib])] / np.outer([abs(xa) or 1.0, abs(xb) or 1.0], [abs(xa) or 1.0, abs(xb) or 1.0])
                vals_, vecs = np.linalg.eigh(sub)
                th = np.linspace(0, 2 * math.pi, 200)
                circle = np.stack([np.cos(th), np.sin(th)])
                ell = vecs @ (np.sqrt(np.maximum(vals_, 0.0) * _CHI2_95_2D)[:, None] * circle)
                ax.plot(100 * ell[0], 100 * ell[1], lw=1.5)
                ax.plot([0], [0], "k+")
                r = run.correlation[a][b]
                ax.set(xlabel=f"Δ{a} / {a} [%]", ylabel=f"Δ{b} / {b} [%]",
                       title=f"95 % region, r = {r:.2f}" if r is not None else "95 % region")
        elif not signals and not has_t:
            axes[0, 0].set_visible(True)
            axes[0, 0].text(0.5, 0.5, "no identifiable pair", ha="center", va="center")
        notes = []
        if getattr(run, "misfit", False):
            notes.append("MISFIT: the model does not fit the data at the given noise")
        if run.not_identifiable:
            notes.append("not identifiable: " + "; ".join(", ".join(c["parameters"]) for c in run.not_identifiable))
        if run.at_bound:
            notes.append("at its bound: " + ", ".join(run.at_bound))
        if notes:
            fig.suptitle(" | ".join(notes), fontsize="small")
    return fig
