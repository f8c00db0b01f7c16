"""Tuning of μ and Γ (jaxfin._tune): gradients vs finite differences, no recompilation
between steps, the SPR map and penalty, masking of failed samples, config errors, outputs.

Kept fast (< 90 s on 2 cores): one tuner (n_elements = 2, T = 1 s, 2 samples, jaxfin's
RODAS4 at tight tolerances: its forward-mode derivatives are those the examples use) is compiled once and shared by the checks that need a solve.
Those checks run inside one test function, so that `pytest -n 2` (xdist distributes tests,
not fixtures) never compiles the tuner twice; each check is a separate helper.
"""

import json
import math

import equinox as eqx
import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import pytest

from jaxfin import Beam, Scenario, SimulationOptions
from jaxfin._tune import (
    Constants,
    TuneConfig,
    Tuner,
    combine,
    masked_mean,
    params_to_gains,
    run_tuning,
    spr_penalty,
    tune_config_from_dict,
)

from . import reference as ref

UNCERTAIN = {"zeta": {"dist": "uniform", "rel_low": -0.2, "rel_high": 0.2}, "J_f": {"dist": "uniform", "rel_low": -0.1, "rel_high": 0.1}}


def _setup():
    sc = Scenario.paper()
    sc = eqx.tree_at(
        lambda s: (s.beam, s.options), sc, (Beam(n_elements=2), SimulationOptions(rtol=1e-10, atol=1e-12, max_steps=50_000))
    )
    cfg = TuneConfig(T=1.0, n_save=101, solver="rosenbrock", n_samples=2, n_val=2, steps=3, learning_rate=0.2)
    tuner = Tuner(sc, cfg, UNCERTAIN)
    result = run_tuning(tuner, progress=False)
    return tuner, result


def _step_compiles_once(setup):
    tuner, result = setup
    assert result.timing.step_traces == 1
    # More steps, with a fresh batch of the same shape and new constants: still one trace.
    train = tuner.train_batch(0)
    params, consts, opt = tuner.init(train)
    other = tuner.samples(100, tuner.cfg.n_samples)
    for batch in (train, other):
        params, opt, info = tuner.step(params, opt, consts, batch)
        jax.block_until_ready(info.loss)
    assert tuner.trace_count == 1
    assert tuner.forward_trace_count == 1  # the validation chunks reuse it too


def _gradient_matches_central_differences(setup):
    tuner, _ = setup
    train = tuner.train_batch(0)
    params, consts, opt = tuner.init(train)
    _, _, info = tuner.step(params, opt, consts, train)
    assert int(info.n_failed) == 0
    assert all(bool(jnp.all(jnp.isfinite(g))) for g in jax.tree.leaves(info.grad))
    np.testing.assert_allclose(float(info.loss), tuner.loss(params, consts, train), rtol=1e-12)
    flat, unravel = jax.flatten_util.ravel_pytree(params)
    g = np.asarray(jax.flatten_util.ravel_pytree(info.grad)[0])
    h = 1e-4
    fd = []
    for k in range(flat.size):
        e = jnp.zeros_like(flat).at[k].set(h)
        fd.append((tuner.loss(unravel(flat + e), consts, train) - tuner.loss(unravel(flat - e), consts, train)) / (2 * h))
    fd = np.asarray(fd)
    rel = np.linalg.norm(g - fd) / np.linalg.norm(fd)
    print(f"FD check: relative error {rel:.3e}; grad {g}; fd {fd}")
    assert rel < 1e-4, (g, fd, rel)


def _tuning_reduces_validation_loss_and_stays_spr(setup):
    _, r = setup
    assert len(r.loss_per_step) == 3
    assert r.loss_per_step[-1] < r.loss_per_step[0]
    assert r.validation["after"]["loss"] < r.validation["before"]["loss"]
    assert r.tuned["mu"] < r.mu_max
    spr = r.validation["after"]["spr"]
    assert spr["n_spr_ok"] == r.validation["after"]["n"]
    assert spr["min_margin"] > 0

    # The SPR summaries against μ*_i = min 2ζω over the modes of an independent modal model
    # (tests/reference.py) of each validation sample.
    mu_star = _reference_mu_star(setup[0].val_batch(), n_elements=2)
    v = r.validation
    for name, mu in [("scenario_gains", 0.5), ("after", r.tuned["mu"]), ("spr_relaxed_probe", 2 * r.mu_max)]:
        spr = v[name]["spr"]
        assert spr["mu"] == pytest.approx(mu, rel=1e-12)
        assert spr["min_mu_star"] == pytest.approx(mu_star.min(), rel=1e-9)
        assert spr["min_margin"] == pytest.approx(mu_star.min() - mu, rel=1e-9, abs=1e-12)
        assert spr["n_spr_ok"] == int(np.sum(mu_star > mu)), name
    # The cap μ_max holds over the [uncertain] box (issue 28 item 1), not only over the drawn
    # samples: ζ at its lowest (0.8·0.005), J_f over its ±10 % box on a grid, from the
    # independent modal model; μ* ∝ ζ, so the box's smallest μ* is there.
    alpha = float(setup[0].base.alpha_deg)
    m_a0, p_a = ref.aero_default(alpha)
    J_f = ref.PAPER["J_f"] * np.linspace(0.9, 1.1, 21)
    box_ref = min(ref.modal(ref.params(n_elements=2, zeta=0.004, J_f=float(j)), m_a0, p_a)["mu_star"] for j in J_f)
    np.testing.assert_allclose(r.spr_box["mu_star"], box_ref, rtol=1e-6)
    assert r.spr_box["params"]["zeta"] == pytest.approx(0.004, rel=1e-12) and "box" in r.spr_over
    np.testing.assert_allclose(r.mu_max, box_ref * (1 - setup[0].cfg.spr_margin), rtol=1e-6)  # every sample lies in the box
    assert r.tuned["mu"] < box_ref
    # This small validation set is SPR at the paper's μ = 0.5 (μ* ≈ 0.52, 0.53), and the
    # relaxed probe at 2·μ_max violates SPR on every sample: the violation is reported.
    assert v["scenario_gains"]["spr"]["n_spr_ok"] == 2
    assert v["spr_relaxed_probe"]["spr"]["n_spr_ok"] == 0 and v["spr_relaxed_probe"]["spr"]["min_margin"] < 0
    # A value-and-gradient step through the solve costs more than one forward evaluation.
    t = r.timing
    assert t.gradient_forward_ratio == pytest.approx(t.step_s / t.forward_ensemble_s, rel=1e-12)
    assert t.gradient_forward_ratio > 1.0, t


def _reference_mu_star(batch, n_elements):
    zeta = np.asarray(batch.beam.zeta)
    n = zeta.shape[0]
    zeta = zeta.reshape(n, -1)[:, 0]
    J_f, m_a0, p_a = (np.asarray(x) for x in (batch.beam.J_f, batch.aero.m_a0, batch.aero.p_a))
    out = []
    for i in range(n):
        md = ref.modal(ref.params(n_elements=n_elements, zeta=float(zeta[i]), J_f=float(J_f[i])), float(m_a0[i]), float(p_a[i]))
        out.append(float(np.min(2 * md["zeta"] * md["omega"])))
    return np.asarray(out)


def _outputs(setup, tmp_path):
    from jaxfin._cli.tune import report
    from jaxfin._io import to_jsonable
    from jaxfin._tune.outputs import write_outputs

    _, r = setup
    assert write_outputs(r, tmp_path) == [tmp_path / "tune.json", tmp_path / "tuning.png"]
    data = json.loads((tmp_path / "tune.json").read_text())
    for key in ("initial", "tuned", "loss_per_step", "validation", "timing", "mu_max"):
        assert key in data
    # The file holds exactly the typed result's dict (strict JSON: non-finite → null).
    assert data == json.loads(json.dumps(to_jsonable(r.to_dict()), allow_nan=False))
    assert r.trajectories.t.shape == r.trajectories.theta_after.shape == r.trajectories.u_before.shape
    for name in ("before", "after"):
        v = data["validation"][name]
        for m in ("ise_theta", "settling_time", "peak_voltage"):
            assert set(v[m]) in ({"mean", "p95"}, {"mean", "p95", "n_not_reached"})
        # T = 1 s: no sample settles; the statistics say so instead of averaging T.
        assert v["settling_time"]["mean"] is None and v["settling_time"]["n_not_reached"] == v["n"] - v["n_failed"]
    assert (tmp_path / "tuning.png").stat().st_size > 10_000
    assert "gradient/forward" in report(r)


def _figure_draws_real_trajectories(setup, tmp_path, monkeypatch):
    """tuning.png's nominal θ(t), u(t) are lines of n_save points (the tuning save grid, from
    the dense output), read back from the `Figure`; they used to be 2 points."""
    import jaxfin._plot.tune as plot_tune

    _, r = setup
    figs = []
    monkeypatch.setattr(plot_tune, "write_figure", lambda path, fig: figs.append(fig))
    plot_tune.plot_tuning(r, tmp_path / "tuning.png")
    ax_theta, ax_u = figs[0].axes[1], figs[0].axes[2]
    tr = r.trajectories
    n = 101  # TuneConfig(T=1.0, n_save=101)
    np.testing.assert_allclose(tr.t, np.linspace(0.0, 1.0, n), rtol=0, atol=1e-15)
    for ax, curves in ((ax_theta, (np.rad2deg(tr.theta_before), np.rad2deg(tr.theta_after))), (ax_u, (tr.u_before, tr.u_after))):
        for line, y in zip(ax.get_lines()[:2], curves):
            x_d, y_d = (np.asarray(v, dtype=float) for v in line.get_data())
            assert x_d.size == n and np.all(np.isfinite(y_d))
            np.testing.assert_array_equal(y_d, y)
            # Not a straight line: far from the chord between its end points.
            chord = y_d[0] + (y_d[-1] - y_d[0]) * (x_d - x_d[0]) / (x_d[-1] - x_d[0])
            assert np.max(np.abs(y_d - chord)) > 0.05 * np.ptp(y_d)


def test_tuning_end_to_end(tmp_path, monkeypatch):
    setup = _setup()
    _tuning_reduces_validation_loss_and_stays_spr(setup)
    _outputs(setup, tmp_path)
    _figure_draws_real_trajectories(setup, tmp_path, monkeypatch)
    _gradient_matches_central_differences(setup)
    _step_compiles_once(setup)


def test_mu_map_stays_below_cap():
    cfg = TuneConfig()
    c = Constants(*(jnp.asarray(x, dtype=jnp.float64) for x in (0.4, 1.0, 1.0)), jnp.zeros(3), jnp.eye(3), jnp.zeros((3, 3)))
    for a in (-50.0, 0.0, 50.0):
        mu = float(params_to_gains({"a_mu": jnp.asarray(a), "log_gamma": jnp.zeros(3)}, c, cfg, None)["mu"])
        assert 0.0 <= mu <= 0.4
    g = params_to_gains({"a_mu": jnp.asarray(0.0), "log_gamma": jnp.log(jnp.array([1.0, 2.0, 3.0]))}, c, cfg, None)
    np.testing.assert_allclose(np.asarray(g["Gamma"]), np.diag([1.0, 2.0, 3.0]))


def test_spr_penalty_is_a_hinge_on_the_worst_sample():
    cfg = TuneConfig(spr_margin=0.0, spr_tau=0.01)
    c = Constants(*(jnp.asarray(x, dtype=jnp.float64) for x in (1.0, 1.0, 1.0)), jnp.zeros(3), jnp.eye(3), jnp.zeros((3, 3)))
    p = lambda mu: {"a_mu": jnp.asarray(math.log(mu / (1 - mu))), "log_gamma": jnp.zeros(3)}
    mu_star = jnp.array([0.6, 0.5, 0.8])
    cert = jnp.array([True, True, True])
    inside = float(spr_penalty(p(0.4), c, cfg, mu_star, cert))
    outside = float(spr_penalty(p(0.55), c, cfg, mu_star, cert))  # violates only sample 1
    assert inside < 1e-6
    np.testing.assert_allclose(outside, 0.55 / 0.5 - 1, rtol=0.05)
    # A sample that cannot be certified at all is excluded from the cap.
    assert float(spr_penalty(p(0.55), c, cfg, mu_star, jnp.array([True, False, True]))) < 1e-5


def test_failed_samples_are_masked():
    J = jnp.array([1.0, jnp.nan, 3.0])
    ok = jnp.array([True, False, True])
    loss, data = combine(J, ok, jnp.zeros(()), TuneConfig())
    assert float(data) == 2.0 and float(loss) == 2.0
    g = {"a": jnp.array([1.0, jnp.nan, 3.0]), "b": jnp.array([[1.0, 1.0], [jnp.inf, jnp.nan], [3.0, 5.0]])}
    m = masked_mean(g, ok)
    np.testing.assert_allclose(np.asarray(m["a"]), 2.0)
    np.testing.assert_allclose(np.asarray(m["b"]), [2.0, 3.0])
    # All samples failed: zeros, not NaN.
    assert float(masked_mean({"a": jnp.array([jnp.nan])}, jnp.array([False]))["a"]) == 0.0


def test_config_errors(tmp_path):
    with pytest.raises(ValueError, match="did you mean 'steps'"):
        tune_config_from_dict({"stpes": 3})
    with pytest.raises(TypeError, match="tune.steps"):
        tune_config_from_dict({"steps": 2.5})
    with pytest.raises(ValueError, match="tune.objective"):
        TuneConfig(objective="speed")
    with pytest.raises(ValueError, match="tune.optimizer"):
        TuneConfig(optimizer="newton")
    with pytest.raises(ValueError, match="tune.solver"):
        TuneConfig(solver="NotASolver")
    with pytest.raises(ValueError, match="spr_margin"):
        TuneConfig(spr_margin=1.5)
    with pytest.raises(ValueError, match="tunes nothing"):
        TuneConfig(tune_mu=False, gamma="fixed")
    with pytest.raises(ValueError, match="remove one of them"):
        Tuner(Scenario.paper(), TuneConfig(), {"mu": {"dist": "uniform", "low": 0.1, "high": 0.2}})
    assert tune_config_from_dict({"steps": 5}, steps=7, seed=None).steps == 7


def test_cli_bad_config_exits_2(tmp_path, capsys):
    from jaxfin._cli import tune as tune_cli

    cfg = tmp_path / "bad.toml"
    cfg.write_text("[tune]\nlearning_rte = 0.1\n")
    import argparse

    p = argparse.ArgumentParser()
    tune_cli.add_parser(p.add_subparsers())
    args = p.parse_args(["tune", "--config", str(cfg), "--steps", "3", "--n-samples", "2", "--seed", "1", "--out", str(tmp_path)])
    assert (args.steps, args.n_samples, args.seed) == (3, 2, 1)
    with pytest.raises(ValueError, match="did you mean 'learning_rate'"):
        tune_cli.run(args)


def test_ensembles_are_deterministic_and_disjoint():
    sc = eqx.tree_at(lambda s: s.beam, Scenario.paper(), Beam(n_elements=2))
    fresh = Tuner(sc, TuneConfig(n_samples=3, n_val=3, resample=True), UNCERTAIN)
    fixed = Tuner(sc, TuneConfig(n_samples=3, n_val=3), UNCERTAIN)
    z = lambda b: np.asarray(b.beam.zeta).reshape(3, -1)[:, 0]
    np.testing.assert_array_equal(z(fresh.train_batch(1)), z(fresh.train_batch(1)))
    assert not np.allclose(z(fresh.train_batch(0)), z(fresh.train_batch(1)))
    np.testing.assert_array_equal(z(fixed.train_batch(0)), z(fixed.train_batch(5)))
    np.testing.assert_array_equal(z(fixed.train_batch(0)), z(fresh.train_batch(0)))  # the sweep's first samples
    assert not set(z(fixed.val_batch()).tolist()) & set(z(fixed.train_batch(0)).tolist())
    # Same distributions as the sweep: the draws are those of jaxfin._distributions.
    from jaxfin._distributions import parse_uncertain, sample_parameters

    spec = parse_uncertain(UNCERTAIN, sc)
    ref = sample_parameters(spec, jax.random.key(0), jnp.arange(3))
    np.testing.assert_allclose(z(fixed.train_batch(0)), np.asarray(ref["zeta"]))


def test_params_for_gains_round_trip_with_nu0_and_gamma_p():
    from jaxfin._tune import params_for_gains

    cfg = TuneConfig(gamma="scalar", tune_nu0=True, tune_gamma_p=True)
    c = Constants(*(jnp.asarray(x, dtype=jnp.float64) for x in (0.4, 1.0, 1.0)), jnp.array([-10.0, 0.0, 0.0]), jnp.eye(3), jnp.zeros((3, 3)))
    gains = {"mu": jnp.asarray(0.7), "Gamma": 3e6 * jnp.eye(3), "nu0": jnp.array([-12.0, 1.0, 2.0]), "Gamma_p": 5e3 * jnp.eye(3)}
    p, c2 = params_for_gains(cfg, c, gains)
    back = params_to_gains(p, c2, cfg, None)
    for k in gains:
        np.testing.assert_allclose(np.asarray(back[k]), np.asarray(gains[k]), rtol=1e-12)
