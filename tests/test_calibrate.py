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
from jaxfin._calibrate.identifiability import covariance
from jaxfin._calibrate.run import MESH_SHIFT, Z_95, build, refined, unpack
from jaxfin._study.param_box import logit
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
            p = ref.params(n_elements=cal.base.beam.n_elements, d31=d31, J_f=J_f, E_b=E_b, rho_b=rho_b, rho_p=x["rho_p"])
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
    w_truth = jnp.asarray(logit(z))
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
    names = [n for n in spec.names if n in ("d31", "J_f", "E_b")]
    # The density pair (not identifiable) keeps its prior: uniform over the box, drawn independently.
    assert sorted(spec.names) == sorted(TRUTH) and spec.correlated == tuple(names)
    for n in ("rho_b", "rho_p"):
        d = spec.dists[spec.names.index(n)]
        assert d.kind == "uniform" and (d.loc, d.loc + d.scale) == pytest.approx(
            (run.parameters[n]["low"], run.parameters[n]["high"]), rel=1e-12), (n, d)
    for n in names:
        assert float(jaxfin._params.get(sc, jaxfin._params.UNCERTAIN[n].path)) == pytest.approx(run.estimate[n], rel=1e-12)
    # The robustness study's horizon (the paper's), not the bench test's 20 ms, anywhere in the file.
    assert float(sc.options.T) == float(jaxfin.Scenario.paper().options.T) != float(cal.base.options.T)
    import tomllib
    sim = tomllib.loads((out / POSTERIOR_TOML).read_text())["simulation"]
    assert sim["T"] == float(jaxfin.Scenario.paper().options.T) and float(cal.base.options.T) not in sim.values(), sim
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


def test_posterior_over_a_study_file(bench, tmp_path):
    """`[calibrate] study = FILE`: posterior.toml is that scenario (its horizon, its other
    [uncertain] entries) with the fitted parameters drawn around the estimate."""
    from jaxfin._calibrate.config import _study
    cal, run, _, _ = bench
    (tmp_path / "study.toml").write_text('[simulation]\nT = 6.0\n[command]\ntheta_cmd_deg = 8.0\n'
                                         '[uncertain]\nmu = { dist = "uniform", low = 0.3, high = 0.7 }\n')
    cfg = dataclasses.replace(cal.config, study="study.toml")
    tables, unc = _study(cfg, cal.tables, tmp_path, "test")
    run2 = dataclasses.replace(run, calibration=dataclasses.replace(cal, config=cfg, study_tables=tables, study_uncertain=unc))
    out = tmp_path / "out"
    out.mkdir()
    write_outputs(run2, out, source="test")
    sc, spec = load_sweep_config(out / POSTERIOR_TOML)
    assert float(sc.options.T) == 6.0 and math.degrees(float(sc.controller.theta_cmd)) == pytest.approx(8.0)
    assert sc.beam.n_elements == jaxfin.Scenario.paper().beam.n_elements  # the study's mesh, not the bench file's
    assert "mu" in spec.names and spec.dists[spec.names.index("mu")].kind == "uniform"
    assert float(jaxfin._params.get(sc, jaxfin._params.UNCERTAIN["E_b"].path)) == pytest.approx(run.estimate["E_b"], rel=1e-12)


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
    "no t column": (None, "clock,theta\n0,0\n0.002,0\n", "", "has no time column"),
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
    "no header row": (None, "0,0,0\n0.001,0.001,1\n0.002,0.002,2\n", "", "has no header row"),
    "t0 neither first nor a number": (None, _OK_CSV, 't0 = "last"', 'must be "first"'),
    "a column map to a missing column": (None, _OK_CSV, 'columns = { u = "V_amp" }', "has no column 'V_amp'"),
    "a column map of an unknown column": (None, _OK_CSV, 'columns = { volts = "u" }', "unknown column 'volts'"),
    "logger clock": (None, "t,theta\n12.5,0\n12.502,0.001\n", "", 't0 = "first"'),
    "study file missing": (None, _OK_CSV, "", "calibrate.study"),
}


@pytest.mark.parametrize("case", list(BAD), ids=list(BAD))
def test_bad_input_exits_2_with_one_line(case, tmp_path, capsys):
    params, csv, extra, phrase = BAD[case]
    params = params or "d31 = { low = 1e-10, high = 3e-10 }"
    cal = _CAL.format(params=params, extra=extra)
    if case == "study file missing":
        cal = cal.replace("[calibrate]\n", '[calibrate]\nstudy = "nowhere.toml"\n')
    (tmp_path / "c.toml").write_text(_SCEN + cal)
    if csv is not None:
        (tmp_path / "d.csv").write_text(csv)
    rc = main(["calibrate", "--config", str(tmp_path / "c.toml"), "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert len(err.strip().splitlines()) == 1 and phrase in err, err
    assert "np.float64" not in err and "float64(" not in err, err  # numbers as %g, never a numpy repr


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


# ---------------------------------------------------------------------------------------
# The bench-data reader: column maps, extra columns, NaN rows, clock offsets, separators.

from jaxfin._calibrate.data import DataFormat, read_data  # noqa: E402

_ROWS = [(0.0, 0.0, 0.0), (0.001, 0.0015, 1.25), (0.002, 0.0025, 2.5)]


def _write(tmp_path, text, name="d.csv"):
    p = tmp_path / name
    p.write_text(text)
    return p


@pytest.mark.parametrize("sep", [",", ";", "\t", "   "], ids=["comma", "semicolon", "tab", "spaces"])
def test_reader_sniffs_the_separator(sep, tmp_path):
    """The same table with four separators reads to the same arrays (the values by hand)."""
    text = sep.join(["t", "theta", "u"]) + "\n" + "".join(sep.join(f"{v:g}" for v in r) + "\n" for r in _ROWS)
    t, d, notes = read_data(_write(tmp_path, text), "x", 0.002)
    np.testing.assert_array_equal(t, [r[0] for r in _ROWS])
    np.testing.assert_array_equal(d["theta"], [r[1] for r in _ROWS])
    np.testing.assert_array_equal(d["u"], [r[2] for r in _ROWS])
    assert notes == []


def test_reader_column_map_and_extra_columns(tmp_path):
    """columns = { t = "time [s]", theta = "angle", u = "V_amp" } reads those; a temperature
    column is ignored with a note naming it; a decimal comma under `;` is read."""
    text = "time [s];angle;temperature_C;V_amp\n" + "".join(f"{r[0]:g};{r[1]:g};21,5;{str(r[2]).replace('.', ',')}\n"
                                                             for r in _ROWS)
    fmt = DataFormat(columns={"t": "time [s]", "theta": "angle", "u": "V_amp"})
    t, d, notes = read_data(_write(tmp_path, text), "x", 0.002, fmt)
    np.testing.assert_array_equal(d["u"], [r[2] for r in _ROWS])
    np.testing.assert_array_equal(d["theta"], [r[1] for r in _ROWS])
    assert len(notes) == 1 and "ignored the column temperature_C" in notes[0], notes
    # Unit-bracketed names need no map; a wrong unit is refused, naming the one read.
    t, d, _ = read_data(_write(tmp_path, "t [s],theta [deg],u [V]\n0,0,0\n0.002,1.0,2\n"), "x", 0.002)
    assert d["theta"][1] == pytest.approx(math.radians(1.0), rel=1e-15)
    with pytest.raises(ValueError, match=r"u is read in V, not kV"):
        read_data(_write(tmp_path, "t,u [kV]\n0,0\n0.002,2\n"), "x", 0.002)
    with pytest.raises(ValueError, match=r"has no column 'V amp'.*did you mean 'V_amp'"):
        read_data(_write(tmp_path, text), "x", 0.002, DataFormat(columns={"t": "time [s]", "u": "V amp"}))


def test_reader_skip_nan_and_clock_offset(tmp_path):
    """A NaN row is refused (naming skip_nan) or dropped with a note; a logger clock at 12.5 s
    is refused with a hint at t0 (numbers as %g, never a numpy repr), and t0 = "first" or a
    number shifts it."""
    text = "t,theta,u\n0,0,0\n0.001,nan,1\n0.0015,,1\n0.002,0.002,2\n"
    with pytest.raises(ValueError, match="skip_nan = true"):
        read_data(_write(tmp_path, text), "x", 0.002)
    t, d, notes = read_data(_write(tmp_path, text), "x", 0.002, DataFormat(skip_nan=True))
    np.testing.assert_array_equal(t, [0.0, 0.002])
    assert len(notes) == 1 and "skipped 2 rows" in notes[0] and "lines 3, 4" in notes[0], notes
    clock = "t,theta\n12.5,0\n12.51,0.001\n12.52,0.002\n"
    with pytest.raises(ValueError) as e:
        read_data(_write(tmp_path, clock), "x", 0.02)
    msg = str(e.value)
    assert 't0 = "first"' in msg and "12.5 s" in msg and "np.float64" not in msg and "float64(" not in msg, msg
    for t0 in ("first", 12.5):
        t, d, notes = read_data(_write(tmp_path, clock), "x", 0.02, DataFormat(t0=t0))
        np.testing.assert_allclose(t, [0.0, 0.01, 0.02], atol=1e-12)
        assert "t shifted by -12.5 s" in notes[0], notes


def test_reader_missing_header(tmp_path):
    with pytest.raises(ValueError, match="has no header row: its first row .* is numbers"):
        read_data(_write(tmp_path, "0,0,0\n0.001,0.001,1\n0.002,0.002,2\n"), "x", 0.002)


# ---------------------------------------------------------------------------------------
# Goodness of fit, unit check, mesh check, Ctrl-C.

PAPER_VOLTAGES = ROOT / "examples" / "calibrate_paper_voltages.toml"


def test_goodness_of_fit_of_the_bench_fit(bench):
    """At the given noise, each signal's χ² is Σ((model − data)/σ)² (recomputed here from the
    fitted trajectories and the data, a Python loop), its p-value scipy's χ² tail at its
    degrees of freedom (n_s − p·n_s/N, p the identifiable directions); the bench fit passes."""
    cal, run, _, _ = bench
    g = run.goodness_of_fit
    sigma = cal.config.noise
    p = sum(1 for s in run.singular_values if s >= run.identifiability_threshold)
    N = run.n_residuals
    for c in g["channels"]:
        s = c["name"]
        chi2 = sum(float(np.sum(((run.trajectories["model"][i][("theta", "theta_dot", "u").index(s)] - e.data[s])
                                 / sigma[s]) ** 2)) for i, e in enumerate(cal.experiments) if s in e.data)
        n = sum(len(e.t) for e in cal.experiments if s in e.data)
        assert c["chi2"] == pytest.approx(chi2, rel=1e-9) and c["n"] == n, c
        assert c["dof"] == pytest.approx(n - p * n / N, rel=1e-12)
        assert c["p_value"] == pytest.approx(scipy.stats.chi2.sf(chi2, c["dof"]), rel=1e-9)
        assert c["quantile"] == pytest.approx(scipy.stats.chi2.ppf(0.999, c["dof"]), rel=1e-9)
        assert c["passed"] and c["tested"]
    o = g["overall"]
    assert o["dof"] == N - p and o["chi2"] == pytest.approx(2 * run.cost["final"], rel=1e-12)
    assert g["passed"] and not run.misfit


def _degrees_config(tmp_path) -> Path:
    """The bench example with bench_a's θ in degrees under the header `theta`."""
    (tmp_path / "data").mkdir()
    a = (ROOT / "examples" / "data" / "bench_a.csv").read_text().splitlines()
    assert a[0] == "t,theta_deg,u"
    (tmp_path / "data" / "bench_a.csv").write_text("\n".join(["t,theta,u"] + a[1:]) + "\n")
    (tmp_path / "data" / "bench_b.csv").write_text((ROOT / "examples" / "data" / "bench_b.csv").read_text())
    (tmp_path / "cal.toml").write_text(BENCH.read_text())
    return tmp_path / "cal.toml"


def test_misfit_theta_in_degrees_exits_1_without_posterior(tmp_path, capsys):
    """θ in degrees under `theta` (all below 1, so the reader's check passes): a unit hint
    before the fit, then the fit fails its test (θ's χ² far above scipy's 99.9 % quantile at
    its dof): one MISFIT line, exit 1, calibrate.json written, no posterior.toml; parameters
    on their bounds are reported so, never as not identifiable. --accept-misfit writes it."""
    cfg = _degrees_config(tmp_path)
    out = tmp_path / "out"
    rc = main(["calibrate", "--config", str(cfg), "--n-starts", "1", "--out", str(out)])
    cap = capsys.readouterr()
    text = cap.out
    assert rc == 1, text
    # The unit hint, before the fit (the CLI prints warnings as one line on stderr).
    hint = [ln for ln in cap.err.splitlines() if "unit check: theta:" in ln]
    assert hint and "theta in degrees?" in hint[0], cap.err
    assert not (out / POSTERIOR_TOML).exists() and (out / "calibrate.json").exists()
    assert [ln for ln in text.splitlines() if ln.startswith("MISFIT")] and "no posterior.toml written" in text
    d = json.loads((out / "calibrate.json").read_text())
    assert d["misfit"] is True
    th = next(c for c in d["goodness_of_fit"]["channels"] if c["name"] == "theta")
    assert th["chi2"] > 100 * scipy.stats.chi2.ppf(0.999, th["dof"]) and not th["passed"], th
    assert th["rms_sigma"] == pytest.approx(d["residual_rms"]["theta"] / 2e-5, rel=1e-9)
    assert d["at_bound"] and "not identifiable" not in text.lower(), text
    for n in d["at_bound"]:
        assert f"AT ITS BOUND: {n}" in text and n not in {p for c in d["not_identifiable"] for p in c["parameters"]}
    rc = main(["calibrate", "--config", str(cfg), "--n-starts", "1", "--accept-misfit", "--out", str(out)])
    text = capsys.readouterr().out
    assert rc == 0 and (out / POSTERIOR_TOML).exists() and "written anyway (--accept-misfit)" in text, text


def test_u_in_kilovolts_gets_a_hint_and_a_misfit_not_a_crash(tmp_path, capsys):
    """u in kV under `u` (the bench data divided by 1000): the unit hint names kV before the
    fit, and the fit ends in a reported misfit (exit 1, no posterior), not in an SVD failure
    of a saturated bound (the Jacobian of a parameter on its bound is held out)."""
    (tmp_path / "data").mkdir()
    for name in ("bench_a.csv", "bench_b.csv"):
        lines = (ROOT / "examples" / "data" / name).read_text().splitlines()
        j = lines[0].split(",").index("u")
        rows = [lines[0]] + [",".join(f"{float(c) / 1000:.10g}" if k == j else c for k, c in enumerate(ln.split(",")))
                             for ln in lines[1:]]
        (tmp_path / "data" / name).write_text("\n".join(rows) + "\n")
    (tmp_path / "cal.toml").write_text(BENCH.read_text())
    out = tmp_path / "out"
    rc = main(["calibrate", "--config", str(tmp_path / "cal.toml"), "--n-starts", "1", "--out", str(out)])
    cap = capsys.readouterr()
    assert rc == 1 and "u in kV?" in cap.err and "MISFIT" in cap.out and "SVD" not in cap.err, (cap.out, cap.err)
    assert not (out / POSTERIOR_TOML).exists()
    d = json.loads((out / "calibrate.json").read_text())
    u = next(c for c in d["goodness_of_fit"]["channels"] if c["name"] == "u")
    assert u["chi2"] > scipy.stats.chi2.ppf(0.999, u["dof"]) and not u["passed"], u


def test_paper_voltages_misfit_is_reported(tmp_path, capsys):
    """The paper-voltage example: one parameter, two targets missed by ≈ 2.6 std each, χ² ≈ 13
    on 1 degree of freedom (scipy: p ≈ 3e-4 < 0.001): a misfit, exit 1 without
    --accept-misfit (its first line has the flag: the example is about this misfit)."""
    out = tmp_path / "out"
    rc = main(["calibrate", "--config", str(PAPER_VOLTAGES), "--out", str(out)])
    text = capsys.readouterr().out
    d = json.loads((out / "calibrate.json").read_text())
    t = next(c for c in d["goodness_of_fit"]["channels"] if c["name"] == "targets")
    res = [v["final_voltage"]["residual"] for v in d["targets"].values()]
    assert t["chi2"] == pytest.approx(sum(r * r for r in res), rel=1e-9) and t["dof"] == pytest.approx(1.0)
    assert t["p_value"] == pytest.approx(scipy.stats.chi2.sf(t["chi2"], 1), rel=1e-9) and t["p_value"] < 1e-3
    assert rc == 1 and d["misfit"] and not (out / POSTERIOR_TOML).exists() and "MISFIT" in text, text
    assert "--accept-misfit" in PAPER_VOLTAGES.read_text().splitlines()[0]


def test_ctrl_c_during_compilation_stops_without_writing(tmp_path):
    """SIGINT to `jaxfin calibrate` while it compiles its LM program (the moment XLA's gc
    callback swallowed the KeyboardInterrupt, and the run went on to write every file): exit
    130 at the next safe point, one line saying nothing was written and naming no --resume
    (calibrate has none), no traceback, no output file. The paper-voltage example: the
    smallest program."""
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "out"
    env = {**__import__("os").environ, "JAX_PLATFORMS": "cpu", "MPLBACKEND": "Agg", "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "jaxfin", "calibrate", "--config", str(PAPER_VOLTAGES), "--out",
                             str(out)], env=env, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    err = []
    for line in proc.stderr:
        err.append(line)
        if "compiling the calibration" in line:
            break
    time.sleep(1.0)
    t0 = time.monotonic()
    proc.send_signal(signal.SIGINT)
    stdout, rest = proc.communicate(timeout=600)
    err = "".join(err) + rest
    assert proc.returncode == 130, (proc.returncode, err[-3000:])
    last = err.strip().splitlines()[-1]
    assert last.startswith("jaxfin calibrate: interrupted: no result was written") and "has no --resume" in last, err
    assert "--resume where offered" not in err and "Traceback" not in err and "Exception ignored" not in err, err
    assert not (out / "calibrate.json").exists() and not (out / POSTERIOR_TOML).exists()
    assert time.monotonic() - t0 < 300


def test_mesh_check_warns_when_data_from_5_elements_are_fitted_at_2():
    """Data made at 5 elements (Kvaerno5 at rtol 1e-10, scripts/make_bench_data.truth_runs, the
    bench's times, plus the bench's noise), fitted at 2 from the truth: the mesh check (a refit
    at 3) moves the estimate by more than 1 standard error (d31 −1.05, E_b +1.11 along their
    −0.99 correlation) and warns, while the residuals pass the χ² test."""
    cal = read_calibration(BENCH)
    cal = refined(cal, 2, [TRUTH[v.name] for v in cal.params])
    runs = make_bench_data.truth_runs(5)
    rng = np.random.default_rng(20261224)
    sig = ("theta", "theta_dot", "u")
    exps = []
    for e in cal.experiments:
        t, tab = runs[e.name]
        np.testing.assert_allclose(t, e.t, rtol=0, atol=1e-15)
        exps.append(dataclasses.replace(e, data={s: tab[sig.index(s)] + make_bench_data.NOISE[s] * rng.standard_normal(t.size)
                                                 for s in e.data}))
    cal = dataclasses.replace(cal, experiments=tuple(exps), config=dataclasses.replace(cal.config, n_starts=1))
    with pytest.warns(jaxfin.JaxfinWarning, match=r"mesh check: refitted at n_elements = 3, the estimate moves by"):
        run = run_calibration(cal)
    assert run.goodness_of_fit["passed"], run.goodness_of_fit
    mc = run.mesh_check
    assert mc["from_n"] == 2 and mc["n_elements"] == 3 and not mc["passed"] and mc["max_shift_se"] > MESH_SHIFT, mc
    # The data were made at 5 elements: the 3-element model explains them significantly better
    # than the 2-element one (the χ² drop beyond scipy's 99 % quantile for the 3 fitted
    # directions), though the 2-element fit passes its χ² test: only the mesh check sees it.
    assert 2 * (run.cost["final"] - mc["cost"]) > scipy.stats.chi2.ppf(0.99, 3), (run.cost, mc["cost"])
