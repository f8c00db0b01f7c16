"""The figures draw what the run computed: read back from the `matplotlib.figure.Figure`.

One compiled solve serves the run-based tests: `examples/command_schedule.toml` at its full
length (the schedule's step at 6 s and ramp from 9 to 11 s), and the same scenario with a
voltage limit (`u_max` is an array leaf: the same program). The study and sweep figures are
fed small synthetic results: those tests are about the drawing.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import types
import warnings
from pathlib import Path

import numpy as np
import pytest
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import PolyCollection
from matplotlib.patches import Rectangle

import jaxfin
from jaxfin._plot.case import case_figure
from jaxfin._plot.compare import compare_figure
from jaxfin._plot.labels import param_text, quantity
from jaxfin._plot.studies import sensitivity_figure, worst_case_figure
from jaxfin._plot.sweep import envelope_figure, hist_bins, histograms_figure

ROOT = Path(__file__).resolve().parents[1]
SCHEDULE = ROOT / "examples" / "command_schedule.toml"


def schedule_deg(t: np.ndarray, pairs) -> np.ndarray:
    """θ_cmd(t) [deg] of a `schedule_deg` table by a plain loop: linear on each segment of
    positive length, a repeated time a step, constant before the first and after the last."""
    out = np.empty(t.size)
    for k, tk in enumerate(t):
        v = pairs[0][1]
        for (t0, v0), (t1, v1) in zip(pairs[:-1], pairs[1:]):
            if tk >= t1:
                v = v1
            elif tk >= t0 and t1 > t0:
                v = v0 + (v1 - v0) * (tk - t0) / (t1 - t0)
                break
        out[k] = v
    return out


def by_gid(ax, gid):
    return [a for a in (*ax.lines, *ax.collections) if a.get_gid() == gid]


def command_line(ax):
    """The one line of `ax` whose legend label names the command."""
    (line,) = [x for x in ax.lines if x.get_label().startswith("command")]
    return line


def assert_legends_cover_no_data(fig):
    """Every legend lies outside every plotting area of the figure."""
    r = FigureCanvasAgg(fig).get_renderer()
    fig.draw(r)
    legends = [*fig.legends, *(ax.get_legend() for ax in fig.axes if ax.get_legend() is not None)]
    assert legends
    for leg in legends:
        box = leg.get_window_extent(r)
        for ax in fig.axes:
            if ax.get_visible():
                assert not box.overlaps(ax.get_window_extent(r)), (leg.get_texts()[0].get_text(), ax.get_title())


@pytest.fixture(scope="module")
def runs():
    """The scheduled command at full length, without and with an 800 V limit."""
    sc = jaxfin.load_scenario(str(SCHEDULE))
    sat = dataclasses.replace(sc, controller=dataclasses.replace(sc.controller, u_max=800.0))
    return sc, jaxfin.simulate(sc), jaxfin.simulate(sat)


def test_case_figure_draws_the_command_schedule(runs):
    """Panel (a)'s command line is the file's schedule at the saved instants (was: a flat line
    at the final −4°), the settling band lies about −4° only from 11 s, where the command gets
    there; the legends cover no data; panels (c), (d) carry units."""
    sc, sol, _ = runs
    assert sol.ok
    pairs = tomllib.loads(SCHEDULE.read_text())["command"]["schedule_deg"]
    n = np.asarray(sol.eta).shape[1]
    modal = types.SimpleNamespace(c0=np.linspace(1.0, 0.1, n), omega=np.arange(1.0, n + 1) * 50.0)  # (drawing only)
    fig = case_figure(sol, title="t", reference=sc.controller.reference, mu=float(sc.controller.mu), modal=modal)
    ax_a, ax_b, ax_c, ax_d = fig.axes[:4]
    line = command_line(ax_a)
    t, y = np.asarray(line.get_xdata()), np.asarray(line.get_ydata())
    np.testing.assert_array_equal(t, np.asarray(sol.t))
    want = schedule_deg(t, pairs)
    assert want.max() == 10.0 and want.min() == -4.0 and np.any(want == 4.0)
    np.testing.assert_allclose(y, want, rtol=0, atol=1e-9)
    (band,) = by_gid(ax_a, "band")
    xy = np.concatenate([p.vertices for p in band.get_paths()])
    t11 = t[np.searchsorted(t, 11.0)]  # the first saved instant at the final command
    assert xy[:, 0].min() == pytest.approx(t11) and xy[:, 0].max() == pytest.approx(14.0)
    np.testing.assert_allclose([xy[:, 1].min(), xy[:, 1].max()], [-4.08, -3.92], rtol=1e-12)
    assert not by_gid(ax_b, "u_cmd") and not by_gid(ax_b, "u_max")  # no limit: neither drawn
    # (c): mode i's share of θ, c₀ᵢηᵢ [deg], scaled to ±0.45 about its own offset 3 − i.
    strips = [x for x in ax_c.lines if np.asarray(x.get_xdata()).size == t.size]
    assert len(strips) == 4
    for i, line in enumerate(strips):
        share = np.rad2deg(modal.c0[i] * np.asarray(sol.eta)[:, i])
        np.testing.assert_allclose(line.get_ydata(), 3 - i + 0.45 * share / np.max(np.abs(share)), rtol=0, atol=1e-12)
    ticks = [x.get_text() for x in ax_c.get_yticklabels()]
    assert len(ticks) == 4 and all("rad/s" in x and "°" in x for x in ticks) and "ω = 100 rad/s" in ticks[1]
    assert all("V·s/rad" in x.get_text() for x in ax_d.get_legend().get_texts())
    assert_legends_cover_no_data(fig)


def test_case_and_compare_figures_draw_the_voltage_limit(runs):
    """Under u_max = 800 V panel (b) draws the law's u_cmd and ±u_max (was: neither); the
    compare figure draws the same command line (one drawing of a run)."""
    sc, sol, sat = runs
    assert sat.ok
    fig = case_figure(sat, title="t", reference=sc.controller.reference, mu=float(sc.controller.mu))
    ax_b = fig.axes[1]
    (u_cmd,) = [x for x in ax_b.lines if "u_cmd" in x.get_label()]
    np.testing.assert_array_equal(u_cmd.get_ydata(), np.asarray(sat.u_cmd))
    assert np.max(np.abs(sat.u_cmd)) > 800.0 >= np.max(np.abs(sat.u)) - 1e-9  # it does saturate
    limits = sorted(float(np.unique(x.get_ydata())[0]) for x in by_gid(ax_b, "u_max"))
    assert limits == [-800.0, 800.0]
    assert_legends_cover_no_data(fig)

    fig = compare_figure({"no limit": sol, "800 V": sat}, title="t")
    line = command_line(fig.axes[0])
    pairs = tomllib.loads(SCHEDULE.read_text())["command"]["schedule_deg"]
    np.testing.assert_allclose(line.get_ydata(), schedule_deg(np.asarray(sol.t), pairs), rtol=0, atol=1e-9)
    assert sorted(float(np.unique(x.get_ydata())[0]) for x in by_gid(fig.axes[1], "u_max")) == [-800.0, 800.0]
    assert_legends_cover_no_data(fig)


# ----------------------------------------------------------------------------- studies


def sensitivity_result(bound_above=3.0):
    """Five metrics, four parameters; S1/ST and their intervals reach −0.2 and 1.9, one DGSM
    bound lies above every bar."""
    names = ("zeta", "p_a", "E_b", "alpha_deg")
    metrics = ("mu_star", "spr_margin", "settling_time", "peak_voltage", "ise_theta")
    ind = {}
    for j, m in enumerate(metrics):
        ind[m] = {}
        for i, n in enumerate(names):
            s1 = (0.6, 0.2, -0.05, 0.1)[i] * (1 + 0.3 * j)
            st = s1 + 0.1 * (1 + j)
            ind[m][n] = {"S1": s1, "S1_ci": [s1 - 0.15, s1 + 0.1], "ST": st, "ST_ci": [st - 0.1, st + 0.3],
                         "dgsm": 1.0, "st_bound": (0.9, 0.5, bound_above, None)[i], "nu": 1.0}
    return types.SimpleNamespace(n_base=64, n_runs=64 * 6, n_gradient_runs=64, names=names, metrics=metrics,
                                 indices=ind, dropped={m: 0 for m in metrics}, status_counts={}, variance={})


def test_sensitivity_figure_holds_every_bar_and_interval():
    """The y-range of every panel holds every bar and CI (was: clipped at 1.1); the DGSM
    bound is a diamond, or a triangle on the top edge when above the range; the figure is
    not a strip (was 1815×374 px)."""
    r = sensitivity_result()
    fig = sensitivity_figure(r)
    axes = [ax for ax in fig.axes if ax.get_visible()]
    assert len(axes) == len(r.metrics)
    for ax, m in zip(axes, r.metrics):
        e = r.indices[m].values()
        lo = min(min(x["S1_ci"][0], x["ST_ci"][0]) for x in e)
        hi = max(max(x["S1_ci"][1], x["ST_ci"][1]) for x in e)
        y0, y1 = ax.get_ylim()
        assert y0 <= min(lo, 0.0) and y1 >= max(hi, 1.0), (m, (y0, y1), (lo, hi))
        heights = [p.get_height() for p in ax.patches if isinstance(p, Rectangle)]
        assert len(heights) == 8 and all(y0 <= h <= y1 for h in heights)
        (inside,) = [x for x in ax.lines if x.get_gid() == "dgsm"]
        assert inside.get_marker() == "D" and list(inside.get_ydata()) == [0.9, 0.5]
        (above,) = [x for x in ax.lines if x.get_gid() == "dgsm_above"]
        assert above.get_marker() == "^" and above.get_ydata()[0] == pytest.approx(y1)
    w, h = fig.get_size_inches()
    assert w / h < 2.5
    assert_legends_cover_no_data(fig)
    labels = [x.get_text() for x in fig.legends[0].get_texts()]
    assert "DGSM bound on ST" in labels and any("above the axis" in x for x in labels)
    # Without DGSM (`--no-dgsm`: every bound None) neither marker nor its legend entry.
    for m in r.metrics:
        for e in r.indices[m].values():
            e["st_bound"] = None
    fig = sensitivity_figure(r)
    assert not [x for ax in fig.axes for x in ax.lines if x.get_gid() in ("dgsm", "dgsm_above")]
    assert not [x for x in fig.legends[0].get_texts() if "DGSM" in x.get_text()]


def test_worst_case_title_has_units():
    t = np.linspace(0.0, 1.0, 11)
    r = types.SimpleNamespace(metric="peak_voltage", direction="max", value=1223.72, mc_best=1180.3, status="ok",
                              params={"zeta": 0.004, "E_b": 5.95e10, "alpha_deg": -9.1, "h_p": 1.27e-4}, t=t,
                              theta=t, nominal_theta=t, u=t, nominal_u=t)
    title = worst_case_figure(r)._suptitle.get_text()
    for s in ("peak_voltage = 1.224 kV", "best 1.18 kV", "zeta = 0.004", "E_b = 59.5 GPa", "alpha_deg = -9.1°",
              "h_p = 127 µm"):
        assert s in title, (s, title)
    assert "e+" not in title


@pytest.mark.parametrize("value, unit, text", [
    (5.95e10, "Pa", "59.5 GPa"), (0.14, "m", "140 mm"), (1.27e-4, "m", "127 µm"), (1.8e-10, "m/V", "180 pm/V"),
    (8300.0, "kg/m³", "8300 kg/m³"), (-10.0, "deg", "-10°"), (0.005, "-", "0.005"), (math.nan, "V", "n/a"),
])
def test_quantity(value, unit, text):
    assert quantity(value, unit) == text


def test_param_text_uses_the_registry_unit():
    assert param_text("E_b", 7e10) == "E_b = 70 GPa" and param_text("controller.u_max", 800.0) == "controller.u_max = 800 V"
    with pytest.raises(KeyError, match="not a declared parameter"):
        param_text("nope", 1.0)


# ----------------------------------------------------------------------------- sweep


def sweep_result(n=64, seed=0):
    """A duck-typed `SweepResult`: n samples of a first-order step, a 3 % spread of τ."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0.0, 10.0, 101)
    tau = 2.0 * (1 + 0.03 * rng.standard_normal(n))
    theta = np.deg2rad(10.0) * (1 - np.exp(-t[None] / tau[:, None]))
    u = 1100.0 * (1 - np.exp(-t[None] / tau[:, None]))
    fin = np.ones(n, bool)
    fin[:2] = False
    metrics = {"settling_time": 4 * tau, "peak_voltage": u.max(axis=1) + 10 * rng.standard_normal(n), "ise_theta": 0.1 * tau}
    metrics["settling_time"][2:5] = np.nan
    nom = {"theta": np.deg2rad(10.0) * (1 - np.exp(-t / 2)), "u": 1100.0 * (1 - np.exp(-t / 2)),
           "metrics": {"settling_time": 8.0, "peak_voltage": 1100.0, "ise_theta": 0.2}}
    pct = (1, 5, 25, 50, 75, 95, 99)  # what SweepResult.envelope() returns, by numpy
    envelope = lambda: {"theta": np.percentile(theta[fin], pct, axis=0), "u": np.percentile(u[fin], pct, axis=0)}
    zeta = rng.uniform(0.003, 0.008, n)
    mu_star = 100.0 * zeta  # μ* ∝ ζ (eq 28), μ = 0.5
    nom |= {"spr_margin": 0.0175, "mu_star": 0.5175}
    return types.SimpleNamespace(finished=fin, t=t, theta=theta, u=u, nominal=nom, n_samples=n, metrics=metrics,
                                 spr_ok=mu_star > 0.5, envelope=envelope, params={"zeta": zeta, "p_a": rng.normal(size=n)},
                                 mu_star=mu_star, spr_margin=mu_star - 0.5)


def test_histogram_bins_follow_n():
    """N = 64: at most √64 = 8 bins per panel (was 40), at least 3 for a bell-shaped sample."""
    r = sweep_result(64)
    fig = histograms_figure(r)
    for ax in fig.axes[:3]:
        lefts = {round(p.get_x(), 12) for p in ax.patches if isinstance(p, Rectangle)}
        assert 3 <= len(lefts) <= 8, (ax.get_xlabel(), len(lefts))
    assert "3 never reach it within T" in " ".join(x.get_text() for x in fig.axes[0].get_legend().get_texts())
    assert_legends_cover_no_data(fig)


def test_histograms_show_the_spr_verdict():
    """Issue 28 item 15: histograms.png holds the SPR margin's histogram (the violated count
    stacked in red, a line at 0) and the margin against ζ (one point per sample)."""
    r = sweep_result(64)
    fig = histograms_figure(r)
    ax_h, ax_s = fig.axes[3], fig.axes[4]
    assert ax_h.get_xlabel() == "SPR margin μ* − μ [1/s]" and "ζ" in ax_s.get_xlabel()
    n_bad = int(np.sum(r.spr_margin <= 0))
    labels = " ".join(x.get_text() for x in ax_h.get_legend().get_texts())
    assert f"SPR violated ({n_bad}, {100 * n_bad / 64:.1f} %)" in labels
    counted = sum(p.get_height() for p in ax_h.patches if isinstance(p, Rectangle))
    assert counted == 64
    pts = np.concatenate([c.get_offsets() for c in ax_s.collections])
    np.testing.assert_allclose(np.sort(pts[:, 0]), np.sort(r.params["zeta"]))
    np.testing.assert_allclose(pts[:, 1], 100.0 * pts[:, 0] - 0.5, rtol=1e-12)  # the margin is μ* − μ at that ζ
    assert_legends_cover_no_data(fig)


def test_hist_bins_is_freedman_diaconis_capped():
    """numpy's Freedman–Diaconis count where it is below the caps; √N, 40, 1 otherwise."""
    x = np.random.default_rng(3).standard_normal(1000)
    fd = len(np.histogram_bin_edges(x, bins="fd")) - 1
    assert fd < math.sqrt(1000) and hist_bins(x) == fd
    assert hist_bins(np.r_[np.zeros(60), 1.0, -1.0, 2.0, 5.0]) == 8  # IQR 0: the √N cap
    assert hist_bins(np.random.default_rng(0).standard_normal(10**5)) == 40 and hist_bins(np.ones(5)) == 1


def test_envelope_draws_the_deviation_from_the_nominal():
    """The bottom row is the bands of θ − θ_nom [deg]: its median is the samples' median minus
    the nominal, computed here with numpy."""
    r = sweep_result(64)
    fig = envelope_figure(r)
    ax = fig.axes[2]
    assert "θ$_\\mathrm{nominal}$ [deg]" in ax.get_ylabel()
    (median,) = [x for x in ax.lines if x.get_label() == "median"]
    want = np.rad2deg(np.median(r.theta[r.finished], axis=0) - r.nominal["theta"])
    np.testing.assert_allclose(median.get_ydata(), want, rtol=0, atol=1e-12)
    bands = [c for c in ax.collections if isinstance(c, PolyCollection)]
    assert len(bands) == 3
    d = np.rad2deg(r.theta[r.finished] - r.nominal["theta"])
    spread = np.max(np.percentile(d, 99, axis=0) - np.percentile(d, 1, axis=0))
    assert spread > 0.5 * np.ptp(ax.get_ylim())  # the spread fills the panel (a sliver of the top row's)
    assert_legends_cover_no_data(fig)


def test_case_figure_of_a_failed_solve(runs):
    """A failed solve's grid ends in inf and its signals in NaN: the figure is drawn, the band
    lies about the last finite command (10° at 5 s here), no warning reaches the console."""
    sc, sol, _ = runs
    half = np.asarray(sol.t) < 5.0
    cut = lambda a: np.where(half.reshape((-1,) + (1,) * (np.ndim(a) - 1)), np.asarray(a), np.nan)
    signals = ("theta", "u", "u_cmd", "nu", "eta", "theta_ref", "y_m", "theta_cmd_t")
    failed = dataclasses.replace(sol, t=np.where(half, np.asarray(sol.t), np.inf), **{k: cut(getattr(sol, k)) for k in signals})
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        fig = case_figure(failed, title="failed", reference=sc.controller.reference, mu=float(sc.controller.mu))
    (band,) = by_gid(fig.axes[0], "band")
    xy = np.concatenate([p.vertices for p in band.get_paths()])
    np.testing.assert_allclose([xy[:, 1].min(), xy[:, 1].max()], [9.8, 10.2], rtol=1e-12)
    assert "10°" in command_line(fig.axes[0]).get_label()


def test_sensitivity_figure_draws_identical_panels_once():
    """Issue 28 item 16: spr_margin = mu_star − μ (μ fixed) has mu_star's indices exactly:
    one panel, titled with both; a metric with other indices keeps its own panel."""
    from jaxfin._plot.studies import same_indices

    r = sensitivity_result()
    r.indices["spr_margin"] = {n: dict(e) for n, e in r.indices["mu_star"].items()}
    assert same_indices(r) == {"spr_margin": "mu_star"}
    fig = sensitivity_figure(r)
    axes = [ax for ax in fig.axes if ax.get_visible()]
    assert len(axes) == len(r.metrics) - 1
    assert axes[0].get_title() == "mu_star = spr_margin (μ* − μ, μ fixed)"
    assert [ax.get_title() for ax in axes[1:]] == ["settling_time", "peak_voltage", "ise_theta"]


def test_sensitivity_warns_when_an_interval_is_wider_than_the_range():
    """Issue 28 item 16: at small N a 95 % CI can be wider than [0, 1] (the issue's S1 = 1.214
    at N = 32): one warning line naming it; none when every interval is narrower."""
    import jaxfin
    from jaxfin._sensitivity import warn_wide_intervals

    e = lambda lo, hi: {"S1": 0.5, "S1_ci": [lo, hi], "ST": 0.6, "ST_ci": [0.4, 0.8]}
    with pytest.warns(jaxfin.JaxfinWarning) as rec:
        warn_wide_intervals({"peak_voltage": {"zeta": e(-0.2, 1.214), "E_b": e(0.1, 0.3)}}, 32)
    (msg,) = [str(w.message) for w in rec]
    assert "1 Sobol index interval(s) are wider" in msg and "S1 of zeta for peak_voltage: 95 % CI [-0.2, 1.21]" in msg
    assert "N = 32" in msg and "--n-base" in msg
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        warn_wide_intervals({"peak_voltage": {"zeta": e(0.1, 0.9), "E_b": e(None, None)}}, 32)


def test_histograms_put_a_tick_offset_into_the_label_and_scale_units():
    """An ISE that varies in its 5th digit (1.547e−4 ± 1e−9): matplotlib's offset text
    ("1e−9+1.547e−4") would sit on the axis label; it is hidden, and the label's second line
    says how a tick reads — tick × 10^k + offset gives the tick's position. The scatter
    against E_b is drawn in GPa, with the unit in its label."""
    import re

    from matplotlib.ticker import ScalarFormatter

    r = sweep_result(256)
    rng = np.random.default_rng(1)
    r.metrics["ise_theta"] = 1.547e-4 + 1e-9 * rng.standard_normal(256)
    r.nominal["metrics"]["ise_theta"] = 1.547e-4
    e_b = 7e10 * (1 + 0.05 * rng.standard_normal(256))
    r.params = {"E_b": e_b}
    fig = histograms_figure(r)
    FigureCanvasAgg(fig).draw()
    ax = fig.axes[2]
    assert not ax.xaxis.offsetText.get_visible()
    label = ax.get_xlabel()
    m = re.search(r"value = tick \$\\times 10\^\{(-?\d+)\}\$ ([+−]) ([0-9.e+-]+)$", label)
    assert m, label
    k, sign, off = int(m[1]), m[2], float(m[3])
    off = off if sign == "+" else -off
    fmt = ax.xaxis.get_major_formatter()
    assert isinstance(fmt, ScalarFormatter)
    locs = [x for x in ax.get_xticks() if ax.get_xlim()[0] <= x <= ax.get_xlim()[1]]
    assert len(locs) >= 3
    for x in locs:
        text = re.sub(r"[^0-9.−-]", "", fmt(x)).replace("−", "-")
        assert float(text) * 10.0**k + off == pytest.approx(x, rel=1e-9, abs=1e-15), (text, x)
    # No offset where none is needed: the other panels keep a one-line label.
    assert "\n" not in fig.axes[1].get_xlabel()
    ax_s = fig.axes[4]
    assert ax_s.get_xlabel() == "E_b [GPa]"
    pts = np.concatenate([c.get_offsets() for c in ax_s.collections])
    np.testing.assert_allclose(np.sort(pts[:, 0]), np.sort(e_b / 1e9), rtol=1e-12)


# ----------------------------------------------------------------------------- frequency


def _plant(seed=0, zeta1=0.00501):
    """A duck-typed `PlantResponse`: three modes, θ/u = Σ bᵢ/(ωᵢ² − ω² + 2jζᵢωᵢω)."""
    w = np.logspace(0, 4, 600)
    omega = np.array([50.0, 450.0, 1400.0]) * (1 + 0.02 * seed)
    zeta = np.array([zeta1, 0.005, 0.005])
    b = np.array([1.0, -0.3, 0.1])
    s = 1j * w[:, None]
    th = np.sum(b / (omega**2 + s**2 + 2 * zeta * omega * s), axis=1)
    mu = 0.5
    y = (1j * w + mu) * th
    return types.SimpleNamespace(w=w, theta_u=th, y_u=y, omega=omega, zeta=zeta, mu=mu, mu_star=float(np.min(2 * zeta * omega)),
                                 spr_ok=bool(np.min(2 * zeta * omega) > mu))


def _texts(fig):
    out = [fig._suptitle.get_text()] if fig._suptitle else []
    for ax in fig.axes:
        out += [ax.get_title(), ax.get_xlabel(), ax.get_ylabel()]
        out += [t.get_text() for t in ax.texts]
    for leg in fig.legends:
        out += [t.get_text() for t in leg.get_texts()]
    return out


def assert_subscripts_are_mathtext(fig):
    """No plain-text subscript ("2ζ_iω_i", "φ_{n+1}"): every "_" sits inside $…$."""
    import re

    for text in _texts(fig):
        outside = re.sub(r"\$[^$]*\$", "", text)
        assert "_" not in outside, text


def test_ensemble_bode_shows_the_band_relative_to_the_nominal():
    """With an ensemble, a third row holds |G| of the samples relative to the nominal [dB]:
    its band is numpy's 5–95 % of 20 log10(|G_k|/|G_nom|) and fills the panel (on the |G|
    axes it is hidden under the nominal line away from the resonances)."""
    from jaxfin._plot.frequency import bode_figure

    nom = _plant()
    samples = [_plant(seed) for seed in np.linspace(-1, 1, 16)]
    resp = types.SimpleNamespace(theta_u=np.stack([p.theta_u for p in samples]), y_u=np.stack([p.y_u for p in samples]))
    fig = bode_figure(nom, types.SimpleNamespace(response=resp, index=np.arange(16)))
    assert len(fig.axes) >= 6
    for col, key in enumerate(("theta_u", "y_u")):
        ax = [a for a in fig.axes if "nominal" in a.get_ylabel() and a.get_ylabel().startswith(("|θ/u|", "|y/u|"))][col]
        (band,) = [c for c in ax.collections if isinstance(c, PolyCollection)]
        ys = band.get_paths()[0].vertices[:, 1]
        rel = 20 * np.log10(np.abs(getattr(resp, key)) / np.abs(getattr(nom, key))[None])
        assert ys.max() == pytest.approx(np.percentile(rel, 95, axis=0).max(), rel=1e-9)
        assert ys.min() == pytest.approx(np.percentile(rel, 5, axis=0).min(), rel=1e-9)
        assert np.ptp(ys) > 0.5 * np.ptp(ax.get_ylim())
    assert_subscripts_are_mathtext(fig)
    assert_legends_cover_no_data(fig)


def test_spr_certificate_bars_are_not_hidden_by_the_mu_line():
    """Mode 1's 2ζ₁ω₁ = 0.501 against μ = 0.5: the μ line is drawn behind the bars, every
    bar carries its value, and the axis starts well below both."""
    from matplotlib.patches import Rectangle as R

    from jaxfin._plot.frequency import mode_shapes_figure, spr_figure

    nom = _plant()
    fig = spr_figure(nom)
    ax2 = fig.axes[-1] if fig.axes[-1].get_ylabel().startswith("$2") else [a for a in fig.axes if a.get_ylabel().startswith("$2")][0]
    bars = [p for p in ax2.patches if isinstance(p, R)]
    dmp = 2 * nom.zeta * nom.omega
    np.testing.assert_allclose(sorted(b.get_height() for b in bars), np.sort(dmp), rtol=1e-12)
    (mu_line,) = [line for line in ax2.lines if np.allclose(line.get_ydata(), nom.mu)]
    assert mu_line.get_zorder() < min(b.get_zorder() for b in bars)
    labels = [t.get_text() for t in ax2.texts]
    assert labels == [f"{d:.4g}" for d in dmp] and labels[0] == "0.501"
    assert ax2.get_ylim()[0] <= min(dmp.min(), nom.mu) / 2
    assert_subscripts_are_mathtext(fig)
    shapes = types.SimpleNamespace(x=np.linspace(0, 0.14, 11), w=np.sin(np.outer([1, 2], np.linspace(0, 3, 11))),
                                   tip_rotation=np.array([1.0, 2.0]), frequency_hz=np.array([8.0, 70.0]),
                                   fin_angle=np.array([0.5, 0.1]))
    assert_subscripts_are_mathtext(mode_shapes_figure(shapes, n_modes=2))
