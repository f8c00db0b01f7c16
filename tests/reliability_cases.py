"""Bad inputs and injected faults, shared by tests/test_reliability.py and scripts/reliability_report.py.

Each bad input is `(id, command, toml, extra_argv, pattern)`: `jaxfin COMMAND --config FILE
[--out DIR] EXTRA` must exit 2 with exactly one line on stderr that matches `pattern` (the
parameter and the value given) and holds no traceback. `toml = None` means "no file written":
the `--config` path then does not exist.
"""

from __future__ import annotations

import contextlib
import io
import os
import re
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

GOOD_SWEEP = '[uncertain]\nzeta = { dist = "uniform", low = 0.003, high = 0.008 }\n'

BAD_INPUTS: list[tuple[str, str, str | None, tuple[str, ...], str]] = [
    # [simulation]
    ("n_save<2", "modal", "[simulation]\nn_save = 1\n", (), r"simulation\.n_save = 1\b"),
    ("n_save float", "modal", "[simulation]\nn_save = 2.5\n", (), r"simulation\.n_save = 2\.5 .*integer"),
    ("rtol=0", "modal", "[simulation]\nrtol = 0\n", (), r"simulation\.rtol = 0\b"),
    ("atol<0", "modal", "[simulation]\natol = -1e-9\n", (), r"simulation\.atol = -1e-09"),
    ("T=0", "modal", "[simulation]\nT = 0.0\n", (), r"simulation\.T = 0\b"),
    ("T=nan", "modal", "[simulation]\nT = nan\n", (), r"simulation\.T = nan"),
    ("max_steps=0", "modal", "[simulation]\nmax_steps = 0\n", (), r"simulation\.max_steps = 0\b"),
    # [command]: a non-Hurwitz reference model
    ("A_m=0", "modal", "[command]\nA_m = 0.0\n", (), r"command\.A_m = 0\b"),
    ("A_m>0", "modal", "[command]\nA_m = 3.0\n", (), r"command\.A_m = 3\b"),
    ("theta_cmd str", "modal", '[command]\ntheta_cmd_deg = "ten"\n', (), r"command\.theta_cmd_deg = 'ten'"),
    ("schedule unsorted", "modal", "[command]\nschedule_deg = [[1.0, 5.0], [0.0, 10.0]]\n", (), r"command\.schedule.*1 then 0"),
    # [controller]: shapes, types, ranges
    ("nu0 length", "modal", "[controller]\nnu0 = [-10.0, 0.0]\n", (), r"controller\.nu0 has shape \(2,\)"),
    ("nu0 str", "modal", '[controller]\nnu0 = ["a", 0.0, 0.0]\n', (), r"controller\.nu0\[0\] = 'a'"),
    ("Gamma 2x2", "modal", "[controller]\nGamma = [[1.0, 0.0], [0.0, 1.0]]\n", (), r"controller\.Gamma has shape \(2, 2\)"),
    ("Gamma neg", "modal", "[controller]\nGamma = -5.0\n", (), r"controller\.Gamma = .*-5.*positive semi-definite"),
    ("Gamma_p neg", "modal", "[controller]\nGamma_p = -1.0\n", (), r"controller\.Gamma_p = -1"),
    ("mu<0", "modal", "[controller]\nmu = -0.5\n", (), r"controller\.mu = -0\.5"),
    ("mu bool", "modal", "[controller]\nmu = true\n", (), r"controller\.mu = True"),
    ("reference", "modal", '[controller]\nreference = "angel"\n', (), r"controller\.reference = 'angel'"),
    ("deadzone<0", "modal", "[controller]\ndeadzone = -0.1\n", (), r"controller\.deadzone = -0\.1"),
    ("u_max=0", "modal", "[controller]\nu_max = 0.0\n", (), r"controller\.u_max = 0\b"),
    ("amp_tau<0", "modal", "[controller]\namp_tau = -1.0\n", (), r"controller\.amp_tau = -1"),
    # [beam]
    ("E_b<0", "modal", "[beam]\nE_b = -70e9\n", (), r"beam\.E_b = -7e\+10"),
    ("h_p=0", "modal", "[beam]\nh_p = 0.0\n", (), r"beam\.h_p = 0\b"),
    ("rho_b inf", "modal", "[beam]\nrho_b = inf\n", (), r"beam\.rho_b = inf"),
    ("zeta=1", "modal", "[beam]\nzeta = 1.0\n", (), r"beam\.zeta = 1\b"),
    ("zeta=0", "modal", "[beam]\nzeta = 0.0\n", (), r"beam\.zeta = 0\b"),
    ("zeta length", "modal", "[beam]\nn_elements = 2\nzeta = [0.01, 0.01, 0.01]\n", (), r"beam\.zeta has shape \(3,\)"),
    ("n_elements=0", "modal", "[beam]\nn_elements = 0\n", (), r"beam\.n_elements = 0\b"),
    ("n_elements float", "modal", "[beam]\nn_elements = 2.5\n", (), r"beam\.n_elements = 2\.5 .*integer"),
    ("J_f<0", "modal", "[beam]\nJ_f = -1e-4\n", (), r"beam\.J_f = -0\.0001"),
    # [aero], [measurement]
    ("alpha nan", "modal", "[aero]\nalpha_deg = nan\n", (), r"aero\.alpha_deg = nan"),
    ("p_coeffs str", "modal", '[aero]\np_coeffs = ["x"]\n', (), r"aero\.p_coeffs\[0\] = 'x'"),
    ("alpha schedule pair", "modal", "[aero]\nalpha_schedule_deg = [[0.0, 1.0], [0.5]]\n", (), r"aero\.alpha_schedule_deg\[1\] = \[0\.5\]"),
    ("noise<0", "modal", "[measurement]\nnoise_theta = -1e-3\n", (), r"measurement\.noise_theta = -0\.001"),
    # unknown keys and tables, with a did-you-mean; TOML syntax with the line
    ("unknown key", "modal", "[beam]\nrho_bb = 8300.0\n", (), r"unknown key 'rho_bb'.*did you mean 'rho_b'"),
    ("unknown table", "modal", "[controler]\nmu = 0.4\n", (), r"unknown table \[controler\].*did you mean 'controller'"),
    ("table not a table", "modal", "beam = 3\n", (), r"\[beam\] .*must be a table, got 3"),
    ("toml syntax", "modal", "[beam]\nL = 0.14\nb = \n", (), r"TOML syntax error .*line 3"),
    ("missing file", "modal", None, (), r"config file '.*missing\.toml' does not exist"),
    # [uncertain] (sweep) and [tune]
    ("uncertain dist", "sweep", '[uncertain]\nzeta = { dist = "unifrom", low = 0.003, high = 0.008 }\n', ("--n-samples", "2"),
     r"uncertain\.zeta\.dist = 'unifrom'.*did you mean 'uniform'"),
    ("uncertain low>high", "sweep", '[uncertain]\nE_b = { dist = "uniform", low = 80e9, high = 60e9 }\n', ("--n-samples", "2"),
     r"uncertain\.E_b: low = 8e\+10 must be < high = 6e\+10"),
    ("uncertain std<0", "sweep", '[uncertain]\nh_p = { dist = "normal", std = -1e-5 }\n', ("--n-samples", "2"),
     r"uncertain\.h_p\.std = -1e-05"),
    ("uncertain not table", "sweep", "[uncertain]\nzeta = 0.01\n", ("--n-samples", "2"), r"uncertain\.zeta = 0\.01 is invalid"),
    ("uncertain unknown param", "sweep", '[uncertain]\nn_elements = { dist = "uniform", low = 1, high = 3 }\n', ("--n-samples", "2"),
     r"unknown uncertain parameter 'n_elements'"),
    ("uncertain bad key", "sweep", '[uncertain]\nzeta = { dist = "uniform", low = 0.003, high = 0.008, hgh = 1 }\n',
     ("--n-samples", "2"), r"unknown key 'hgh' in uncertain\.zeta"),
    ("tune unknown key", "tune", "[tune]\nstepz = 3\n", (), r"unknown key 'stepz' in \[tune\].*did you mean 'steps'"),
    ("tune lr<0", "tune", "[tune]\nlearning_rate = -0.1\n", (), r"tune\.learning_rate = -0\.1"),
    ("tune T=0", "tune", "[tune]\nT = 0.0\n", (), r"tune\.T = 0"),
    ("tune T=inf", "tune", "[tune]\nT = inf\n", (), r"tune\.T = inf"),
    ("tune margin", "tune", "[tune]\nspr_margin = 1.5\n", (), r"tune\.spr_margin = 1\.5"),
    ("tune objective", "tune", '[tune]\nobjective = "speed"\n', (), r"tune\.objective = 'speed'"),
    ("tune steps str", "tune", '[tune]\nsteps = "many"\n', (), r"tune\.steps = 'many'"),
    ("tune --n-samples -1", "tune", "[tune]\n", ("--n-samples", "-1"), r"--n-samples: -1 is invalid"),
    # command-line flags
    ("--alpha nan", "reproduce", None, ("--alpha", "-10", "nan"), r"--alpha = nan \(in \[-10\.\s+nan\]\) is invalid"),
    ("--alpha x", "reproduce", None, ("--alpha", "x"), r"--alpha: invalid float value: 'x'"),
    ("compare unknown key", "compare", "[compare]\nsigmaa = 1.0\n", (), r"unknown key 'sigmaa' in \[compare\].*did you mean 'sigma'"),
    ("--n-samples 0", "sweep", GOOD_SWEEP, ("--n-samples", "0"), r"--n-samples: 0 is invalid"),
    ("--n-samples x", "sweep", GOOD_SWEEP, ("--n-samples", "x"), r"--n-samples: 'x' is not an integer"),
    ("--chunk-size -1", "sweep", GOOD_SWEEP, ("--n-samples", "2", "--chunk-size", "-1"), r"--chunk-size: -1 is invalid"),
    ("--batch-size 0", "sweep", GOOD_SWEEP, ("--n-samples", "2", "--batch-size", "0"), r"--batch-size: 0 is invalid"),
    ("--n-traj 1", "sweep", GOOD_SWEEP, ("--n-samples", "2", "--n-traj", "1"), r"--n-traj = 1 is invalid"),
    ("--seed -1", "sweep", GOOD_SWEEP, ("--n-samples", "2", "--seed", "-1"), r"--seed: -1 is invalid"),
    ("--resume --force", "sweep", GOOD_SWEEP, ("--n-samples", "2", "--resume", "--force"), r"--force: not allowed with argument --resume"),
    ("--progress", "sweep", GOOD_SWEEP, ("--n-samples", "2", "--progress", "sometimes"), r"--progress: invalid choice: 'sometimes'"),
]

# Commands that take --out (modal does not).
_TAKES_OUT = ("sweep", "tune", "simulate", "reproduce", "compare")


def argv_for(case, folder: Path) -> list[str]:
    """Write the case's config into `folder` and return the jaxfin argv."""
    _, command, toml, extra, _ = case
    cfg = folder / ("missing.toml" if toml is None else "case.toml")
    if toml is not None:
        cfg.write_text(toml)
    argv = [command] if command == "reproduce" else [command, "--config", str(cfg)]
    if command in _TAKES_OUT:
        argv += ["--out", str(folder / "out")]
    return argv + list(extra)


def run_main(argv: list[str]) -> tuple[int, str]:
    """`jaxfin ARGV` in-process (the console script's `main`): (exit code, stderr)."""
    from jaxfin._cli import main

    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        try:
            rc = main(argv)
        except SystemExit as e:  # argparse errors
            rc = e.code
    return rc, err.getvalue()


def clean_error(rc, stderr: str, pattern: str) -> tuple[bool, str]:
    """Exit 2, exactly one line, matching `pattern`, no traceback: (ok, why not)."""
    lines = stderr.strip("\n").splitlines()
    if rc != 2:
        return False, f"exit code {rc!r} (want 2); stderr {stderr!r}"
    if len(lines) != 1:
        return False, f"{len(lines)} lines on stderr (want 1): {stderr!r}"
    if "Traceback" in stderr:
        return False, f"traceback on stderr: {stderr!r}"
    if not re.search(pattern, lines[0]):
        return False, f"stderr {lines[0]!r} does not match {pattern!r}"
    return True, ""


def unwritable_dir(base: Path) -> Path | None:
    """A directory this process cannot write in: chmod 0o555 when not root; for root (which
    ignores permissions) a path on the read-only sysfs. None when neither is available."""
    if hasattr(os, "geteuid") and os.geteuid() != 0:
        d = base / "readonly"
        d.mkdir()
        d.chmod(0o555)
        return d
    probe = Path("/sys/jaxfin-readonly-probe")
    try:
        probe.mkdir()
    except OSError:
        return probe
    probe.rmdir()
    return None


# ---------------------------------------------------------------------------------------
# Fault injection on `jaxfin sweep`.

# A small sweep, so that every run is a few seconds once compiled.
FAULT_SWEEP_TOML = textwrap.dedent(
    """
    [beam]
    n_elements = 2

    [simulation]
    T = 0.5
    n_save = 11

    [uncertain]
    zeta = { dist = "uniform", low = 0.003, high = 0.008 }
    p_a = { dist = "uniform", low = 0.0, high = 0.3 }
    """
)
FAULT_N, FAULT_CHUNK = 10, 2  # 5 chunks
SWEEP_FILES = ("samples.csv", "samples.parquet", "summary.json", "envelope.png", "histograms.png", "trajectories.npz")


def fault_argv(config: Path, out: Path, *, resume: bool = False) -> list[str]:
    argv = ["sweep", "--config", str(config), "--n-samples", str(FAULT_N), "--chunk-size", str(FAULT_CHUNK),
            "--batch-size", "2", "--n-traj", "5", "--seed", "7", "--out", str(out), "--progress", "never",
            "--save-trajectories", "--table", "both"]
    return argv + (["--resume"] if resume else [])


# Runs `jaxfin ARGV` and kills itself with SIGKILL at the chosen moment:
#   after_chunk NAME   right after chunk NAME was renamed into place (a chunk boundary);
#   before_rename NAME with NAME's temporary written and fsynced, before its rename (mid-write);
# or, for a kill from outside, holds chunk NAME back:
#   stall_before NAME  chunk NAME is computed but waits (up to 10 min) before it is written,
#                      so that an outside kill is sure to land while that chunk is unfinished.
_WRAPPER = r"""
import os, signal, sys, time
mode, target, argv = sys.argv[1], sys.argv[2], sys.argv[3:]
import jaxfin._study.chunks as S  # the sweep writes its chunks through `chunks.write_chunk`
die = lambda: os.kill(os.getpid(), signal.SIGKILL)
if mode == "stall_before":
    write = S.write_chunk
    def _write_chunk(path, *a, **k):
        if path.name == target:
            time.sleep(600)
        write(path, *a, **k)
    S.write_chunk = _write_chunk
elif mode == "after_chunk":
    write = S.write_chunk
    def _write_chunk(path, *a, **k):
        write(path, *a, **k)
        if path.name == target:
            die()
    S.write_chunk = _write_chunk
elif mode == "before_rename":
    replace = os.replace
    def _replace(src, dst, *a, **k):
        if os.path.basename(dst) == target:
            die()
        return replace(src, dst, *a, **k)
    os.replace = _replace
else:
    raise SystemExit(f"unknown mode {mode}")
from jaxfin._cli import main
sys.exit(main(argv))
"""


# A persistent compilation cache shared by the fault runs' subprocesses (`{"dir": path}`, set by
# tests/test_reliability.py): the fault sweep then compiles once per test session.
XLA_CACHE: dict = {}


def _env() -> dict:
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "MPLBACKEND": "Agg"}
    if XLA_CACHE.get("dir"):
        env.update(JAX_COMPILATION_CACHE_DIR=str(XLA_CACHE["dir"]), JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
                   JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0")
    return env


def kill_inside(mode: str, target: str, argv: list[str], timeout: float = 600) -> int:
    """Run the sweep in a subprocess that SIGKILLs itself at `mode`/`target`; its exit code."""
    p = subprocess.run([sys.executable, "-c", _WRAPPER, mode, target, *argv], env=_env(), timeout=timeout,
                       stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    return p.returncode


def kill_from_outside(argv: list[str], out: Path, after: str, delay: float = 0.05, timeout: float = 600) -> int:
    """Start `jaxfin ARGV` and `kill -9` it `delay` s after chunk `after` (`chunk_%06d.bin`)
    appears, so mid-way through the next chunk. The process holds that next chunk back from
    disk (`stall_before`), so the kill always lands before the chunk is finished. Its exit
    code: -9 when the kill landed (anything else is a failure of the setup)."""
    k = int(after.removeprefix("chunk_").removesuffix(".bin"))
    p = subprocess.Popen([sys.executable, "-c", _WRAPPER, "stall_before", f"chunk_{k + 1:06d}.bin", *argv], env=_env(),
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    t0 = time.monotonic()
    try:
        while p.poll() is None and not (out / "chunks" / after).exists():
            if time.monotonic() - t0 > timeout:
                raise TimeoutError(f"chunk {after} never appeared")
            time.sleep(0.005)
        time.sleep(delay)
        if p.poll() is None:
            os.kill(p.pid, signal.SIGKILL)
        return p.wait(timeout=60)
    finally:
        if p.poll() is None:
            os.kill(p.pid, signal.SIGKILL)
            p.wait()


def same_files(a: Path, b: Path) -> list[str]:
    """The final sweep files that differ (byte for byte) between two output folders."""
    return [f for f in SWEEP_FILES if not (a / f).exists() or not (b / f).exists() or (a / f).read_bytes() != (b / f).read_bytes()]


def finished_samples(out: Path) -> int:
    """Samples in valid chunk files of a sweep folder (what a kill must not lose)."""
    import json

    import numpy as np

    from jaxfin._study.chunks import read_chunk

    manifest = json.loads((out / "manifest.json").read_text())
    n, c = manifest["n_samples"], manifest["chunk_size"]
    total = 0
    for k in range(manifest["n_chunks"]):
        idx = np.arange(k * c, min((k + 1) * c, n))
        expected = np.concatenate([[-1], idx]) if k == 0 else idx
        if read_chunk(out / "chunks" / f"chunk_{k:06d}.bin", manifest["config_hash"], expected) is not None:
            total += idx.size
    return total
