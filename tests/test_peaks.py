"""Reported metrics are properties of the continuous solution, never of a save grid.

The tuned "angle" case of `examples/tune_angle.toml` (μ = 0.386 1/s, Γ = 3.8e7·I) has a
voltage spike of ≈ 1670 V at t ≈ 0.07 ms, far between the saved instants of any practical
grid (a 1-ms grid sees a few hundred volts). Its peak |u| must come out within 1e-3 relative
of an independent dense reference — scipy's Radau at rtol 1e-11 on the same vector field,
its dense output maximized by a bounded scalar search — in `jaxfin simulate`'s
metrics.json, in the tuner's `voltage = "peak"` term and its report, and in the sweep.
θ(6 s) is not reached when T < 6 s: NaN in Python, null in files.

One short horizon (T = 5 ms: the spike and the first swing) keeps the compilations small.
"""

import json
import math
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.optimize import minimize_scalar

import jaxfin
from jaxfin._cli import main
from jaxfin._online import no_derivatives, simulate_metrics
from jaxfin._runs import run_case
from jaxfin._tune import Constants, TuneConfig
from jaxfin._tune.config import with_tuning_options
from jaxfin._tune.loss import sample_terms
from jaxfin._tune.params import params_for_gains

from . import reference as R

T = 0.005  # [s]
N_SAVE = 6  # a 1-ms save grid: the old maximum over it is far too low
MU, GAMMA = 0.386, 3.8e7
CONFIG = f"""
[beam]
n_elements = 2

[controller]
reference = "angle"
mu = {MU}
Gamma = {GAMMA}

[simulation]
T = {T}
n_save = {N_SAVE}
rtol = 1e-6
atol = 1e-8
max_steps = 200000
"""


def _scenario(tmp_path):
    path = tmp_path / "tuned_angle.toml"
    path.write_text(CONFIG)
    return path, jaxfin.load_scenario(path)


def _dense_peak(sc) -> float:
    """max_t |u(t)| on [0, T] from scipy's Radau (rtol 1e-11) dense output: the largest of
    20001 samples, refined by a bounded search around it."""
    cl = sc.closed_loop()
    f = jax.jit(lambda t, y: cl(t, y))
    jac = jax.jit(jax.jacfwd(lambda y, t: cl(t, y)))
    u_of = jax.jit(jax.vmap(lambda t, y: cl.signals(t, y).u, in_axes=(0, 1)))
    sol = solve_ivp(lambda t, y: np.asarray(f(t, y)), (0.0, T), np.asarray(cl.init()), method="Radau", rtol=1e-11,
                    atol=1e-13, jac=lambda t, y: np.asarray(jac(y, t)), dense_output=True)
    assert sol.success, sol.message
    absu = lambda ts: np.abs(np.asarray(u_of(jnp.asarray(ts), jnp.asarray(sol.sol(ts)))))
    ts = np.linspace(0.0, T, 20001)
    vals = absu(ts)
    k = int(np.argmax(vals))
    dt = ts[1]
    r = minimize_scalar(lambda t: -float(absu(np.array([t]))[0]), bounds=(max(ts[k] - dt, 0.0), min(ts[k] + dt, T)), method="bounded",
                        options={"xatol": 1e-12})
    # The gains' peaks max |ν̂ᵢ| (compare's max_abs_nu) from the same dense output.
    nu_of = jax.jit(jax.vmap(lambda y: cl.split(y)[2][:3], in_axes=1))
    nu_peak = np.max(np.abs(np.asarray(nu_of(jnp.asarray(sol.sol(ts))))), axis=0)
    return max(-r.fun, vals[k]), nu_peak


@pytest.fixture(scope="module")
def case(tmp_path_factory):
    path, sc = _scenario(tmp_path_factory.mktemp("peak"))
    ref, nu_peak = _dense_peak(sc)
    return path, sc, ref, nu_peak


def test_peak_voltage_is_the_continuous_peak_in_simulate_tune_and_sweep(case, tmp_path):
    path, sc, ref, nu_peak = case
    # jaxfin simulate: metrics.json. The spike is between the saved instants: the maximum
    # over the saved trajectory (what the old metrics.json reported) cannot see it.
    out = tmp_path / "sim"
    assert main(["simulate", "--config", str(path), "--out", str(out)]) == 0
    grid_peak = float(np.max(np.abs(np.load(out / "trajectory.npz")["u"])))
    assert ref > 1600.0 and grid_peak < 0.9 * ref, (ref, grid_peak)
    m = json.loads((out / "metrics.json").read_text())["metrics"]
    assert m["peak_voltage"] == pytest.approx(ref, rel=1e-3)
    assert m["theta_6s_deg"] is None  # T < 6 s: not reached (null), not θ(T)
    # The single runs' gain peaks (compare.json's max_abs_nu): the same compiled solve.
    np.testing.assert_allclose(run_case(sc).peak_nu, nu_peak, rtol=1e-4)

    # The tuner (voltage = "peak", on the explicit Tsit5 of examples/tune_paper.toml: the
    # value of its peak term comes from the continuous solution for a diffrax solver too):
    # its loss term U and the peak of its report are the continuous peak.
    cfg = TuneConfig(voltage="peak", gamma="scalar", solver="Tsit5", T=T, n_save=N_SAVE, objective="reference")
    base = with_tuning_options(sc, cfg)
    f64 = lambda x: jnp.asarray(x, dtype=jnp.float64)
    consts = Constants(f64(1.0), f64(1.0), f64(1.0), f64(sc.controller.nu0), f64(sc.controller.Gamma), f64(sc.controller.Gamma_p))
    params, consts = params_for_gains(cfg, consts, {"mu": f64(MU), "Gamma": f64(GAMMA * np.eye(3))})
    terms, metrics, run = sample_terms(params, consts, cfg, base)
    assert bool(terms.ok)
    assert float(terms.U) == pytest.approx(ref, rel=1e-3)
    assert float(metrics.peak_voltage) == pytest.approx(ref, rel=1e-3)
    assert math.isnan(float(metrics.theta_6s_deg))

    # The sweep (one nominal sample, the default Rosenbrock solver): samples.csv.
    sweep_cfg = tmp_path / "sweep.toml"
    sweep_cfg.write_text(CONFIG + '\n[uncertain]\nzeta = { dist = "uniform", rel_low = -1e-9, rel_high = 1e-9 }')
    r = jaxfin.sweep(str(sweep_cfg), n_samples=1, out=tmp_path / "sw", batch_size=1, progress=False)
    assert float(r.metrics["peak_voltage"][0]) == pytest.approx(ref, rel=1e-3)
    assert math.isnan(float(r.metrics["theta_6s_deg"][0]))


def test_peak_voltage_meets_the_standard_at_the_default_tolerances(tmp_path):
    """The "angle" case (n = 5 elements, α = 0, μ = 0.45, Γ = 6e7) at the DEFAULT
    tolerances: its |u| peaks at ≈ 34 µs, and `jaxfin simulate`'s peak must meet the accuracy
    standard (1e-5·max|u| + 1e-3 V) against the independent numpy model's dense Radau solve
    (tests/reference.py, rtol 1e-10). Before u was under error control (and the peak located
    between the Lobatto nodes) it was 1.3 V off."""
    path = tmp_path / "angle_default.toml"
    path.write_text('[beam]\nn_elements = 5\n[aero]\nalpha_deg = 0.0\n[controller]\nreference = "angle"\n'
                    "mu = 0.45\nGamma = 6e7\n[simulation]\nT = 0.002\n")
    sc = jaxfin.load_scenario(path)
    got = run_case(sc, warn=False).metrics["peak_voltage"]
    m_a0, p_a = R.aero_default(0.0)
    ref = R.closed_loop_metrics(R.params(n_elements=5), m_a0, p_a, dict(reference="angle", mu=0.45, Gamma=6e7),
                                0.002, rtol=1e-10, atol=1e-13)["peak_voltage"]
    assert 1300.0 < ref < 1340.0, ref  # the spike, not the end of the horizon
    assert abs(got - ref) <= 1e-5 * ref + 1e-3, (got, ref)


def test_peak_voltage_of_a_sample_does_not_depend_on_its_batch():
    """Two samples of the sweep's ensemble (examples/sweep_paper.toml's, 50 ms), solved alone
    (a batch of one) and together (two lanes): the peak |u| must be the same, and must equal
    the maximum of |u| on a 1-µs grid of the same solution to its sampling error. XLA:CPU's
    fusion emitters (jax 0.10.2) once mis-evaluated the peak's refinement step in the
    two-lane program where the parabola's bracket had collapsed (x₁ = x₂), reporting 76.09
    and 74.88 V where the solution peaks at 75.99 and 74.72 V; the refinement now never
    re-evaluates a point whose value it has (`_online._peak_between_nodes`)."""
    import dataclasses

    base = jaxfin.load_scenario(str(Path(__file__).resolve().parents[1] / "examples" / "sweep_paper.toml"))
    base = dataclasses.replace(base, options=dataclasses.replace(base.options, T=0.05, n_save=50_001))
    draws = [{"E_b": 68530503002.5906, "p_a": 0.028477075882762132, "zeta": 0.004640134317298896},
             {"E_b": 72742278327.27643, "p_a": 0.022380356327097714, "zeta": 0.006778206668948098}]
    scs = [jaxfin.apply_parameters(base, {k: jnp.asarray(v) for k, v in d.items()}) for d in draws]
    both = jax.tree.map(lambda *xs: jnp.stack(xs) if eqx.is_array(xs[0]) else xs[0], *scs)
    metrics = lambda s: simulate_metrics(no_derivatives(s), 2).metrics.peak_voltage
    together = np.asarray(jax.jit(jax.vmap(metrics))(both))
    alone = np.array([float(jax.jit(metrics)(s)) for s in scs])
    np.testing.assert_allclose(together, alone, rtol=1e-9)
    for s, p in zip(scs, alone):
        u = np.abs(np.asarray(jaxfin.simulate(no_derivatives(s)).u))
        # The accuracy standard for u (1e-5·max|u| + 1e-3 V); the 1-µs grid's own sampling error is ~1e-7 V.
        assert abs(p - u.max()) <= 1e-5 * p + 1e-3, (p, u.max())
