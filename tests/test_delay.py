"""The measurement delay's Padé approximant: its phase error against e^{−jωτ} (analytic), the
order chosen from the plant's highest mode, the simulator's states against python-control's
`pade`, and the frozen loop at 10 elements against python-control's `margin` (docs/frequency.md)."""

import json
import math
from pathlib import Path

import control
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxfin
from jaxfin._cli import main
from jaxfin._frequency import pade_delay
from jaxfin._io.scenario_file import scenario_from_dict, scenario_to_dict
from jaxfin._measurement import PADE_ORDER_MAX, pade_order_for, pade_phase_error

ROOT = Path(__file__).resolve().parents[1]
TAU = 2e-5  # examples/noise_delay.toml
NU = "540,3000,3000"


def control_pade_response(n, x):
    """python-control's [n/n] Padé of e^{−s} (τ = 1) at s = jx, from its polynomials."""
    num, den = control.pade(1.0, n)
    return np.polyval(num, 1j * x) / np.polyval(den, 1j * x)


def control_phase_error(n, x):
    """∠P_n(jx) + x [rad], unwrapped from x = 0 along a fine grid ending at each x."""
    out = []
    for xe in np.atleast_1d(x):
        g = np.linspace(0.0, xe, 4001)
        out.append(np.unwrap(np.angle(control_pade_response(n, g)))[-1] + xe)
    return np.asarray(out)


def noise_delay_file(tmp_path, n_elements, extra=""):
    text = (ROOT / "examples" / "noise_delay.toml").read_text()
    cfg = tmp_path / f"nd{n_elements}.toml"
    cfg.write_text(text + f"\n[beam]\nn_elements = {n_elements}\n" + extra)
    return cfg


@pytest.mark.parametrize("n", [1, 2, 3, 5, 8])
def test_pade_phase_error_is_the_remainder_of_the_approximant(n):
    # Small ωτ: ε → (n!)² x^{2n+1} / ((2n)! (2n+1)!), the first term of e^{−x} − Q_n(−x)/Q_n(x).
    # At x where that term is 1e-9 (above rounding), then at x/1.5: the ratio tends to 1.
    f = math.factorial
    coef = f(n) ** 2 / (f(2 * n) * f(2 * n + 1))
    x = (1e-9 / coef) ** (1.0 / (2 * n + 1))
    r1, r2 = (pade_phase_error(n, v) / (coef * v ** (2 * n + 1)) for v in (x, x / 1.5))
    assert 0.75 < r1 <= 1.0 + 1e-3 and abs(r2 - 1.0) < 0.6 * abs(r1 - 1.0) + 1e-3
    # Anywhere: the phase of python-control's polynomials, and the state space is that all-pass.
    x = np.linspace(0.0, 3.0 * n, 7)
    assert np.allclose(pade_phase_error(n, x), control_phase_error(n, x), atol=1e-9)
    w = x / TAU
    G = np.asarray(jaxfin.frequency_response(pade_delay(TAU, order=n), w))[:, 0, 0]
    assert np.allclose(G, control_pade_response(n, x), rtol=1e-10, atol=1e-12)
    assert np.allclose(np.abs(G), 1.0, atol=1e-12)
    # The first-order approximant the simulator used to have: 39° short of e^{−jωτ} at ωτ = 2.5.
    assert math.degrees(pade_phase_error(1, 2.5)) == pytest.approx(2.5 * 180 / math.pi - 2 * math.degrees(math.atan(1.25)))


@pytest.mark.parametrize("x_max", [0.085, 0.64, 2.64, 10.6, 42.0])
def test_auto_order_is_the_smallest_with_a_phase_error_within_one_degree(x_max):
    n = pade_order_for(TAU, x_max / TAU)
    grid = np.linspace(0.0, x_max, 41)
    assert np.degrees(control_phase_error(n, grid).max()) <= 1.0 + 1e-9
    if n > 1:
        assert np.degrees(control_phase_error(n - 1, np.array([x_max]))[0]) > 1.0
    assert n <= PADE_ORDER_MAX


def test_simulator_delay_states_are_the_pade_state_space():
    """Measurement's delay per channel is `pade_delay(τ, n)`: the same (A, B, C, D), read off
    the controller's measurement by jacfwd, and differentiable in τ (against central differences)."""
    n = 3
    m = jaxfin.Measurement(delay=TAU, pade_order=n)
    assert m.n_state == 2 * n and m.pade_order == n
    ref = pade_delay(TAU, order=n)

    def f(w, x):
        th, thd, w_dot = m(0.0, x[0], x[1], w)
        return jnp.concatenate([w_dot, jnp.stack([th, thd])])

    w0, x0 = jnp.zeros(2 * n), jnp.zeros(2)
    Jw, Jx = jax.jacfwd(f, argnums=(0, 1))(w0, x0)
    Jw, Jx = np.asarray(Jw), np.asarray(Jx)
    for ch in range(2):
        s = slice(ch * n, (ch + 1) * n)
        assert np.allclose(Jw[s, s], ref.A, rtol=1e-13) and np.allclose(Jx[s, ch], ref.B[:, 0], rtol=1e-13)
        assert np.allclose(Jw[2 * n + ch, s], ref.C[0], rtol=1e-13) and Jx[2 * n + ch, ch] == pytest.approx(float(ref.D[0, 0]))
    # d/dτ of the delayed θ at a state off rest, against a central difference.
    w1 = jnp.linspace(0.1, 0.6, 2 * n)

    def g(tau):
        mm = jaxfin.Measurement(delay=tau, pade_order=n, delay_states=True)
        return jnp.sum(mm(0.0, 0.3, -0.2, w1)[2])

    h = 1e-10
    fd = (g(TAU + h) - g(TAU - h)) / (2 * h)
    assert float(jax.grad(g)(jnp.asarray(TAU))) == pytest.approx(float(fd), rel=1e-6)
    # Without a plant or an order: the first-order approximant (two states), as before.
    assert jaxfin.Measurement(delay=TAU).pade_order == 1


def test_pade_order_is_validated_with_a_clear_error(tmp_path):
    with pytest.raises(ValueError, match=r"controller\.measurement\.pade_order = 0 is invalid: must be an integer in \[1, 32\]"):
        jaxfin.Measurement(delay=TAU, pade_order=0)
    with pytest.raises(TypeError, match=r"controller\.measurement\.pade_order = 2\.5 is invalid: must be an integer"):
        jaxfin.Measurement(delay=TAU, pade_order=2.5)
    cfg = noise_delay_file(tmp_path, 5)
    cfg.write_text(cfg.read_text().replace("delay = 2e-5", "delay = 2e-5\npade_order = 40"))
    with pytest.raises(ValueError, match=r"measurement\.pade_order = 40 is invalid: must be an integer in \[1, 32\]"):
        jaxfin.load_scenario(str(cfg), note=lambda m: None)


def test_file_order_follows_the_plant_and_round_trips(tmp_path):
    for n_el, want in ((2, 1), (5, 2), (10, 3)):
        sc = jaxfin.load_scenario(str(noise_delay_file(tmp_path, n_el)), note=lambda m: None)
        m = sc.controller.measurement
        x = TAU * float(np.max(np.asarray(sc.modal().omega)))
        assert m.pade_order == want and m.n_state == 2 * want
        assert np.degrees(control_phase_error(want, np.array([x]))[0]) <= 1.0
        if want > 1:
            assert np.degrees(control_phase_error(want - 1, np.array([x]))[0]) > 1.0
        d = scenario_to_dict(sc)
        assert d["measurement"]["pade_order"] == want
        d = {t: {k: v for k, v in tab.items() if v is not None} for t, tab in d.items()}  # (as the TOML writer)
        assert scenario_from_dict(d)[0].controller.measurement.pade_order == want
    given = noise_delay_file(tmp_path, 10)
    given.write_text(given.read_text().replace("delay = 2e-5", "delay = 2e-5\npade_order = 6"))
    assert jaxfin.load_scenario(str(given), note=lambda m: None).controller.measurement.pade_order == 6


def _scaled(A, B, C, D, w0):
    """The system at s/w0 (margins unchanged, frequencies /w0): python-control's polynomial
    margins stay conditioned."""
    return control.ss(np.asarray(A) / w0, np.asarray(B) / w0, np.asarray(C), np.asarray(D))


@pytest.mark.filterwarnings("ignore:overflow encountered:RuntimeWarning")
@pytest.mark.filterwarnings("ignore:invalid value encountered:RuntimeWarning")
def test_ten_elements_margins_match_python_control_and_the_exported_loop(tmp_path, capsys):
    """At 10 elements (the mesh where the old first-order delay read stable): modal --loop's
    exact-delay margins are python-control's `margin` with `pade(τ, 10)`; the simulated loop
    (loop_state_space.npz) has the margins printed for it and the closed-loop poles they imply."""
    cfg = noise_delay_file(tmp_path, 10)
    out = tmp_path / "m10"
    assert main(["modal", "--config", str(cfg), "--loop", "--nu", NU, "--out", str(out)]) == 0
    cap = capsys.readouterr()
    lp = json.loads((out / "modal.json").read_text())["loop"]
    sc = jaxfin.load_scenario(str(cfg), note=lambda m: None)
    fl = jaxfin.frozen_loop(sc.modal(), sc.controller, [540.0, 3000.0, 3000.0])
    r, w0 = fl.rational, 1e5
    Lct = control.series(_scaled(r.A, r.B, r.C, r.D, w0), control.tf(*control.pade(TAU * w0, 10)))
    gm, pm, wcg, wcp = control.margin(Lct)
    assert lp["gain_margin"] == pytest.approx(gm, rel=1e-6) and lp["phase_crossover_rad_s"] == pytest.approx(wcg * w0, rel=1e-6)
    assert lp["gain_crossover_rad_s"] == pytest.approx(wcp * w0, rel=1e-5)
    # python-control's polynomial phase margin of this 53rd-order loop is 16.18° (its
    # conditioning); its own evaluation of L at the crossover gives |L| = 1 and jaxfin's 16.20°.
    assert lp["phase_margin_deg"] == pytest.approx(pm, abs=0.05)
    L_gc = complex(np.squeeze(Lct(1j * lp["gain_crossover_rad_s"] / w0)))
    assert abs(L_gc) == pytest.approx(1.0, rel=1e-8)
    assert lp["phase_margin_deg"] == pytest.approx(np.degrees(np.angle(L_gc)) + 180.0, abs=1e-6)
    assert lp["gain_margin"] < 1.0  # the exact delay: unstable at ν̂₁ = 540
    # The exported loop: its states, its margins (python-control) and its poles.
    npz = np.load(out / "loop_state_space.npz")
    sim = lp["as_simulated"]
    assert sim["pade_order"] == 3 and list(npz["states"][-3:]) == ["w_delay1", "w_delay2", "w_delay3"]
    gs, _, wgs, _ = control.margin(_scaled(npz["A"], npz["B"], npz["C"], npz["D"], w0))
    assert sim["gain_margin"] == pytest.approx(gs, rel=1e-6) and sim["phase_crossover_rad_s"] == pytest.approx(wgs * w0, rel=1e-6)
    assert sim["gain_margin"] == pytest.approx(lp["gain_margin"], rel=0.01)  # the approximant agrees to 1 % here
    poles = np.linalg.eigvals(npz["A"] - npz["B"] @ npz["C"])  # negative unit feedback
    assert poles.real.max() > 0  # unstable, as both gain margins < 1 say
    # The printout names each loop, and warns that the margins sit at the mesh's top modes.
    text = cap.out
    assert f"with the exact delay e^(−jωτ): gain margin {lp['gain_margin']:.4g}" in text
    assert f"as simulated (the delay as its Padé approximant of order 3, the loop of loop_state_space.npz" in text
    assert f"gain margin {sim['gain_margin']:.4g}" in text
    warn = [ln for ln in cap.err.splitlines() if ln.startswith("warning: not mesh-converged")]
    assert len(warn) == 1 and "at mode 20 of 20" in warn[0] and "refine [beam] n_elements" in warn[0]


def test_the_simulated_closed_loop_and_modal_agree_on_stability(tmp_path):
    """The vector field `jaxfin simulate` integrates, linearized with ν̂ frozen (Γ = 0, noise
    off; eigenvalues of its Jacobian by numpy), is unstable exactly where the frozen loop's
    gain margins (exact delay and as simulated) are below 1: at 10 elements, not at 5. With
    the old first-order delay the 10-element vector field read stable."""
    import dataclasses

    for n_el in (5, 10):
        sc = jaxfin.load_scenario(str(noise_delay_file(tmp_path, n_el)), note=lambda m: None)
        m0 = sc.controller.measurement
        fl = jaxfin.frozen_loop(sc.modal(), sc.controller, [540.0, 3000.0, 3000.0])
        gms = (fl.margins().gm, fl.simulated_margins().gm)

        def max_re(order):
            m = jaxfin.Measurement(noise_theta=0.0, noise_theta_dot=0.0, delay=m0.delay, delay_states=True,
                                   pade_order=order)
            c = dataclasses.replace(sc.controller, Gamma=np.zeros((3, 3)), nu0=np.array([540.0, 3000.0, 3000.0]),
                                    measurement=m)
            cl = dataclasses.replace(sc, controller=c).closed_loop()
            ev = np.linalg.eigvals(np.asarray(jax.jacfwd(lambda y: cl(0.0, y))(cl.init())))
            return ev[np.abs(ev) > 1e-6].real.max()

        unstable = max_re(m0.pade_order) > 0
        assert unstable == (n_el == 10) and all((g < 1) == unstable for g in gms)
        if n_el == 10:
            assert max_re(1) < 0  # the first-order approximant hid it
