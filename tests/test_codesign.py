"""Co-design (jaxfin._codesign): the gradient of the augmented Lagrangian, of the objective
and of each constraint against central differences; the constraint handling drives a
violated SPR constraint to its known boundary (μ* from scipy's eigensolution of the
reference FE model); the static voltage of the field constraint against the cantilever
formula; bad [design] / [codesign] input is refused before tracing; the Kvaerno5 certificate
catches a limit that the default solver's numbers miss; the random-search baseline spends the
optimizer's budget, chooses by its rule (replayed in a loop) and is reproducible.

Kept cheap: every check that solves uses the structure of examples/codesign_field.toml
(n_elements = 2, T = 8 s, 4 samples, the same design keys, scales and constraints), so the
step and the forward evaluation compile once for this file and for the example's run in
tests/test_examples.py (same xdist group); bounds, limits, starts and multipliers are
array arguments and never recompile. The solving checks share one test function, so that
xdist cannot split them over two workers.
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

import jaxfin
from jaxfin import Beam, Scenario
from jaxfin._cli import main
from jaxfin._cli.codesign import report as codesign_report
from jaxfin._codesign import (
    TRACES,
    Codesigner,
    augmented_lagrangian,
    codesign_config_from_dict,
    constraint_value,
    masked_quantile,
    objective_value,
    pareto_config_from_dict,
    parse_param_box,
    parse_pareto_flag,
    run_codesign,
)
from jaxfin._codesign.baseline import EQUAL_TOL, compare, random_search
from jaxfin._codesign.certificate import tight_batch
from jaxfin._codesign.problem import Q_NAMES, static_voltage
from jaxfin._study.param_box import from_unit_box
from jaxfin._codesign.report import report as _report
from jaxfin._io import read_scenario_tables
from jaxfin._plot.codesign import codesign_figure

from . import reference as ref

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "codesign_field.toml"


def _example(design=None, **overrides):
    sc, extras = read_scenario_tables(EXAMPLE, extra_tables=("design", "codesign", "uncertain"))
    table = dict(extras["codesign"], **overrides)
    cfg = codesign_config_from_dict(table)
    dvars = parse_param_box(extras["design"] if design is None else design, sc)
    return Codesigner(sc, dvars, cfg, extras["uncertain"])


def _gradients_match_central_differences():
    d = _example()
    train = d.train_batch()
    z = d.z0() + jnp.asarray([0.05, 0.1, -0.05])  # an interior point
    d.set_constraints(0.45)
    lam, rho, f0 = np.asarray([0.3, 0.2]), 7.0, 2e-3
    _, _, info = d.step(z, d.init_optimizer(z), lam, rho, f0, train)
    assert bool(jnp.all(info.ok))
    ok = info.ok

    def functions(Q):
        t = augmented_lagrangian(Q, ok, jnp.asarray(lam), rho, f0, d.spec, d.limits)
        return jnp.concatenate([t.lagrangian[None], objective_value(Q, ok, d.spec)[None],
                                jnp.stack([constraint_value(Q, ok, n, s) for n, s in d.spec.constraints])])

    # Analytic: reverse mode over the statistics, contracted with the step's forward-mode Jacobian.
    J = jnp.einsum("fnq,nqd->fd", jax.jacrev(functions)(info.Q), info.dQ)
    np.testing.assert_allclose(np.asarray(J[0]), np.asarray(info.grad), rtol=1e-12)
    h = 1e-4
    for k in range(z.size):
        e = jnp.zeros_like(z).at[k].set(h)
        fp = functions(jnp.asarray(d.forward(z + e, train).Q))
        fm = functions(jnp.asarray(d.forward(z - e, train).Q))
        fd = np.asarray((fp - fm) / (2 * h))
        # Each function: 1e-4 relative (the constraints' worst sample does not switch here).
        np.testing.assert_allclose(np.asarray(J[:, k]), fd, rtol=1e-4, atol=0.0, err_msg=f"variable {k}")


def _reference_box_mu_star(h_p=1.27e-4, h_b=5.0e-4, zeta_low=0.004):
    """min over the box of the example's [uncertain] table (ζ ∈ [0.004, 0.006], α ∈ [−10°, 10°])
    of μ* = min 2ζω from scipy's eigensolution of the reference FE model (tests/reference.py):
    μ* ∝ ζ, checked on three ζ; α on a grid of 41 points, refined by a bounded scalar search."""
    def mu_star(zeta, alpha):
        m_a0, p_a = ref.aero_default(alpha)
        return ref.modal(ref.params(n_elements=2, zeta=zeta, h_p=h_p, h_b=h_b), m_a0, p_a)["mu_star"]

    for a in (-10.0, 3.0):
        np.testing.assert_allclose([mu_star(z, a) / z for z in (0.004, 0.005, 0.006)], mu_star(0.005, a) / 0.005, rtol=1e-12)
    alphas = np.linspace(-10.0, 10.0, 41)
    values = [mu_star(zeta_low, a) for a in alphas]
    k = int(np.argmin(values))
    r = scipy.optimize.minimize_scalar(lambda a: mu_star(zeta_low, a), bounds=(alphas[max(k - 1, 0)], alphas[min(k + 1, 40)]),
                                       method="bounded", options={"xatol": 1e-10})
    return min(min(values), float(r.fun))


def _violated_spr_is_driven_to_its_boundary():
    """Design μ only (h_p, h_b pinned by 1e-4-wide boxes), start at μ = 1 > μ* (infeasible),
    minimize ISE θ (which falls with μ below ≈ 0.36 1/s) under μ ≤ μ* − m over the **box** of
    the [uncertain] table (issue 28 item 1: ζ ± 20 %, α ∈ [−10°, 10°]), not only over the
    training samples: the answer is μ = min_box μ* − m, with μ* from scipy's eigensolution of
    the reference FE model at ζ's lowest value and the worst α (`_reference_box_mu_star`).
    The sample-only rule of before (μ → min_i μ*_i − m) is more than 20 × the tolerance
    away, so this fails for it. The pinned h_p, h_b wander in their tiny boxes (Adam's steps
    do not shrink with the gradient), so the run goes to its cap (xtol 1e-12: never
    converged), and says so (issue 28 item 2)."""
    design = {
        "h_p": {"low": 1.26995e-4, "high": 1.27005e-4, "scale": "log"},
        "h_b": {"low": 4.9998e-4, "high": 5.0002e-4},
        "mu": {"low": 0.05, "high": 2.0, "init": 1.0},
    }
    margin = 0.15  # puts the boundary below the unconstrained minimizer of ISE θ in μ (≈ 0.36 1/s)
    cap = 120
    d = _example(design, spr_margin_min=margin, field_max=1e12, steps=cap, learning_rate=0.05, backoff=0.0, dual_every=5,
                 rho_growth=1.0, xtol=1e-12, certify=False, baseline=False)
    train = d.train_batch()
    mu_star_samples = []
    for i in range(d.cfg.n_samples):
        zeta, alpha = float(train.beam.zeta[i]), float(train.alpha_deg[i])
        m_a0, p_a = ref.aero_default(alpha)
        mu_star_samples.append(ref.modal(ref.params(n_elements=2, zeta=zeta), m_a0, p_a)["mu_star"])
    expected = _reference_box_mu_star() - margin
    samples_only = min(mu_star_samples) - margin
    assert samples_only > expected * (1 + 20 * 5e-3), (samples_only, expected)
    run = run_codesign(d, progress=False)
    h = run.history
    assert h[0]["constraints"]["spr_margin"] < 0  # the start violates it
    mu = run.design["controller.mu"]
    tail = [(e["design"]["controller.mu"], e["constraints"]["spr_margin"], e["multipliers"]) for e in h[-6:]]
    assert run.feasible_train and run.constraints_train["spr_margin"]["satisfied"], (expected, tail)
    np.testing.assert_allclose(mu, expected, rtol=5e-3, err_msg=str((run.stop_reason, tail)))
    assert run.objective["final"] < run.objective["initial"] or mu < 1.0
    assert "spr_margin" in run.limiting
    # The box search's answer at the returned design: ζ at its lowest, α at the reference's
    # worst, μ* to 1e-6.
    box = run.spr_box["design"]
    at_design = _reference_box_mu_star(h_p=run.design["beam.h_p"], h_b=run.design["beam.h_b"])
    np.testing.assert_allclose(box["mu_star"], at_design, rtol=1e-6)
    assert box["params"]["zeta"] == pytest.approx(0.004, rel=1e-12) and box["exact"] is False
    assert "box" in run.holds_over["spr_margin"] and "box" not in run.holds_over.get("field", "")
    # At the cap, and why.
    assert run.stop_reason.startswith(f"step cap reached: {cap} steps without converging (still moving") and \
        run.n_steps == len(h) == cap, run.stop_reason


@pytest.mark.xdist_group("ensemble")  # with the example's run in tests/test_examples.py: one compilation
def test_codesign_gradients_and_constraint_handling():
    traces = TRACES["step"]
    _gradients_match_central_differences()
    _violated_spr_is_driven_to_its_boundary()
    # One compilation of the step for both problems (new boxes, limits, starts, multipliers).
    assert TRACES["step"] - traces <= 1


def test_masked_quantile_matches_numpy():
    rng = np.random.default_rng(0)
    v = rng.normal(size=9)
    ok = np.ones(9, dtype=bool)
    ok[[2, 5]] = False
    for q in (0.1, 0.5, 0.9, 0.95):
        np.testing.assert_allclose(float(masked_quantile(jnp.asarray(v), jnp.asarray(ok), q)), np.quantile(v[ok], q), rtol=1e-14)


@pytest.mark.parametrize(
    "design, fragment",
    [
        ({"h_q": {"low": 1e-4, "high": 1e-3}}, "unknown key 'h_q' in [design]"),
        ({"E_b": {"low": 1e9, "high": 1e11}}, "'beam.E_b' is not designable"),
        ({"beam.E_b": {"low": 1e9, "high": 1e11}}, "'beam.E_b' is not designable"),
        ({"h_p": {"low": 1e-3, "high": 1e-4}}, "design.h_p: low = 0.001 must be < high = 0.0001"),
        ({"h_p": {"low": -1e-4, "high": 1e-3}}, "outside the valid range of beam.h_p: (0.0, inf) m"),
        ({"zeta": {"low": 0.001, "high": 0.01}}, "'beam.zeta' is not designable"),
        ({"h_p": {"low": 2e-4, "high": 1e-3}}, "design.h_p: the start 0.000127 m is outside [low, high]"),
        ({"h_p": {"low": 1e-4, "high": 1e-3, "scale": "cubic"}}, "design.h_p.scale = 'cubic'"),
        ({"h_p": {"low": 1e-4}}, "needs low and high"),
        ({}, "[design] is empty"),
    ],
)
def test_bad_design_is_refused_before_tracing(design, fragment):
    sc, _ = read_scenario_tables(EXAMPLE, extra_tables=("design", "codesign", "uncertain"))
    traces = dict(TRACES)
    with pytest.raises(ValueError) as e:
        parse_param_box(design, sc)
    assert fragment in str(e.value) and "\n" not in str(e.value)
    assert TRACES == traces


def test_bad_codesign_table_and_cli_one_line(tmp_path, capsys):
    with pytest.raises(ValueError, match=r"unknown key 'objectiv' in \[codesign\]"):
        codesign_config_from_dict({"objectiv": "ise_theta"})
    with pytest.raises(ValueError, match="codesign.objective = 'ise_thta'"):
        codesign_config_from_dict({"objective": "ise_thta"})
    with pytest.raises(ValueError, match=r"codesign.field_max = -1.0: must be > 0 \[V/m\]"):
        codesign_config_from_dict({"field_max": -1.0})
    with pytest.raises(TypeError, match="codesign.steps = 2.5"):
        codesign_config_from_dict({"steps": 2.5})
    sc, extras = read_scenario_tables(EXAMPLE, extra_tables=("design", "codesign", "uncertain"))
    dvars = parse_param_box({"mu": {"low": 0.05, "high": 2.0}}, sc)
    with pytest.raises(ValueError, match="samples mu, which \\[design\\] optimizes"):
        Codesigner(sc, dvars, codesign_config_from_dict({}), {"mu": {"dist": "uniform", "low": 0.1, "high": 0.2}})
    bad = tmp_path / "bad.toml"
    bad.write_text(EXAMPLE.read_text().replace("h_b = { low = 3.0e-4", "E_b = { low = 3.0e-4"))
    traces = dict(TRACES)
    rc = main(["codesign", "--config", str(bad), "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and err.count("\n") == 0 and "'beam.E_b' is not designable" in err, err
    assert TRACES == traces


@pytest.mark.parametrize("alpha, h_p, h_b", [(-10.0, 0.127e-3, 0.5e-3), (10.0, 0.4e-3, 0.35e-3)])
def test_static_voltage_matches_the_cantilever_formula(alpha, h_p, h_b):
    """The voltage that holds θ_cmd at rest, against Euler–Bernoulli: a tip moment M = −c·u
    and a tip force m_a0/L + (p_a/L²)·w give w = M L²/(2EI) + F L³/(3EI) (Hermite cubics
    are exact for tip loads), θ = w/L."""
    sc = Scenario.paper(alpha_deg=alpha, theta_cmd_deg=3.0)
    sc = eqx.tree_at(lambda s: s.beam, sc, Beam(n_elements=3, h_p=h_p, h_b=h_b))
    sp = ref.section_properties(ref.params(h_p=h_p, h_b=h_b))
    EI, c, L = sp["EI"], sp["c"], ref.PAPER["L"]
    m_a0, p_a = ref.aero_default(alpha)
    th = np.radians(3.0)
    M = (th * L * (1.0 - p_a * L / (3.0 * EI)) - m_a0 * L**2 / (3.0 * EI)) * 2.0 * EI / L**2
    np.testing.assert_allclose(float(static_voltage(sc)), -M / c, rtol=1e-9)


# -- the certificate and the random-search baseline (issue 21 item 5) -------------------------

def _certificate_catches_what_the_default_solver_misses(tmp_path, capsys):
    """A field limit between the default solver's value and the tight Kvaerno5 value of the
    returned design: the optimizer's own validation numbers say it holds, the certificate
    says it does not, so the run is not feasible (exit 1) and names the constraint. At 0.5°
    and α ∈ [5°, 10°] the field is the transient's peak |u| (the static voltage is smaller),
    which the solvers compute with different errors; learning_rate = 1e-9 keeps the design
    at the start (to ~1e-9 in box units, far below the gap between the two values)."""
    text = EXAMPLE.read_text().replace("theta_cmd_deg = 3.0", "theta_cmd_deg = 0.5")
    text = text.replace('zeta = { dist = "uniform", rel_low = -0.2, rel_high = 0.2 }\n', "")
    text = text.replace("alpha_deg = { dist = \"uniform\", low = -10.0, high = 10.0 }",
                        "alpha_deg = { dist = \"uniform\", low = 5.0, high = 10.0 }")
    text = text.replace("spr_margin_min = 0.03", "spr_margin_min = 0.0").replace("steps = 150", "steps = 1")
    text = text.replace("learning_rate = 0.05", "learning_rate = 1e-9\nbaseline = false")
    cfg_path = tmp_path / "certify.toml"
    cfg_path.write_text(text)
    sc, extras = read_scenario_tables(cfg_path, extra_tables=("design", "codesign", "uncertain"))
    d = Codesigner(sc, parse_param_box(extras["design"], sc), codesign_config_from_dict(extras["codesign"]), extras["uncertain"])
    val, z0 = d.val_batch(), d.z0()
    h_p = float(sc.beam.h_p)
    fields = []
    for batch in (val, tight_batch(val)):
        ev = d.evaluate(z0, batch, d.cfg.n_samples)
        Q = np.asarray(ev.Q)
        peak, u_s = Q[:, Q_NAMES.index("peak_voltage")], Q[:, Q_NAMES.index("u_static")]
        assert np.max(peak) > np.max(np.abs(u_s))  # the transient sets the worst field here
        fields.append(float(np.max(peak)) / h_p)
    f_default, f_tight = fields
    assert f_tight > f_default * (1 + 1e-6), fields  # the precondition: a gap to put the limit in
    limit = 0.5 * (f_default + f_tight)
    cfg_path.write_text(text.replace("field_max = 2.0e6", f"field_max = {limit!r}"))
    rc = main(["codesign", "--config", str(cfg_path), "--out", str(tmp_path / "out")])
    out = capsys.readouterr().out
    data = json.loads((tmp_path / "out" / "codesign.json").read_text())
    cons, cert = data["constraints"]["field"], data["certificate"]
    assert cons["satisfied"] and np.isclose(cons["value"], f_default, rtol=1e-7)  # the default solver: holds
    c = cert["design"]["constraints"]["field"]
    assert not c["satisfied"] and np.isclose(c["value"], f_tight, rtol=1e-7)  # Kvaerno5: violated
    np.testing.assert_allclose(c["relative_difference"], (f_tight - f_default) / f_default, rtol=1e-2)
    assert cert["certified"] is False and data["feasible"] is False and "field" in data["limiting"]
    assert cert["solver"] == "kvaerno5" and cert["rtol"] <= 1e-8 and cert["n_samples"] == d.cfg.n_val
    assert rc == 1 and "NOT certified" in out and "VIOLATED" in out.split("certificate (")[1], out
    # codesign.json: the certificate's fields and types.
    for entry in (cert["design"], cert["initial"]):
        assert isinstance(entry["objective"], float) and isinstance(entry["objective_optimizer"], float)
        assert isinstance(entry["feasible"], bool) and entry["failures"]["n"] == d.cfg.n_val
        for v in entry["constraints"].values():
            assert {"value", "limit", "unit", "sense", "satisfied", "value_optimizer", "relative_difference"} <= set(v)
    assert isinstance(cert["beats_initial"], bool) and data["baseline"] is None


def _baseline_budget_choice_and_reproducibility():
    """The random search: m = steps·(d + 1) + 2 designs on the N training samples (the
    optimizer's solves), each design's training terms from the batched program equal to
    the per-design forward evaluation, the choice rule replayed in a Python loop, and the
    same seed giving the same answer."""
    d = _example(steps=2)
    d.set_constraints(0.45)
    train, val = d.train_batch(), d.val_batch()
    seen = []
    batched = d.evaluate_candidates

    def counting(Z, batch, chunk):
        seen.append(np.asarray(Z))
        return batched(Z, batch, chunk)

    d.evaluate_candidates = counting
    b = random_search(d, train, val, d.cfg.n_samples, objective_val=1.0, feasible_val=True, optimizer_s=0.0)
    N, steps, n_d = d.cfg.n_samples, 2, 3
    assert b["budget"]["optimizer"] == b["budget"]["baseline"] == N * (steps * (n_d + 1) + 2) == 40
    (Z,) = seen
    assert Z.shape == (steps * (n_d + 1) + 2, n_d) and np.all((Z >= 0) & (Z <= 1)) and len(np.unique(Z, axis=0)) == len(Z)
    # Independent of the batched program: one forward evaluation per design, the rule in a loop.
    keys, Fs = [], []
    for z in Z:
        F, cons, _, fail = _report(d.evaluate(z, train, N), d)
        viol = max(max(c["normalized"] + d.cfg.backoff, 0.0) for c in cons.values())
        keys.append((fail["n_failed"] > 0, viol > 0, viol, F))  # usable first, then feasible, then the objective
        Fs.append(F)
    best = min(range(len(Z)), key=lambda k: keys[k])
    x = np.asarray(from_unit_box(jnp.asarray(Z[best]), d.spec, d.box))
    np.testing.assert_allclose([b["design"][v.key] for v in d.dvars], x, rtol=1e-12)
    np.testing.assert_allclose(b["objective_train"], Fs[best], rtol=1e-10)
    assert b["n_train_feasible"] == sum(not k[0] and not k[1] for k in keys)
    F_val, _, feas_val, _ = _report(d.evaluate(Z[best], val, N), d)
    assert b["objective_val"] == F_val and b["feasible"] == feas_val
    assert b["comparison"]["result"] in ("optimizer better", "baseline better", "equal", "neither feasible")
    assert isinstance(b["objective_val"], float) and isinstance(b["feasible"], bool)
    # Reproducible (the same stream), and the seed matters.
    d.evaluate_candidates = batched
    again = random_search(d, train, val, N, objective_val=1.0, feasible_val=True, optimizer_s=0.0)
    assert again["design"] == b["design"] and again["objective_val"] == b["objective_val"]
    d1 = _example(steps=2, seed=1)
    d1.set_constraints(0.45)
    other = random_search(d1, d1.train_batch(), d1.val_batch(), N, objective_val=1.0, feasible_val=True, optimizer_s=0.0)
    assert other["design"] != b["design"] and other["seed"] == 1


@pytest.mark.xdist_group("ensemble")  # shares the tight and the batched programs with the examples' runs
def test_codesign_certificate_and_baseline(tmp_path, capsys):
    traces = dict(TRACES)
    _certificate_catches_what_the_default_solver_misses(tmp_path, capsys)
    _baseline_budget_choice_and_reproducibility()
    assert TRACES["candidates"] - traces["candidates"] <= 1 and TRACES["step"] - traces["step"] <= 1


def test_baseline_comparison_rule():
    """Feasibility first, then the objective (minimize: sign +1), equal within EQUAL_TOL."""
    assert compare(1.0, 1.0, True, 1.5, True) == ("optimizer better", 0.5)
    assert compare(1.0, 1.0, True, 0.5, True) == ("baseline better", -0.5)
    assert compare(-1.0, 1.0, True, 1.5, True) == ("baseline better", -0.5)  # maximize
    assert compare(1.0, 1.0, False, 1.5, True)[0] == "baseline better"
    assert compare(1.0, 1.0, True, 0.5, False)[0] == "optimizer better"
    assert compare(1.0, 1.0, False, 0.5, False)[0] == "neither feasible"
    assert compare(1.0, 1.0, True, 1.0 + 0.5 * EQUAL_TOL, True)[0] == "equal"


# -- issue 28: the SPR box, the stopping rule, the outputs that lead somewhere ----------------

def _issue_example(tmp_path) -> Path:
    """The issue's example (ζ uniform ±20 % the only [uncertain] entry, spr_margin_min = 0,
    h_p, h_b, μ designed, 2e6 V/m) in a cheap form with the structure of codesign_field.toml
    (its compiled programs): 150 steps at most, no certificate nor random search, and a
    [codesign] T = 6 s that `--T 8` replaces (8 s: the shared structure)."""
    text = EXAMPLE.read_text().replace('alpha_deg = { dist = "uniform", low = -10.0, high = 10.0 }\n', "")
    text = text.replace("spr_margin_min = 0.03", "spr_margin_min = 0.0")
    text = text.replace("T = 8.0", "T = 6.0\ncertify = false\nbaseline = false")
    path = tmp_path / "issue28.toml"
    path.write_text(text)
    return path


def _check_figure(fig):
    """codesign.png (issue 28 item 13): every legend outside its axes, the initial design
    dashed and drawn over the optimized one, units on panels (a), (b) and in (f)'s legend,
    which design each line is."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    canvas = FigureCanvasAgg(fig)
    canvas.draw()
    renderer = canvas.get_renderer()
    axes = fig.axes
    for a in axes:
        leg = a.get_legend()
        assert leg is not None
        assert not leg.get_window_extent(renderer).overlaps(a.get_window_extent(renderer)), a.get_title()
    assert axes[0].get_ylabel() == "ise_theta [rad²·s]" and "[-]" in axes[1].get_ylabel()
    for a in axes[3:]:
        lines = {ln.get_label(): ln for ln in a.get_lines()}
        init = next(ln for k, ln in lines.items() if k.startswith("initial design"))
        opt = next(ln for k, ln in lines.items() if k.startswith("returned design"))
        assert init.get_linestyle() == "--" and init.get_zorder() > opt.get_zorder()
    labels = [t.get_text() for t in axes[5].get_legend().get_texts()]
    assert any(t.startswith("initial design: static hold of the command") and t.endswith("V/m") for t in labels), labels
    assert any(t.startswith("returned design: static hold of the command") and t.endswith("V/m") for t in labels), labels


def _box_example_and_design_file(tmp_path, capsys, monkeypatch):
    from jaxfin._codesign import run as run_module

    path = _issue_example(tmp_path)
    out = tmp_path / "out"
    monkeypatch.setattr(run_module, "_COMPILED", set())  # a fresh process: the "compiling" line appears once
    runs = []
    real = run_module.run_codesign
    monkeypatch.setattr("jaxfin._codesign.run_codesign", lambda *a, **k: runs.append(real(*a, **k)) or runs[-1])
    rc = main(["codesign", "--config", str(path), "--T", "8", "--out", str(out)])
    cap = capsys.readouterr()
    data = json.loads((out / "codesign.json").read_text())
    assert data["config"]["T"] == 8.0 and data["config"]["steps"] == 150  # --T replaced the file's 6 s
    assert cap.err.count("compiling the co-design step") == 1, cap.err
    # Why it stopped (converged, before its cap): in the JSON, the log (stderr) and the report.
    assert data["stop_reason"].startswith("converged at step") and data["n_steps"] == len(data["history"]) < 150
    assert f"stopped: {data['stop_reason']}" in cap.err and f"stopped: {data['stop_reason']}" in cap.out
    # SPR at every ζ of the box, against the reference FE model: μ* ∝ ζ is smallest at the
    # lowest ζ (0.004), where jaxfin's exact corner agrees with the reference to 1e-9.
    x = data["design"]
    mu, h_p, h_b = x["controller.mu"], x["beam.h_p"], x["beam.h_b"]
    m_a0, p_a = ref.aero_default(-10.0)
    mu_star_ref = [ref.modal(ref.params(n_elements=2, zeta=z, h_p=h_p, h_b=h_b), m_a0, p_a)["mu_star"]
                   for z in np.linspace(0.004, 0.006, 5)]
    assert min(mu_star_ref) == mu_star_ref[0] and mu < mu_star_ref[0], (mu, mu_star_ref)
    box = data["spr_box"]["design"]
    assert box["exact"] is True and box["params"] == {"zeta": pytest.approx(0.004, rel=1e-12)}
    np.testing.assert_allclose(box["mu_star"], mu_star_ref[0], rtol=1e-9)
    np.testing.assert_allclose(box["margin"], mu_star_ref[0] - mu, rtol=1e-9, atol=1e-12)
    assert data["holds_over"]["spr_margin"].startswith("the [uncertain] box")
    assert data["holds_over"]["field"] == "the 8 validation samples"
    assert "SPR over the [uncertain] box" in cap.out and "over the [uncertain] box" in cap.out
    # Every number of the text report has its unit (issue 28 item 14).
    assert "rad²·s ->" in cap.out and " V/m:" in cap.out and " m -> " in cap.out
    for n in data["limiting"]:  # a limit that holds on validation is the training back-off's doing
        c = data["constraints"][n]
        assert ("back-off binds" in data["limiting_reasons"][n]) == c["satisfied"], data["limiting_reasons"]
    # design.toml: the scenario at the design, from where, and it runs in every command.
    design_toml = out / "design.toml"
    head = design_toml.read_text().splitlines()[0]
    assert head.startswith("# Written by jaxfin") and str(path) in head
    sc = jaxfin.load_scenario(design_toml)
    assert float(sc.beam.h_p) == h_p and float(sc.controller.mu) == mu and float(sc.options.T) == 8.0
    assert rc == (0 if data["feasible"] else 1)
    rc = main(["simulate", "--config", str(design_toml), "--out", str(tmp_path / "sim")])
    capsys.readouterr()
    assert rc == 0
    metrics = json.loads((tmp_path / "sim" / "metrics.json").read_text())
    nominal = data["nominal"]["design"]
    np.testing.assert_allclose(metrics["metrics"]["ise_theta"] if "metrics" in metrics else metrics["ise_theta"],
                               nominal["ise_theta"], rtol=1e-7)
    np.testing.assert_allclose(metrics["metrics"]["peak_voltage"] if "metrics" in metrics else metrics["peak_voltage"],
                               nominal["peak_voltage"], rtol=1e-7)
    # The figure (issue 28 item 13): every legend outside its axes, the initial design dashed
    # and drawn over the optimized one, units on panels (a) and (b), which design each line is.
    _check_figure(codesign_figure(runs[0]))

    # Wording (issue 28 item 8): an infeasible initial design cannot be "not beaten".
    run = runs[0]
    cons = {n: {"value": c["value"], "unit": c["unit"], "satisfied": c["satisfied"], "relative_difference": 0.0}
            for n, c in run.constraints.items()}
    cert = {"solver": "kvaerno5", "rtol": 1e-8, "atol": 1e-10, "n_samples": 8, "certified": True, "beats_initial": False,
            "design": {"objective": 2.0, "objective_relative_difference": 0.0, "constraints": cons},
            "initial": {"objective": 1.0, "feasible": False}}
    text = codesign_report(dataclasses.replace(run, certificate=cert))
    assert "(the initial design is infeasible, so there is no feasible design to beat)" in text and "does not beat" not in text
    cert["initial"]["feasible"] = True
    assert "(does not beat the initial design)" in codesign_report(dataclasses.replace(run, certificate=cert))
    return data


@pytest.mark.xdist_group("ensemble")  # the compiled programs of examples/codesign_field.toml
def test_codesign_spr_over_the_box_stop_reason_and_design_file(tmp_path, capsys, monkeypatch):
    traces = TRACES["step"]
    _box_example_and_design_file(tmp_path, capsys, monkeypatch)
    assert TRACES["step"] - traces <= 1


def test_codesign_file_in_every_reader_and_path_api(tmp_path, capsys):
    """A co-design file is a scenario file for simulate/modal/read_scenario_tables (its [design],
    [codesign], [pareto] tables skipped, as a sweep file's [uncertain]); `jaxfin.codesign`
    takes its path (errors in its tables raised before tracing)."""
    sc = jaxfin.load_scenario(EXAMPLE)
    assert sc.beam.n_elements == 2 and float(np.degrees(sc.controller.theta_cmd)) == pytest.approx(3.0)
    rc = main(["modal", "--config", str(EXAMPLE), "--out", str(tmp_path / "modal")])
    err = capsys.readouterr().err
    assert rc == 0 and "unknown table" not in err and "ignoring [uncertain], [design], [codesign]" in err, err
    bad = tmp_path / "bad.toml"
    bad.write_text(EXAMPLE.read_text().replace("h_b = { low = 3.0e-4", "E_b = { low = 3.0e-4"))
    traces = dict(TRACES)
    with pytest.raises(ValueError, match="'beam.E_b' is not designable"):
        jaxfin.codesign(bad)
    none = tmp_path / "none.toml"
    none.write_text("[command]\ntheta_cmd_deg = 3.0\n")
    with pytest.raises(ValueError, match=r"none.toml: no \[design\] table"):
        jaxfin.codesign(str(none))
    assert TRACES == traces


def test_field_limits_in_kv_per_mm_warn_with_the_unit():
    """A field limit typed in kV/mm (2.0 for 2e6 V/m) warns, naming the unit, for
    [codesign] field_max and for a Pareto front over field_max (issue 28 item 4)."""
    with pytest.warns(jaxfin.JaxfinWarning, match=r"codesign.field_max = 2 V/m .*entered in kV/mm\? 2 kV/mm is 2e\+06 V/m"):
        codesign_config_from_dict({"field_max": 2.0})
    with pytest.warns(jaxfin.JaxfinWarning, match=r"field_max low = 1.5 V/m .*1.5 kV/mm is 1.5e\+06 V/m"):
        pareto_config_from_dict(parse_pareto_flag("field_max=1.5:3:3"))
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        codesign_config_from_dict({"field_max": 2.0e6})
        pareto_config_from_dict(parse_pareto_flag("field_max=1.5e6:3e6:3"))


def test_codesign_ctrl_c_says_nothing_was_kept(tmp_path, capsys, monkeypatch):
    """Ctrl-C during a co-design (issue 28 item 11): exit 130, says no result was written and
    offers no --resume that the command does not have."""
    from jaxfin._codesign import run as run_module

    def interrupted(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(run_module, "run_codesign", interrupted)
    monkeypatch.setattr("jaxfin._codesign.run_codesign", interrupted)
    rc = main(["codesign", "--config", str(EXAMPLE), "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert rc == 130 and "no result was written" in err and "--resume where offered" not in err, err
    assert not (tmp_path / "out" / "codesign.json").exists()


def test_stationarity_measures_of_the_stopping_rule():
    """`run.stationarity` against a hand computation: the largest move of the design over the
    window (max norm, box coordinates) and the relative improvement of the best feasible
    objective; inf until the window is full or while no feasible iterate is that old."""
    from jaxfin._codesign.run import stationarity

    zs = [np.array([0.5, 0.5]), np.array([0.6, 0.5]), np.array([0.6, 0.45]), np.array([0.61, 0.45])]
    bests = [math.inf, 2.0, 1.5, 1.5]
    assert stationarity(zs[:2], bests[:2], 2) == (math.inf, math.inf)
    moved, improved = stationarity(zs, bests, 2)
    assert moved == pytest.approx(0.05) and improved == pytest.approx((2.0 - 1.5) / 1.5)
    moved, improved = stationarity(zs, bests, 3)
    assert moved == pytest.approx(0.11) and improved == math.inf


def test_selection_returns_the_best_iterate_feasible_on_validation():
    """The returned design (`selection.select`): ranked on the training set (feasible with the
    back-off by objective, then by violation), the first that holds on the validation set
    among the first N_CHECKED and the initial design; the initial design when every better
    one fails validation, so a feasible start never ends infeasible. Replayed by hand."""
    from jaxfin._codesign.selection import N_CHECKED, ranked, select

    # (violation, signed objective, step, z): step 0 is the initial design.
    initial = (0.01, 5.0, 0, "z0")  # violates the training back-off, holds on validation
    cands = [initial, (0.0, 3.0, 1, "z1"), (-0.1, 2.0, 2, "z2"), (0.02, 1.0, 3, "z3"), (0.005, 4.0, 4, "z4")]
    assert [c[2] for c in ranked(cands)] == [2, 1, 4, 0, 3]
    holds = {"z0"}
    seen = []

    def on_validation(c):
        seen.append(c[2])
        return c[3] in holds

    chosen, why = select(cands, initial, on_validation, n_steps=4)
    assert chosen is initial and seen == [2, 1, 4, 0] and N_CHECKED == 3
    assert why.startswith("the initial design, feasible on the validation set: the iterates ranked above it")
    assert "step 2's design, step 1's design, the last update's design" in why
    holds = {"z1", "z0"}
    seen.clear()
    chosen, why = select(cands, initial, on_validation, n_steps=5)
    assert chosen[2] == 1 and seen == [2, 1] and "step 2's design) violates the validation set" in why
    holds = {"z2"}
    chosen, why = select(cands, initial, on_validation, n_steps=5)
    assert chosen[2] == 2 and why == ("step 2's design: the best training-feasible iterate (with the back-off), "
                                      "feasible on the validation set")
    holds = set()  # nothing holds: the best-ranked, said so
    chosen, why = select(cands, initial, on_validation, n_steps=5)
    assert chosen[2] == 2 and "none of the designs checked" in why and "the initial design" in why
    with pytest.raises(ValueError, match="no design to report"):
        select([], None, on_validation, n_steps=1)


def test_baseline_verdict_names_whose_design_each_number_is():
    """The issue's contradiction — "validation 0.0029337 (feasible); baseline better (baseline
    +15.8 % vs the optimizer)" — read as: the baseline's design wins on feasibility although
    its objective is worse; each case of `compare` in words."""
    from jaxfin._cli.codesign import baseline_verdict

    cmp = lambda result, rel, fo, fb: {"result": result, "relative_difference": rel, "feasible_optimizer": fo,
                                       "feasible_baseline": fb}
    assert baseline_verdict(cmp(*compare(1.0, 2.5e-3, False, 2.9e-3, True), False, True)) == (
        "the baseline's design is better: it is feasible on the validation set, the returned design is not (the "
        "baseline's validation objective is 16.0 % worse than the returned design's)")
    assert baseline_verdict(cmp("optimizer better", 0.2, True, True)) == (
        "the returned design is better: both are feasible on the validation set, and the baseline's validation "
        "objective is 20.0 % worse than the returned design's")
    assert baseline_verdict(cmp("baseline better", -0.05, True, True)).startswith(
        "the baseline's design is better: both are feasible") and "5.0 % better than the returned" in \
        baseline_verdict(cmp("baseline better", -0.05, True, True))
    assert baseline_verdict(cmp("optimizer better", -0.3, True, False)).startswith(
        "the returned design is better: it is feasible on the validation set, the baseline's is not")
    assert baseline_verdict(cmp("neither feasible", 0.1, False, False)).startswith("neither the returned design")
    assert baseline_verdict(cmp("equal", 1e-4, True, True)).startswith("the returned design and the baseline's are equal")


@pytest.mark.xdist_group("ensemble")  # the compiled programs of examples/codesign_field.toml (the same structure)
def test_a_feasible_start_never_ends_infeasible():
    """examples/codesign_2kv.toml at 10 steps (the issue's run): the paper's design holds on
    the validation set but not with the training back-off; no iterate is training-feasible,
    and the least violating one drives the field past 2 MV/m on validation. The returned
    design is feasible on every validation sample (the initial design, as no better iterate
    holds there), the certificate agrees, and the report says which design each number is."""
    path = EXAMPLE.parent / "codesign_2kv.toml"
    sc, extras = read_scenario_tables(path, extra_tables=("design", "codesign", "uncertain"))
    cfg = codesign_config_from_dict(dict(extras["codesign"], steps=10, baseline=False))
    run = run_codesign(Codesigner(sc, parse_param_box(extras["design"], sc), cfg, extras["uncertain"]), progress=False)
    assert all(c["satisfied"] for c in run.constraints_initial.values())  # the start holds on validation
    assert run.feasible and all(c["satisfied"] for c in run.constraints.values())
    assert all(c["satisfied"] for c in run.certificate["design"]["constraints"].values())
    # The rule had work to do: no iterate was training-feasible, so the training ranking's
    # first (the least violating iterate) was checked and failed validation.
    assert all(h["max_violation"] > 0 for h in run.history)
    assert run.selection["step"] == 0 and run.selection["what"] == "the initial design"
    assert "violates the validation set" in run.selection["why"]
    assert run.design == run.initial
    text = codesign_report(run)
    assert text.splitlines()[0] == f"returned design: {run.selection['why']}"
    assert "A the initial design, B the returned design" in text
    assert "the returned design is feasible on every validation sample" in text
    # codesign.png marks the returned iterate on the objective's panel.
    (star,) = [ln for ln in codesign_figure(run).axes[0].get_lines() if ln.get_label().startswith("returned design:")]
    np.testing.assert_array_equal(star.get_xydata(), [[0.0, run.history[0]["objective"]]])
