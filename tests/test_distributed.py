"""Multi-process runs (jax.distributed, gloo on CPU): real processes on 127.0.0.1.

- Importing jaxfin and building the CLI parser initialize no JAX backend (else
  `jax.distributed.initialize` refuses to run).
- Bad or missing distributed flags: one line, exit 2, before anything starts.
- A sweep over 3 processes loses one (killed after chunk 1): the others stop with exit 3
  and a one-line error, the finished chunks stay; `--resume` over 2 fresh processes
  completes, and the files (chunks from 3 and from 2 processes) are byte-identical to the
  single-process run.
- A 2-step tuning over 2 processes (`--distributed` with the environment `srun` sets: JAX's
  SLURM detection) and over 2 local devices of one process gives the single-process gains to
  rtol 1e-10. (A 3-process tuning also matches, by hand; on 2 shared cores the suite runs
  3 processes for the sweep only.)

Every process is a `python -m jaxfin` subprocess with a timeout, so a hang fails the test.
Jobs run concurrently (the cost is one compilation per process) to keep the wall time low;
the sweep's processes share one compilation through a persistent cache of the test's own.
"""

import json
import os
import socket
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
TIMEOUT = 540  # s, per job: generous for a shared 2-core machine; a hang fails the test
SWEEP_FILES = ("samples.csv", "samples.parquet", "summary.json", "envelope.png", "histograms.png", "trajectories.npz")

SWEEP_TOML = textwrap.dedent(
    """
    [beam]
    n_elements = 2

    [simulation]
    T = 1.0
    n_save = 11

    [uncertain]
    zeta = { dist = "uniform", low = 0.003, high = 0.008 }
    p_a = { dist = "uniform", low = 0.0, high = 1.5 }
    """
)
# N = 7 in chunks of 2: 4 chunks (chunk 0 also holds the nominal), each one microbatch.
SWEEP_ARGS = ["--n-samples", "7", "--chunk-size", "2", "--batch-size", "2", "--n-traj", "11", "--seed", "3",
              "--save-trajectories", "--progress", "never", "--table", "both"]

TUNE_TOML = textwrap.dedent(
    """
    [beam]
    n_elements = 2

    [simulation]
    rtol = 1e-8
    atol = 1e-10
    max_steps = 20000

    [uncertain]
    zeta = { dist = "uniform", rel_low = -0.2, rel_high = 0.2 }
    J_f = { dist = "uniform", rel_low = -0.1, rel_high = 0.1 }

    [tune]
    steps = 2
    n_samples = 2
    n_val = 2
    n_calib = 4
    T = 0.3
    n_save = 31
    solver = "Tsit5"
    learning_rate = 0.2
    """
)

# A process of the sweep that kills itself (SIGKILL, no clean-up) once chunk `DIE_AT` is done.
DIE = textwrap.dedent(
    """
    import os, signal, sys
    import jaxfin._sweep as S
    from jaxfin._cli import main
    die_at, argv = int(sys.argv[1]), sys.argv[2:]
    orig = S.sweep
    def sweep(*a, **k):
        def on_chunk(k_done, n):
            if k_done == die_at:
                os.kill(os.getpid(), signal.SIGKILL)
        return orig(*a, on_chunk=on_chunk, **k)
    S.sweep = sweep
    sys.exit(main(argv))
    """
)


def _env(**extra):
    # No cluster settings of the machine running the tests (a CI job under SLURM) leak in.
    env = {k: v for k, v in os.environ.items()
           if k not in ("XLA_FLAGS", "JAX_COORDINATOR_ADDRESS") and not k.startswith(("SLURM_", "OMPI_", "PMI_"))}
    env.update(PYTHONPATH=str(ROOT) + os.pathsep + env.get("PYTHONPATH", ""), JAX_PLATFORMS="cpu", MPLBACKEND="Agg")
    env.update(extra)
    return env


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _slurm_env(k: int) -> dict:
    """What `srun` sets for k tasks on one node (task ids added per process), for JAX's SLURM
    detection: the coordinator is the first node of SLURM_STEP_NODELIST, its port
    61440 + (job id mod 4096), so the job id picks a free port."""
    port = next(p for p in np.random.default_rng().permutation(np.arange(61440, 65536)) if _port_is_free(int(p)))
    return {"SLURM_JOB_ID": str(int(port) - 61440), "SLURM_STEP_NODELIST": "127.0.0.1", "SLURM_NTASKS": str(k),
            "SLURM_STEP_NUM_NODES": "1"}


def _port_is_free(port: int) -> bool:
    with socket.socket() as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


class _Job:
    """One command in K processes (the distributed flags appended; `slurm`: `--distributed`
    with srun's environment instead), or in one plain process."""

    def __init__(self, args, k=None, *, die=None, env=None, cwd=None, slurm=False):
        self.procs = []
        flags = [] if k is None else ["--coordinator-address", f"127.0.0.1:{_free_port()}", "--num-processes", str(k)]
        slurm_env = _slurm_env(k) if slurm else None
        for i in range(k or 1):
            argv = [*args, *flags, *(["--process-id", str(i)] if k is not None else [])]
            proc_env = env or _env()
            if slurm:
                argv = [*args, "--distributed"]
                proc_env = {**proc_env, **slurm_env, "SLURM_PROCID": str(i), "SLURM_LOCALID": str(i)}
            cmd = [sys.executable, "-m", "jaxfin", *argv]
            if die is not None and i == die[0]:
                cmd = [sys.executable, "-c", DIE, str(die[1]), *argv]
            self.procs.append(
                subprocess.Popen(cmd, env=proc_env, cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            )

    def wait(self):
        """[(returncode, stdout, stderr)] per process; kills all and fails on a timeout."""
        out = []
        try:
            for p in self.procs:
                so, se = p.communicate(timeout=TIMEOUT)
                out.append((p.returncode, so, se))
        except subprocess.TimeoutExpired:
            for p in self.procs:
                p.kill()
            pytest.fail(f"a process did not finish within {TIMEOUT} s (hang)")
        return out


def _ok(results):
    for rc, so, se in results:
        assert rc == 0, se[-3000:]


def test_import_and_parser_initialize_no_backend():
    code = (
        "import jax, jaxfin, jaxfin._sweep, jaxfin._tune\n"
        "from jaxfin._cli import build_parser\n"
        "build_parser()\n"
        f"jax.distributed.initialize('127.0.0.1:{_free_port()}', 1, 0)\n"  # refuses once a backend is up
        "print(jax.process_count())\n"
    )
    r = subprocess.run([sys.executable, "-c", code], env=_env(), capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split()[-1] == "1"


@pytest.mark.parametrize(
    "flags, words",
    [
        (["--num-processes", "2"], ["--coordinator-address", "--process-id", "missing"]),
        (["--coordinator-address", "127.0.0.1:1234", "--num-processes", "2", "--process-id", "2"], ["--process-id = 2", "[0, 1]"]),
        (["--coordinator-address", "127.0.0.1", "--num-processes", "2", "--process-id", "0"], ["--coordinator-address", "HOST:PORT"]),
        (["--coordinator-address", "127.0.0.1:1234", "--num-processes", "0", "--process-id", "0"], ["--num-processes = 0"]),
        (["--num-processes", "two"], ["--num-processes", "invalid int value"]),
    ],
)
def test_bad_distributed_flags_exit_2_with_one_line(tmp_path, capsys, flags, words):
    from jaxfin._cli import main

    cfg = tmp_path / "s.toml"
    cfg.write_text(SWEEP_TOML)
    for command in (["sweep", "--config", str(cfg), "--n-samples", "2", "--out", str(tmp_path / "o")],
                    ["tune", "--config", str(cfg), "--out", str(tmp_path / "t")]):
        capsys.readouterr()
        try:
            rc = main([*command, *flags])
        except SystemExit as e:  # argparse
            rc = e.code
        err = capsys.readouterr().err
        assert rc == 2, err
        assert len(err.strip().splitlines()) == 1, err
        for w in words:
            assert w in err, err
    assert not (tmp_path / "o").exists() and not (tmp_path / "t").exists()


def test_distributed_alone_without_a_cluster_exits_2(tmp_path):
    cfg = tmp_path / "s.toml"
    cfg.write_text(SWEEP_TOML)
    env = _env()  # no cluster variables
    r = subprocess.run([sys.executable, "-m", "jaxfin", "sweep", "--config", str(cfg), "--n-samples", "2",
                        "--out", str(tmp_path / "o"), "--distributed"], env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, r.stderr
    assert "--distributed" in r.stderr and "--coordinator-address" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1, r.stderr


def test_sweep_across_processes_is_byte_identical_and_survives_a_kill(tmp_path):
    """3 processes, one killed after chunk 1; then --resume over 2 processes. The final
    files hold chunks computed by 3 processes and by 2: both must match 1 process."""
    cfg = tmp_path / "sweep.toml"
    cfg.write_text(SWEEP_TOML)
    # Relative paths, run from tmp_path: the figures' titles name the config as given.
    args = ["sweep", "--config", "sweep.toml", *SWEEP_ARGS]
    # Every process runs the same single-device program: the single run compiles it into a
    # compilation cache of this test's own, and the five processes after it load it from there.
    env = _env(JAX_COMPILATION_CACHE_DIR=str(tmp_path / "xla-cache"), JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
               JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0")
    _ok(_Job([*args, "--out", "single"], cwd=tmp_path, env=env).wait())
    killed = _Job([*args, "--out", "multi"], 3, die=(2, 1), cwd=tmp_path, env=env)  # process 2 dies after chunk 1
    results = killed.wait()
    assert results[2][0] == -9  # SIGKILL
    for rc, so, se in results[:2]:  # the others stop with a clear one-line error, exit 3
        assert rc == 3, se[-3000:]
        line = se.strip().splitlines()[-1]
        assert line.startswith("jaxfin sweep: error: another process stopped") and "--resume" in line, se[-3000:]
    multi = tmp_path / "multi"
    assert (multi / "chunks" / "chunk_000000.bin").exists()  # finished chunks stay
    assert not (multi / "samples.csv").exists()
    resumed = _Job([*args, "--out", "multi", "--resume"], 2, cwd=tmp_path, env=env).wait()
    _ok(resumed)
    assert "finished chunk(s) reused" in resumed[0][1]
    assert [l for l in resumed[1][1].splitlines() if not l.startswith("[Gloo]")] == []  # only process 0 reports
    for f in SWEEP_FILES:
        assert (multi / f).read_bytes() == (tmp_path / "single" / f).read_bytes(), f


def test_tuning_across_processes_and_devices_matches_single_process(tmp_path):
    cfg = tmp_path / "tune.toml"
    cfg.write_text(TUNE_TOML)
    args = lambda out: ["tune", "--config", str(cfg), "--out", str(tmp_path / out)]
    # Two processes of two devices each (4 devices: 2 samples and their padding), by the README's
    # srun recipe: processes and devices in one job, one compile fewer on the 2 shared cores.
    jobs = {
        "single": _Job(args("single")),
        "two_processes": _Job(args("two_processes"), 2, slurm=True,
                              env=_env(XLA_FLAGS="--xla_force_host_platform_device_count=2")),
    }
    results = {name: job.wait() for name, job in jobs.items()}
    for r in results.values():
        _ok(r)
    ref = json.loads((tmp_path / "single" / "tune.json").read_text())
    assert len(ref["loss_per_step"]) == 2 and ref["failed_per_step"] == [0, 0]
    # (3 processes, with a padded lane, are exercised by the sweep test: on 2 shared cores the
    # suite cannot afford 7 concurrent tuning compiles.)
    for name in ("two_processes",):
        got = json.loads((tmp_path / name / "tune.json").read_text())
        for key in ("initial", "tuned"):
            np.testing.assert_allclose(got[key]["mu"], ref[key]["mu"], rtol=1e-10, err_msg=f"{name} {key}")
            np.testing.assert_allclose(got[key]["Gamma_diag"], ref[key]["Gamma_diag"], rtol=1e-10, err_msg=f"{name} {key}")
        np.testing.assert_allclose(got["loss_per_step"], ref["loss_per_step"], rtol=1e-10, err_msg=name)
        assert got["failed_per_step"] == [0, 0], name
        for when in ("before", "after"):
            np.testing.assert_allclose(got["validation"][when]["loss"], ref["validation"][when]["loss"], rtol=1e-10)
    # Only process 0 reports.
    for rc, so, se in results["two_processes"][1:]:
        assert "mu_max" not in so
