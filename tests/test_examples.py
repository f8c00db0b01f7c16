"""The gallery and the documentation run: every example file's first-line command, and every
Python snippet and every `jaxfin …` command that the README or a page of the documentation
site (docs/*.md) quotes.

Everything runs in-process through `jaxfin._cli.main`. The single-run commands (simulate,
compare, reproduce) run at their **full length** (the file's T: a gallery example that fails
late, as noise_delay.toml once did at 1.1 s of 10, must fail here); scenarios that differ only
in array values share one compiled solve (T is static, so a shortened form would compile its
own). The ensemble commands are shortened in their sample and step counts only. The tests that can share compiled programs are pinned to one worker each
(`xdist_group`, with `--dist loadgroup` in pyproject.toml): "single" (simulate, reproduce,
compare) and "ensemble" (sweep, sensitivity, worst case, tune on the gallery's files). The
short forms are explicit (`SHORT`, `README_SHORT`): a README edit that they no longer match
fails the test instead of running the long form.
"""

import csv
import dataclasses
import json
import math
import re
import shlex
import stat
from pathlib import Path

import jax
import numpy as np
import pytest

import jaxfin
import jaxfin._plot.case
from jaxfin._cli import main
from jaxfin._measurement import Measurement
from jaxfin._io import JOB_MARKER
from jaxfin._online import no_derivatives, simulate_with_metrics
from scripts import make_bench_data

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = sorted((ROOT / "examples").glob("*.toml"))
README = (ROOT / "README.md").read_text()
# The README and the site's pages: every command and snippet they show runs here.
DOC_FILES = [ROOT / "README.md"] + sorted((ROOT / "docs").glob("*.md"))
DOCS = {p.relative_to(ROOT).as_posix(): p.read_text() for p in DOC_FILES}
# Flags appended to each command (argparse: the last value wins), per subcommand; the
# single-run commands run as written (full length).
SHORT = {
    "simulate": [],
    "compare": [],
    "reproduce": [],
    "modal": [],
    "sweep": ["--n-samples", "2", "--batch-size", "2", "--n-traj", "5"],
    "tune": ["--steps", "1", "--n-samples", "1", "--n-val", "1"],
    "calibrate": [],  # at full length: the examples are small, and share their compilation with tests/test_calibrate.py
    "codesign": [],  # at full length: the examples are small, and share their compilation with tests/test_codesign.py
    "sensitivity": ["--n-base", "4", "--n-boot", "20", "--no-dgsm", "--metrics", "peak_voltage,mu_star", "--batch-size", "2"],
    "worst-case": ["--starts", "2", "--steps", "2"],
}


def first_line_command(path: Path) -> list[str]:
    line = path.read_text().splitlines()[0]
    assert line.startswith("# jaxfin "), f"{path.name}: the first line must be '# jaxfin COMMAND …', got {line!r}"
    return shlex.split(line[2:])[1:]


def short_form(argv: list[str], out: Path) -> list[str]:
    argv = list(argv)
    if "--out" in argv:
        i = argv.index("--out")
        argv[i + 1] = str(out)
    elif argv[0] not in ("modal",):
        argv += ["--out", str(out)]
    return argv + SHORT[argv[0]]


def run_cli(argv, capsys):
    rc = main(argv)
    captured = capsys.readouterr()
    assert rc == 0, f"jaxfin {' '.join(argv)} → exit {rc}\n{captured.out}\n{captured.err}"
    return captured


@pytest.fixture(autouse=True)
def _workdir(tmp_path, monkeypatch):
    """A fresh working directory whose examples/ is the repository's: the commands name
    examples/… relatively, and whatever they write stays out of the repository."""
    (tmp_path / "examples").symlink_to(ROOT / "examples")
    monkeypatch.chdir(tmp_path)


def test_every_example_names_its_command():
    assert len(EXAMPLES) >= 15
    for p in EXAMPLES:
        argv = first_line_command(p)
        assert argv[0] in SHORT and argv[argv.index("--config") + 1] == f"examples/{p.name}", p.name


def strict_json(path: Path):
    def reject(name):
        raise ValueError(f"{path.name}: non-strict JSON constant {name}")

    return json.loads(path.read_text(), parse_constant=reject)


def check_files(out: Path, command: str):
    """Strict JSON, mode 0644 and the job marker, for every file a command wrote."""
    files = [p for p in out.rglob("*") if p.is_file()]
    assert files
    for p in files:
        assert stat.S_IMODE(p.stat().st_mode) == 0o644, (p.name, oct(p.stat().st_mode))
        if p.suffix == ".json":
            strict_json(p)
    if (out / "trajectory.csv").exists():  # simulate --csv: the NPZ's arrays, one column each
        rows = list(csv.DictReader((out / "trajectory.csv").open()))
        npz = np.load(out / "trajectory.npz")
        assert nan_equal([float(r["theta"]) for r in rows], npz["theta"])
        assert nan_equal([float(r["nu1"]) for r in rows], npz["nu"][:, 0])
        assert nan_equal([float(r[f"eta_dot{npz['eta'].shape[1]}"]) for r in rows], npz["eta_dot"][:, -1])
    # A co-design Pareto study (a [pareto] table or --pareto) marks its directory as its own job.
    job = "codesign --pareto" if command == "codesign" and (out / "pareto.json").exists() else command
    assert strict_json(out / JOB_MARKER)["command"] == job


def nan_equal(a, b) -> bool:
    return np.array_equal(np.asarray(a, dtype=float), np.asarray(b, dtype=float), equal_nan=True)


def null_to_nan(v):
    return math.nan if v is None else v


def check_load_round_trip(out: Path, argv: list[str]):
    """`jaxfin.load(out)` gives back what the command computed and wrote."""
    r = jaxfin.load(out)
    command = argv[0]
    if command == "simulate":
        cfg = argv[argv.index("--config") + 1] if "--config" in argv else None
        sc = jaxfin.load_scenario(cfg, note=lambda m: None) if cfg else jaxfin.Scenario.paper()
        # The command's one solve (`jaxfin._runs.run_case`: the "none" adjoint), the save grid and the
        # online metrics: compiled already, so cached.
        sol, online = simulate_with_metrics(no_derivatives(sc))
        for k in ("t", "theta", "u", "nu", "eta"):
            assert np.array_equal(r.trajectory[k], np.asarray(getattr(sol, k))), k
        m = online.metrics
        for k in ("settling_time", "rise_time", "peak_voltage", "ise_theta", "theta_6s_deg"):
            assert nan_equal(r.metrics[k], getattr(m, k)), k
        assert math.isnan(r.metrics["theta_6s_deg"]) == (sc.options.T < 6.0)  # not reached: null in metrics.json
        assert r.metrics["settled"] == bool(m.settled) and r.solver_ok == bool(sol.ok)
        # Every gallery scenario runs to its own T, and metrics.json says so in a word.
        assert bool(sol.ok) and float(sol.t_stop) == sc.options.T, (cfg, sol.outcome, float(sol.t_stop))
        assert r.solver_result == "ok" and strict_json(out / "metrics.json")["divergence"] is None
    elif command == "compare":
        data = strict_json(out / "compare.json")["laws"]
        assert r.names == list(data)
        assert nan_equal(r.columns["iae_theta"], [null_to_nan(v["metrics"]["iae_theta"]) for v in data.values()])
    elif command == "sweep":
        rows = list(csv.DictReader((out / "samples.csv").open()))
        assert r.n_samples == len(rows)
        assert nan_equal(r.metrics["peak_voltage"], [float(x["peak_voltage"]) for x in rows])
        assert list(r.status_names) == [x["status"] for x in rows]
        summary = strict_json(out / "summary.json")
        assert json.loads(json.dumps(r.summary(), allow_nan=False)) == summary
    elif command == "tune":
        data = strict_json(out / "tune.json")
        assert nan_equal(r.loss_per_step, [null_to_nan(v) for v in data["loss_per_step"]])
        assert r.tuned["mu"] == data["tuned"]["mu"]
    elif command == "codesign" and (out / "pareto.json").exists():  # a Pareto study: one row per point
        data = strict_json(out / "pareto.json")
        rows = list(csv.DictReader((out / "pareto.csv").open()))
        df = r.to_pandas()
        assert r.kind == "codesign-pareto" and data["complete"] and len(df) == len(rows) == data["pareto"]["n"]
        assert nan_equal(df["objective_val"], [float(x["objective_val"]) for x in rows])
        assert any(p["feasible"] for p in data["points"])  # the command exits 1 when no point is feasible
        for p in data["points"]:
            assert strict_json(out / p["dir"] / "codesign.json")["design"] == p["design"]
    elif command == "codesign":
        data = strict_json(out / "codesign.json")
        assert r.kind == "codesign" and r.data["design"] == data["design"] and r.data["feasible"] is True
        assert len(r.to_pandas()) == len(data["history"])
        # Feasible means certified by the tight Kvaerno5 run; the baseline had the same budget.
        cert, base = data["certificate"], data["baseline"]
        assert cert["certified"] is True and base["budget"]["baseline"] == base["budget"]["optimizer"]
        if "--config" in argv and Path(argv[argv.index("--config") + 1]).name in CODESIGN_ANSWERS:
            # The docs' claims, from the run: the paper's design is a feasible competitor
            # (under the tight run too), the co-design beats it, the random search does not.
            assert cert["initial"]["feasible"] and data["constraints_initial"]["field"]["satisfied"]
            assert cert["beats_initial"] and data["objective"]["final_val"] < data["objective"]["initial_val"]
            assert base["comparison"]["result"] in ("optimizer better", "equal"), base["comparison"]
    elif command == "calibrate":
        data = strict_json(out / "calibrate.json")
        df = r.to_pandas()
        assert r.kind == "calibrate" and list(df["param"]) == list(data["estimate"]) and data["converged"]
        assert (out / "posterior.toml").exists() and (out / "calibrate.png").exists()
        name = Path(argv[argv.index("--config") + 1]).name
        if name in CALIBRATE_ANSWERS:  # the docs' claims, from the run
            CALIBRATE_ANSWERS[name](data)
    elif command in ("sensitivity", "worst-case"):
        name = "sensitivity.json" if command == "sensitivity" else "worst_case.json"
        data = strict_json(out / name)
        assert r.kind == command
        key = "n_runs" if command == "sensitivity" else "n_evals"
        assert r.data[key] == data[key]
    elif command == "reproduce":
        data = strict_json(out / "summary.json")["cases"]
        assert nan_equal(r.columns["theta_final_deg"], [c["metrics"]["theta_final_deg"] for c in data])
        # θ(6 s) is null exactly when T < 6 s: not reached (it was θ(T)).
        T = float(argv[argv.index("--T") + 1]) if "--T" in argv else 10.0
        assert all((c["theta_at_6s_deg"] is None) == (c["metrics"]["theta_6s_deg"] is None) == (T < 6.0) for c in data)


def _bench_answer(d):
    """docs/calibrate.md, "The bench example": the generating parameters (scripts/make_bench_data.py) lie inside
    the 95 % intervals; the two densities are the one non-identifiable combination."""
    truth = {k.split(".")[-1]: v for k, v in make_bench_data.TRUTH.items()}
    for k in ("d31", "J_f", "E_b"):
        v = truth[k]
        lo, hi = d["ci95"][k]
        assert lo <= v <= hi, (k, v, lo, hi)
    assert [sorted(c["parameters"]) for c in d["not_identifiable"]] == [["rho_b", "rho_p"]]


def _paper_voltage_answer(d):
    """docs/calibrate.md, "What would reproduce the paper's voltages?": d31 about 39 % below the paper's 1.8e-10 m/V matches the two
    voltages' mean, but not their asymmetry: both model voltages sit about 2.5 std from their
    targets, less than 20 V apart (the paper's differ by 250 V)."""
    m = {e: v["final_voltage"]["model"] for e, v in d["targets"].items()}
    assert abs(m["alpha_+10"] - m["alpha_-10"]) < 20.0 and 1880.0 < m["alpha_-10"] < 1970.0, m
    assert all(2.0 < abs(v["final_voltage"]["residual"]) < 3.0 for v in d["targets"].values())
    assert 1.0e-10 < d["estimate"]["d31"] < 1.2e-10 and d["not_identifiable"] == []


CALIBRATE_ANSWERS = {"calibrate_bench.toml": _bench_answer, "calibrate_paper_voltages.toml": _paper_voltage_answer}
ENSEMBLE_COMMANDS = ("sweep", "tune", "sensitivity", "worst-case", "codesign")
# The co-design answer of docs/codesign-study.md ("The best fin at 1 and 2 kV/mm").
CODESIGN_ANSWERS = ("codesign_1kv.toml", "codesign_2kv.toml")


def group_of(argv) -> str:
    """The worker group of a command: the one whose compiled programs it shares."""
    if argv and argv[0] == "calibrate":  # tests/test_calibrate.py runs the bench example's program
        return "calibrate"
    return "ensemble" if argv and argv[0] in ENSEMBLE_COMMANDS else "single"


@pytest.mark.parametrize(
    "path",
    [pytest.param(p, marks=pytest.mark.xdist_group(group_of(first_line_command(p)))) for p in EXAMPLES],
    ids=lambda p: p.stem,
)
def test_example_runs(path, tmp_path, capsys):
    argv = short_form(first_line_command(path), tmp_path / "out")
    run_cli(argv, capsys)
    check_files(tmp_path / "out", argv[0])
    check_load_round_trip(tmp_path / "out", argv)


def test_gallery_table_lists_every_example():
    gallery = DOCS["docs/gallery.md"]
    for p in EXAMPLES:
        assert f"`examples/{p.name}` |" in gallery, f"docs/gallery.md does not list {p.name}"


# ---------------------------------------------------------------------------------------
# README


def python_snippets() -> list[str]:
    """The Python blocks of the README and the docs, each once (the tour is on two pages)."""
    found = [s for text in DOCS.values() for s in re.findall(r"```python\n(.*?)```", text, flags=re.S)]
    return list(dict.fromkeys(found))


# Short forms of the Python snippets of the README and the docs: (what the README says, what the test runs).
README_SHORT = [
    # the short form of the sweep example (test_example_runs): the same compiled batch
    ("n_samples=1000, seed=0", "n_samples=2, seed=0, batch_size=2, n_traj=5"),
    ("jaxfin.Scenario.paper(alpha_deg=-10.0)", "jaxfin.Scenario.paper(alpha_deg=-10.0, T=0.3, n_save=4)"),
    # the sensitivity snippet: the study's machinery on 4 base points, without the gradients
    ('n_base=256, out="jaxfin-out/sensitivity_paper")',
     'n_base=4, out="jaxfin-out/sensitivity_paper", gradients=False, metrics=("peak_voltage", "mu_star"), batch_size=2)'),
]


SNIPPETS = python_snippets()
# The snippets that run ensembles (sweep; sensitivity and worst case) share the gallery's
# compiled ensemble programs; the others share the single-run ones.
SNIPPET_GROUPS = ["ensemble" if any(f"jaxfin.{f}(" in s for f in ("sweep", "sensitivity", "worst_case")) else "single"
                  for s in SNIPPETS]


def test_readme_short_forms_still_match():
    assert len(SNIPPETS) >= 2
    for old, new in README_SHORT:
        assert any(old in s for s in SNIPPETS), f"no README or docs snippet contains {old!r} any more: update README_SHORT"


@pytest.mark.parametrize(
    "i", [pytest.param(i, marks=pytest.mark.xdist_group(g)) for i, g in enumerate(SNIPPET_GROUPS)]
)
def test_readme_python_snippet_runs(i, capsys):
    # The README's first command (`jaxfin reproduce`, short form) makes jaxfin-out/reproduce,
    # which a snippet loads.
    if "jaxfin-out/reproduce" in SNIPPETS[i]:
        run_cli(["reproduce"], capsys)
    s = SNIPPETS[i]
    for old, new in README_SHORT:
        s = s.replace(old, new)
    where = next(name for name, text in DOCS.items() if SNIPPETS[i] in text)
    exec(compile(s, where, "exec"), {"__name__": "readme_snippet"})  # a fresh namespace


def readme_commands() -> list[str]:
    """Every `jaxfin …` command of the README and the docs: the lines of their shell blocks,
    and the inline code spans that carry a flag; synopses with placeholders ([…], DIR, FILE,
    COMMAND) are left out."""
    cmds, fence = [], None
    for line in "\n".join(DOCS.values()).splitlines():
        if line.startswith("```"):
            fence = line[3:].strip() if fence is None else None
            continue
        if fence in ("bash", "sh", ""):
            if line.rstrip().endswith("\\"):
                # A multi-line command: the multi-process recipes of "Sweeps and tuning on a
                # cluster", which need several processes; tests/test_distributed.py runs them.
                continue
            for part in line.split("#")[0].split("&&"):
                if part.strip().startswith("jaxfin "):
                    cmds.append(part.strip())
    cmds += [c for text in DOCS.values() for c in re.findall(r"`(jaxfin [^`]*)`", text) if "--" in c]
    placeholder = re.compile(r"\[|…|\bDIR\b|FILE|\bF\b|COMMAND|\bS\.toml|SWEEP\.toml|TUNE\.toml|\bN\b|\bK\b")
    return sorted({c for c in cmds if not placeholder.search(c) and c not in FLAG_NAMES})


# Inline spans that name a flag in prose rather than quote a command (its runs are examples).
FLAG_NAMES = {"jaxfin codesign --pareto"}  # docs/codesign.md; examples/codesign_pareto.toml runs it


def without_out(argv: list[str]) -> tuple[str, ...]:
    if "--out" in argv:
        i = argv.index("--out")
        argv = argv[:i] + argv[i + 2 :]
    return tuple(argv)


def _readme_commands_to_run() -> list[str]:
    # A README command that is an example's own command (up to --out) is run by
    # test_example_runs already; it is not compiled and run a second time here.
    examples = {without_out(first_line_command(p)) for p in EXAMPLES}
    return [c for c in readme_commands() if without_out(shlex.split(c)[1:]) not in examples]


def test_readme_quotes_the_main_commands():
    cmds = readme_commands()
    assert any(c.startswith("jaxfin reproduce") for c in cmds) and any(c.startswith("jaxfin sweep") for c in cmds)


@pytest.mark.parametrize(
    "c", [pytest.param(c, marks=pytest.mark.xdist_group(group_of(shlex.split(c)[1:]))) for c in _readme_commands_to_run()]
)
def test_readme_command_runs(c, tmp_path, capsys):
    argv = shlex.split(c)[1:]
    if argv[0] == "--help" or "--help" in argv:
        with pytest.raises(SystemExit) as e:
            main(argv)
        assert e.value.code == 0
        capsys.readouterr()
        return
    out = tmp_path / "c"
    if "--resume" in argv:  # a sweep to resume: the same command without --resume, first
        first = [a for a in argv if a != "--resume"]
        run_cli(short_form(first, out), capsys)
        before = (out / "samples.csv").read_bytes()
    argv = short_form(argv, out)
    captured = run_cli(argv, capsys)
    if "--resume" in argv:
        assert (out / "samples.csv").read_bytes() == before and "reused" in captured.out + captured.err
    if argv[0] != "modal":
        check_files(out, argv[0])
        check_load_round_trip(out, argv)
    elif "--out" in argv:  # modal --bode/--shapes/--mat: its files (no jaxfin.load kind)
        check_files(out, "modal")


@pytest.mark.xdist_group("single")
def test_a_delay_the_loop_does_not_tolerate_is_reported_as_diverged(tmp_path, capsys, monkeypatch):
    """examples/noise_delay.toml with the 100 µs delay it once had: the delayed adaptive loop is
    unstable (scipy Radau/DOP853 at rtol 1e-9 blow up at t = 0.055 s; see the file's comment).
    `jaxfin simulate` must say "diverged" with the time, stop early (not at the 100,000-step
    budget), write the outcome word to metrics.json and mark the time in the figure. The
    scenario differs from the example only in an array value: it shares the compiled solve."""
    cfg = tmp_path / "diverging.toml"
    text = (ROOT / "examples" / "noise_delay.toml").read_text()
    cfg.write_text(re.sub(r"(?m)^delay = [^\n]*$", "delay = 1e-4", text))
    figures = []
    monkeypatch.setattr(jaxfin._plot.case, "write_figure", lambda path, fig: figures.append(fig))
    out = tmp_path / "out"
    rc = main(["simulate", "--config", str(cfg), "--out", str(out)])
    text_out = capsys.readouterr().out
    assert rc == 1
    data = strict_json(out / "metrics.json")
    assert data["solver_result"] == "diverged" and data["solver_ok"] is False
    n_acc, n_rej, t_stop = data["num_steps"], data["num_rejected"], data["t_stop"]
    assert 0.0 < t_stop < 10.0 and n_acc + n_rej < 20_000  # stopped at the divergence, cheaply
    assert f"diverged at t = {t_stop:.6g} s" in text_out and f"{n_acc} accepted and {n_rej} rejected steps" in text_out
    assert "solver failed" not in text_out and "max_steps" not in text_out, text_out
    assert "> 1e+06 V" in text_out or "> 1 rad" in text_out, text_out
    # The growing signal: u_cmd beyond 1e6 V at t_stop, from below 1e4 V on the whole saved
    # grid before it (the grid holds inf after t_stop: never reached).
    d = data["divergence"]
    assert d["t"] == t_stop and d["signal"] == "u_cmd" and abs(d["u_cmd"]) > 1e6 and abs(d["theta"]) < 1.0
    traj = np.load(out / "trajectory.npz")
    t = traj["t"]
    assert np.nanmax(np.abs(traj["u"][t < t_stop])) < 1e4 and np.all(~np.isfinite(traj["theta"][t > t_stop]))
    # The figure: a vertical line at t_stop in every panel, labelled once.
    (fig,) = figures
    lines = [ln for ax in fig.axes for ln in ax.get_lines()
             if np.size(ln.get_xdata()) == 2 and np.allclose(ln.get_xdata(), [t_stop, t_stop])]
    assert len(lines) == 4 and any(ln.get_label().startswith("diverged at t = ") for ln in lines)
    # The reference for "unstable": with the gains frozen at the run's ν̂(0.5 s), the linear
    # loop (noise off, Γ = 0) has an eigenvalue in the right half plane with this delay and none
    # with the example's own 20 µs (eigenvalues of the Jacobian of the closed loop, by numpy).
    nu = traj["nu"][np.searchsorted(t, 0.5)]
    sc = jaxfin.load_scenario(str(cfg), note=lambda m: None)

    def max_re(delay):
        m = Measurement(noise_theta=0.0, noise_theta_dot=0.0, delay=delay, delay_states=True)
        c = dataclasses.replace(sc.controller, Gamma=np.zeros((3, 3)), nu0=nu, measurement=m)
        cl = dataclasses.replace(sc, controller=c).closed_loop()
        J = np.asarray(jax.jacfwd(lambda y: cl(0.0, y))(cl.init()))
        ev = np.linalg.eigvals(J)
        return ev[np.abs(ev) > 1e-6].real.max()

    assert max_re(1e-4) > 100.0 and max_re(2e-5) < 0.0
