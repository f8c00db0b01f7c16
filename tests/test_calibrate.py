"""Calibration (`jaxfin calibrate`, docs/calibration.md) against independent references.

Every fit here runs the bench example's compiled program (examples/calibrate_bench.toml: two
experiments, five parameters, 20 ms at n_elements = 2), which tests/test_examples.py also
runs: data, weights, starts and pinned parameters are arrays of that program, so nothing
here compiles a second Levenberg–Marquardt program.

- Coverage: data drawn around the model at known parameters, refitted; the truth must lie in
  the 95 % Gauss–Newton interval about 95 % of the time (binomial tolerance), and the
  Mahalanobis distances of the estimates must sum like a χ².
- The estimate on the bench data equals `scipy.optimize.least_squares` on the independent
  numpy model of tests/reference.py (scipy Radau at rtol 1e-9) to 1e-4.
- The two densities enter the model only through ρA = b(ρ_b h_b + ρ_p h_p) (the section of
  tests/reference.py): the reported non-identifiable direction is that one.
- `posterior.toml` feeds the sweep, whose drawn samples have the fitted means and
  correlations; bad inputs exit 2 with one line.
"""

import dataclasses
import json
import math
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.optimize
import scipy.stats

import jaxfin
from jaxfin._calibrate import read_calibration, run_calibration
from jaxfin._calibrate.outputs import POSTERIOR_TOML, write_outputs
from jaxfin._calibrate.problem import dx_dw, residuals_x, solve
from jaxfin._calibrate.run import Z_95, _logit, build, covariance, unpack
from jaxfin._calibrate.quasi_random import sobol_sequence
from jaxfin._cli import main
from jaxfin._distributions import sample_parameters
from jaxfin._sweep import load_sweep_config

from scripts import make_bench_data

from . import reference as ref

ROOT = Path(__file__).resolve().parents[1]
BENCH = ROOT / "examples" / "calibrate_bench.toml"
# The generating parameters of the bench data (scripts/make_bench_data.py), by short name, in
# the example's parameter order.
TRUTH = {k.split(".")[-1]: v for k, v in make_bench_data.TRUTH.items()}
pytestmark = pytest.mark.xdist_group("calibrate")


@pytest.fixture(scope="module")
def bench():
    """The bench calibration started at the truth (one start, with its profile likelihood):
    its run, and the program's spec and arrays."""
    cal = read_calibration(BENCH)
    params = tuple(dataclasses.replace(v, init=TRUTH[v.name]) for v in cal.params)
    cal = dataclasses.replace(cal, params=params, config=dataclasses.replace(cal.config, n_starts=1, profile=True))
    run = run_calibration(cal)
    spec, arrays = build(cal, cal.config.noise)
    return cal, run, spec, arrays


def test_sobol_points_match_scipy():
    assert np.array_equal(sobol_sequence(33, 7, skip=1), scipy.stats.qmc.Sobol(7, scramble=False).random(64)[1:34])


def test_bench_fit_agrees_with_scipy_on_the_reference_model(bench):
    """scipy least_squares on tests/reference.py's model (Radau, rtol 1e-9), the same data and
    weights; ρ_p fixed at jaxfin's value (the pair is not identifiable: the test below), the
    other four fitted by scipy from jaxfin's estimate: it must stay there."""
    cal, run, _, _ = bench
    x = run.estimate
    sigma = cal.config.noise

    def model(p4):
        d31, J_f, E_b, rho_b = p4 * scale
        res = []
        for e in cal.experiments:
            p = ref.params(n_elements=2, d31=d31, J_f=J_f, E_b=E_b, rho_b=rho_b, rho_p=x["rho_p"])
            m_a0, p_a = ref.aero_default(float(e.scenario.alpha_deg))
            cmd = math.degrees(float(e.scenario.controller.theta_cmd))
            out = ref.closed_loop_modal_numpy(p, m_a0, p_a, {"theta_cmd_deg": cmd}, e.t, rtol=1e-9, atol=1e-12)
            res += [(out[s] - e.data[s]) / sigma[s] for s in e.data]
        return np.concatenate(res)

    names = ["d31", "J_f", "E_b", "rho_b"]
    scale = np.array([x[n] for n in names])
    sol = scipy.optimize.least_squares(model, np.ones(4), method="lm", xtol=1e-9, ftol=1e-9, diff_step=1e-7)
    assert sol.success
    est = sol.x * scale
    for n, v in zip(names, est):
        assert abs(x[n] / v - 1.0) < 1e-4, (n, x[n], v)
    # The same optimum: the costs agree too.
    assert 0.5 * sol.fun @ sol.fun == pytest.approx(run.cost["final"], rel=1e-5)


def test_the_density_pair_is_reported_not_identifiable(bench):
    """ρ_b and ρ_p enter only through ρA = b(ρ_b h_b + ρ_p h_p) (reference.section_properties):
    the null direction in ln ρ is ∝ (ρ_p h_p, −ρ_b h_b); the other three parameters get intervals."""
    _, run, _, _ = bench
    assert len(run.not_identifiable) == 1
    c = run.not_identifiable[0]
    assert sorted(c["parameters"]) == ["rho_b", "rho_p"] and "not separately identifiable" in c["text"]
    x = run.estimate
    sec = lambda rb, rp: ref.section_properties(ref.params(rho_b=rb, rho_p=rp))["rhoA"]
    # The analytic null direction, by the reference's section: d ln ρA / d ln ρ_j.
    g = np.array([(sec(x["rho_b"] * (1 + 1e-6), x["rho_p"]) / sec(x["rho_b"], x["rho_p"]) - 1) / 1e-6,
                  (sec(x["rho_b"], x["rho_p"] * (1 + 1e-6)) / sec(x["rho_b"], x["rho_p"]) - 1) / 1e-6])
    null = np.array([g[1], -g[0]]) / np.hypot(*g)
    v = np.array([c["direction"].get("rho_b", 0.0), c["direction"].get("rho_p", 0.0)])
    assert abs(abs(v @ null) - 1.0) < 1e-4, (v, null)
    assert c["singular_value"] < 1e-6 * run.singular_values[0]
    assert run.ci95["rho_b"] is None and run.ci95["rho_p"] is None
    assert all(run.ci95[n] is not None for n in ("d31", "J_f", "E_b"))
    assert run.correlation["d31"]["rho_b"] is None


def test_coverage_of_the_95_percent_intervals(bench):
    """8 data sets drawn around the model at the truth (the bench's times, signals and noise;
    the densities pinned at their truth by tight priors, so that d31, J_f, E_b are the
    parameters), each refitted by the same compiled program (started at the truth's
    Gauss–Newton step, so that LM needs a few steps). The truth must lie
    inside the 95 % interval in ≈ 95 % of the 24 (repetition, parameter) cases: at least the
    binomial's 0.1 % quantile; and Σ of the Mahalanobis distances (χ² with 3·8 degrees of
    freedom) between its 0.1 % and 99.9 % quantiles, which standard errors off by a factor 2
    (either way) fail."""
    cal, run, spec, arrays = bench
    truth = np.array(list(TRUTH.values()))
    z = np.array([v.to_unit(TRUTH[v.name]) for v in cal.params])
    w_truth = jnp.asarray(_logit(z))
    model = np.nan_to_num(np.stack(run.trajectories["initial"]))  # the model at the truth (run's start)
    w = np.asarray(arrays.w)
    pm = np.asarray(arrays.pm).copy()
    pw = np.asarray(arrays.pw).copy()
    for j, n in ((3, "rho_b"), (4, "rho_p")):
        pm[j], pw[j] = TRUTH[n], 1.0 / (1e-5 * TRUTH[n])
    with_data = lambda y: eqx.tree_at(lambda q: (q.y, q.pm, q.pw), arrays, (jnp.asarray(y), jnp.asarray(pm), jnp.asarray(pw)))
    # The Jacobian at the truth (noise-free data: LM stays there), for the warm starts below.
    f0 = jax.device_get(solve(w_truth, with_data(np.where(w > 0, model, 0.0)), spec))
    J0 = np.asarray(f0.J)
    rng = np.random.default_rng(20261223)
    hits, d2 = [], 0.0
    R = 8
    for _ in range(R):
        noise = rng.standard_normal(w.shape)
        y = np.where(w > 0, model + noise / np.where(w > 0, w, 1.0), 0.0)
        # Start at the truth's Gauss–Newton step (r(truth) = −noise on the data rows): the
        # optimum of each data set is still LM's, in a few steps instead of ~15.
        r_truth = np.concatenate([np.where(w > 0, -noise, 0.0).reshape(-1), np.zeros(J0.shape[0] - w.size)])
        w_start = np.asarray(w_truth) - np.linalg.lstsq(J0, r_truth, rcond=None)[0]
        f = jax.device_get(solve(jnp.asarray(w_start), with_data(y), spec))
        assert bool(f.ok)
        x = np.asarray(f.x)
        J_x = np.asarray(f.J) / np.asarray(dx_dw(jnp.asarray(f.w), spec, arrays.box))[None, :]
        J_x = J_x[: w.size]  # the data's rows (the pinning prior is not data)
        keep = [0, 1, 2]
        cov, s, _, ok = covariance(J_x[:, keep], np.abs(x[keep]), 1.0)
        assert ok.all()
        e = x[keep] - truth[keep]
        hits += list(np.abs(e) <= Z_95 * np.sqrt(np.diag(cov)))
        d2 += float(e @ np.linalg.solve(cov, e))
    n = len(hits)
    assert sum(hits) >= scipy.stats.binom.ppf(0.001, n, 0.95), (sum(hits), n)
    dof = 3 * R
    assert scipy.stats.chi2.ppf(0.001, dof) < d2 < scipy.stats.chi2.ppf(0.999, dof), (d2, dof)


def test_posterior_feeds_the_sweep(bench, tmp_path):
    """posterior.toml: the scenario at the estimate and a correlated normal; its samples have
    the fitted means and correlations (to sampling accuracy), as the sweep draws them; the
    directory loads with one row per parameter."""
    cal, run, _, _ = bench
    out = tmp_path / "cal"
    out.mkdir()
    write_outputs(run, out, source=str(BENCH))
    (out / ".jaxfin-job.json").write_text(json.dumps({"command": "calibrate", "config": None}))
    sc, spec = load_sweep_config(out / POSTERIOR_TOML)
    names = list(spec.names)
    assert sorted(names) == ["E_b", "J_f", "d31"] and spec.correlated == tuple(names)  # the pair is left out
    for n in names:
        assert float(jaxfin._params.get(sc, jaxfin._params.UNCERTAIN[n].path)) == pytest.approx(run.estimate[n], rel=1e-12)
    N = 20000
    s = sample_parameters(spec, jax.random.key(3), jnp.arange(N))
    X = np.stack([np.asarray(s[n]) for n in names], axis=1)
    for j, n in enumerate(names):
        assert abs(X[:, j].mean() - run.estimate[n]) < 4 * run.std_error[n] / math.sqrt(N)
        assert X[:, j].std() == pytest.approx(run.std_error[n], rel=4 * math.sqrt(0.5 / N))
    C = np.corrcoef(X.T)
    for i, a in enumerate(names):
        for j, b in enumerate(names):
            r = run.correlation[a][b]
            assert abs(C[i, j] - r) < 4 * (1 - r * r) / math.sqrt(N) + 1e-12, (a, b, C[i, j], r)
    df = jaxfin.load(out).to_pandas()
    assert list(df["param"]) == list(TRUTH) and df.loc[df.param == "rho_b", "identifiable"].item() is False
    assert math.isnan(df.loc[df.param == "rho_p", "ci95_low"].item())
    # `jaxfin sweep --config DIR/posterior.toml` reads exactly this (load_sweep_config) and draws
    # exactly these samples (sample_parameters); it runs (short: 3 samples over 20 ms) and its
    # drawn samples are those of sample_parameters.
    sweep_out = tmp_path / "sweep"
    assert main(["sweep", "--config", str(out / POSTERIOR_TOML), "--n-samples", "3", "--batch-size", "3", "--n-traj", "5",
                 "--T", "0.02", "--progress", "never", "--out", str(sweep_out)]) == 0
    drawn = jaxfin.load(sweep_out).to_pandas()
    assert len(drawn) == 3 and drawn["status"].isin(["ok", "spr_violated"]).all()  # every solve finished (μ = 0.5 > μ* here)
    first = sample_parameters(spec, jax.random.key(int(json.loads((sweep_out / "summary.json").read_text())["seed"])),
                              jnp.asarray(drawn["index"].to_numpy()))
    for n in names:
        np.testing.assert_allclose(drawn[n].to_numpy(), np.asarray(first[n]), rtol=1e-12)


def test_profile_likelihood_of_the_bench_fit(bench):
    """The profile likelihood (held x_j, the others refitted): in this nearly linear Gaussian
    problem the profile deviance at x̂ ± c·σ̂ is c² (σ̂ is the marginal standard error), so the
    profile and quadratic intervals agree. The refit is real: holding d31 at +1σ̂ with the
    others at x̂ (no refit) costs a deviance of ≈ 1/(1 − ρ²) ≫ 1 for its correlation ρ with
    E_b; the profile is far below that. Only identifiable parameters get a profile."""
    cal, run, spec, arrays = bench
    assert sorted(run.profile) == ["E_b", "J_f", "d31"]  # rho_b, rho_p: not identifiable
    for n, pr in run.profile.items():
        c, D = np.asarray(pr["se_units"]), np.asarray(pr["deviance"])
        assert D[c == 0] == 0 and set(c) >= {-2.0, -1.0, 1.0, 2.0}, (n, c)
        # J_f, E_b to 2 %; d31 (ρ ≈ −0.99 with E_b) is skewed: D(−2σ̂) ≈ 4.6, D(+2σ̂) ≈ 3.5.
        np.testing.assert_allclose(D[c != 0], c[c != 0] ** 2, rtol=0.2 if n == "d31" else 0.03, err_msg=n)
        assert pr["agrees"] and not pr["lower_cost"], n
        lo, hi = pr["ci95"]
        qlo, qhi = pr["quadratic_ci95"]
        assert lo < run.estimate[n] < hi and abs(lo - qlo) < 0.2 * run.std_error[n] and abs(hi - qhi) < 0.2 * run.std_error[n]
    names = list(run.estimate)
    j = names.index("d31")
    x = np.array([run.estimate[k] for k in names])
    x[j] += run.std_error["d31"]
    r = np.asarray(residuals_x(jnp.asarray(x), arrays, spec))
    x_hat = np.array([run.estimate[k] for k in names])
    r_hat = np.asarray(residuals_x(jnp.asarray(x_hat), arrays, spec))
    conditional = float(r @ r - r_hat @ r_hat)
    rho = run.correlation["d31"]["E_b"]
    assert conditional > 0.5 / (1 - rho**2) > 10, (conditional, rho)
    D1 = dict(zip(run.profile["d31"]["se_units"], run.profile["d31"]["deviance"]))[1.0]
    assert D1 < 0.1 * conditional
    # The report says it, per parameter.
    from jaxfin._cli.calibrate import report
    assert report(run).count("the quadratic interval holds") == 3


def test_calibrate_json_has_the_issues_fields(bench, tmp_path):
    _, run, _, _ = bench
    d = run.to_dict()
    for k in ("estimate", "std_error", "ci95", "correlation", "singular_values", "not_identifiable", "cost",
              "residual_rms", "converged", "n_starts", "starts"):
        assert k in d, k
    assert set(d["cost"]) == {"initial", "final"} and d["cost"]["final"] <= d["cost"]["initial"]
    assert set(d["residual_rms"]) == {"theta", "theta_dot", "u"}
    json.dumps(d, allow_nan=False)


# ---------------------------------------------------------------------------------------
# Bad input: one line, exit 2, before anything is traced.

_SCEN = '[beam]\nn_elements = 2\n[simulation]\nT = 0.002\n'
_CAL = '[calibrate]\nnoise = {{ theta = 1e-4, u = 1.0 }}\n[calibrate.parameters]\n{params}\n' \
       '[[calibrate.experiment]]\ndata = "d.csv"\n{extra}\n'
_OK_CSV = "t,theta,u\n0,0,0\n0.001,0.001,1\n0.002,0.002,2\n"

BAD = {
    "unsorted t": (None, "t,theta,u\n0,0,0\n0.0015,0,0\n0.001,0,0\n0.002,0,0\n", "", "not increasing"),
    "repeated t": (None, "t,theta,u\n0,0,0\n0.001,0,0\n0.001,0,0\n0.002,0,0\n", "", "repeated"),
    "NaN": (None, "t,theta,u\n0,0,0\n0.001,nan,0\n0.002,0,0\n", "", "not finite"),
    "degrees under theta": (None, "t,theta,u\n0,0,0\n0.001,5.0,0\n0.002,10.0,0\n", "", "name it theta_deg"),
    "shorter than the horizon": (None, "t,theta,u\n0,0,0\n0.001,0,0\n", "", "before the horizon"),
    "no t column": (None, "time,theta\n0,0\n0.002,0\n", "", "unknown column 'time'"),
    "no signal column": (None, "t\n0\n0.002\n", "", "no measured column"),
    "not a number": (None, "t,theta,u\n0,0,0\n0.001,x,0\n0.002,0,0\n", "", "is not a number"),
    "missing file": (None, None, "", "does not exist"),
    "unknown parameter": ("d3l = { low = 1e-10, high = 3e-10 }", _OK_CSV, "", "did you mean"),
    "not calibratable": ("mu = { low = 0.1, high = 1.0 }", _OK_CSV, "", "is not calibratable"),
    "unknown target": (None, _OK_CSV, "targets = { final_volts = { value = 1.0, std = 1.0 } }", "did you mean"),
    "noise for a measured signal missing": (None, "t,theta_dot\n0,0\n0.002,0\n", "", "calibrate.noise has no 'theta_dot'"),
    "m_a0 across angles": ("m_a0 = { low = -0.01, high = 0.01 }", _OK_CSV,
                           'alpha_deg = 5.0\n[[calibrate.experiment]]\ndata = "d.csv"\nalpha_deg = -5.0', "cannot hold"),
    "a shared key overridden": (None, _OK_CSV, "n_elements = 3", "cannot differ between experiments"),
}


@pytest.mark.parametrize("case", list(BAD), ids=list(BAD))
def test_bad_input_exits_2_with_one_line(case, tmp_path, capsys):
    params, csv, extra, phrase = BAD[case]
    params = params or "d31 = { low = 1e-10, high = 3e-10 }"
    (tmp_path / "c.toml").write_text(_SCEN + _CAL.format(params=params, extra=extra))
    if csv is not None:
        (tmp_path / "d.csv").write_text(csv)
    rc = main(["calibrate", "--config", str(tmp_path / "c.toml"), "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert len(err.strip().splitlines()) == 1 and phrase in err, err


def test_correlation_table_is_validated_and_refused_by_independent_studies():
    sc = jaxfin.Scenario.paper()
    base = {"E_b": {"dist": "normal", "std": 1e9}, "d31": {"dist": "normal", "std": 1e-12}}
    bad = [({"names": ["E_b", "d31"], "matrix": [[1, 1.2], [1.2, 1]]}, "not positive definite"),
           ({"names": ["E_b", "d31"], "matrix": [[1, 0.2], [0.3, 1]]}, "symmetric"),
           ({"names": ["E_b", "zeta"], "matrix": [[1, 0.2], [0.2, 1]]}, "has no entry")]
    for corr, phrase in bad:
        with pytest.raises(ValueError, match=phrase):
            jaxfin.parse_uncertain({**base, "correlation": corr}, sc)
    spec = jaxfin.parse_uncertain({**base, "correlation": {"names": ["d31", "E_b"], "matrix": [[1, -0.5], [-0.5, 1]]}}, sc)
    assert spec.correlated == ("E_b", "d31")
    with pytest.raises(ValueError, match="assumes independent inputs"):
        jaxfin.sensitivity(sc, uncertain=spec)
    with pytest.raises(ValueError, match="assumes independent inputs"):
        jaxfin.worst_case(sc, uncertain=spec)
