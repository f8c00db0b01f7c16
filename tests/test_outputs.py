"""Everyday-use guarantees: no silent overwrite, strict JSON, honest metrics (NaN when never
reached), sweep statistics that keep invalid samples apart, plausibility warnings, the
solver key, scenario files round-tripping through the TOML writer.

One short scenario (T = 0.3 s) is simulated in-process; everything else is pure Python.
"""

import json
import math
import stat
import sys
import warnings

import equinox as eqx
import jax
import numpy as np
import pytest

import jaxfin
from jaxfin._cli import main
from jaxfin._io import JOB_MARKER, read_scenario, scenario_from_dict, scenario_to_toml, to_jsonable
from jaxfin._metrics import _first_crossing, settling_time
from jaxfin._sweep import INVALID, OK, SPR_VIOLATED, STATUS, SweepResult, _summary
from .helpers import tree_allclose

SHORT = "[simulation]\nT = 0.3\nn_save = 31\n"


def strict(text: str):
    return json.loads(text, parse_constant=lambda c: (_ for _ in ()).throw(ValueError(c)))


@pytest.fixture(scope="module")
def short_config(tmp_path_factory):
    p = tmp_path_factory.mktemp("cfg") / "short.toml"
    p.write_text(SHORT)
    return p


def run(argv, capsys):
    try:
        rc = main([str(a) for a in argv])
    except SystemExit as e:  # argparse's own errors (one line, see _OneLineParser)
        rc = e.code
    c = capsys.readouterr()
    return rc, c.out, c.err


# ------------------------------------------------------------------ never overwrite


def test_no_command_overwrites_a_foreign_directory(short_config, tmp_path, capsys):
    out = tmp_path / "out"
    rc, _, err = run(["simulate", "--config", short_config, "--out", out], capsys)
    assert rc == 0, err
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    marker = strict((out / JOB_MARKER).read_text())
    assert marker["command"] == "simulate" and marker["config"] == str(short_config.resolve())
    # Another command, another config, a sweep: refused with one line naming what is there.
    other = tmp_path / "other.toml"
    other.write_text(SHORT)
    for argv in (
        ["reproduce", "--T", "0.3", "--out", out],
        ["simulate", "--config", other, "--out", out],
        ["compare", "--config", other, "--out", out],
        ["tune", "--steps", "1", "--out", out],
        ["sweep", "--n-samples", "2", "--out", out],
    ):
        rc, _, err = run(argv, capsys)
        assert rc == 2 and len(err.strip().splitlines()) == 1, (argv, err)
        assert "is not empty" in err and "jaxfin simulate" in err, err
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    # The same job again replaces its own files; --force lets another job in.
    rc, _, err = run(["simulate", "--config", short_config, "--out", out], capsys)
    assert rc == 0, err
    rc, _, err = run(["simulate", "--config", other, "--out", out, "--force"], capsys)
    assert rc == 0 and strict((out / JOB_MARKER).read_text())["config"] == str(other.resolve())
    # A directory with the user's own files is never written without --force.
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("mine")
    rc, _, err = run(["simulate", "--config", short_config, "--out", mine], capsys)
    assert rc == 2 and "files that jaxfin did not make" in err
    assert [p.name for p in mine.iterdir()] == ["notes.txt"]


def test_each_command_has_its_own_default_directory():
    from jaxfin._cli import build_parser

    parser = build_parser()
    defaults = {}
    for cmd in ("reproduce", "simulate", "compare", "sweep", "tune", "sensitivity", "worst-case"):
        defaults[cmd] = parser.parse_args([cmd]).out  # (every command runs without --config)
    assert defaults == {c: f"jaxfin-out/{c}" for c in defaults}


# ------------------------------------------------------------------ strict JSON, modes


def test_json_is_strict_and_files_are_0644(short_config, tmp_path, capsys):
    out = tmp_path / "o"
    rc, stdout, err = run(["simulate", "--config", short_config, "--out", out], capsys)
    assert rc == 0, err
    data = strict((out / "metrics.json").read_text())
    # 0.3 s: θ is far from the band and below 90 % of the command: never reached → null.
    m = data["metrics"]
    assert m["settling_time"] is None and m["settled"] is False and m["rise_time"] is None
    assert "settling not reached" in stdout
    assert "u_max" not in data["scenario"]["controller"] or data["scenario"]["controller"]["u_max"] is None
    for p in out.iterdir():
        assert stat.S_IMODE(p.stat().st_mode) == 0o644, p.name
    assert to_jsonable({"a": [1.0, math.inf, -math.inf, math.nan], "b": np.float64("nan")}) == {
        "a": [1.0, None, None, None],
        "b": None,
    }


def test_failed_solve_reports_the_failure_first(tmp_path, capsys):
    cfg = tmp_path / "f.toml"
    cfg.write_text("[simulation]\nT = 0.3\nn_save = 31\nmax_steps = 3\n")
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # no plotting RuntimeWarning leaks out
        rc, stdout, err = run(["simulate", "--config", cfg, "--out", tmp_path / "o"], capsys)
    assert rc == 1
    first = stdout.strip().splitlines()[0]
    assert "solver failed" in first and "θ(T)" not in stdout and "RuntimeWarning" not in err
    data = strict((tmp_path / "o" / "metrics.json").read_text())
    assert data["solver_ok"] is False


# ------------------------------------------------------------------ metrics: NaN when never reached


def test_settling_and_rise_time_against_a_first_order_step():
    """θ = θc(1 − e^{−t/τ}): the 2 % band is entered at τ ln 50, 10 %/90 % at τ ln(10/9),
    τ ln 10 (analytic); on a shorter horizon neither is reached → NaN."""
    tau, cmd = 0.7, 0.2
    t = np.linspace(0.0, 6.0, 60001)
    th = cmd * (1 - np.exp(-t / tau))
    ts = float(settling_time(t, th, cmd))
    assert abs(ts - tau * math.log(50.0)) < 1e-6
    rise = float(_first_crossing(t, th / cmd, 0.9) - _first_crossing(t, th / cmd, 0.1))
    assert abs(rise - tau * math.log(9.0)) < 1e-6
    short = t <= 1.5  # τ ln 10 = 1.61 s: 90 % not reached, the band not entered
    assert math.isnan(float(settling_time(t[short], th[short], cmd)))
    assert math.isnan(float(_first_crossing(t[short], th[short] / cmd, 0.9)))
    assert float(settling_time(t, np.full_like(t, cmd), cmd)) == 0.0  # never outside the band


# ------------------------------------------------------------------ sweep statistics


def _fake_sweep(status, spr_ok, settling):
    n = len(status)
    nan = np.full(n, np.nan)
    metrics = {k: np.where(np.asarray(status) <= SPR_VIOLATED, 1.0, np.nan) for k in ("peak_voltage",)}
    metrics["settling_time"] = np.asarray(settling, dtype=float)
    return SweepResult(
        index=np.arange(n),
        params={"zeta": np.linspace(0.003, 0.008, n)},
        metrics=metrics,
        mu_star=nan,
        spr_margin=nan,
        spr_ok=np.asarray(spr_ok),
        status=np.asarray(status, dtype=np.int8),
        num_steps=np.zeros(n, dtype=np.int64),
        t=np.linspace(0, 1, 3),
        theta=np.zeros((n, 3)),
        u=np.zeros((n, 3)),
        nominal={"params": {"zeta": 0.005}, "metrics": {"settling_time": np.nan}, "mu_star": 0.5,
                 "spr_margin": 0.0, "spr_ok": True, "status": 0, "theta": np.zeros(3), "u": np.zeros(3)},
        config_hash="x",
        seed=0,
    )


def test_sweep_headline_never_counts_invalid_samples_as_spr_violated():
    # The case: 4 ok, 2 spr_violated, 2 invalid → 2 of the 6 valid samples.
    status = [OK] * 4 + [SPR_VIOLATED] * 2 + [INVALID] * 2
    spr_ok = [True] * 4 + [False] * 4
    settling = [1.0, 2.0, np.nan, 4.0, 5.0, np.nan, np.nan, np.nan]
    s = _summary(_fake_sweep(status, spr_ok, settling))
    assert s["n_valid_samples"] == 6 and s["spr_violated_fraction"] == pytest.approx(2 / 6)
    st = s["metrics"]["settling_time"]  # over the 4 ok samples: one never settles
    assert st["n"] == 3 and st["n_not_reached"] == 1 and st["mean"] == pytest.approx(7 / 3)
    st = s["metrics_incl_spr_violated"]["settling_time"]
    assert st["n"] == 4 and st["n_not_reached"] == 2
    json.dumps(s, allow_nan=False)
    assert STATUS[INVALID] == "invalid_sample"


def test_resume_takes_the_batch_size_from_the_manifest(tmp_path):
    cfg = tmp_path / "s.toml"
    cfg.write_text(SHORT + '[uncertain]\nzeta = { dist = "uniform", low = 0.004, high = 0.006 }\n')
    out = tmp_path / "sw"
    out.mkdir()
    manifest = {"config_hash": "0" * 64, "seed": 0, "n_samples": 3, "chunk_size": 2, "batch_size": 3, "n_traj": 4}
    (out / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(ValueError, match=r"batch_size = 2 differs from the 3 this sweep was started with; leave --batch-size out"):
        jaxfin.sweep(cfg, out=out, resume=True, batch_size=2)
    # Without --batch-size everything comes from the manifest: the (fake) hash differs and
    # the message names the configuration, not a flag.
    with pytest.raises(ValueError, match="different configuration"):
        jaxfin.sweep(cfg, out=out, resume=True)


# ------------------------------------------------------------------ inputs


def test_tune_steps_must_be_at_least_one(capsys):
    rc, _, err = run(["tune", "--steps", "0"], capsys)
    assert rc == 2 and "--steps" in err and ">= 1" in err and len(err.strip().splitlines()) == 1
    with pytest.raises(ValueError, match=r"tune\.steps = 0"):
        jaxfin.TuneConfig(steps=0)


class _Reached(Exception):
    pass


@pytest.mark.parametrize("command, target", [("worst-case", "jaxfin._worst_case.worst_case"),
                                             ("sensitivity", "jaxfin._sensitivity.sensitivity"),
                                             ("tune", "jaxfin._tune.Tuner")])
def test_T_sets_the_horizon_of_the_study(command, target, monkeypatch, tmp_path, capsys):
    """Issue 28 item 12: `--T` for tune, sensitivity and worst-case, as the other commands
    have: the study gets the scenario with that horizon (the study itself is stubbed: this
    checks the wiring); a bad --T is a one-line error before any tracing."""
    seen = []

    def reached(scenario, *a, **k):
        seen.append(float(scenario.options.T))
        raise _Reached

    monkeypatch.setattr(target, reached)
    with pytest.raises(_Reached):
        main([command, "--T", "0.25", "--out", str(tmp_path / command)])
    assert seen == [0.25]
    rc, _, err = run([command, "--T", "-1", "--out", str(tmp_path / "bad")], capsys)
    assert rc == 2 and "--T = -1 is invalid" in err and len(err.strip().splitlines()) == 1


@pytest.mark.parametrize(
    "table, words",
    [
        ({"aero": {"alpha_deg": 45.0}}, ["aero.alpha_deg = 45", "±10"]),
        ({"aero": {"alpha_schedule_deg": [[0.0, -10.0], [1.0, 20.0]]}}, ["aero.alpha_schedule_deg value = 20", "±10"]),
        # Every length gets the same "entered in mm?" hint (`Param.mm_hint`), the paper's value in m and mm.
        ({"beam": {"h_p": 0.127}}, ["beam.h_p = 0.127 m", "0.127 mm", "entered in mm?"]),
        ({"beam": {"h_p": 0.002}}, ["beam.h_p = 0.002 m (2 mm)", "0.002 mm is 2e-06 m", "entered in mm?"]),
        ({"beam": {"L": 140.0}}, ["beam.L = 140 m", "0.14 m = 140 mm", "entered in mm? 140 mm is 0.14 m"]),
        ({"beam": {"b": 25.0}}, ["beam.b = 25 m", "0.025 m = 25 mm", "entered in mm?"]),
        ({"beam": {"h_b": 0.5}}, ["beam.h_b = 0.5 m", "0.0005 m = 0.5 mm", "entered in mm?"]),
        # Issue 28 item 5: moduli in GPa and densities in g/cm³ typed as Pa and kg/m³ (`Param.unit_hint`).
        ({"beam": {"E_b": 70.0}}, ["beam.E_b = 70 Pa", "substrate Young's modulus", "entered in GPa? 70 GPa is 7e+10 Pa"]),
        ({"beam": {"E_p": 63.0}}, ["beam.E_p = 63 Pa", "entered in GPa? 63 GPa is 6.3e+10 Pa"]),
        ({"beam": {"rho_b": 8.3}}, ["beam.rho_b = 8.3 kg/m³", "entered in g/cm³? 8.3 g/cm³ is 8300 kg/m³"]),
        ({"beam": {"rho_p": 7.5}}, ["beam.rho_p = 7.5 kg/m³", "entered in g/cm³? 7.5 g/cm³ is 7500 kg/m³"]),
        # A thick layer in metres on a short beam: the slender-beam warning, no unit hint.
        ({"beam": {"h_b": 0.004, "L": 0.03}}, ["beam.h_b = 0.004 m", "L = 0.03 m", "slender"]),
        ({"command": {"theta_cmd_deg": 50.0}}, ["θ_cmd = 50", "small-angle"]),
    ],
)
def test_plausibility_warnings(table, words):
    with pytest.warns(jaxfin.JaxfinWarning) as rec:
        scenario_from_dict(table)
    msgs = [str(w.message) for w in rec if issubclass(w.category, jaxfin.JaxfinWarning)]
    assert len(msgs) == 1 and "\n" not in msgs[0]
    assert all(w in msgs[0] for w in words), msgs[0]


def test_wording_of_three_errors(tmp_path, capsys):
    """Issue 28 item 20: a string where a number goes names the file like every other
    message; statistic = "median" points to quantile = 0.5 (not to 'mean')."""
    from jaxfin._validate import did_you_mean

    cfg = tmp_path / "mu.toml"
    cfg.write_text('[controller]\nmu = "0.5"\n')
    rc, _, err = run(["simulate", "--config", str(cfg)], capsys)
    assert rc == 2 and f"controller.mu = '0.5' has type str: must be a number (in {cfg})" in err
    assert "quantile = 0.5" in did_you_mean("median", ("mean", "quantile"))
    assert did_you_mean("mena", ("mean", "quantile")) == " (did you mean 'mean'?)"


def test_paper_values_raise_no_plausibility_warning():
    with warnings.catch_warnings():
        warnings.simplefilter("error", jaxfin.JaxfinWarning)
        scenario_from_dict({"aero": {"alpha_deg": 10.0}})


def test_solver_key_and_toml_round_trip(tmp_path):
    sc, _ = scenario_from_dict({"simulation": {"solver": "kvaerno5", "max_steps": 5000}})
    assert isinstance(sc.options.solver, jaxfin.DiffraxSolver) and sc.options.max_steps == 5000
    assert isinstance(scenario_from_dict({})[0].options.solver, jaxfin.RosenbrockSolver)
    with pytest.raises(ValueError, match=r"simulation\.solver = 'radau' is invalid: must be one of 'rosenbrock', 'kvaerno5'"):
        scenario_from_dict({"simulation": {"solver": "radau"}})
    table = {
        "beam": {"n_elements": 3, "zeta": 0.004},
        "aero": {"alpha_deg": 5.0, "alpha_schedule_deg": [[0.0, 5.0], [1.0, -5.0]]},
        "controller": {"modification": "sigma", "sigma": 1e-8, "u_max": 900.0, "anti_windup": "augmented", "amp_tau": 1e-5},
        "command": {"schedule_deg": [[0.0, 8.0], [2.0, 8.0], [2.0, 3.0]]},
        "measurement": {"noise_theta": 1e-4, "noise_seed": 3, "delay": 1e-4},
        "simulation": {"T": 2.5, "n_save": 11, "solver": "kvaerno5", "rtol": 1e-6},
    }
    sc, _ = scenario_from_dict(table)
    p = tmp_path / "back.toml"
    p.write_text(scenario_to_toml(sc))
    back = read_scenario(p)
    arrays = lambda x: eqx.filter(x, eqx.is_array)
    assert jax.tree.structure(back) == jax.tree.structure(sc)  # same options, solver, statics
    assert tree_allclose(arrays(back), arrays(sc), rtol=1e-14, atol=0)  # degrees ↔ radians: rounding only
    assert back.options == sc.options


def test_load_scenario_reads_any_file_kind(tmp_path, capsys):
    """Reading the scenario part is `jaxfin.load_scenario`'s purpose: it says nothing about
    the other tables (no print, no warning); the commands name them with a filterable
    `jaxfin.IgnoredTablesWarning`."""
    from jaxfin._cli._common import read_scenario_part

    notes = []
    f = tmp_path / "t.toml"
    f.write_text('[controller]\nmu = 0.4\n[tune]\nsteps = 3\n[uncertain]\nzeta = { dist = "uniform", low = 0.003, high = 0.008 }\n')
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        sc = jaxfin.load_scenario(f)
    assert float(sc.controller.mu) == 0.4 and capsys.readouterr() == ("", "")
    jaxfin.load_scenario(f, note=notes.append)
    assert len(notes) == 1 and "[tune]" in notes[0] and "[uncertain]" in notes[0]
    with pytest.warns(jaxfin.IgnoredTablesWarning, match=r"ignoring \[uncertain\], \[tune\]"):
        assert float(read_scenario_part(f).controller.mu) == 0.4
    assert issubclass(jaxfin.IgnoredTablesWarning, jaxfin.JaxfinWarning) and capsys.readouterr() == ("", "")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        warnings.simplefilter("ignore", jaxfin.IgnoredTablesWarning)  # a user silences only this one
        read_scenario_part(f)
    with pytest.raises(ValueError, match=r"unknown table \[tunes\]"):
        f.write_text("[tunes]\n")
        jaxfin.load_scenario(f)


def test_load_refuses_what_is_not_an_output(tmp_path):
    with pytest.raises(FileNotFoundError):
        jaxfin.load(tmp_path / "nope")
    with pytest.raises(ValueError, match="not a jaxfin output directory"):
        jaxfin.load(tmp_path)


def test_to_pandas_is_optional(short_config, tmp_path, capsys, monkeypatch):
    """pandas is imported only by `.to_pandas()`: its columns are the trajectory's; without
    pandas the rest works and `.to_pandas()` says how to get it."""
    out = tmp_path / "o"
    assert run(["simulate", "--config", short_config, "--out", out], capsys)[0] == 0
    r = jaxfin.load(out)
    df = r.to_pandas()  # pandas is a test extra
    assert list(df["theta"]) == list(r.trajectory["theta"]) and "nu_3" in df
    # t first, then the trajectory's own order (the archive's names are sorted: eta_1 would lead).
    n = r.trajectory["eta"].shape[1]
    assert list(df.columns) == ["t", "theta", "theta_dot", "u", "nu_1", "nu_2", "nu_3", *[f"eta_{i + 1}" for i in range(n)],
                                *[f"eta_dot_{i + 1}" for i in range(n)], "x_m", "y_m", "y_tilde", "theta_ref"]
    monkeypatch.setitem(sys.modules, "pandas", None)  # as if not installed: `import pandas` raises
    r = jaxfin.load(out)
    with pytest.raises(ImportError, match=r"pip install pandas .*jaxfin\[pandas\]"):
        r.to_pandas()


def test_simulate_accepts_a_sweep_file(tmp_path, capsys):
    f = tmp_path / "sweep.toml"
    f.write_text(SHORT + '[uncertain]\nzeta = { dist = "uniform", low = 0.003, high = 0.008 }\n')
    rc, stdout, err = run(["simulate", "--config", f, "--out", tmp_path / "o"], capsys)
    assert rc == 0, err
    assert "ignoring [uncertain]" in err and "θ(T)" in stdout


def test_paper_reading_target_is_the_first_order_response():
    """θ̇ + μθ = y_m, solved exactly for a ramp y_m = t: θ = t/μ − 1/μ² + e^{−μt}/μ² (θ(0) = 0)."""
    from jaxfin._plot.case import paper_reading_target

    mu, t = 0.5, np.linspace(0.0, 5.0, 51)
    got = paper_reading_target(t, t.copy(), mu, 0.0)
    assert np.max(np.abs(got - (t / mu - 1 / mu**2 + np.exp(-mu * t) / mu**2))) < 1e-12
