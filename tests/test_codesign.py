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

import json
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxfin import Beam, Scenario
from jaxfin._cli import main
from jaxfin._codesign import (
    TRACES,
    Codesigner,
    augmented_lagrangian,
    codesign_config_from_dict,
    constraint_value,
    masked_quantile,
    objective_value,
    parse_design,
    run_codesign,
)
from jaxfin._codesign.baseline import EQUAL_TOL, compare, random_search
from jaxfin._codesign.certificate import tight_batch
from jaxfin._codesign.problem import Q_NAMES, static_voltage, to_design
from jaxfin._codesign.report import report as _report
from jaxfin._io import load_scenario

from . import reference as ref

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "codesign_field.toml"


def _example(design=None, **overrides):
    sc, extras = load_scenario(EXAMPLE, extra_tables=("design", "codesign", "uncertain"))
    table = dict(extras["codesign"], **overrides)
    cfg = codesign_config_from_dict(table)
    dvars = parse_design(extras["design"] if design is None else design, sc)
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


def _violated_spr_is_driven_to_its_boundary():
    """Design μ only (h_p, h_b pinned by 1e-4-wide boxes), start at μ = 1 > μ* (infeasible),
    minimize ISE θ (which falls with μ below ≈ 0.36 1/s) under μ ≤ μ*_i − m: the answer is
    μ = min_i μ*_i − m, with μ*_i = min 2ζω from scipy's eigensolution of the reference FE
    model of each training sample (tests/reference.py)."""
    design = {
        "h_p": {"low": 1.26995e-4, "high": 1.27005e-4, "scale": "log"},
        "h_b": {"low": 4.9998e-4, "high": 5.0002e-4},
        "mu": {"low": 0.05, "high": 2.0, "init": 1.0},
    }
    margin = 0.15  # puts the boundary below the unconstrained minimizer of ISE θ in μ (≈ 0.36 1/s)
    d = _example(design, spr_margin_min=margin, field_max=1e12, steps=80, learning_rate=0.05, backoff=0.0, dual_every=5,
                 rho_growth=1.0)
    train = d.train_batch()
    mu_star = []
    for i in range(d.cfg.n_samples):
        zeta, alpha = float(train.beam.zeta[i]), float(train.alpha_deg[i])
        m_a0, p_a = ref.aero_default(alpha)
        mu_star.append(ref.modal(ref.params(n_elements=2, zeta=zeta), m_a0, p_a)["mu_star"])
    expected = min(mu_star) - margin
    run = run_codesign(d, progress=False)
    h = run.history
    assert h[0]["constraints"]["spr_margin"] < 0  # the start violates it
    mu = run.design["controller.mu"]
    tail = [(e["design"]["controller.mu"], e["constraints"]["spr_margin"], e["multipliers"]) for e in h[-6:]]
    assert run.feasible_train and run.constraints_train["spr_margin"]["satisfied"], (expected, tail)
    np.testing.assert_allclose(mu, expected, rtol=5e-3)
    assert run.objective["final"] < run.objective["initial"] or mu < 1.0
    assert "spr_margin" in run.limiting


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
    sc, _ = load_scenario(EXAMPLE, extra_tables=("design", "codesign", "uncertain"))
    traces = dict(TRACES)
    with pytest.raises(ValueError) as e:
        parse_design(design, sc)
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
    sc, extras = load_scenario(EXAMPLE, extra_tables=("design", "codesign", "uncertain"))
    dvars = parse_design({"mu": {"low": 0.05, "high": 2.0}}, sc)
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
    sc, extras = load_scenario(cfg_path, extra_tables=("design", "codesign", "uncertain"))
    d = Codesigner(sc, parse_design(extras["design"], sc), codesign_config_from_dict(extras["codesign"]), extras["uncertain"])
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
    x = np.asarray(to_design(jnp.asarray(Z[best]), d.spec, d.box))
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
