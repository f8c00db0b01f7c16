"""Worst-case search: known maximisers of smooth functions in a box (interior and corner),
and the fin's worst mu* over a (zeta, E_b) box against a dense grid of the modal model."""

import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxfin._distributions import apply_parameters, parse_uncertain
from jaxfin._modal import spr_certificate
from jaxfin._sweep import load_sweep_config
from jaxfin._study.box import search_box, uncertainty_box
from jaxfin._worst_case import worst_case


def test_interior_maximum():
    c = jnp.array([0.3, -1.2, 2.0])
    f = lambda x: -jnp.sum(((x - c) / jnp.array([1.0, 2.0, 0.5])) ** 2) + 0.1 * jnp.sin(x[0] - c[0]) ** 2
    r = search_box(f, [-1.0, -3.0, 1.0], [1.0, 1.0, 4.0], starts=6, steps=150, seed=0)
    np.testing.assert_allclose(r["x"], c, atol=2e-3)
    assert r["value"] >= r["start_value"] and r["value"] == pytest.approx(0.0, abs=1e-5)
    assert r["n_evals"] == 6 * 151


def test_corner_and_minimum():
    # Rosenbrock-like valley plus a tilt: the maximum over the box is at the corner (2, -1).
    f = lambda x: x[0] ** 2 - 3.0 * x[1] + 0.5 * x[0] * x[1] ** 2
    lo, hi = np.array([-1.0, -1.0]), np.array([2.0, 1.5])
    grid = np.stack(np.meshgrid(np.linspace(lo[0], hi[0], 301), np.linspace(lo[1], hi[1], 301)), -1).reshape(-1, 2)
    vals = np.array(jax.vmap(f)(jnp.asarray(grid)))
    r = search_box(f, lo, hi, starts=8, steps=80, seed=1)
    np.testing.assert_allclose(r["x"], grid[np.argmax(vals)], atol=1e-9)
    assert r["value"] == pytest.approx(vals.max(), rel=1e-12)
    r = search_box(f, lo, hi, starts=8, steps=120, seed=1, maximize=False)
    assert r["value"] == pytest.approx(vals.min(), abs=1e-3)


def test_failed_points_stay_put():
    f = lambda x: jnp.where(x[0] > 0.5, jnp.nan, -(x[0] - 0.4) ** 2)
    r = search_box(f, [0.0], [1.0], starts=4, steps=60, seed=2)
    assert r["n_failed"] > 0 and r["x"][0] == pytest.approx(0.4, abs=1e-3)


def test_box():
    sc = load_sweep_config("examples/sweep_paper.toml")[0]
    spec = parse_uncertain({"zeta": {"dist": "uniform", "low": 0.003, "high": 0.008},
                            "p_a": {"dist": "normal", "std": 0.01}, "J_f": {"dist": "lognormal", "sigma": 0.1},
                            "m_a0": {"dist": "truncnormal", "rel_std": 0.05, "rel_high": 0.1}}, sc)
    lo, hi = uncertainty_box(spec)
    x = dict(zip(spec.names, zip(lo, hi)))
    assert x["zeta"] == (0.003, 0.008)
    p0 = float(sc.aero.p_a)
    np.testing.assert_allclose(x["p_a"], (p0 - 0.03, p0 + 0.03))
    np.testing.assert_allclose(x["J_f"], (float(sc.beam.J_f) * np.exp(-0.3), float(sc.beam.J_f) * np.exp(0.3)))
    m0 = float(sc.aero.m_a0)
    np.testing.assert_allclose(x["m_a0"], (m0 - 0.15 * abs(m0), m0 + 0.1 * abs(m0)))


FIN_TOML = textwrap.dedent(
    """
    [controller]
    mu = 0.5
    [simulation]
    T = 1.0
    n_save = 11
    [uncertain]
    zeta = { dist = "uniform", low = 0.003, high = 0.008 }
    E_b = { dist = "uniform", rel_low = -0.3, rel_high = 0.2 }
    """
)


@pytest.mark.xdist_group("worst_case_fin")  # shares the compiled tight re-simulation with the next test
def test_fin_worst_mu_star_vs_grid(tmp_path):
    cfg = tmp_path / "wc.toml"
    cfg.write_text(FIN_TOML)
    sc, spec = load_sweep_config(cfg)
    lo, hi = uncertainty_box(spec)
    g = np.stack(np.meshgrid(*[np.linspace(a, b, 41) for a, b in zip(lo, hi)], indexing="ij"), -1).reshape(-1, 2)

    @jax.vmap
    def mu_star(x):
        p = dict(zip(spec.names, x))
        return spr_certificate(apply_parameters(sc, p).modal(), sc.controller.mu).mu_star

    grid = np.asarray(mu_star(jnp.asarray(g)))
    r = worst_case(cfg, metric="mu_star", starts=3, steps=25, seed=0, out=tmp_path / "out")
    assert r.direction == "min"
    assert r.value == pytest.approx(grid.min(), rel=1e-9)
    np.testing.assert_allclose([r.params[n] for n in spec.names], g[np.argmin(grid)], rtol=1e-9)
    assert r.value <= r.mc_best and r.beats_mc
    assert r.status == "spr_violated" and r.spr_margin == pytest.approx(r.value - 0.5, rel=1e-9)
    assert (tmp_path / "out" / "worst_case.json").exists() and (tmp_path / "out" / "worst_case.png").exists()


def test_bad_inputs_raise_before_tracing():
    import jaxfin

    cfg = "examples/sweep_paper.toml"
    with pytest.raises(ValueError, match="metric 'peak_volt' is invalid"):
        jaxfin.worst_case(cfg, metric="peak_volt")
    with pytest.raises(ValueError, match="direction = 'up' is invalid"):
        jaxfin.worst_case(cfg, metric="peak_voltage", direction="up")
    with pytest.raises(ValueError, match=r"starts = 0 is invalid"):
        jaxfin.worst_case(cfg, starts=0)
    with pytest.raises(ValueError, match=r"n_base = 1 is invalid"):
        jaxfin.sensitivity(cfg, n_base=1)
    with pytest.raises(TypeError, match="uncertain="):
        jaxfin.sensitivity(jaxfin.Scenario.paper(), n_base=4)
    with pytest.raises(ValueError, match="metrics is empty"):
        jaxfin.sensitivity(cfg, n_base=4, metrics=())


@pytest.mark.xdist_group("worst_case_fin")
def test_monte_carlo_worse_than_the_search_is_reported(tmp_path):
    """Issue 28 item 7: with one step the search cannot beat the Monte Carlo (seed 5: the
    Monte Carlo's best μ* is smaller); the reported worst point is the Monte Carlo's, said so in
    the text and the JSON. Item 17: the spr figure draws 2ζᵢωᵢ against μ (the worst point's
    smallest bar is the reported μ*) and μ* along the search."""
    import json

    from matplotlib.patches import Rectangle

    from jaxfin._cli.worst_case import search_report
    from jaxfin._plot.studies import worst_case_figure

    cfg = tmp_path / "wc.toml"
    cfg.write_text(FIN_TOML)
    sc, spec = load_sweep_config(cfg)
    out = tmp_path / "out"
    r = worst_case(cfg, metric="mu_star", starts=2, steps=0, seed=5, out=out)
    text = "\n".join(search_report(r, 2, "1/s"))  # what `jaxfin worst-case` prints
    j = json.loads((out / "worst_case.json").read_text())
    assert j["found_by"] == "monte carlo" and not j["beats_mc"] and j["mc_best"] < j["value_search"]
    assert j["params"] == j["mc_params"] and j["search_params"] != j["params"]
    # The reported value is μ* at the Monte Carlo's point, not at the search's.
    mu_star = lambda p: float(spr_certificate(apply_parameters(sc, {k: jnp.asarray(v) for k, v in p.items()}).modal(),
                                              sc.controller.mu).mu_star)
    assert j["value"] == pytest.approx(mu_star(j["mc_params"]), rel=1e-9)
    assert j["value"] < mu_star(j["search_params"])
    assert "the worst point found, by the plain Monte Carlo" in text and "(found by the monte carlo)" in text
    fig = worst_case_figure(r)
    bars = [p.get_height() for p in fig.axes[0].patches if isinstance(p, Rectangle)]
    n = len(bars) // 2
    assert min(bars[n:]) == pytest.approx(r.value, rel=1e-9)  # μ* = min 2ζᵢωᵢ (eq 28) at the worst point
    assert [ln.get_ydata()[0] for ln in fig.axes[0].lines] == [0.5]  # the line at μ
    assert np.asarray(fig.axes[1].lines[0].get_ydata()).shape == (1,)  # μ* along the (0-step) search
