"""The commands' messages and their consistency (issue 20, item 8): help texts, flag errors,
one set of solver names, the defaults without --config, the worst-case and tuning reports,
metric units, the units of the example files' comments. Compile-free: no ODE is solved here.
"""

import math
import re
import tomllib
from pathlib import Path

import numpy as np
import pytest

import jaxfin
from jaxfin._cli import build_parser, main
from jaxfin._cli._common import load_cli_study, with_solver
from jaxfin._cli.tune import timing_line
from jaxfin._cli.worst_case import search_report
from jaxfin._params import BY_TOML, UNCERTAIN
from jaxfin._metrics import METRIC_UNITS
from jaxfin._study.inputs import METRIC_NAMES
from jaxfin._sweep import DEFAULT_UNCERTAIN
from jaxfin._tune.result import TuneTiming
from jaxfin._worst_case import WorstCaseResult

ROOT = Path(__file__).resolve().parents[1]


def run(argv, capsys):
    try:
        rc = main([str(a) for a in argv])
    except SystemExit as e:  # argparse's own exits (errors, --help, --version)
        rc = e.code
    c = capsys.readouterr()
    return rc, c.out, c.err


def test_version(capsys):
    rc, out, _ = run(["--version"], capsys)
    assert rc == 0 and out.strip() == f"jaxfin {jaxfin.__version__}"


@pytest.mark.parametrize("argv, command", [
    (["simulate", "--n-samples", "3"], "simulate"),   # an unknown flag: found by the top-level parser
    (["worst-case", "--bogus"], "worst-case"),
    (["sweep", "--n-samples", "0"], "sweep"),         # a bad value: the subcommand's own parser
])
def test_flag_errors_name_the_subcommands_help(argv, command, capsys):
    rc, _, err = run(argv, capsys)
    assert rc == 2 and len(err.strip().splitlines()) == 1
    assert err.startswith(f"jaxfin {command}: error: ") and err.rstrip().endswith(f"(see jaxfin {command} --help)")


@pytest.mark.parametrize("typo, meant", [("simulat", "simulate"), ("worstcase", "worst-case"), ("calibarte", "calibrate")])
def test_a_mistyped_command_gets_a_did_you_mean(typo, meant, capsys):
    rc, out, err = run([typo], capsys)
    assert rc == 2 and out == "" and len(err.strip().splitlines()) == 1
    assert err.startswith(f"jaxfin: error: unknown command '{typo}': did you mean '{meant}'? (choose from reproduce, ")
    # Nothing close: no guess, the valid commands only.
    rc, _, err = run(["xyzzy"], capsys)
    assert rc == 2 and "did you mean" not in err and "unknown command 'xyzzy' (choose from" in err
    # A mistyped choice of a flag gets the same help, with the flag named.
    rc, _, err = run(["sweep", "--table", "cvs"], capsys)
    assert rc == 2 and "argument --table: invalid choice: 'cvs': did you mean 'csv'?" in err


def test_help_defaults_and_percent_signs(capsys):
    """`sweep --batch-size` states the engine's defaults (not a literal copy); no help text
    shows a doubled `%%` (argparse formats help strings but prints descriptions as written)."""
    from jaxfin._sweep import BATCH_SIZE_BY_PLATFORM

    rc, out, _ = run(["sweep", "--help"], capsys)
    text = " ".join(out.split())
    assert rc == 0 and f"(default {BATCH_SIZE_BY_PLATFORM['cpu']} on CPU, {BATCH_SIZE_BY_PLATFORM['gpu']} on GPU/TPU;" in text
    assert BATCH_SIZE_BY_PLATFORM["cpu"] == 256  # the engine's CPU default the docs quote
    for command in ("reproduce", "simulate", "modal", "tune", "codesign", "calibrate", "sweep", "compare",
                    "sensitivity", "worst-case"):
        rc, out, _ = run([command, "--help"], capsys)
        assert rc == 0 and "%%" not in out, command
    rc, out, _ = run(["calibrate", "--help"], capsys)
    assert "95 % intervals" in " ".join(out.split())


def test_sensitivity_help_shows_percent_and_whole_metric_names(capsys, monkeypatch):
    monkeypatch.setenv("COLUMNS", "70")  # argparse wraps at the terminal width
    rc, out, _ = run(["sensitivity", "--help"], capsys)
    assert rc == 0 and "%%" not in out and "95 % CIs" in out
    words = set(re.findall(r"[\w]+", out))
    for m in ("mu_star", "spr_margin", "settling_time", "peak_voltage", "ise_theta"):
        assert m in words, f"{m} is split across lines in:\n{out}"


@pytest.mark.parametrize("command", ["sweep", "sensitivity", "worst-case", "compare", "simulate", "tune"])
def test_every_command_runs_without_config(command):
    """The README: without --config every command runs the paper's case (the studies: the
    default ensemble; compare: the default [compare] values)."""
    args = build_parser().parse_args([command])
    assert args.config is None


def test_the_default_study_is_the_sweeps_default_ensemble():
    sc, spec = load_cli_study(None)
    assert set(spec.names) == set(DEFAULT_UNCERTAIN)
    assert float(sc.controller.mu) == 0.5 and float(sc.options.T) == 10.0


def test_solver_names_are_the_scenario_files(capsys):
    """`--solver` takes the `[simulation] solver` names; the old spellings are refused with
    the new one named."""
    parse = build_parser().parse_args
    assert parse(["sweep", "--solver", "kvaerno5"]).solver == "kvaerno5"
    assert parse(["sweep", "--solver", "rosenbrock"]).solver == "rosenbrock"
    assert parse(["sweep"]).solver is None  # the scenario's own
    for old, hint in (("diffrax", "now spelled 'kvaerno5'"), ("default", "leave --solver out")):
        rc, _, err = run(["sweep", "--n-samples", "2", "--solver", old], capsys)
        assert rc == 2 and hint in err and "(see jaxfin sweep --help)" in err
    sc = with_solver(jaxfin.Scenario.paper(), "kvaerno5")
    assert isinstance(sc.options.solver, jaxfin.DiffraxSolver) and type(sc.options.solver.solver).__name__ == "Kvaerno5"
    assert isinstance(with_solver(sc, "rosenbrock").options.solver, jaxfin.RosenbrockSolver)
    # The same names as the file's key (one declaration: the registry's choices).
    assert BY_TOML["simulation.solver"].choices == ("rosenbrock", "kvaerno5")


def test_sweep_takes_T_like_simulate(capsys):
    parse = build_parser().parse_args
    for command in ("sweep", "simulate", "reproduce", "compare"):
        assert parse([command, "--T", "0.5"]).T == 0.5
    rc, _, err = run(["sweep", "--n-samples", "2", "--T", "-1", "--out", "/nonexistent/never-made"], capsys)
    assert rc == 2 and "--T = -1 is invalid" in err


def test_metric_units_cover_every_metric():
    assert set(METRIC_UNITS) == set(METRIC_NAMES)
    assert METRIC_UNITS["peak_voltage"] == "V" and METRIC_UNITS["spr_margin"] == "1/s"
    assert METRIC_UNITS["settling_time"] == "s" and METRIC_UNITS["ise_theta"] == "rad²·s"


def _worst(direction, metric, value_search, start_value, mc_best):
    z = np.zeros(3)
    return WorstCaseResult(
        metric=metric, direction=direction, value=value_search, value_search=value_search,
        params={"zeta": 0.003, "p_a": 0.31}, status="spr_violated", spr_margin=-0.2, start_value=start_value,
        mc_best=mc_best, mc_params={"zeta": 0.004, "p_a": 0.30}, n_evals=248, n_failed=0,
        box={"zeta": (0.003, 0.008), "p_a": (0.27, 0.36)}, t=z, theta=z, u=z, nominal_theta=z, nominal_u=z,
    )


def test_worst_case_report_says_which_value_is_worse():
    """The issue's numbers: a min search at −0.215744 from starts whose best was −0.17568 (the
    search is the worse, i.e. the better result); the old text read the other way round."""
    lines = search_report(_worst("min", "spr_margin", -0.215744, -0.17568, -0.19), 8, METRIC_UNITS["spr_margin"])
    text = "\n".join(lines)
    assert lines[0].startswith("min spr_margin = -0.215744 1/s")
    assert "search: -0.215744 1/s, smaller (worse) than the best of its 8 starting points, -0.17568 1/s" in text
    assert "0.0401 1/s further" in text  # −0.17568 − (−0.215744) = 0.040064
    assert "zeta = 0.003, p_a = 0.31 N·m/rad" in text
    assert "smallest value -0.19 1/s (the search's is worse: it beats the Monte Carlo)" in text
    # A max search with units, and a Monte Carlo that beat it.
    text = "\n".join(search_report(_worst("max", "peak_voltage", 1223.72, 1223.72, 1300.0), 4, "V"))
    assert "max peak_voltage = 1223.72 V" in text
    assert "the best of its 4 starting points (the ascent found nothing larger)" in text
    assert "largest value 1300 V  WARNING: larger than the search's" in text


def test_tune_report_with_one_step_has_no_nan():
    one = TuneTiming(forward_ensemble_s=0.5, step_s=math.nan, first_step_incl_compile_s=42.0,
                     gradient_forward_ratio=math.nan, n_samples=4, step_traces=1)
    line = timing_line(one)
    assert "nan" not in line.lower() and "time per step n/a (one step" in line and "42 s" in line
    two = TuneTiming(forward_ensemble_s=0.5, step_s=1.5, first_step_incl_compile_s=42.0,
                     gradient_forward_ratio=3.0, n_samples=4, step_traces=1)
    assert timing_line(two).startswith("time per step 1.5 s vs forward ensemble 0.5 s, both per training batch after "
                                       "compilation (gradient/forward 3)")


def test_tune_report_says_before_is_the_tuners_start():
    """Issue 28 item 19: the file's μ = 0.5 is above μ_max, so the tuner starts at 0.9·μ_max =
    0.354: the report's "before" is that start, and it says so (and is silent otherwise)."""
    import types

    from jaxfin._cli.tune import report

    one = TuneTiming(forward_ensemble_s=0.5, step_s=1.5, first_step_incl_compile_s=42.0,
                     gradient_forward_ratio=3.0, n_samples=4, step_traces=1)
    summary = {"loss": 1.0, "ise_theta": {"mean": 0.1}, "peak_voltage": {"mean": 900.0}, "n": 4,
               "spr": {"n_spr_ok": 4, "min_margin": 0.01}}
    gains = lambda mu: {"mu": mu, "Gamma_diag": [5e6, 5e6, 5e6]}
    r = types.SimpleNamespace(validation={"before": summary, "after": summary}, initial=gains(0.354),
                              tuned=gains(0.3), scenario_gains=gains(0.5), objective="command", reference="paper",
                              mu_max=0.3933, timing=one, spr_over="the box (exact)",
                              spr_box={"mu_star": 0.3933})
    text = report(r)
    assert "(before: the tuner's start, not the file's mu = 0.5 1/s" in text and "not below mu_max" in text
    r.scenario_gains = gains(0.354)
    assert "tuner's start" not in report(r)


def _example_comments():
    """(file, key, the first word of the key's comment) for every `key = value  # ...` line
    of the example files."""
    for path in sorted((ROOT / "examples").glob("*.toml")):
        table = None
        for line in path.read_text().splitlines():
            if m := re.match(r"^\[(\w+)\]", line):
                table = m.group(1)
            elif table and (m := re.match(r"^(\w+)\s*=.*?#\s*([^\s,(]+)", line)):
                yield path.name, f"{table}.{m.group(1)}", m.group(2)


UNITS = {"rad", "rad/s", "s", "V", "m", "deg", "Pa", "1/s", "kg/m³", "N·m", "N·m/rad"}


def test_example_comments_give_the_registrys_unit():
    """A comment that starts with a unit gives the parameter's unit in the registry
    (`docs/parameters.md`): the dead-zone acts on |ỹ| [rad/s], not rad."""
    checked = 0
    for name, key, word in _example_comments():
        if word in UNITS and key in BY_TOML:
            assert word == BY_TOML[key].unit, f"{name}: {key} is commented in {word}, the registry says {BY_TOML[key].unit}"
            checked += 1
    assert checked >= 8
    assert BY_TOML["controller.deadzone"].unit == "rad/s"
    assert "(deadzone, in rad)" not in (ROOT / "examples" / "noise_delay.toml").read_text()
    tomllib.loads((ROOT / "examples" / "noise_delay.toml").read_text())  # still a valid file



def test_T_redraws_the_noise_for_the_new_horizon():
    """`--T` longer than the file's T: the noise goes on (not held at its last value past the
    old horizon); the same seed gives the same noise on the common part."""
    from jaxfin._cli._common import with_horizon
    from jaxfin._io import scenario_from_dict

    sc, _ = scenario_from_dict({"measurement": {"noise_theta": 1e-4, "noise_dt": 0.1, "noise_seed": 3},
                                "simulation": {"T": 1.0}})
    long = with_horizon(sc, 3.0)
    m0, m1 = sc.controller.measurement, long.controller.measurement
    assert (m0.horizon, m1.horizon, float(long.options.T)) == (1.0, 3.0, 3.0)
    assert m1.unit_noise.shape == (31, 2) and m0.unit_noise.shape == (11, 2)
    np.testing.assert_array_equal(m1.unit_noise[:11], m0.unit_noise)
    assert float(m1.noise_theta) == 1e-4 and m1.seed == 3 and m1.delay_states == m0.delay_states


def test_T_keeps_the_delay_pade_order():
    """`--T` rebuilds the measurement model for the new horizon: the delay's Padé order (chosen
    from the file's plant, or given) and its states stay as they were."""
    from jaxfin._cli._common import with_horizon
    from jaxfin._io import scenario_from_dict

    sc, _ = scenario_from_dict({"measurement": {"delay": 2e-5, "pade_order": 3}, "simulation": {"T": 1.0}})
    short = with_horizon(sc, 0.5)
    m0, m1 = sc.controller.measurement, short.controller.measurement
    assert (m0.pade_order, m1.pade_order, m1.horizon) == (3, 3, 0.5)
    assert m1.delay_states and float(m1.delay) == 2e-5


def test_readme_and_examples_write_under_jaxfin_out():
    """Every output folder the README, a docs page or an example suggests is under jaxfin-out/
    (ignored by git), so following them leaves no untracked files (a cluster's /shared/... aside)."""
    docs = [ROOT / "README.md"] + sorted((ROOT / "docs").glob("*.md"))
    texts = [p.read_text() for p in docs] + [p.read_text() for p in (ROOT / "examples").glob("*.toml")]
    outs = [m for t in texts for m in re.findall(r"--out[ =](\S+)", t) + re.findall(r"\bout=\"([^\"]+)\"", t)]
    outs = [o.strip("`]") for o in outs if o.strip("`]") not in ("DIR", "dir")]  # ([--out DIR]: a synopsis)
    assert len(outs) >= 20
    assert all(o.startswith(("jaxfin-out/", "/shared/jaxfin-out/")) for o in outs), sorted(set(outs))
    assert "jaxfin-out/" in (ROOT / ".gitignore").read_text().split()


def test_modal_refuses_a_horizon_it_would_not_use(capsys):
    """`modal --T` is the horizon of `--loop`'s run; without a run to use it, it is refused
    (was: silently ignored)."""
    for argv in (["modal", "--T", "1"], ["modal", "--bode", "--T", "1"], ["modal", "--loop", "--nu", "1,2,3", "--T", "1"]):
        rc, _, err = run(argv, capsys)
        assert rc == 2 and "--T 1 is the horizon of --loop's run" in err, (argv, err)


def test_compile_notice_says_once_when_a_block_is_slow():
    """A block still running after `after_s` (a run that compiles) says so once on the
    stream; a quick block (a cached program) and a repeat say nothing."""
    import io
    import time

    from jaxfin._progress import compile_notice

    buf = io.StringIO()
    with compile_notice("a test program", after_s=0.05, stream=buf):
        time.sleep(0.3)
    assert buf.getvalue().startswith("jaxfin: compiling a test program ")  # then how long it took
    with compile_notice("a test program", after_s=0.05, stream=buf):
        time.sleep(0.3)
    assert buf.getvalue().count("compiling") == 1
    quick = io.StringIO()
    with compile_notice("another program", after_s=0.5, stream=quick):
        pass
    time.sleep(0.6)
    assert quick.getvalue() == ""


def test_scenario_replace_changes_static_options_with_validation():
    """`Scenario.replace` changes the static options (`eqx.tree_at` cannot: they are not
    leaves) and gives what building the scenario with them gives; a bad value is refused
    naming the option, an unknown name lists the valid ones."""
    import dataclasses

    import equinox as eqx

    from jaxfin._measurement import Measurement
    from jaxfin._scenario import Scenario, SimulationOptions
    from jaxfin._solver import DiffraxSolver

    sc = Scenario.paper()
    with pytest.raises(TypeError, match="not a leaf"):  # the reason for the method
        eqx.tree_at(lambda s: s.options.T, sc, 2.0)
    short = sc.replace(T=2, n_save=401, rtol=1e-7)
    assert short.options == SimulationOptions(T=2.0, n_save=401, rtol=1e-7)
    assert isinstance(short.options.T, float) and isinstance(short.options.n_save, int)
    assert sc.options.T == 10.0  # the original is unchanged
    assert isinstance(sc.replace(solver=DiffraxSolver()).options.solver, DiffraxSolver)
    for kw, msg in [({"T": -1.0}, "options.T = -1 is invalid"), ({"n_save": 1}, "options.n_save = 1 is invalid"),
                    ({"n_save": 2.5}, "options.n_save = 2.5 is invalid"), ({"T": "2"}, "options.T = '2' is invalid"),
                    ({"solver": "kvaerno5"}, "options.solver = 'kvaerno5' is invalid"),
                    ({"horizon": 2.0}, "the static options are T, n_save, rtol, atol, max_steps, solver")]:
        with pytest.raises((ValueError, TypeError), match=re.escape(msg)):
            sc.replace(**kw)
    # A measurement's noise is drawn for the horizon: replace(T=) gives the model built at that horizon.
    m = Measurement(noise_theta=1e-4, noise_theta_dot=2e-3, delay=2e-5, seed=7, horizon=10.0)
    noisy = dataclasses.replace(sc, controller=dataclasses.replace(sc.controller, measurement=m))
    got = noisy.replace(T=1.5).controller.measurement
    want = Measurement(noise_theta=1e-4, noise_theta_dot=2e-3, delay=2e-5, seed=7, horizon=1.5)
    assert got.horizon == 1.5 and got.delay_states == want.delay_states
    np.testing.assert_array_equal(np.asarray(got.unit_noise), np.asarray(want.unit_noise))


class _FakeClock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


def test_progress_rate_and_eta_with_a_fake_clock():
    """One rate: the units after the first update (which holds the compilation) over the wall
    time since it, the time between updates (host work) included; the ETA is what is left
    over that rate. Hand arithmetic on a fake clock."""
    import io

    from jaxfin._progress import Progress

    clock, log = _FakeClock(), io.StringIO()
    bar = Progress(100, label="sweep", unit="samples", stream=log, enabled="log", clock=clock, log_fraction=1.0)
    clock.t = 10.0
    bar.update(10)  # compilation and the first 10
    assert math.isnan(bar.rate) and bar.eta == math.inf and not bar.measured
    clock.t = 12.0
    bar.update(10)
    assert bar.rate == pytest.approx(10 / 2) and bar.eta == pytest.approx(80 / 5)
    assert log.getvalue() == ("sweep: 5 samples/s after the first 10 samples (compilation left out); estimated 0:00:16 "
                              "for the remaining 80 samples\n")
    clock.t = 14.0  # host work, no update: it costs rate
    assert bar.rate == pytest.approx(10 / 4) and bar.eta == pytest.approx(80 / 2.5)
    clock.t = 16.0
    bar.update(20)
    assert bar.rate == pytest.approx(30 / 6) and bar.eta == pytest.approx(60 / 5)
    bar.skip(10)  # found done (a resumed chunk): not in the rate, not in what is left
    assert bar.rate == pytest.approx(30 / 6) and bar.eta == pytest.approx(50 / 5)
    assert bar.line() == "sweep: 50/100 samples (50 %), 5 samples/s, ETA 0:00:10, elapsed 0:00:16"
    clock.t = 26.0
    bar.update(50)
    assert bar.eta == 0.0 and bar.rate == pytest.approx(80 / 16)
    bar.close()
    assert log.getvalue().splitlines()[-1] == "sweep: 100/100 samples (100 %), 5 samples/s, ETA 0:00:00, elapsed 0:00:26"
    # The bar shows the same rate (tqdm's own, compilation included, is not shown).
    clock, buf = _FakeClock(), io.StringIO()
    with Progress(10, unit="samples", stream=buf, enabled=True, clock=clock) as bar:
        clock.t = 5.0
        bar.update(2)
        clock.t = 6.0
        bar.update(4)
    assert "4 samples/s, ETA 0:00:01" in buf.getvalue()


def test_sweep_estimate_counts_the_chunk_writing():
    """The sweep's announced rate is the bar's: it starts after the first chunk (the
    compilation and the nominal's extra, padded microbatch) and holds a chunk's microbatch
    and its writing: 4 samples in 1 s of solving + 1 s of writing = 2 samples/s; 4 left = 2 s."""
    import io

    import numpy as np

    from jaxfin._progress import Progress
    from jaxfin._sweep.api import _Estimate

    clock, out = _FakeClock(), io.StringIO()

    class Engine:
        calls = 0

        def run(self, piece):
            clock.t += (10.0 if self.calls == 0 else 0.0) + -(-piece.size // 4)  # compile, then 1 s per microbatch of 4
            self.calls += 1
            return {"x": piece.astype(float)}

    bar = Progress(12, label="sweep", unit="samples", stream=out, enabled="log", announce=False, clock=clock,
                   log_fraction=1.0)
    est, engine = _Estimate(bar, 12, 0, 4, 1, None), Engine()
    chunk = np.arange(-1, 4)  # the nominal (−1) and samples 0..3: two microbatches
    np.testing.assert_array_equal(est.run(engine, chunk)["x"], chunk)
    assert est.t_compile == 11.0 and clock.t == 12.0
    clock.t += 2.0  # writing the first chunk
    bar.update(4)
    est.chunk_done(None, 5)
    assert out.getvalue() == ""  # no rate yet: the first chunk held the compilation
    chunk = np.arange(4, 8)
    np.testing.assert_array_equal(est.run(engine, chunk)["x"], chunk)
    clock.t += 1.0  # writing
    bar.update(4)
    est.chunk_done(None, 4)
    assert out.getvalue() == ("sweep: 2 samples/s after the first 4 samples (compilation left out); estimated 0:00:02 "
                              "for the remaining 4 samples (1 device)\n")
