"""Uncertain-parameter distributions: moments, truncation, determinism, bad entries."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxfin
from jaxfin._distributions import apply_parameters, parse_uncertain, sample_parameters

SC = jaxfin.Scenario.paper()


def _draw(table, n=20000, seed=0):
    spec = parse_uncertain(table, SC)
    return spec, sample_parameters(spec, jax.random.key(seed), jnp.arange(n))


@pytest.mark.parametrize(
    "name, entry",
    [
        ("zeta", {"dist": "uniform", "low": 0.003, "high": 0.008}),
        ("p_a", {"dist": "normal", "rel_std": 0.2}),
        ("J_f", {"dist": "lognormal", "sigma": 0.2}),
        ("E_b", {"dist": "truncnormal", "rel_std": 0.1, "rel_low": -0.05, "rel_high": 0.15}),
        ("alpha_deg", {"dist": "uniform", "rel_low": -0.2, "rel_high": 0.2}),
    ],
)
def test_moments(name, entry):
    spec, p = _draw({name: entry})
    x = np.asarray(p[name])
    mean, std = spec[name].moments()
    se = std / math.sqrt(x.size)
    assert abs(x.mean() - mean) < 5 * se
    assert abs(x.std() - std) < 0.03 * std
    d = spec[name]
    if d.kind in ("uniform", "truncnormal"):
        assert x.min() >= d.low and x.max() <= d.high
        # the draws reach close to both bounds
        assert x.min() - d.low < 0.01 * (d.high - d.low) and d.high - x.max() < 0.01 * (d.high - d.low)


def test_relative_bounds_negative_nominal():
    spec, p = _draw({"alpha_deg": {"dist": "uniform", "rel_low": -0.2, "rel_high": 0.2}}, n=100)
    assert spec["alpha_deg"].low == pytest.approx(-12.0) and spec["alpha_deg"].high == pytest.approx(-8.0)


def test_deterministic_per_index():
    table = {"zeta": {"dist": "uniform", "low": 0.003, "high": 0.008}, "p_a": {"dist": "normal", "rel_std": 0.2}}
    _, a = _draw(table, n=50)
    spec = parse_uncertain(table, SC)
    b = sample_parameters(spec, jax.random.key(0), jnp.array([49, 3, 17]))
    for k in a:
        np.testing.assert_array_equal(np.asarray(a[k])[[49, 3, 17]], np.asarray(b[k]))
    # A parameter's draws do not depend on which other parameters are uncertain.
    _, c = _draw({"p_a": table["p_a"]}, n=50)
    np.testing.assert_array_equal(np.asarray(a["p_a"]), np.asarray(c["p_a"]))
    _, d = _draw(table, n=50, seed=1)
    assert not np.array_equal(np.asarray(a["zeta"]), np.asarray(d["zeta"]))


def test_apply_parameters_alpha_recomputes_aero():
    sc = apply_parameters(SC, {"alpha_deg": jnp.asarray(10.0), "zeta": jnp.asarray(0.004)})
    assert float(sc.aero.p_a) == pytest.approx(-0.0286, abs=1e-12)
    assert float(sc.aero.m_a0) == pytest.approx(0.005, abs=1e-12)
    assert float(sc.beam.zeta) == 0.004
    sc = apply_parameters(SC, {"alpha_deg": jnp.asarray(10.0), "p_a": jnp.asarray(0.01)})
    assert float(sc.aero.p_a) == 0.01


@pytest.mark.parametrize(
    "table, exc, match",
    [
        ({"zetta": {"dist": "uniform", "low": 0.1, "high": 0.2}}, ValueError, r"unknown uncertain parameter 'zetta'.*did you mean 'zeta'"),
        ({"zeta": 0.005}, TypeError, r"uncertain.zeta = 0.005 is invalid: must be a table"),
        ({"zeta": {"low": 0.1, "high": 0.2}}, ValueError, r"uncertain.zeta: missing key 'dist'"),
        ({"zeta": {"dist": "gauss", "std": 0.1}}, ValueError, r"uncertain.zeta.dist = 'gauss' is invalid"),
        ({"zeta": {"dist": "uniform", "low": 0.1, "hgh": 0.2}}, ValueError, r"unknown key 'hgh' in uncertain.zeta.*did you mean 'high'"),
        ({"zeta": {"dist": "uniform", "low": 0.01, "high": 0.002}}, ValueError, r"low = 0.01 must be < high = 0.002"),
        ({"zeta": {"dist": "uniform", "low": -0.01, "high": 0.002}}, ValueError, r"leaves the valid range of zeta, \(0.0, 1.0\)"),
        ({"zeta": {"dist": "uniform", "low": 0.001, "rel_low": 0.1, "high": 0.01}}, ValueError, r"either 'low' or 'rel_low'"),
        ({"p_a": {"dist": "normal"}}, ValueError, r"dist = 'normal' needs 'std' or 'rel_std'"),
        ({"p_a": {"dist": "normal", "std": -1.0}}, ValueError, r"uncertain.p_a.std = -1 is invalid: must be > 0"),
        ({"p_a": {"dist": "normal", "std": "big"}}, TypeError, r"uncertain.p_a.std = 'big' has type str"),
        # Issue 28 item 20: the key that was typed (rel_std), then what it means.
        ({"E_b": {"dist": "normal", "rel_std": -0.1}}, ValueError,
         r"uncertain.E_b.rel_std = -0.1 is invalid: must be > 0 \(std = rel_std·\|x₀\| = -7e\+09\)"),
        ({"p_a": {"dist": "normal", "std": float("nan")}}, ValueError, r"must be finite"),
        ({"J_f": {"dist": "lognormal", "median": -1.0, "sigma": 0.1}}, ValueError, r"median > 0"),
        ({"E_b": {"dist": "truncnormal", "rel_std": 0.01, "rel_low": 0.5}}, ValueError, r"more than 8 std"),
        ({}, ValueError, r"is empty"),
    ],
)
def test_bad_entries(table, exc, match):
    with pytest.raises(exc, match=match):
        parse_uncertain(table, SC)


def test_normal_outside_range_warns():
    with pytest.warns(jaxfin.JaxfinWarning, match="outside the valid range of zeta"):
        parse_uncertain({"zeta": {"dist": "normal", "std": 0.004}}, SC)


# ---------------------------------------------------------------------------------------
# Against scipy.stats: the analytic moments and tail masses at tight tolerance, and the draws
# of the sweep's own sampler by a Kolmogorov–Smirnov test and by quantiles (DKW bound).

_SCIPY_CASES = [
    ("zeta", {"dist": "uniform", "low": 0.003, "high": 0.008}),
    ("p_a", {"dist": "normal", "rel_std": 0.2}),
    ("J_f", {"dist": "lognormal", "sigma": 0.3}),
    ("E_b", {"dist": "truncnormal", "rel_std": 0.1, "rel_low": -0.05, "rel_high": 0.15}),
    ("E_p", {"dist": "truncnormal", "rel_std": 0.1, "rel_low": -0.1}),  # one-sided: high = +inf
    ("alpha_deg", {"dist": "truncnormal", "std": 4.0, "high": -12.0}),  # mass mostly cut off
]


def _scipy_frozen(d):
    import scipy.stats as st

    if d.kind == "uniform":
        return st.uniform(loc=d.loc, scale=d.scale)
    if d.kind == "normal":
        return st.norm(loc=d.loc, scale=d.scale)
    if d.kind == "lognormal":
        return st.lognorm(s=d.scale, scale=math.exp(d.loc))
    return st.truncnorm((d.low - d.loc) / d.scale, (d.high - d.loc) / d.scale, loc=d.loc, scale=d.scale)


@pytest.mark.parametrize("name, entry", _SCIPY_CASES, ids=[f"{n}-{e['dist']}" for n, e in _SCIPY_CASES])
def test_against_scipy_stats(name, entry):
    import scipy.stats as st

    n = 20000
    spec, p = _draw({name: entry}, n=n, seed=3)
    d = spec[name]
    ref = _scipy_frozen(d)
    mean, std = d.moments()
    np.testing.assert_allclose([mean, std], [ref.mean(), ref.std()], rtol=1e-9)
    x = np.asarray(p[name])
    assert x.dtype == np.float64 and x.shape == (n,)
    ks = st.kstest(x, ref.cdf)
    assert ks.pvalue > 1e-3, ks
    # Dvoretzky–Kiefer–Wolfowitz: P(sup|F_n − F| > ε) ≤ 2e^{−2nε²}; ε for a 1e-6 false alarm.
    eps = math.sqrt(math.log(2e6) / (2 * n))
    q = np.array([0.01, 0.05, 0.5, 0.95, 0.99])
    assert np.all(np.abs(np.mean(x[:, None] <= ref.ppf(q)[None, :], axis=0) - q) < eps)
    if d.kind in ("uniform", "truncnormal"):
        assert x.min() >= d.low and x.max() <= d.high


@pytest.mark.parametrize(
    "entry, low, high",
    [
        ({"dist": "normal", "mean": 1.0, "std": 0.7}, 0.0, None),
        ({"dist": "normal", "mean": 0.2, "std": 0.5}, 0.0, 1.0),
        ({"dist": "lognormal", "median": 0.5, "sigma": 0.8}, 0.1, 2.0),
        ({"dist": "lognormal", "median": 0.5, "sigma": 0.8}, None, 0.3),
    ],
)
def test_mass_outside_against_scipy(entry, low, high):
    spec = parse_uncertain({"p_a": entry}, SC)
    d = spec["p_a"]
    ref = _scipy_frozen(d)
    expect = (ref.cdf(low) if low is not None else 0.0) + (ref.sf(high) if high is not None else 0.0)
    assert d.mass_outside(low, high) == pytest.approx(expect, rel=1e-12, abs=1e-15)


@pytest.mark.parametrize(
    "name, entry, ref",
    [
        ("zeta", {"dist": "uniform", "low": 0.003, "high": 0.008}, lambda st: st.uniform(0.003, 0.005)),
        ("p_a", {"dist": "normal", "mean": 0.3, "std": 0.05}, lambda st: st.norm(0.3, 0.05)),
        ("J_f", {"dist": "lognormal", "median": 2e-5, "sigma": 0.2}, lambda st: st.lognorm(0.2, scale=2e-5)),
        ("E_b", {"dist": "truncnormal", "mean": 7e10, "std": 3.5e9, "low": 6.5e10, "high": 8e10},
         lambda st: st.truncnorm(-5e9 / 3.5e9, 1e10 / 3.5e9, loc=7e10, scale=3.5e9)),
        ("E_b", {"dist": "truncnormal", "mean": 7e10, "std": 3.5e9, "low": 7.7e10},
         lambda st: st.truncnorm(2.0, np.inf, loc=7e10, scale=3.5e9)),
        ("p_a", {"dist": "truncnormal", "mean": 0.3, "std": 0.05, "high": 0.2},
         lambda st: st.truncnorm(-np.inf, -2.0, loc=0.3, scale=0.05)),
    ],
)
def test_icdf_matches_scipy(name, entry, ref):
    st = pytest.importorskip("scipy.stats")
    d = parse_uncertain({name: entry}, SC)[name]
    u = np.array([1e-9, 1e-4, 0.01, 0.2, 0.5, 0.77, 0.99, 1 - 1e-6])
    np.testing.assert_allclose(np.asarray(d.icdf(jnp.asarray(u))), ref(st).ppf(u), rtol=1e-9)
