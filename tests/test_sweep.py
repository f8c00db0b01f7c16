"""Monte Carlo sweeps: vmap = loop, chunk/device/resume invariance, corruption, bad samples.

One sweep file for all tests, so the batched program compiles once per process: ζ uniform
and p_a uniform over [0, 1.5] N·m/rad, wide enough that about half the samples have
ω₁² ≤ 0 (the tip stiffness is overwhelmed near p_a ≈ 0.74).
"""

import csv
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
from jaxfin._io import json_bytes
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
    r = sweep(config, chunk_size=3, out=out, save_trajectories=True, table="both", **KW)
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
    # One convention for the yes/no columns: True/False, and no value (an empty cell) where
    # the sample has no metrics (was: settled 1.0/0.0/nan, spr_ok True/False).
    rows = list(csv.DictReader((out / "samples.csv").open()))
    finished = [row["status"] in ("ok", "spr_violated") for row in rows]
    assert {row["spr_ok"] for row in rows} <= {"True", "False"}
    assert [row["settled"] in ("True", "False") for row in rows] == finished
    assert all(row["settled"] == "" for row, f in zip(rows, finished) if not f)
    df = jaxfin.load(out).to_pandas()
    assert str(df["settled"].dtype) == str(df["spr_ok"].dtype) == "boolean"
    assert df["settled"].isna().tolist() == [not f for f in finished]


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
    import pandas as pd
    import pyarrow.parquet as pq

    ref_out, ref = reference
    r = sweep(config, chunk_size=2, out=tmp_path / "o", save_trajectories=True, table="both", **KW)
    _same_files(ref_out, tmp_path / "o")
    for k in ref.metrics:
        np.testing.assert_array_equal(ref.metrics[k], r.metrics[k])
    # samples.parquet: one row group per chunk, the same values whatever the chunk size, and
    # the same table as samples.csv (each read in one pandas call).
    assert [pq.ParquetFile(d / "samples.parquet").num_row_groups for d in (ref_out, tmp_path / "o")] == [2, 3]
    a, b = pd.read_parquet(ref_out / "samples.parquet"), pd.read_parquet(tmp_path / "o" / "samples.parquet")
    pd.testing.assert_frame_equal(a, b)
    c = pd.read_csv(ref_out / "samples.csv", dtype={"settled": "boolean", "spr_ok": "boolean"})
    pd.testing.assert_frame_equal(a.astype({"settled": "boolean", "spr_ok": "boolean", "status": object}),
                                  c.astype({"status": object}))
    # In memory (no `out`): the same rows, summary and envelope as streamed from the chunks.
    mem = sweep(config, **KW)
    assert isinstance(mem, jaxfin.SweepResult) and isinstance(ref, jaxfin.SweepView)
    assert json_bytes(mem.summary(), sort_keys=True) == (ref_out / "summary.json").read_bytes()
    np.testing.assert_array_equal(mem.theta, ref.theta)
    for name in ("theta", "u"):  # the streamed envelope, in passes of one time point, = one in-memory call
        want = np.percentile(mem.theta[mem.finished] if name == "theta" else mem.u[mem.finished], [1, 5, 25, 50, 75, 95, 99], axis=0)
        np.testing.assert_array_equal(ref.envelope(block_bytes=1)[name], want)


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


def test_progress_bar_and_log_lines():
    import io

    from jaxfin._progress import Progress

    buf = io.StringIO()  # a bar (tqdm): done/total, rate and the time left
    with Progress(10, label="sweep", unit="samples", stream=buf, enabled=True, initial=2) as bar:
        bar.update(3)
    text = buf.getvalue()
    assert "5/10" in text and "samples/s" in text and "ETA" in text and text.endswith("\n")
    # Not a terminal (a batch job's log): one line per 5 % of the total (interval not reached
    # here), the last one at the end; after the first update, the rate and the estimate.
    log = io.StringIO()
    with Progress(200, label="sweep", unit="samples", stream=log) as bar:
        for _ in range(40):
            bar.update(5)
    lines = log.getvalue().splitlines()
    # The estimate comes after the second update, from the rate since the first (which holds
    # the compilation): issue 28 item 10.
    assert lines[0].startswith("sweep: ") and "estimated" in lines[0] and "remaining 190" in lines[0]
    assert "after the first 5 samples (compilation left out)" in lines[0]
    progress = lines[1:]
    assert len(progress) == 20 and progress[-1].startswith("sweep: 200/200 samples (100 %)")
    assert progress[0].startswith("sweep: 10/200 samples (5 %)") and all("ETA" in l and "samples/s" in l for l in progress)
    log = io.StringIO()  # and every `log_interval_s` seconds whatever the fraction, from the
    with Progress(10**6, stream=log, log_interval_s=0.0, announce=False) as bar:  # second update
        for _ in range(3):
            bar.update(1)
    assert log.getvalue().splitlines()[0].startswith("2/1000000 it (0 %)") and len(log.getvalue().splitlines()) == 2
    quiet = io.StringIO()
    with Progress(10, stream=quiet, enabled=False) as bar:
        bar.update(10)
    assert quiet.getvalue() == ""


# ---------------------------------------------------------------------------------------
# Streaming passes over the chunks on disk (no compilation: a synthetic 10⁴-sample sweep).


def _synthetic_rows(n: int, n_traj: int = 11) -> dict:
    """Rows 0 … n (row 0: the nominal) of every chunk member, with every status, NaN
    metrics for the unfinished rows and some finished rows that never settle."""
    from jaxfin._sweep import SPR_VIOLATED

    rng = np.random.default_rng(0)
    p = np.r_[0.55, 0.25, np.full(len(STATUS) - 2, 0.2 / (len(STATUS) - 2))]  # every status appears
    status = rng.choice(len(STATUS), size=n + 1, p=p).astype(np.int8)
    status[0] = 0
    bad = status > SPR_VIOLATED
    rows = {"index": np.arange(-1, n, dtype=np.int64), "p:zeta": rng.uniform(0.003, 0.008, n + 1),
            "p:p_a": rng.normal(0.5, 0.1, n + 1)}
    for k in SCALAR_METRICS:
        v = rng.integers(0, 2, n + 1).astype(float) if k == "settled" else rng.lognormal(size=n + 1)
        if k in ("settling_time", "rise_time"):
            v[rng.random(n + 1) < 0.2] = np.nan  # never reached
        rows[f"m:{k}"] = np.where(bad, np.nan, v)
    rows.update(mu_star=rng.random(n + 1), spr_margin=rng.normal(size=n + 1), spr_ok=status == 0, status=status,
                num_steps=rng.integers(50, 500, n + 1))
    for name in ("theta", "u"):
        rows[name] = np.where(bad[:, None], np.nan, rng.normal(size=(n + 1, n_traj)))
    return rows


def _synthetic_sweep(out: Path, rows: dict, chunk_size: int) -> Path:
    from jaxfin._study.chunks import chunk_indices, chunk_path, write_chunk

    n = rows["index"].size - 1
    n_chunks = -(-n // chunk_size)
    (out / "chunks").mkdir(parents=True)
    config = {"uncertain": {"zeta": {}, "p_a": {}}, "scenario": {"simulation": {"T": 2.0}}}
    manifest = {"config_hash": "synthetic", "seed": 0, "n_samples": n, "chunk_size": chunk_size, "n_chunks": n_chunks,
                "n_traj": rows["theta"].shape[1], "batch_size": 8, "config": config}
    (out / "manifest.json").write_text(json.dumps(manifest))
    for k in range(n_chunks):
        idx = chunk_indices(k, chunk_size, n) + 1  # row 0 is the nominal (index −1)
        write_chunk(chunk_path(out, k), {name: v[idx] for name, v in rows.items()}, "synthetic")
    return out


def test_streamed_statistics_tables_and_envelope_equal_in_memory(tmp_path, monkeypatch):
    import pandas as pd

    from jaxfin._sweep import SweepView, _from_chunks, _summary
    from jaxfin._sweep import stream

    n = 10_000
    rows = _synthetic_rows(n)
    a = SweepView(_synthetic_sweep(tmp_path / "a", rows, 1000))
    b = SweepView(_synthetic_sweep(tmp_path / "b", rows, 384))
    mem = _from_chunks([rows], names=("zeta", "p_a"), t=a.t, config_hash="synthetic", seed=0)
    # Summary: a column at a time from the chunks = the in-memory computation, byte for byte,
    # whatever the chunk size; the exact percentiles are numpy's over the whole column.
    summary = json_bytes(_summary(mem), sort_keys=True)
    assert json_bytes(_summary(a), sort_keys=True) == summary == json_bytes(_summary(b), sort_keys=True)
    ok = rows["status"][1:] == 0
    x = rows["m:peak_voltage"][1:][ok]
    s = json.loads(summary)
    assert s["metrics"]["peak_voltage"]["p95"] == np.percentile(x, 95) and s["metrics"]["peak_voltage"]["n"] == ok.sum()
    t_fin = rows["m:settling_time"][1:][rows["status"][1:] <= 1]
    assert s["metrics_incl_spr_violated"]["settling_time"]["n_not_reached"] == np.isnan(t_fin).sum()
    # Envelope: exact per-time-point percentiles in passes of a few time points (here 4
    # passes of 3 of the 11 points), equal to one numpy call over all finished rows.
    fin = rows["status"][1:] <= 1
    block = 3 * 2 * 8 * int(fin.sum())
    for view in (a, b):
        env = view.envelope(block_bytes=block)
        for name in ("theta", "u"):
            want = np.percentile(rows[name][1:][fin], [1, 5, 25, 50, 75, 95, 99], axis=0)
            np.testing.assert_array_equal(env[name], want)
    # Tables: samples.csv and trajectories.npz byte-identical across chunk sizes and equal to
    # the whole table; samples.parquet the same values in one row group per chunk.
    for v in (a, b):
        stream.write_csv(v, v.path / "samples.csv")
        stream.write_parquet(v, v.path / "samples.parquet")
        stream.write_trajectories(v, v.path / "trajectories.npz")
    for f in ("samples.csv", "trajectories.npz"):
        assert (a.path / f).read_bytes() == (b.path / f).read_bytes(), f
    with np.load(a.path / "trajectories.npz") as z:
        np.testing.assert_array_equal(z["theta"], rows["theta"][1:])
        np.testing.assert_array_equal(z["nominal_u"], rows["u"][0])
    pa_, pb = pd.read_parquet(a.path / "samples.parquet"), pd.read_parquet(b.path / "samples.parquet")
    pd.testing.assert_frame_equal(pa_, pb)
    np.testing.assert_array_equal(pa_["ise_theta"].to_numpy(), rows["m:ise_theta"][1:])
    assert pa_["settled"].isna().tolist() == (rows["status"][1:] > 1).tolist()
    # jaxfin.load: a lazy view; opening it and reading two columns from the Parquet table
    # reads no chunk at all.
    (a.path / "samples.csv").unlink()
    (a.path / "summary.json").write_bytes(summary)

    def no_chunk_reads(*args, **kw):
        raise AssertionError("a chunk was read")

    monkeypatch.setattr(stream.ChunkStore, "members", no_chunk_reads)
    monkeypatch.setattr(stream.ChunkStore, "read", no_chunk_reads)
    view = jaxfin.load(a.path)
    df = view.to_pandas(columns=["index", "peak_voltage"])
    assert list(df.columns) == ["index", "peak_voltage"] and len(df) == n
    np.testing.assert_array_equal(df["peak_voltage"].to_numpy(), rows["m:peak_voltage"][1:])
    assert view.summary() == json.loads(summary)
    # An unfinished directory (a chunk missing) is refused with the resume command.
    (b.path / "summary.json").write_bytes(summary)
    (b.path / "chunks" / "chunk_000003.bin").unlink()
    with pytest.raises(ValueError, match=r"unfinished sweep \(1 of its 27 chunks are missing\).*--resume"):
        jaxfin.load(b.path)
