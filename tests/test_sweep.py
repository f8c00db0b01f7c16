"""Monte Carlo sweeps: vmap = loop, chunk/device/resume invariance, corruption, bad samples.

One sweep file for all tests, so the batched program compiles once per process: ζ uniform
and p_a uniform over [0, 1.5] N·m/rad, wide enough that about half the samples have
ω₁² ≤ 0 (the tip stiffness is overwhelmed near p_a ≈ 0.74).
"""

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxfin
from jaxfin._distributions import apply_parameters
from jaxfin._metrics import SCALAR_METRICS
from jaxfin._online import simulate_metrics
from jaxfin._sweep import FINAL_FILES, STATUS, load_sweep_config, sweep

N, B = 5, 2
SWEEP_TOML = textwrap.dedent(
    """
    [simulation]
    T = 2.0
    n_save = 21

    [uncertain]
    zeta = { dist = "uniform", low = 0.003, high = 0.008 }
    p_a = { dist = "uniform", low = 0.0, high = 1.5 }
    """
)
KW = dict(n_samples=N, seed=3, batch_size=B, n_traj=11)
FILES = ("samples.csv", "summary.json", "envelope.png", "histograms.png", "trajectories.npz")


@pytest.fixture(scope="module")
def config(tmp_path_factory):
    p = tmp_path_factory.mktemp("cfg") / "sweep.toml"
    p.write_text(SWEEP_TOML)
    return p


@pytest.fixture(scope="module")
def reference(config, tmp_path_factory):
    out = tmp_path_factory.mktemp("ref") / "out"
    r = sweep(config, chunk_size=3, out=out, save_trajectories=True, **KW)
    return out, r


def _same_files(a: Path, b: Path):
    for f in FILES:
        assert (a / f).read_bytes() == (b / f).read_bytes(), f


def test_statuses_and_summary(reference):
    out, r = reference
    names = set(r.status_names.tolist())
    assert "unstable_plant" in names and names & {"ok", "spr_violated"}
    s = json.loads((out / "summary.json").read_text())  # strict JSON: no NaN anywhere
    assert sum(s["status_counts"].values()) == N
    assert s["status_counts"]["unstable_plant"] == int(np.sum(r.status_names == "unstable_plant"))
    for stats in (*s["metrics"].values(), *s["metrics_incl_spr_violated"].values()):
        assert all(v is None or np.isfinite(v) for v in stats.values())
    bad = r.status >= STATUS.index("solver_failed")
    assert np.all(np.isnan(r.metrics["settling_time"][bad]))
    # unstable ⇔ ω₁² ≤ 0 ⇔ SPR certificate unstable
    header = (out / "samples.csv").read_text().splitlines()[0].split(",")
    assert header[:3] == ["index", "zeta", "p_a"] and header[-4:] == ["mu_star", "spr_margin", "spr_ok", "status"]
    assert set(SCALAR_METRICS) <= set(header)
    assert not r.spr_ok[r.status_names == "unstable_plant"].any()


def test_vmap_equals_loop(config, reference):
    _, r = reference
    scenario, _ = load_sweep_config(config)
    done = np.flatnonzero(r.status <= STATUS.index("spr_violated"))
    assert done.size >= 1
    for i in done[:2]:
        # One sample at a time through the public API (no vmap, no sharding, no nominal stand-in).
        sc = apply_parameters(scenario, {k: jnp.asarray(v[i]) for k, v in r.params.items()})
        run = jax.jit(simulate_metrics, static_argnums=1)(sc, r.t.shape[0])
        for k in SCALAR_METRICS:
            np.testing.assert_allclose(r.metrics[k][i], float(getattr(run.metrics, k)), rtol=1e-9, atol=1e-12, err_msg=k)
        assert float(sc.spr().mu_star) == pytest.approx(r.mu_star[i], rel=1e-12)
        np.testing.assert_allclose(r.theta[i], np.asarray(run.theta), rtol=1e-9, atol=1e-14)


def test_chunk_size_invariance_and_in_memory(config, reference, tmp_path):
    ref_out, ref = reference
    r = sweep(config, chunk_size=2, out=tmp_path / "o", save_trajectories=True, **KW)
    _same_files(ref_out, tmp_path / "o")
    for k in ref.metrics:
        np.testing.assert_array_equal(ref.metrics[k], r.metrics[k])


def test_resume_after_interruption_and_corruption(config, reference, tmp_path):
    ref_out, _ = reference
    out = tmp_path / "o"

    class Stop(Exception):
        pass

    def stop_after_first(k, n_done):
        if k == 0:
            raise Stop

    with pytest.raises(Stop):
        sweep(config, chunk_size=2, out=out, save_trajectories=True, on_chunk=stop_after_first, **KW)
    assert (out / "chunks" / "chunk_000000.bin").exists() and not (out / "samples.csv").exists()
    with pytest.raises(FileExistsError, match="not empty.*--resume.*--force"):
        sweep(config, chunk_size=2, out=out, **KW)
    sweep(config, out=out, resume=True, save_trajectories=True, **KW)  # chunk size from the manifest
    _same_files(ref_out, out)
    # Corrupt one chunk (flip a byte) and truncate another: both are recomputed.
    c1, c2 = out / "chunks" / "chunk_000001.bin", out / "chunks" / "chunk_000002.bin"
    data = bytearray(c1.read_bytes())
    data[-10] ^= 0xFF
    c1.write_bytes(bytes(data))
    c2.write_bytes(c2.read_bytes()[:50])
    (out / "samples.csv").unlink()
    st = sweep(config, out=out, resume=True, save_trajectories=True, **KW).run_stats
    assert st.chunks_recomputed == 2 and st.chunks_reused == 1
    _same_files(ref_out, out)
    # A fixed setting given on resume must be the manifest's; the error names it.
    with pytest.raises(ValueError, match="seed = 4 differs from the 3 this sweep was started with"):
        sweep(config, out=out, resume=True, **{**KW, "seed": 4})
    # A different scenario is refused, naming the key (every fixed setting from the manifest).
    other = config.parent / "other.toml"
    other.write_text(SWEEP_TOML.replace("T = 2.0", "T = 3.0"))
    with pytest.raises(ValueError, match=r"different configuration.*scenario simulation\.T"):
        sweep(other, out=out, resume=True)


def test_device_count_invariance(config, reference, tmp_path):
    ref_out, _ = reference
    out = tmp_path / "o2"
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=2", "JAX_PLATFORMS": "cpu"}
    code = (
        "import jax, jaxfin; assert len(jax.devices()) == 2;"
        f"jaxfin.sweep({str(config)!r}, chunk_size=3, out={str(out)!r}, save_trajectories=True, "
        f"n_samples={N}, seed=3, batch_size={B}, n_traj=11)"
    )
    subprocess.run([sys.executable, "-c", code], env=env, check=True, timeout=600)
    _same_files(ref_out, out)


class _Run:
    def __init__(self, returncode, stderr):
        self.returncode, self.stderr = returncode, stderr


@pytest.fixture
def _cli(capsys):
    """`jaxfin sweep ARGS` in-process (the same `main` as the console script)."""
    from jaxfin._cli import main

    def run(*args):
        capsys.readouterr()
        try:
            rc = main(["sweep", *args])
        except SystemExit as e:  # argparse errors
            rc = e.code
        return _Run(rc, capsys.readouterr().err)

    return run


def test_cli_refuses_existing_dir_and_bad_inputs(config, tmp_path, _cli):
    out = tmp_path / "busy"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    p = _cli("--config", str(config), "--n-samples", "2", "--out", str(out))
    assert p.returncode == 2 and "not empty" in p.stderr and "Traceback" not in p.stderr
    assert (out / "notes.txt").read_text() == "mine"
    bad = tmp_path / "bad.toml"
    bad.write_text('[uncertain]\nzeta = { dist = "uniform", low = 0.01, high = 0.002 }\n')
    p = _cli("--config", str(bad), "--n-samples", "2", "--out", str(tmp_path / "x"))
    assert p.returncode == 2 and "uncertain.zeta: low = 0.01 must be < high = 0.002" in p.stderr
    bad.write_text('[uncertain]\nE_bb = { dist = "normal", rel_std = 0.1 }\n')
    p = _cli("--config", str(bad), "--n-samples", "2", "--out", str(tmp_path / "x"))
    assert p.returncode == 2 and "did you mean 'E_b'" in p.stderr
    bad.write_text("[simulation]\nT = 2.0\n")
    p = _cli("--config", str(bad), "--n-samples", "2", "--out", str(tmp_path / "x"))
    assert p.returncode == 2 and "no [uncertain] table" in p.stderr
    p = _cli("--config", str(config), "--n-samples", "2", "--resume", "--force")
    assert p.returncode == 2
    p = _cli("--config", str(tmp_path / "missing.toml"), "--n-samples", "2", "--out", str(tmp_path / "x"))
    assert p.returncode == 2 and "does not exist" in p.stderr
    assert not (tmp_path / "x").exists()


def test_api_bad_arguments(config):
    with pytest.raises(ValueError, match="n_samples = 0 is invalid"):
        sweep(config, n_samples=0)
    with pytest.raises(TypeError, match="n_samples = 2.5 is invalid: must be an integer"):
        sweep(config, n_samples=2.5)
    with pytest.raises(TypeError, match="give the uncertain table"):
        sweep(jaxfin.Scenario.paper(), n_samples=2)


def test_progress_bar():
    import io

    from jaxfin._progress import Progress

    buf = io.StringIO()
    with Progress(10, label="sweep", unit="samples", stream=buf, enabled=True, min_interval=0.0) as bar:
        bar.skip(2)
        bar.update(3)
    text = buf.getvalue()
    assert "5/10 samples" in text and "samples/s" in text and "ETA" in text and text.endswith("\n")
    quiet = io.StringIO()  # not a TTY: silent by default
    with Progress(10, stream=quiet) as bar:
        bar.update(10)
    assert quiet.getvalue() == ""
