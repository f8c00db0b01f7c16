"""Sobol and DGSM estimators against analytic models (Ishigami, linear, an analytic
E[(∂f/∂x)²]); the ensemble runner against a loop and through a resume; the fin's study
through the CLI in a short form."""

import json
import math
import re
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxfin._cli import main
from jaxfin._distributions import Distribution
from jaxfin._sensitivity import analyze, saltelli_points, sobol_indices
from jaxfin._study.chunks import chunk_path
from jaxfin._study.evaluate import evaluate_params
from jaxfin._study.gradients import FinValues
from jaxfin._study.inputs import load_sweep_config
from jaxfin._study.points import run_points

PI = math.pi
U = lambda lo, hi: Distribution(kind="uniform", loc=lo, scale=hi - lo, low=lo, high=hi)
N_ = lambda m, s: Distribution(kind="normal", loc=m, scale=s)

# Ishigami, a = 7, b = 0.1, x ~ U(−π, π)³ (Saltelli et al. 2008, §4.1; Sobol' & Levitan 1999).
A, B = 7.0, 0.1
ISHIGAMI = [U(-PI, PI)] * 3


def ishigami(x):
    return np.sin(x[:, 0]) + A * np.sin(x[:, 1]) ** 2 + B * x[:, 2] ** 4 * np.sin(x[:, 0])


def ishigami_exact():
    v1 = 0.5 * (1 + B * PI**4 / 5) ** 2
    v2 = A**2 / 8
    v13 = B**2 * PI**8 * (1 / 18 - 1 / 50)
    v = v1 + v2 + v13
    return np.array([v1, v2, 0.0]) / v, np.array([v1 + v13, v2, v13]) / v


def _covered(r, s1, st):
    return np.r_[(r["S1_ci"][:, 0] <= s1) & (s1 <= r["S1_ci"][:, 1]), (r["ST_ci"][:, 0] <= st) & (st <= r["ST_ci"][:, 1])]


def test_ishigami_within_cis_at_2_12():
    """At N = 2¹², the 95 % CIs cover the analytic indices at their nominal rate (20
    independent designs: a single design misses one of its 6 CIs 1 time in 4 by chance),
    and every estimate is within 0.06 of the analytic value."""
    s1, st = ishigami_exact()
    cover = []
    for seed in range(20):
        r = analyze(ishigami, ISHIGAMI, n_base=2**12, seed=seed, n_boot=200)
        cover.append(_covered(r, s1, st))
        assert np.max(np.abs(np.r_[r["S1"] - s1, r["ST"] - st])) < 0.06
        assert r["n_dropped"] == 0 and r["n_used"] == 2**12
    cover = np.array(cover)
    assert cover.mean() >= 0.88  # nominal 0.95; binomial(120, 0.95) falls below 0.88 with p < 0.1 %
    assert cover.mean(axis=0).min() >= 0.75


def test_ishigami_cis_shrink():
    widths = []
    for n in (2**10, 2**12, 2**14):
        r = analyze(ishigami, ISHIGAMI, n_base=n, seed=1, n_boot=300)
        widths.append(np.r_[np.diff(r["S1_ci"]).ravel(), np.diff(r["ST_ci"])[[0, 1]].ravel()])
    widths = np.array(widths)
    # CI width ∝ N^(−1/2): a factor 2 per factor 4 in N (ST₂'s… all indices)
    ratio = widths[1:] / widths[:-1]
    assert np.all(ratio < 0.65) and np.all(ratio > 0.35)


def test_linear_model_and_dgsm_bound():
    """f = Σ aᵢxᵢ, xᵢ ~ N(mᵢ, σᵢ): Sᵢ = STᵢ = aᵢ²σᵢ²/Σ aⱼ²σⱼ²; for normals the DGSM bound
    Cᵢνᵢ/V = σᵢ²aᵢ²/V equals STᵢ."""
    a = np.array([1.0, -2.0, 0.5, 3.0])
    dists = [N_(1.0, 0.5), N_(-2.0, 1.0), N_(0.0, 2.0), N_(5.0, 0.1)]
    sig = np.array([d.scale for d in dists])
    exact = a**2 * sig**2 / np.sum(a**2 * sig**2)
    cover = []
    for seed in range(10):
        r = analyze(lambda x: x @ a, dists, n_base=2**12, seed=seed, n_boot=200,
                    grad=lambda x: np.broadcast_to(a, x.shape))
        cover.append(_covered(r, exact, exact))
        np.testing.assert_allclose(r["S1"], exact, atol=0.05)
        np.testing.assert_allclose(r["ST"], exact, atol=0.05)
    assert np.mean(cover) >= 0.85  # nominal 0.95 over 80 CIs
    np.testing.assert_allclose(r["st_bound"], exact, rtol=0.05)
    np.testing.assert_allclose(r["dgsm"], exact, rtol=0.05)
    np.testing.assert_allclose(r["nu"], a**2)


def test_dgsm_analytic():
    """f = x₁² + x₁x₂ + exp(x₃), x₁ ~ U(0, 1), x₂ ~ N(0, 1), x₃ ~ U(0, 1):
    E[(∂₁f)²] = E[(2x₁ + x₂)²] = 4/3 + 1, E[(∂₂f)²] = E[x₁²] = 1/3, E[(∂₃f)²] = (e² − 1)/2."""
    f = lambda x: x[0] ** 2 + x[0] * x[1] + jnp.exp(x[2])
    grad = jax.jit(jax.vmap(jax.grad(f)))
    dists = [U(0.0, 1.0), N_(0.0, 1.0), U(0.0, 1.0)]
    r = analyze(lambda x: np.asarray(jax.vmap(f)(jnp.asarray(x))), dists, n_base=2**15, seed=3, n_boot=20,
                grad=lambda x: np.asarray(grad(jnp.asarray(x))))
    np.testing.assert_allclose(r["nu"], [7 / 3, 1 / 3, (math.e**2 - 1) / 2], rtol=0.02)
    # Poincaré: ST ≤ C·ν/V
    assert np.all(r["ST"] <= r["st_bound"] * 1.02)


def test_failed_rows_dropped():
    x = saltelli_points(ISHIGAMI, 64, 0)
    y = ishigami(x)
    y[[3, 64 + 5, 64 * 3 + 3, 64 * 4 + 9]] = np.nan  # rows 3 (twice), 5, 9
    r = sobol_indices(y, 3, n_boot=20)
    assert r["n_dropped"] == 3 and r["n_used"] == 61 and np.all(np.isfinite(r["ST"]))
    with pytest.raises(ValueError, match="N·"):
        sobol_indices(y[:-1], 3)


SMALL = textwrap.dedent(
    """
    [controller]
    mu = 0.5
    [simulation]
    T = 1.0
    n_save = 11
    [uncertain]
    zeta = { dist = "uniform", low = 0.003, high = 0.008 }
    p_a = { dist = "normal", rel_std = 0.1 }
    """
)


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    p = tmp_path_factory.mktemp("sens") / "small.toml"
    p.write_text(SMALL)
    return p


def test_ensemble_equals_loop_and_resumes(small, tmp_path):
    sc, spec = load_sweep_config(small)
    pts = {"zeta": np.array([0.004, 0.006, 0.0075]), "p_a": np.array([0.30, 0.33, 0.36])}
    fn = FinValues(("peak_voltage", "mu_star"))
    store = tmp_path / "store"
    r = run_points(fn, sc, pts, batch_size=2, store=store, chunk_size=2, key="k")
    single = jax.jit(lambda p: evaluate_params(sc, p, 2))  # the reference: one point at a time
    for i in range(3):
        one = single({k: jnp.asarray(v[i]) for k, v in pts.items()})
        np.testing.assert_allclose(r["values"][i], [one["metrics"]["peak_voltage"], one["mu_star"]], rtol=1e-10)
    # A corrupt chunk is recomputed, an intact one is reused: the results are the same.
    path = chunk_path(store, 1)
    path.write_bytes(path.read_bytes()[:-10])
    again = run_points(fn, sc, pts, batch_size=2, store=store, chunk_size=2, key="k")
    np.testing.assert_array_equal(again["values"], r["values"])


def test_cli_short_form(small, tmp_path, capsys):
    """The README's commands in a short form (--no-dgsm: the gradient compile takes minutes)."""
    from jaxfin import load as jaxfin_load

    out = tmp_path / "s"
    assert main(["sensitivity", "--config", str(small), "--n-base", "8", "--n-boot", "50", "--no-dgsm",
                 "--metrics", "peak_voltage,mu_star", "--batch-size", "2", "--out", str(out)]) == 0
    j = json.loads((out / "sensitivity.json").read_text())
    assert j["n_base"] == 8 and j["n_runs"] == 8 * 4 and (out / "sensitivity.png").exists()
    e = j["indices"]["mu_star"]["zeta"]
    assert set(e) >= {"S1", "S1_ci", "ST", "ST_ci", "dgsm"} and e["dgsm"] is None
    # mu* = min 2ζω: ζ enters linearly, p_a only through ω₁'s small aerodynamic stiffness shift
    assert j["indices"]["mu_star"]["zeta"]["ST"] > 10 * j["indices"]["mu_star"]["p_a"]["ST"]
    assert "S1 95% CI" in capsys.readouterr().out
    # The table of `jaxfin.load(out).to_pandas()`: every index with its interval and the DGSM bound.
    df = jaxfin_load(out).to_pandas().set_index(["metric", "param"])
    assert list(df.columns) == ["S1", "S1_lo", "S1_hi", "ST", "ST_lo", "ST_hi", "dgsm", "st_bound"]
    e = j["indices"]["peak_voltage"]["p_a"]
    assert list(df.loc[("peak_voltage", "p_a"), ["S1", "S1_lo", "S1_hi", "ST", "ST_lo", "ST_hi"]]) == [
        e["S1"], *e["S1_ci"], e["ST"], *e["ST_ci"]]
    # The README's API snippet, short form: the same numbers as the command's JSON.
    import jaxfin

    api = jaxfin.sensitivity(small, n_base=8, n_boot=50, gradients=False, metrics=("peak_voltage", "mu_star"),
                             batch_size=2)
    assert api.indices["peak_voltage"]["p_a"]["ST"] == j["indices"]["peak_voltage"]["p_a"]["ST"]
    assert api.indices["peak_voltage"]["p_a"]["ST_ci"] == j["indices"]["peak_voltage"]["p_a"]["ST_ci"]
    out2 = tmp_path / "w"
    assert main(["worst-case", "--config", str(small), "--metric", "spr_margin", "--starts", "2", "--steps", "30",
                 "--out", str(out2)]) == 0
    w = json.loads((out2 / "worst_case.json").read_text())
    assert set(w) >= {"metric", "direction", "value", "params", "mc_best", "n_evals", "status", "spr_margin"}
    assert w["n_evals"] == 62 and w["direction"] == "min" and w["value"] <= w["mc_best"]
    assert w["params"]["zeta"] == pytest.approx(0.003)
    assert w["certificate"]["solver"] == "kvaerno5"  # the [simulation] solver names, everywhere
    # What is compared, with units, and which value is the worse (here: the smaller margin).
    printed = capsys.readouterr().out
    assert re.search(r"^zeta\s+0\.003\s+0\.008\s+-$", printed, re.M)  # the box table's unit column
    assert re.search(r"^p_a\s+\S+\s+\S+\s+N·m/rad$", printed, re.M)
    assert f"min spr_margin = {w['value']:.6g} 1/s" in printed
    if w["value_search"] < w["start_value"]:
        assert f"smaller (worse) than the best of its 2 starting points, {w['start_value']:.6g} 1/s" in printed
    else:
        assert "the ascent found nothing smaller" in printed
    assert f"smallest value {w['mc_best']:.6g} 1/s (the search's is worse" in printed
    wdf = jaxfin_load(out2).to_pandas().set_index("param")
    assert list(wdf.loc["zeta", ["value", "low", "high", "at_bound", "metric_value"]]) == [
        w["params"]["zeta"], *w["box"]["zeta"], "low", w["value"]]
    assert wdf.loc["p_a", "unit"] == "N·m/rad" and set(wdf["metric_unit"]) == {"1/s"}
    assert main(["sensitivity", "--config", str(small), "--metrics", "nope", "--out", str(out)]) == 2


@pytest.mark.slow
def test_fin_gradients_vs_finite_differences(small):
    """The DGSM's gradients through the solve (forward mode, or reverse mode where the
    solver's loop allows only that) against central differences of a tight-tolerance solve
    (differences of the default-tolerance solve would be dominated by its step-size
    changes). Slow: the reverse-mode compile of the solve takes ~1 min of CPU."""
    import dataclasses

    from jaxfin._study.gradients import fin_gradients

    sc, _ = load_sweep_config(small)
    pts = {"zeta": np.array([0.0045]), "p_a": np.array([0.31])}
    metrics = ("peak_voltage", "ise_theta", "mu_star")
    g = fin_gradients(metrics, lambda fn: run_points(fn, sc, pts, batch_size=1))
    # The reference: central differences of the same metrics (computed online, Lobatto
    # quadrature on each step) from a tight-tolerance solve (the structured solver: the
    # reference needs no second compilation).
    tight = dataclasses.replace(sc, options=dataclasses.replace(sc.options, rtol=1e-9, atol=1e-13, max_steps=200_000))
    f = jax.jit(jax.vmap(lambda p: FinValues(metrics)(tight, p)["values"]))
    for name in ("zeta", "p_a"):
        h = 1e-3 * pts[name][0]
        shifted = {k: jnp.asarray(v[0] + (np.array([h, -h]) if k == name else np.zeros(2))) for k, v in pts.items()}
        up, dn = np.asarray(f(shifted))
        fd = (up - dn) / (2 * h)
        np.testing.assert_allclose(g[f"grad:{name}"][0], fd, rtol=2e-2)
