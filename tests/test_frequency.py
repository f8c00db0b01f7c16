"""The plant in the frequency domain: state space vs python-control, the FE matrices and the
modal sum; SPR shading vs the certificate; margins vs python-control's `margin`; the frozen
loop's gain vs the control law; mode shapes vs scipy's Hermite spline; state-space files."""

import json
import sys
from pathlib import Path

import control
import equinox as eqx
import jax
import jax.numpy as jnp
import matplotlib as mpl
import numpy as np
import pytest
import scipy.interpolate
import scipy.io

import jaxfin
from jaxfin._cli import main
from jaxfin._frequency import magnitude_phase
from jaxfin._plot.frequency import bode_figure, mode_shapes_figure, spr_figure
from jaxfin._sweep.api import load_sweep_config
from . import reference as ref

ROOT = Path(__file__).resolve().parents[1]
L_BEAM = 0.14
MU = 0.5


@pytest.fixture(scope="module")
def paper():
    sc = jaxfin.Scenario.paper(-10.0)
    return sc, sc.modal()


def physical_transfer(alpha, mu, w):
    """The 4×2 matrix (θ, θ̇, y, w_tip) / (u, m_a) from the FE matrices of tests/reference.py,
    q = (−ω²M + jωC + K_m)⁻¹ (B0 u + e*/L m_a), with the modal damping C = M V 2ZΩ Vᵀ M (no modal sum)."""
    m_a0, p_a = ref.aero_default(alpha)
    r = ref.modal(ref.params(), m_a0, p_a)
    M, Km, B0, V = r["M"], r["K_m"], r["B0"], r["V"]
    C = M @ V @ np.diag(2 * r["zeta"] * r["omega"]) @ V.T @ M
    e = np.zeros(M.shape[0])
    e[-2] = 1.0
    F = np.stack([B0, e / L_BEAM], axis=1)
    out = np.empty((w.size, 4, 2), dtype=complex)
    for k, x in enumerate(w):
        tip = e @ np.linalg.solve(-(x**2) * M + 1j * x * C + Km, F)  # w_{n+1} per input
        theta = tip / L_BEAM
        out[k] = np.stack([theta, 1j * x * theta, (1j * x + mu) * theta, tip])
    return out


def modal_sum(alpha, mu, w):
    """θ/u = Σ c0ᵢb1ᵢ/(ωᵢ² − ω² + 2jζᵢωᵢω) and y/u = (jω + μ)θ/u from tests/reference.py's modes."""
    m_a0, p_a = ref.aero_default(alpha)
    r = ref.modal(ref.params(), m_a0, p_a)
    den = r["omega"] ** 2 - w[:, None] ** 2 + 2j * (r["zeta"] * r["omega"]) * w[:, None]
    theta = np.sum(r["cb"] / den, axis=1)
    return theta, (1j * w + mu) * theta


def rel_err(a, b):
    return float(np.max(np.abs(np.asarray(a) - b) / np.abs(b)))


def test_state_space_matches_python_control_fe_and_modal_sum(paper):
    sc, m = paper
    ss = m.state_space(MU)
    assert ss.inputs == ("u", "m_a") and ss.outputs == ("theta", "theta_dot", "y", "w_tip")
    w = jaxfin.frequency_grid(m)
    # Points around every resonance: the half-power band ω_i(1 ± ζ_i) holds several grid points.
    for om, z in zip(np.asarray(m.omega), np.asarray(m.zeta)):
        assert np.sum(np.abs(w / om - 1) <= z) >= 5
    G = np.asarray(jaxfin.frequency_response(ss, w))
    # python-control's own evaluation of the exported system.
    G_ctrl = np.moveaxis(control.frequency_response(ss.to_control(), w).complex, -1, 0)  # (n_w, 4, 2)
    assert rel_err(G, G_ctrl) < 1e-10
    # The modal sum of the same modes, written out here: θ/u, θ̇/u, y/u, w_tip/u and θ/m_a.
    den = np.asarray(m.omega_sq) - w[:, None] ** 2 + 1j * np.asarray(m.damping) * w[:, None]
    th_u = np.sum(np.asarray(m.c0 * m.b1) / den, axis=1)
    th_m = np.sum(np.asarray(m.c0 * m.ba) / den, axis=1)
    s = 1j * w
    for j, th in ((0, th_u), (1, th_m)):
        want = np.stack([th, s * th, (s + MU) * th, L_BEAM * th], axis=1)
        assert rel_err(G[:, :, j], want) < 1e-10
    r = jaxfin.plant_response(m, jnp.asarray(MU), w)
    assert rel_err(r.theta_u, th_u) < 1e-12 and rel_err(r.y_u, (s + MU) * th_u) < 1e-12
    # Fully independent: the FE matrices of tests/reference.py (scipy's eigensolver, no modal
    # sum). At a resonance peak G ∝ 1/(2ζω_i²) moves by (1/ζ = 200)·δω_i/ω_i, so the two
    # eigensolvers' ~5e-13 apart in ω_i show as ~1e-10 there; 1e-9 allows for that.
    assert rel_err(G, physical_transfer(-10.0, MU, w)) < 1e-9
    assert rel_err(r.y_u, modal_sum(-10.0, MU, w)[1]) < 1e-9


def test_ss2tf_of_the_first_modes_matches(paper):
    # python-control's ss2tf works with polynomial coefficients, which lose ~1e-5 on the 20-state
    # plant (ω² spans 1e3..1e9); on the first two modes (8 states) it is exact enough to compare.
    sc, m = paper
    m2 = eqx.tree_at(lambda x: (x.omega_sq, x.zeta, x.b1, x.c0, x.ba, x.V), m,
                     (m.omega_sq[:2], m.zeta[:2], m.b1[:2], m.c0[:2], m.ba[:2], m.V[:, :2]))
    ss = m2.state_space(MU).select("y", "u")
    tf = control.ss2tf(ss.to_control())
    w = jaxfin.frequency_grid(m2)
    assert rel_err(jaxfin.frequency_response(ss, w)[:, 0, 0], tf(1j * w).ravel()) < 1e-10


def test_state_space_jits_and_differentiates(paper):
    sc, m = paper

    def gain(m, mu, w):
        return jnp.abs(jaxfin.frequency_response(m.state_space(mu), w[None])[0, 2, 0])  # |y/u|

    w0 = jnp.asarray(300.0)
    g = jax.jit(jax.grad(gain, argnums=(0, 1, 2)))(m, jnp.asarray(MU), w0)
    h = 1e-6
    fd_mu = (gain(m, MU + h, w0) - gain(m, MU - h, w0)) / (2 * h)
    fd_w = (gain(m, MU, w0 + 1e-4) - gain(m, MU, w0 - 1e-4)) / 2e-4
    dw2 = 1e-3 * float(m.omega_sq[0])
    bump = lambda d: eqx.tree_at(lambda x: x.omega_sq, m, m.omega_sq.at[0].add(d))
    fd_w2 = (gain(bump(dw2), MU, w0) - gain(bump(-dw2), MU, w0)) / (2 * dw2)
    assert float(g[1]) == pytest.approx(float(fd_mu), rel=1e-6)
    assert float(g[2]) == pytest.approx(float(fd_w), rel=1e-6)
    assert float(g[0].omega_sq[0]) == pytest.approx(float(fd_w2), rel=1e-5)
    assert float(jax.jit(gain)(m, MU, w0)) == pytest.approx(float(gain(m, MU, w0)), rel=1e-13)


# The README's `jaxfin modal --config examples/sweep_paper.toml --bode --n-samples 24` runs the same
# 24-sample ensemble in the "single" group of tests/test_examples.py: one worker, shared programs.
@pytest.mark.xdist_group("single")
def test_spr_shading_agrees_with_certificate_on_both_sides_of_mu_star():
    sc, spec = load_sweep_config(ROOT / "examples" / "sweep_paper.toml")
    nominal, ens = jaxfin.ensemble_response(sc, spec, n_samples=24, seed=0)
    r = ens.response
    ok = np.asarray(r.spr_ok)
    ratio = np.asarray(r.mu) / np.asarray(r.mu_star)
    assert ok.any() and (~ok).any() and (ratio > 1.5).any()  # samples on both sides of μ*
    re = np.asarray(r.y_u).real
    for i in range(ratio.size):
        if ok[i]:
            # The certificate is sufficient: no point of the grid may violate Re > 0.
            assert not np.asarray(r.spr_violated[i]).any()
        if ratio[i] > 1.5:
            # Well past μ*, the first mode's negative real part dominates (docs/model.md §11).
            assert np.asarray(r.spr_violated[i]).any()
        assert (re[i] <= 0).any() <= (not ok[i])  # violated on the jω axis ⇒ the certificate fails
    # The figure shades exactly the ω where Re{G_y} ≤ 0 on the nominal at μ = 0.8 (past μ*).
    m = sc.modal()
    bad = jaxfin.plant_response(m, jnp.asarray(0.8), nominal.w)
    wd = np.logspace(-1.5, 5.6, 20000)  # an independent dense grid
    with mpl.rc_context(jaxfin._plot.STYLE):
        fig = spr_figure(bad)
    spans = [p for p in fig.axes[0].patches if p.get_facecolor()[3] > 0 and p.get_width() > 0]
    assert spans, "no shading where Re{G_y} ≤ 0"
    re_dense = np.real((1j * wd + 0.8) * np.sum(np.asarray(m.c0 * m.b1) /
                       (np.asarray(m.omega_sq) - wd[:, None] ** 2 + 1j * np.asarray(m.damping) * wd[:, None]), axis=1))
    shaded = np.zeros(wd.size, bool)
    for p in spans:
        x0, x1 = p.get_x(), p.get_x() + p.get_width()
        shaded |= (wd >= x0) & (wd <= x1)
    assert np.all(shaded[re_dense < 0])  # every violation is shaded
    assert np.mean(re_dense[shaded] < 0) > 0.8  # and the shading is not much wider
    ok_fig = spr_figure(jaxfin.plant_response(m, jnp.asarray(MU), nominal.w))
    assert not [p for p in ok_fig.axes[0].patches if p.get_width() > 0]
    with mpl.rc_context(jaxfin._plot.STYLE):
        ens_figs = [bode_figure(nominal, ens), spr_figure(nominal, ens)]
    for f in ens_figs:  # legends outside the axes (they cover no data)
        assert all(not ax.get_legend() for ax in f.axes) and f.legends


@pytest.mark.xdist_group("single")
def test_modal_bode_n_samples_uses_uncertain_and_says_so(tmp_path, capsys, monkeypatch):
    """Issue 28 item 6: `modal --bode --n-samples` draws its bands from [uncertain]: it must
    not warn that it ignores the table, and it says that it uses it (same 24-sample ensemble
    as the test above: the compiled programs are shared; the figures, tested above, are not drawn)."""
    import jaxfin._plot.frequency as plot_frequency

    for name in ("plot_bode", "plot_spr"):
        monkeypatch.setattr(plot_frequency, name, lambda *a, **k: None)
    cfg = str(ROOT / "examples" / "sweep_paper.toml")
    assert main(["modal", "--config", cfg, "--bode", "--n-samples", "24", "--out", str(tmp_path / "b")]) == 0
    err = capsys.readouterr().err
    assert "ignoring" not in err and "[uncertain]" in err
    assert f"bands over the first 24 samples of the [uncertain] table of {cfg}" in err
    sc, spec = load_sweep_config(cfg)
    _, ens = jaxfin.ensemble_response(sc, spec, n_samples=24, seed=0)
    npz = np.load(tmp_path / "b" / "frequency_response.npz")
    np.testing.assert_array_equal(npz["samples_mu_star"], np.asarray(ens.response.mu_star))
    # Without --n-samples the table is not used, and the warning says so.
    assert main(["modal", "--config", cfg]) == 0
    assert "ignoring [uncertain]" in capsys.readouterr().err


def _siso(A, B, C):
    return jaxfin.StateSpace(A=jnp.asarray(A, float), B=jnp.asarray(B, float), C=jnp.asarray(C, float),
                             D=jnp.zeros((1, 1)), states=tuple(f"x{i}" for i in range(len(A))), inputs=("e",),
                             outputs=("v",), input_units=("V",), output_units=("V",))


@pytest.mark.filterwarnings("ignore:overflow encountered:RuntimeWarning")  # python-control's polynomials
def test_margins_match_python_control(paper):
    sc, m = paper
    # A loop with finite margins: 20/((s+1)(s+2)(s+3)).
    L3 = _siso([[0, 1, 0], [0, 0, 1], [-6, -11, -6]], [[0], [0], [1]], [[20, 0, 0]])
    cases = [L3, jaxfin.frozen_loop(m, sc.controller, [2000.0, 0.0, 0.0]).loop]
    lag = jaxfin.CGTController(amp_lag=True, amp_tau=1e-3)
    cases.append(jaxfin.frozen_loop(m, lag, [800.0, 0.0, 0.0]).loop)
    for loop in cases:
        mine = jaxfin.stability_margins(loop)
        theirs = control.margin(loop.to_control())
        for a, b in zip((mine.gm, mine.pm, mine.wcg, mine.wcp), theirs):
            assert (np.isinf(a) and np.isinf(b)) or (np.isnan(a) and np.isnan(b)) or a == pytest.approx(float(b), rel=1e-8)
    assert jaxfin.stability_margins(L3).gm == pytest.approx(3.0, rel=1e-10)  # 60/20: analytic


def _with_delay(ctrl, tau):
    return eqx.tree_at(lambda c: c.measurement, ctrl, jaxfin.Measurement(delay=tau), is_leaf=lambda x: x is None)


@pytest.mark.filterwarnings("ignore:overflow encountered:RuntimeWarning")
@pytest.mark.filterwarnings("ignore:invalid value encountered:RuntimeWarning")
def test_delay_margins_match_python_control_pade(paper):
    """Issue 28 item 3: the frozen loop with a measurement delay τ has L = k·G_y·A·e^{−sτ}; its
    margins (delay exact on jω) agree with python-control's `margin` on the same loop in series
    with `control.pade(τ, 10)`. The loop is time-scaled by ω₀ (L(ω₀s): margins unchanged,
    frequencies /ω₀) so that python-control's polynomial method stays well conditioned."""
    sc, m = paper
    nu = [540.0, 3000.0, 3000.0]
    free = jaxfin.frozen_loop(m, sc.controller, nu).margins()
    lag = jaxfin.CGTController(amp_lag=True, amp_tau=2e-5)
    for ctrl, tau in ((sc.controller, 1e-4), (lag, 2e-5)):
        fl = jaxfin.frozen_loop(m, _with_delay(ctrl, tau), nu)
        mine = fl.margins()
        r, w0 = fl.rational, 1e4
        num, den = control.pade(tau * w0, 10)
        Ls = control.series(control.ss(np.asarray(r.A) / w0, np.asarray(r.B) / w0, np.asarray(r.C), np.asarray(r.D)),
                            control.tf(num, den))
        gm, pm, wcg, wcp = control.margin(Ls)
        assert mine.gm == pytest.approx(gm, rel=1e-7) and mine.pm == pytest.approx(pm, rel=1e-7)
        assert mine.wcg == pytest.approx(wcg * w0, rel=1e-7) and mine.wcp == pytest.approx(wcp * w0, rel=1e-7)
        assert np.isfinite(mine.gm) and mine.pm < free.pm - 20  # the delay bounds the gain and costs phase
        if tau == 1e-4:  # 100 µs at ν̂₁ = 540: the linear loop is unstable (gain margin < 1, pm < 0)
            assert mine.gm < 1 and mine.pm < 0
        # The state space holds the simulator's first-order Padé: rational·(1 − sτ/2)/(1 + sτ/2).
        w = np.logspace(1, 5, 30)
        pade1 = (1 - 1j * w * tau / 2) / (1 + 1j * w * tau / 2)
        want = np.asarray(jaxfin.frequency_response(r, w))[:, 0, 0] * pade1
        assert rel_err(jaxfin.frequency_response(fl.loop, w)[:, 0, 0], want) < 1e-9
        assert fl.loop.states[-1] == "w_delay" and len(fl.loop.states) == len(r.states) + 1
        assert rel_err(fl.response(w), np.asarray(jaxfin.frequency_response(r, w))[:, 0, 0] * np.exp(-1j * w * tau)) < 1e-12
    # Without a delay nothing changes: the same loop and margins as before.
    same = jaxfin.frozen_loop(m, _with_delay(sc.controller, 1e-4), nu).margins(delay=False)
    assert (same.pm, same.gm) == (free.pm, free.gm)
    assert free.pm == pytest.approx(float(control.margin(jaxfin.frozen_loop(m, sc.controller, nu).loop.to_control())[1]),
                                    rel=1e-8)


def test_noise_delay_example_margin_has_the_delay(tmp_path, capsys):
    """Issue 28 item 3: `modal --loop` on examples/noise_delay.toml (20 µs) prints a phase
    margin that differs from the delay-free one, says what the loop includes, and writes both."""
    out = tmp_path / "nd"
    cfg = str(ROOT / "examples" / "noise_delay.toml")
    assert main(["modal", "--config", cfg, "--loop", "--nu", "540,3000,3000", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    lp = json.loads((out / "modal.json").read_text())["loop"]
    assert lp["measurement_delay_s"] == 2e-5 and "measurement delay" in lp["included"][0]
    assert abs(lp["phase_margin_deg"] - lp["without_delay"]["phase_margin_deg"]) > 1.0
    assert f"phase margin {lp['phase_margin_deg']:.4g}°" in text and "without the measurement delay" in text
    assert "the loop includes: measurement delay" in text
    assert np.load(out / "loop_state_space.npz")["states"][-1] == "w_delay"
    sc = jaxfin.load_scenario(cfg)
    no_delay = eqx.tree_at(lambda c: c.measurement, sc.controller, None)
    ref_pm = jaxfin.frozen_loop(sc.modal(), no_delay, [540.0, 3000.0, 3000.0]).margins().pm
    assert lp["without_delay"]["phase_margin_deg"] == pytest.approx(ref_pm, rel=1e-12)


def test_frozen_loop_is_the_control_law_linearized(paper):
    sc, m = paper
    ctrl = jaxfin.CGTController(Gamma_p=jnp.diag(jnp.array([1e3, 2e3, 3e3])), amp_lag=True, amp_tau=2e-3)
    nu = jnp.array([700.0, 50.0, 20.0])
    fl = jaxfin.frozen_loop(m, ctrl, nu)
    # −∂u/∂y of the law itself (eq 34) at ỹ = 0, with x_m at its steady state.
    u_m = ctrl.mu * ctrl.theta_cmd
    x_m = -ctrl.ref.B_m * u_m / ctrl.ref.A_m
    theta = x_m / ctrl.mu  # y = μθ = y_m = x_m: ỹ = 0
    z = jnp.concatenate([nu, jnp.array([x_m, 0.0])])

    def u_of(dy):
        return ctrl(0.0, theta, dy, z).u_cmd

    h = 1e-6
    k_fd = -(u_of(h) - u_of(-h)) / (2 * h)
    assert float(fl.gain) == pytest.approx(float(k_fd), rel=1e-7)
    w = np.logspace(0, 4, 50)
    _, y = modal_sum(-10.0, ctrl.mu, w)
    want = float(fl.gain) * y / (1j * w * 2e-3 + 1)
    assert rel_err(jaxfin.frequency_response(fl.loop, w)[:, 0, 0], want) < 1e-9


def test_mode_shapes_are_the_hermite_interpolation_of_the_eigenvectors(paper):
    sc, m = paper
    fe = sc.beam.assemble()
    s = jaxfin.mode_shapes(fe, m, points_per_element=8)
    V = np.asarray(m.V)
    n_el = V.shape[0] // 2
    xn = np.linspace(0, L_BEAM, n_el + 1)
    for i in range(3):
        w_n = np.concatenate([[0.0], V[0::2, i]])
        phi_n = np.concatenate([[0.0], V[1::2, i]])
        spline = scipy.interpolate.CubicHermiteSpline(xn, w_n, phi_n)
        np.testing.assert_allclose(np.asarray(s.w[i]), spline(np.asarray(s.x)), rtol=0, atol=1e-12 * np.abs(w_n).max())
        assert float(s.tip_rotation[i]) == pytest.approx(V[-1, i], rel=1e-14)
        assert float(s.fin_angle[i]) == pytest.approx(V[-2, i] / L_BEAM, rel=1e-12)
    # The first mode is the cantilever's: tip slope ≈ 1.5·w_tip/L for a tip-loaded beam (φ/θ ≈ 1.47 here).
    assert float(s.tip_rotation[0] / s.fin_angle[0]) == pytest.approx(1.5, abs=0.1)
    np.testing.assert_allclose(np.asarray(s.frequency_hz), np.asarray(m.omega) / (2 * np.pi), rtol=1e-15)
    with mpl.rc_context(jaxfin._plot.STYLE):
        fig = mode_shapes_figure(s)
    assert not fig.axes[0].get_legend() and fig.legends


def test_state_space_files_round_trip(paper, tmp_path, monkeypatch):
    sc, m = paper
    ss = m.state_space(MU)
    jaxfin.write_state_space(tmp_path / "ss.mat", ss)
    jaxfin.write_state_space(tmp_path / "ss.npz", ss)
    mat = scipy.io.loadmat(tmp_path / "ss.mat")
    npz = np.load(tmp_path / "ss.npz")
    for k in "ABCD":
        assert np.array_equal(mat[k], np.asarray(getattr(ss, k))) and np.array_equal(npz[k], np.asarray(getattr(ss, k)))
    assert [str(x[0][0]) for x in mat["outputs"]] == ["theta", "theta_dot", "y", "w_tip"]
    # Issue 28 item 18: y = θ̇ + μθ depends on μ, so the files record it.
    assert mat["mu"].shape == (1, 1) and mat["mu"][0, 0] == MU and float(npz["mu"][0, 0]) == MU
    assert list(npz["inputs"]) == ["u", "m_a"] and list(npz["input_units"]) == ["V", "N*m"]
    with pytest.raises(ValueError, match=r"suffix must be \.npz or \.mat, got '\.csv'"):
        jaxfin.write_state_space(tmp_path / "ss.csv", ss)
    # The .mat writer is numpy only (scipy is a test dependency, the independent reader above):
    # with scipy hidden it writes the same bytes.
    monkeypatch.setitem(sys.modules, "scipy.io", None)
    monkeypatch.setitem(sys.modules, "scipy", None)
    jaxfin.write_state_space(tmp_path / "x.mat", ss)
    assert (tmp_path / "x.mat").read_bytes() == (tmp_path / "ss.mat").read_bytes()
    monkeypatch.undo()
    assert [str(x[0][0]) for x in mat["input_units"]] == ["V", "N*m"] and mat["A"].shape == np.asarray(ss.A).shape
    monkeypatch.setitem(sys.modules, "control", None)
    with pytest.raises(ImportError, match="pip install control"):
        ss.to_control()


def test_modal_json_reports_hz_and_spr_terms(paper, tmp_path, capsys):
    sc, m = paper
    out = tmp_path / "m"
    assert main(["modal", "--json", "--out", str(out), "--loop", "--nu", "2000,0,0"]) == 0
    printed = json.loads(capsys.readouterr().out)
    written = json.loads((out / "modal.json").read_text())
    assert printed == written
    np.testing.assert_allclose(written["frequency_hz"], np.asarray(m.omega) / (2 * np.pi), rtol=1e-14)
    np.testing.assert_allclose(written["omega_rad_s"], np.asarray(m.omega), rtol=1e-14)
    d = np.asarray(written["damping_2zeta_omega"])
    np.testing.assert_allclose(written["spr_contribution"], np.asarray(written["c0b1"]) * (d - MU), rtol=1e-14)
    assert written["loop"]["gain_margin"] is None  # inf: no phase crossover (SPR loop, positive gain)
    # Issue 28 item 21: written consistently (the margin, its dB value and its crossover all
    # null) and documented where the README states the JSON rule.
    assert written["loop"]["gain_margin_db"] is None and written["loop"]["phase_crossover_rad_s"] is None
    readme = " ".join((ROOT / "docs" / "commands.md").read_text().split())  # the site's "Files and JSON"
    assert "*infinite* for a stability margin with no crossover (`gain_margin`, `gain_margin_db`" in readme
    assert 90.0 < written["loop"]["phase_margin_deg"] < 91.0
    ss = np.load(out / "state_space.npz")
    assert np.array_equal(ss["A"], np.asarray(m.state_space(MU).A))
    loop = np.load(out / "loop_state_space.npz")  # k·(μC₀, C₀) with k = ν̂₁ = 2000
    np.testing.assert_allclose(loop["C"][0], 2000.0 * ss["C"][2], rtol=1e-15)
    assert (out / "loop.png").stat().st_size > 0


def test_bad_modal_flags_are_one_line_errors(capsys):
    assert main(["modal", "--n-samples", "4"]) == 2
    assert "--n-samples needs --bode and a sweep file" in capsys.readouterr().err
    assert main(["modal", "--nu", "1,2,3"]) == 2
    assert "--nu is the gains of --loop" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["modal", "--loop", "--nu", "1,2"])
    assert "give three numbers" in capsys.readouterr().err


def test_bad_inputs_name_the_value(paper):
    sc, m = paper
    # Issue 28 item 18: μ from the controller, and the explicit form rejects what the TOML rejects.
    s1, s2 = sc.state_space(), m.state_space(sc.controller.mu)
    assert float(s1.mu) == 0.5 and all(np.array_equal(getattr(s1, k), getattr(s2, k)) for k in "ABCD")
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError, match=rf"mu = {bad:g} is invalid: must be finite and in \(0, inf\)"):
            m.state_space(mu=bad)
    with pytest.raises(ValueError, match=r"nu_hat has shape \(2,\): must be \(3,\)"):
        jaxfin.frozen_loop(m, sc.controller, [1.0, 2.0])
    with pytest.raises(ValueError, match=r"w_min = 10, w_max = 1 rad/s are invalid"):
        jaxfin.frequency_grid(m, w_min=10.0, w_max=1.0)
    with pytest.raises(ValueError, match=r"no output 'phi': valid: theta, theta_dot, y, w_tip"):
        m.state_space(MU).select("phi", "u")
    with pytest.raises(ValueError, match=r"needs a SISO loop, got 4 outputs x 2 inputs"):
        jaxfin.stability_margins(m.state_space(MU))
    with pytest.raises(ValueError, match=r"n_samples = 0 is invalid: must be an integer >= 1"):
        jaxfin.ensemble_response(sc, None, n_samples=0)


def test_magnitude_phase_unwraps():
    w = np.logspace(-1, 3, 400)
    G = 1.0 / (1j * w + 1.0) ** 3  # phase from 0 to −270°: unwrapped, not folded to ±180
    mag, ph = magnitude_phase(G)
    np.testing.assert_allclose(ph, -3 * np.degrees(np.arctan(w)), atol=1e-10)
    np.testing.assert_allclose(mag, (1 + w**2) ** -1.5, rtol=1e-14)
