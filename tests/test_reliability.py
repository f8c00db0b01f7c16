"""Every bad input gets one clean line and exit 2; every injected fault is survived; nothing finished is lost.

The bad inputs (tests/reliability_cases.py, shared with scripts/reliability_report.py) go
through the in-process `jaxfin._cli.main` (the console script's entry point), a handful through
real `python -m jaxfin` subprocesses, and the API equivalents through `pytest.raises`.
Fault injection kills `jaxfin sweep` subprocesses with SIGKILL at a chunk boundary and
mid-chunk, resumes, and compares the final files byte for byte with an uninterrupted run.
What tests/test_sweep.py already covers (in-process interruption, a flipped byte and a
truncated chunk, a different config refused on resume) is not repeated here.
"""

import json
import math
import os
import re
import signal
import subprocess
import sys
import time
import warnings

import numpy as np
import pytest

import jaxfin
from jaxfin._validate import JaxfinWarning
from .reliability_cases import (
    BAD_INPUTS,
    FAULT_CHUNK,
    FAULT_N,
    FAULT_SWEEP_TOML,
    argv_for,
    clean_error,
    fault_argv,
    finished_samples,
    kill_from_outside,
    XLA_CACHE,
    _env,
    kill_inside,
    run_main,
    same_files,
    unwritable_dir,
)


@pytest.mark.parametrize("case", BAD_INPUTS, ids=[c[0] for c in BAD_INPUTS])
def test_bad_input_cli_in_process(case, tmp_path):
    rc, err = run_main(argv_for(case, tmp_path))
    ok, why = clean_error(rc, err, case[4])
    assert ok, why
    assert not (tmp_path / "out").exists(), "a rejected input must not create the output directory"


# A few of the same through the real console entry point (a fresh interpreter each: ~2 s + import).
# One here (scripts/reliability_report.py runs four): the in-process cases run the same `main`.
_SUBPROCESS_CASES = ["n_save<2"]


@pytest.mark.parametrize("name", _SUBPROCESS_CASES)
def test_bad_input_cli_subprocess(name, tmp_path):
    case = next(c for c in BAD_INPUTS if c[0] == name)
    p = subprocess.run([sys.executable, "-m", "jaxfin", *argv_for(case, tmp_path)], capture_output=True, text=True,
                       timeout=300, env={**os.environ, "JAX_PLATFORMS": "cpu"})
    ok, why = clean_error(p.returncode, p.stderr, case[4])
    assert ok, why


def test_debug_shows_the_traceback(tmp_path):
    case = next(c for c in BAD_INPUTS if c[0] == "n_save<2")
    argv = argv_for(case, tmp_path)
    with pytest.raises(ValueError, match=r"simulation\.n_save = 1"):
        run_main([argv[0], "--debug", *argv[1:]])


# ---------------------------------------------------------------------------------------
# The Python API raises the same messages, naming the field path (`options.T`) where the
# files name the key (`simulation.T`).


def _api_cases():
    from jaxfin import CGTController, Measurement, ReferenceModel
    from jaxfin._io import ensure_writable_dir, read_toml, scenario_from_dict

    return [
        (lambda: jaxfin.SimulationOptions(n_save=1), ValueError, r"options\.n_save = 1\b"),
        (lambda: jaxfin.SimulationOptions(n_save=3.0), TypeError, r"options\.n_save = 3\.0 is invalid: must be an integer"),
        (lambda: jaxfin.SimulationOptions(rtol=0.0), ValueError, r"options\.rtol = 0\b"),
        (lambda: jaxfin.SimulationOptions(atol=-1.0), ValueError, r"options\.atol = -1\b"),
        (lambda: jaxfin.SimulationOptions(T=-1.0), ValueError, r"options\.T = -1\b"),
        (lambda: ReferenceModel(A_m=0.0), ValueError, r"controller\.ref\.A_m = 0\b.*\(-inf, 0\)"),
        (lambda: ReferenceModel(A_m=2.0), ValueError, r"controller\.ref\.A_m = 2\b"),
        (lambda: CGTController(nu0=[1.0, 2.0]), ValueError, r"controller\.nu0 has shape \(2,\): must have shape \(3,\)"),
        (lambda: CGTController(Gamma=np.eye(2)), ValueError, r"controller\.Gamma has shape \(2, 2\)"),
        (lambda: CGTController(Gamma=np.diag([1.0, -2.0, 1.0])), ValueError, r"controller\.Gamma = .*positive semi-definite .*-2"),
        (lambda: CGTController(mu=0.0), ValueError, r"controller\.mu = 0\b"),
        (lambda: CGTController(mu="0.5"), TypeError, r"expected a number, got '0\.5'"),
        (lambda: CGTController(reference="angel"), ValueError, r"controller\.reference = 'angel'"),
        (lambda: Measurement(noise_theta=-1.0), ValueError, r"controller\.measurement\.noise_theta = -1\b"),
        (lambda: jaxfin.Beam(E_b=0.0), ValueError, r"beam\.E_b = 0\b"),
        (lambda: jaxfin.Beam(zeta=1.0), ValueError, r"beam\.zeta = 1\b.*\(0, 1\)"),
        (lambda: jaxfin.Beam(n_elements=0), ValueError, r"beam\.n_elements = 0\b"),
        (lambda: jaxfin.Beam(n_elements=2.0), TypeError, r"beam\.n_elements = 2\.0 is invalid: must be an integer"),
        (lambda: jaxfin.Beam(n_elements=2, zeta=[0.01] * 3), ValueError, r"beam\.zeta has shape \(3,\)"),
        (lambda: jaxfin.Beam(L=float("nan")), ValueError, r"beam\.L = nan"),
        (lambda: scenario_from_dict({"beam": {"Eb": 1.0}}), ValueError, r"unknown key 'Eb'.*did you mean 'E_b'"),
        (lambda: scenario_from_dict({"simulaton": {}}), ValueError, r"unknown table \[simulaton\].*did you mean 'simulation'"),
        (lambda: scenario_from_dict({"controller": {"nu0": [0, "x", 0]}}), TypeError, r"controller\.nu0\[1\] = 'x'"),
        (lambda: scenario_from_dict({"aero": {"alpha_deg": math.inf}}), ValueError, r"aero\.alpha_deg = inf"),
        (lambda: read_toml("/nonexistent/jaxfin.toml"), FileNotFoundError, r"'/nonexistent/jaxfin\.toml' does not exist"),
        (lambda: ensure_writable_dir(__file__), NotADirectoryError, r"cannot be written: it exists and is not a directory"),
    ]


@pytest.mark.parametrize("i", range(len(_api_cases())))
def test_bad_input_api(i):
    make, exc, pattern = _api_cases()[i]
    with pytest.raises(exc, match=pattern):
        make()


def test_toml_syntax_error_names_the_line(tmp_path):
    from jaxfin._io import read_toml

    p = tmp_path / "s.toml"
    p.write_text("[beam]\nL = 0.14\n\n[controller\nmu = 0.4\n")
    with pytest.raises(ValueError, match=r"TOML syntax error in '.*s\.toml'.*line 4"):
        read_toml(p)


def test_unreadable_config(tmp_path):
    if os.geteuid() == 0:
        pytest.skip("root reads any file")
    p = tmp_path / "s.toml"
    p.write_text("[beam]\n")
    p.chmod(0)
    rc, err = run_main(["modal", "--config", str(p)])
    ok, why = clean_error(rc, err, r"config file '.*s\.toml' is not readable")
    assert ok, why


# ---------------------------------------------------------------------------------------
# Legal but dangerous: warn with numbers, carry on.


def test_dangerous_conditions_warn_with_numbers():
    from jaxfin._modal import ModalModel, spr_certificate, warn_if_unsafe

    m = jaxfin.Scenario.paper(-10.0).modal()
    # c0_i b1_i <= 0 (a flipped actuator), with ω² of mode 1 pushed negative.
    bad = ModalModel(omega_sq=m.omega_sq.at[0].set(-4.0), zeta=m.zeta, b1=-m.b1, c0=m.c0, ba=m.ba, m_a0=m.m_a0, V=m.V)
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        warn_if_unsafe(spr_certificate(bad, 0.5))
    msgs = [str(x.message) for x in w if issubclass(x.category, JaxfinWarning)]
    assert any("omega^2 = [-4.]" in s and "modes [0]" in s for s in msgs), msgs
    assert any("c0_i*b1_i <= 0" in s and "values [" in s for s in msgs), msgs
    assert any("mu = 0.5 >= mu* =" in s and "margin" in s for s in msgs), msgs


def test_spr_violation_through_the_cli_warns_and_exits_0(tmp_path):
    cfg = tmp_path / "s.toml"
    cfg.write_text("[controller]\nmu = 0.9\n")
    rc, err = run_main(["modal", "--config", str(cfg)])
    assert rc == 0
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("jaxfin modal: warning: SPR violated: mu = 0.9 >= mu* = min 2*zeta_i*omega_i = 0.50"), err


# ---------------------------------------------------------------------------------------
# Output directories.


def test_unwritable_out_dir_exits_2(tmp_path):
    ro = unwritable_dir(tmp_path)
    if ro is None:
        pytest.skip("no unwritable directory available")
    cfg = tmp_path / "s.toml"
    cfg.write_text("[simulation]\nT = 0.1\nn_save = 3\n")
    rc, err = run_main(["simulate", "--config", str(cfg), "--out", str(ro / "out")])
    ok, why = clean_error(rc, err, r"output directory '.*out' cannot be written")
    assert ok, why


def test_sweep_into_unwritable_or_existing_dir(tmp_path):
    """exit 2, one line, and the user's files are untouched (in-process: the same `main`)."""
    cfg = tmp_path / "sw.toml"
    cfg.write_text(FAULT_SWEEP_TOML)
    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / "notes.txt").write_text("mine")
    rc, err = run_main(["sweep", "--config", str(cfg), "--n-samples", "2", "--out", str(busy)])
    ok, why = clean_error(rc, err, r"output directory '.*busy' is not empty: .*pass --resume .* or --force")
    assert ok, why
    assert sorted(os.listdir(busy)) == ["notes.txt"] and (busy / "notes.txt").read_text() == "mine"
    ro = unwritable_dir(tmp_path)
    if ro is not None:
        rc, err = run_main(["sweep", "--config", str(cfg), "--n-samples", "2", "--out", str(ro / "sw")])
        ok, why = clean_error(rc, err, r"output directory '.*sw' cannot be written")
        assert ok, why


# ---------------------------------------------------------------------------------------
# kill -9, then --resume: the same bytes as an uninterrupted run.


@pytest.fixture(scope="module", autouse=True)
def _fault_xla_cache(tmp_path_factory):
    """The fault sweep's subprocesses share one persistent compilation cache (one per
    xdist worker's module): the first compiles, the others load."""
    XLA_CACHE["dir"] = tmp_path_factory.mktemp("xla-cache")
    yield
    XLA_CACHE.clear()


@pytest.fixture(scope="module")
def fault_config(tmp_path_factory):
    p = tmp_path_factory.mktemp("faultcfg") / "sweep.toml"
    p.write_text(FAULT_SWEEP_TOML)
    return p


@pytest.fixture(scope="module")
def uninterrupted(fault_config, tmp_path_factory):
    out = tmp_path_factory.mktemp("ref") / "out"
    rc, err = run_main(fault_argv(fault_config, out))
    assert rc == 0, err
    return out


def _resume_and_compare(config, out, reference):
    before = finished_samples(out)
    rc, err = run_main(fault_argv(config, out, resume=True))
    assert rc == 0, err
    assert same_files(reference, out) == []
    assert finished_samples(out) == FAULT_N >= before
    leftovers = [p.name for p in (out / "chunks").iterdir() if p.name.endswith(".tmp")]
    assert leftovers == []


def test_kill9_at_chunk_boundary_and_mid_chunk_then_resume(fault_config, uninterrupted, tmp_path):
    """One test, so that under pytest-xdist the uninterrupted reference compiles once."""
    out = tmp_path / "out"
    rc = kill_inside("after_chunk", "chunk_000001.bin", fault_argv(fault_config, out))
    assert rc == -9
    assert finished_samples(out) == 2 * FAULT_CHUNK and not (out / "samples.csv").exists()
    rc, err = run_main(fault_argv(fault_config, out))  # neither --resume nor --force: refused
    assert rc == 2 and "not empty" in err and len(err.strip().splitlines()) == 1
    _resume_and_compare(fault_config, out, uninterrupted)

    # `kill -9` from outside, shortly after chunk 2 appeared: mid-way through chunk 3, which
    # the process holds back from disk until the kill, so the kill always lands there.
    out = tmp_path / "out2"
    rc = kill_from_outside(fault_argv(fault_config, out), out, after="chunk_000002.bin")
    assert rc == -9
    assert finished_samples(out) == 3 * FAULT_CHUNK
    assert not (out / "chunks" / "chunk_000003.bin").exists() and not (out / "samples.csv").exists()
    _resume_and_compare(fault_config, out, uninterrupted)


@pytest.mark.slow
@pytest.mark.skipif(not os.environ.get("JAXFIN_FULL_FAULTS"),
                    reason="set JAXFIN_FULL_FAULTS=1 (scripts/reliability_report.py injects these faults)")
@pytest.mark.parametrize("target", ["manifest.json", "chunk_000003.bin", "summary.json"])
def test_kill9_before_rename_then_resume(fault_config, uninterrupted, tmp_path, target):
    """Killed with a fully written temporary not yet renamed: the manifest (nothing done yet),
    a chunk, and a final output file. Each kill is a fresh process that compiles the sweep
    (~25 s of CPU), so the default suite leaves these to scripts/reliability_report.py, which
    injects them all; JAXFIN_FULL_FAULTS=1 runs them here."""
    out = tmp_path / "out"
    assert kill_inside("before_rename", target, fault_argv(fault_config, out)) == -9
    if target == "manifest.json":
        assert not (out / "manifest.json").exists()
        rc, err = run_main(fault_argv(fault_config, out, resume=True))
        assert rc == 0, err
        assert same_files(uninterrupted, out) == []
        return
    _resume_and_compare(fault_config, out, uninterrupted)


def test_report_smoke(tmp_path):
    """scripts/reliability_report.py in its small form: bad inputs only, in-process."""
    from scripts import reliability_report as mod

    out = tmp_path / "report.json"
    assert mod.main(["--no-faults", "--json", str(out)]) == 0
    r = json.loads(out.read_text())
    assert r["bad_inputs_tried"] == len(BAD_INPUTS) and r["clean_errors"] == r["bad_inputs_tried"]
    assert r["finished_samples_lost"] == 0


# ---------------------------------------------------------------------------------------
# Ctrl-C: exit 130 every time, with the finished chunks kept and said.

_INTERRUPTED = re.compile(r"^jaxfin sweep: interrupted after (\d+)/(\d+) samples \((\d+) chunks? kept in '.*'\); "
                          r"(rerun with --resume|every output is written)$")


def _until_manifest(proc, out) -> float:
    while proc.poll() is None and not (out / "manifest.json").exists():
        time.sleep(0.005)
    return time.monotonic()


def test_sigint_at_random_moments_exits_130_and_keeps_the_work(fault_config, tmp_path):
    """SIGINT at 10 random moments of a sweep (loading the compiled program, running chunks,
    writing the final files): every time exit 130 (never a crash in the teardown, which
    segfaulted 2 times in 8 during compilation), one line saying how many samples and chunks
    were kept, and those chunks are valid. One interrupted run resumed gives the bytes of
    an uninterrupted one. 40 samples (the fault
    sweep's compiled program: N is a run-time value); the delays are drawn over the length of
    a first, uninterrupted run."""
    n = 40

    def argv(out, resume=False):
        a = fault_argv(fault_config, out, resume=resume)
        a[a.index("--n-samples") + 1] = str(n)
        return [sys.executable, "-m", "jaxfin", *a]

    ref = tmp_path / "ref"
    proc = subprocess.Popen(argv(ref), env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    t_run = _until_manifest(proc, ref)  # this run fills the compilation cache; the others load it
    _, err = proc.communicate(timeout=600)
    assert proc.returncode == 0, err
    t_run = time.monotonic() - t_run  # from the manifest to the exit: compile, chunks, files (shorter once cached)
    rng = np.random.default_rng()
    kept_runs, tries = [], 0
    while len(kept_runs) < 10:
        tries += 1
        assert tries <= 20, f"the sweep ended before the signal {tries - 1 - len(kept_runs)} times"
        out = tmp_path / f"int{tries}"
        proc = subprocess.Popen(argv(out), env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        t0 = _until_manifest(proc, out)
        time.sleep(rng.uniform(0.0, 0.8 * t_run))
        if proc.poll() is not None:  # finished before the signal: not a try; the warm run is this long
            proc.communicate()
            t_run = min(t_run, time.monotonic() - t0)
            continue
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=120)
        if proc.returncode == 0:
            # The signal came after the command had finished (the interpreter's exit), when
            # Ctrl-C is ignored: a success only with every output written; not a try.
            assert (out / "summary.json").is_file() and finished_samples(out) == n, (tries, err[-3000:])
            continue
        assert proc.returncode == 130, (tries, proc.returncode, err[-3000:])
        line = err.strip().splitlines()[-1]
        m = _INTERRUPTED.match(line)
        assert m, line
        done, total, chunks = (int(g) for g in m.group(1, 2, 3))
        assert total == n and done == finished_samples(out) == min(n, chunks * FAULT_CHUNK), line
        kept_runs.append(out)
    out = kept_runs[-1]
    p = subprocess.run(argv(out, resume=True), env=_env(), capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr
    assert same_files(ref, out) == []
