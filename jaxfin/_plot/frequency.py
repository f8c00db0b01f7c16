"""The plant in the frequency domain (`jaxfin modal --bode`, `--shapes`): Bode diagrams of θ/u
and y/u, the SPR condition Re{G_y(jω)} > 0, and the mode shapes along the beam.

Each `*_figure` builds a `matplotlib.figure.Figure` from a `jaxfin._frequency` result (one
scenario, or an ensemble's samples as bands); call it under `matplotlib.rc_context(STYLE)`,
as the `plot_*` writers do. Legends sit outside the axes, below them, so they cover no data.
"""

from __future__ import annotations

import matplotlib as mpl
import numpy as np
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch

from .._frequency import EnsembleResponse, Margins, ModeShapes, PlantResponse, magnitude_phase
from .._io import write_figure
from .style import STYLE

_BAND = (5, 95)


def _hz_axis(ax) -> None:
    """A top axis in Hz over an ω [rad/s] axis."""
    top = ax.secondary_xaxis("top", functions=(lambda w: w / (2 * np.pi), lambda f: f * 2 * np.pi))
    top.set_xlabel("frequency [Hz]")


def _mode_lines(ax, omega) -> None:
    for w in np.asarray(omega):
        if w > 0:
            ax.axvline(w, color="0.6", lw=0.6, ls=":", zorder=0)


def _outside_legend(fig, handles, ncol: int) -> None:
    fig.legend(handles=handles, loc="outside lower center", ncol=ncol)


def bode_figure(nominal: PlantResponse, ensemble: EnsembleResponse | None = None, *, title: str = "") -> Figure:
    """|G(jω)| and ∠G(jω) of θ/u [rad/V] and y/u = (s + μ)θ/u [rad/(s·V)]; dotted lines at the
    nominal ω_i; with `ensemble`, the 5–95 % band and the median of its samples."""
    w = np.asarray(nominal.w)
    ens = ensemble is not None
    # With an ensemble, a third row: the samples' |G| relative to the nominal's [dB]. On the
    # |G| axes (ten decades) the band is a few % wide, hidden under the nominal's line except
    # at the resonances; relative to the nominal it fills its own axes.
    fig = Figure(figsize=(10.0, 8.6 if ens else 6.6), layout="constrained")
    axes = fig.subplots(3 if ens else 2, 2, sharex=True, height_ratios=(1.2, 1.0, 0.9) if ens else None)
    panels = (("theta_u", "θ/u", "θ/u", "rad/V"), ("y_u", "y/u", "y/u = (s + μ)·θ/u", "rad/(s·V)"))
    for col, (key, name, long_name, unit) in enumerate(panels):
        mag, ph = magnitude_phase(getattr(nominal, key))
        ax_m, ax_p = axes[0, col], axes[1, col]
        if ens:
            emag, eph = magnitude_phase(getattr(ensemble.response, key))
            ax_r = axes[2, col]
            rel = 20.0 * np.log10(emag / mag[None, :])
            for ax, data in ((ax_m, emag), (ax_p, eph), (ax_r, rel)):
                lo, med, hi = np.percentile(data, [_BAND[0], 50, _BAND[1]], axis=0)
                ax.fill_between(w, lo, hi, color="C0", alpha=0.3, lw=0.6, edgecolor="C0", zorder=2)
                ax.plot(w, med, color="C0", lw=1.0, zorder=3)
            ax_r.set_xscale("log")
            ax_r.axhline(0.0, color="k", lw=0.9, ls="--", zorder=4)
            ax_r.set_ylabel(f"|{name}| / |{name}|$_\\mathrm{{nominal}}$ [dB]")
        # The nominal on top, thin (with an ensemble: the band shows at its sides).
        style = dict(color="k", lw=0.9, ls="--", zorder=4) if ens else dict(color="C0", lw=1.2)
        ax_m.loglog(w, mag, **style)
        ax_p.semilogx(w, ph, **style)
        for ax in axes[:, col]:
            _mode_lines(ax, nominal.omega)
        ax_m.set_ylabel(f"|{name}| [{unit}]")
        ax_p.set_ylabel(f"∠ {name} [deg]")
        axes[-1, col].set_xlabel("ω [rad/s]")
        ax_p.yaxis.set_major_locator(mpl.ticker.MultipleLocator(90))
        ax_m.set_title(f"({'ab'[col]}) {long_name}")
        _hz_axis(ax_m)
    handles = [Line2D([], [], color="0.6", lw=0.6, ls=":", label=r"natural frequencies $\omega_i$ (nominal)")]
    if ensemble is not None:
        n = int(np.asarray(ensemble.index).size)
        handles = [Line2D([], [], color="k", lw=1.2, ls="--", label="nominal"),
                   Line2D([], [], color="C0", lw=1.0, label=f"median of {n} samples"),
                   Patch(color="C0", alpha=0.25, label=f"{_BAND[0]}–{_BAND[1]} % of samples")] + handles
    else:
        handles = [Line2D([], [], color="C0", lw=1.2, label=f"plant, μ = {float(nominal.mu):.4g} 1/s")] + handles
    _outside_legend(fig, handles, ncol=len(handles))
    if title:
        fig.suptitle(title)
    return fig


def _violated_spans(ax, w, bad, color="C3", alpha=0.18) -> None:
    """Shade the ω intervals where `bad` holds (each run of grid points, edge to edge)."""
    bad = np.asarray(bad, dtype=bool)
    if not bad.any():
        return
    edges = np.flatnonzero(np.diff(np.concatenate([[0], bad.astype(int), [0]])))
    for a, b in zip(edges[::2], edges[1::2]):
        lo = w[max(a - 1, 0)] if a > 0 else w[0]
        hi = w[min(b, w.size - 1)]
        ax.axvspan(lo, hi, color=color, alpha=alpha, lw=0)


def spr_figure(nominal: PlantResponse, ensemble: EnsembleResponse | None = None, *, title: str = "") -> Figure:
    """(a) Re{G_y(jω)} on a log scale (its magnitude; where it is negative, red), shaded
    where the condition Re{G_y(jω)} > 0 fails; (b) the mode-wise certificate 2ζ_iω_i against
    μ (eqs 24-28) — or, for an ensemble, the samples' μ* against μ."""
    w = np.asarray(nominal.w)
    fig = Figure(figsize=(10.0, 6.6), layout="constrained")
    ax, ax2 = fig.subplots(2, 1, height_ratios=(2.2, 1.0))
    handles = []
    if ensemble is None:
        re = np.asarray(nominal.y_u).real
        ax.loglog(w, np.where(re > 0, re, np.nan), color="C0", lw=1.3)
        ax.loglog(w, np.where(re <= 0, -re, np.nan), color="C3", lw=1.3, ls="--")
        bad = re <= 0
        handles += [Line2D([], [], color="C0", lw=1.3, label=r"Re{$G_y$} > 0"),
                    Line2D([], [], color="C3", lw=1.3, ls="--", label=r"−Re{$G_y$} where Re{$G_y$} ≤ 0")]
        verdict = "<" if bool(nominal.spr_ok) else "≥"
        n_bad = int(bad.sum())
        ax.set_title(rf"(a) SPR on the jω axis: Re{{$G_y$}} ≤ 0 at {n_bad} of {w.size} frequencies; certificate: "
                     f"μ = {float(nominal.mu):.4g} {verdict} μ* = {float(nominal.mu_star):.4g} "
                     f"({'holds' if bool(nominal.spr_ok) else 'FAILS'})")
    else:
        r = ensemble.response
        re = np.asarray(r.y_u).real  # (n, n_w)
        ok = np.asarray(r.spr_ok)
        for i in range(re.shape[0]):
            c = "C0" if ok[i] else "C1"
            ax.loglog(w, np.where(re[i] > 0, re[i], np.nan), color=c, lw=0.5, alpha=0.5)
            ax.loglog(w, np.where(re[i] <= 0, -re[i], np.nan), color="C3", lw=0.6, alpha=0.6, ls="--")
        bad = (re <= 0).any(axis=0)
        n_fd = int((re <= 0).any(axis=1).sum())
        handles += [Line2D([], [], color="C0", lw=0.8, label=rf"Re{{$G_y$}} > 0, certificate holds ({int(ok.sum())})"),
                    Line2D([], [], color="C1", lw=0.8, label=rf"Re{{$G_y$}} > 0, certificate fails ({int((~ok).sum())})"),
                    Line2D([], [], color="C3", lw=0.8, ls="--", label=r"−Re{$G_y$} where Re{$G_y$} ≤ 0")]
        ax.set_title(rf"(a) SPR on the jω axis over {re.shape[0]} samples: {n_fd} have Re{{$G_y$}} ≤ 0 somewhere, "
                     f"{int((~ok).sum())} fail the mode-wise certificate")
    _violated_spans(ax, w, bad)
    handles.append(Patch(color="C3", alpha=0.18, label=r"shaded: Re{$G_y$(jω)} ≤ 0 (SPR violated)"))
    _mode_lines(ax, nominal.omega)
    ax.set_xlabel("ω [rad/s]")
    ax.set_ylabel(r"|Re{$G_y$(jω)}| [rad/(s·V)]")
    _hz_axis(ax)
    if ensemble is None:
        dmp = 2 * np.asarray(nominal.zeta) * np.asarray(nominal.omega)
        k = np.arange(1, dmp.size + 1)
        colors = ["C0" if d > float(nominal.mu) else "C3" for d in dmp]
        # μ behind the bars and each bar's value above it: mode 1's 2ζ₁ω₁ is often within a
        # fraction of a percent of μ (μ* = 0.5018 against μ = 0.5 in the paper's case), which a
        # line drawn over the bar would hide.
        bars = ax2.bar(k, dmp, color=colors, width=0.6, zorder=2)
        ax2.bar_label(bars, labels=[f"{d:.4g}" for d in dmp], padding=2, fontsize=7)
        ax2.set_yscale("log")
        ax2.set_ylim(min(dmp.min(), float(nominal.mu)) / 4.0, dmp.max() * 6.0)
        ax2.axhline(float(nominal.mu), color="k", lw=1.0, ls="--", zorder=1)
        ax2.set_xticks(k)
        ax2.set_xlabel("mode i")
        ax2.set_ylabel(r"$2\zeta_i\omega_i$ [1/s]")
        ax2.set_title(r"(b) the certificate: every mode's $2\zeta_i\omega_i$ must exceed μ (μ* = the smallest)")
        handles += [Patch(color="C0", label=r"$2\zeta_i\omega_i$ > μ"), Patch(color="C3", label=r"$2\zeta_i\omega_i$ ≤ μ"),
                    Line2D([], [], color="k", lw=1.0, ls="--", label=f"μ = {float(nominal.mu):.4g} 1/s")]
    else:
        r = ensemble.response
        ratio = np.asarray(r.mu) / np.asarray(r.mu_star)
        fd_bad = (np.asarray(r.y_u).real <= 0).any(axis=1)
        edges = np.linspace(min(ratio.min(), 0.9), max(ratio.max(), 1.1), 31)
        ax2.hist([ratio[~fd_bad], ratio[fd_bad]], bins=edges, stacked=True, color=["C0", "C3"])
        ax2.axvline(1.0, color="k", lw=1.0, ls="--")
        ax2.set_xlabel("μ/μ* of each sample")
        ax2.set_ylabel("samples")
        ax2.set_title("(b) the certificate fails right of μ/μ* = 1; the jω-axis test (red) only further right")
        handles += [Patch(color="C0", label=r"Re{$G_y$} > 0 on the grid"), Patch(color="C3", label=r"Re{$G_y$} ≤ 0 somewhere"),
                    Line2D([], [], color="k", lw=1.0, ls="--", label="μ = μ* (certificate boundary)")]
    _outside_legend(fig, handles, ncol=4)
    if title:
        fig.suptitle(title)
    return fig


def mode_shapes_figure(shapes: ModeShapes, *, n_modes: int = 4, title: str = "") -> Figure:
    """The first `n_modes` mode shapes w(x), each scaled to max |w| = 1, with the FE nodes and,
    at the tip, the beam's slope φ_{n+1} drawn as a short tangent (the tip rotation)."""
    x = np.asarray(shapes.x)
    W = np.asarray(shapes.w)
    L = float(x[-1])
    n_modes = min(n_modes, W.shape[0])
    fig = Figure(figsize=(9.0, 5.2), layout="constrained")
    ax = fig.subplots()
    handles = []
    for i in range(n_modes):
        scale = np.max(np.abs(W[i])) or 1.0
        c = f"C{i}"
        ax.plot(x * 1e3, W[i] / scale, color=c, lw=1.5)
        # The tangent at the tip: slope φ/scale per metre, drawn over ±4 % of L.
        dx = 0.04 * L
        s = float(shapes.tip_rotation[i]) / scale
        y_tip = W[i, -1] / scale
        ax.plot(np.array([L - dx, L + dx]) * 1e3, [y_tip - s * dx, y_tip + s * dx], color=c, lw=3.0, alpha=0.6,
                solid_capstyle="butt")
        f = float(shapes.frequency_hz[i])
        th = float(shapes.fin_angle[i])
        ratio = f"{float(shapes.tip_rotation[i]) / th:+.3g}" if th != 0 else "∞"
        handles.append(Line2D([], [], color=c, lw=1.5, label=f"mode {i + 1}: {f:.4g} Hz; at the tip φ/θ = {ratio}"))
    ax.axhline(0.0, color="0.5", lw=0.8)
    ax.axvline(0.0, color="0.3", lw=2.0)
    ax.set_xlim(-0.02 * L * 1e3, 1.07 * L * 1e3)
    ax.set_xlabel("position along the beam x [mm] (clamp at 0, fin hinge at the tip)")
    ax.set_ylabel("transverse displacement w(x) / max|w| [-]")
    ax.set_title("Mode shapes from the FE eigenvectors (Hermite cubics); thick segments: the slope at the tip")
    handles.append(Line2D([], [], color="0.3", lw=3.0, alpha=0.6,
                          label=r"tangent at the tip: the beam's rotation $\varphi_{n+1}$ (θ = $w_{n+1}/L$: the fin angle, eq 13)"))
    _outside_legend(fig, handles, ncol=2)
    if title:
        fig.suptitle(title)
    return fig


def loop_figure(w, L, margins: Margins, *, title: str = "", delay: bool = False, lag: bool = False) -> Figure:
    """|L(jω)| [-] and ∠L(jω) [deg] of the frozen-controller loop (`jaxfin.frozen_loop`) with
    the gain crossover, the −180° line and the margins (python-control's `margin`); `delay`,
    `lag`: whether L holds the measurement delay e^{−jωτ} and the amplifier lag A(jω) (named
    in the legend, so that a margin is never shown as if it had an element it does not)."""
    w = np.asarray(w)
    mag, ph = magnitude_phase(L)
    fig = Figure(figsize=(9.0, 5.8), layout="constrained")
    ax_m, ax_p = fig.subplots(2, 1, sharex=True)
    ax_m.loglog(w, mag, color="C0", lw=1.3)
    ax_m.axhline(1.0, color="k", lw=0.8, ls="--")
    ax_p.semilogx(w, ph, color="C0", lw=1.3)
    ax_p.axhline(-180.0, color="C3", lw=0.8, ls="--")
    terms = r"k·$G_y$(jω)" + ("·A(jω)" if lag else "") + (r"·$e^{-j\omega\tau}$" if delay else "")
    handles = [Line2D([], [], color="C0", lw=1.3, label=f"L(jω) = {terms}" + ("" if lag else ", no amplifier lag")
                      + ("" if delay else ", no measurement delay")),
               Line2D([], [], color="k", lw=0.8, ls="--", label="|L| = 1"),
               Line2D([], [], color="C3", lw=0.8, ls="--", label="∠L = −180°")]
    if np.isfinite(margins.wcp):
        for ax in (ax_m, ax_p):
            ax.axvline(margins.wcp, color="C2", lw=1.0, ls=":")
        handles.append(Line2D([], [], color="C2", lw=1.0, ls=":", label=f"gain crossover {margins.wcp:.4g} rad/s: "
                              f"phase margin {margins.pm:.3g}°"))
    if np.isfinite(margins.wcg):
        for ax in (ax_m, ax_p):
            ax.axvline(margins.wcg, color="C1", lw=1.0, ls=":")
        handles.append(Line2D([], [], color="C1", lw=1.0, ls=":", label=f"phase crossover {margins.wcg:.4g} rad/s: "
                              f"gain margin {margins.gm:.3g}"))
    ax_m.set_ylabel("|L(jω)| [-]")
    ax_p.set_ylabel("∠L(jω) [deg]")
    ax_p.set_xlabel("ω [rad/s]")
    ax_p.yaxis.set_major_locator(mpl.ticker.MultipleLocator(90))
    gm = "∞" if np.isinf(margins.gm) else f"{margins.gm:.3g}"
    ax_m.set_title(f"Loop of the frozen controller: gain margin {gm}, phase margin {margins.pm:.3g}° "
                   "(a linear diagnostic: the adaptive loop is nonlinear)")
    _hz_axis(ax_m)
    _outside_legend(fig, handles, ncol=2)
    if title:
        fig.suptitle(title)
    return fig


def plot_loop(path, w, L, margins: Margins, *, title: str = "", delay: bool = False, lag: bool = False) -> None:
    """`loop_figure` written as PNG to `path`, in the house style."""
    with mpl.rc_context(STYLE):
        write_figure(path, loop_figure(w, L, margins, title=title, delay=delay, lag=lag))


def plot_bode(path, nominal: PlantResponse, ensemble: EnsembleResponse | None = None, *, title: str = "") -> None:
    """`bode_figure` written as PNG to `path`, in the house style."""
    with mpl.rc_context(STYLE):
        write_figure(path, bode_figure(nominal, ensemble, title=title))


def plot_spr(path, nominal: PlantResponse, ensemble: EnsembleResponse | None = None, *, title: str = "") -> None:
    """`spr_figure` written as PNG to `path`, in the house style."""
    with mpl.rc_context(STYLE):
        write_figure(path, spr_figure(nominal, ensemble, title=title))


def plot_mode_shapes(path, shapes: ModeShapes, *, n_modes: int = 4, title: str = "") -> None:
    """`mode_shapes_figure` written as PNG to `path`, in the house style."""
    with mpl.rc_context(STYLE):
        write_figure(path, mode_shapes_figure(shapes, n_modes=n_modes, title=title))
