"""`sweep()`, the sweep file (`load_sweep_config`), the default ensemble and the final files."""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Callable

import jax
import numpy as np

from .. import _distributed as _dist, _interrupt
from .._distributions import UncertainSpec, parse_uncertain
from .._io import atomic_write_bytes, json_bytes, read_scenario_tables
from .._plot.sweep import plot_envelope, plot_histograms
from .._progress import Progress, fmt_bytes
from .._scenario import Scenario
from .._study import chunks as chunk_format
from .._study.chunks import chunk_indices, chunk_path, config_hash as hash_config
from .._study.inputs import load_sweep_config
from .._validate import check_int, warn
from .engine import BATCH_SIZE_BY_PLATFORM, DEFAULT_BATCH_SIZE, _Engine
from .result import RunStats, SweepResult, _from_chunks
from .stream import SweepView, import_pyarrow, table_files, write_csv, write_parquet, write_trajectories
from .store import _open_out, _prepare_out, _read_manifest, _share_plan

# The ensemble of `jaxfin sweep` without --config (the paper's scenario; the same table as
# examples/sweep_paper.toml): modal damping 0.3 … 0.8 %, the CFD moment slope and offset
# ±10 % (1σ), the substrate modulus ±5 % (1σ, truncated at ±15 %).
DEFAULT_SWEEP_UNCERTAIN = {
    "zeta": {"dist": "uniform", "low": 0.003, "high": 0.008},
    "p_a": {"dist": "normal", "rel_std": 0.10},
    "m_a0": {"dist": "normal", "rel_std": 0.10},
    "E_b": {"dist": "truncnormal", "rel_std": 0.05, "rel_low": -0.15, "rel_high": 0.15},
}




def write_outputs(r: SweepView, out: str | os.PathLike, *, save_trajectories: bool = False, title: str = "",
                  table: str = "auto") -> None:
    """Write the final files of the sweep in `out` from its chunks, in streaming passes
    (`stream`): the samples table (`table`: "auto" = samples.csv up to
    `stream.CSV_MAX_SAMPLES` samples, samples.parquet above; "csv", "parquet", "both"),
    summary.json, envelope.png, histograms.png (and trajectories.npz)."""
    out = Path(out)
    for name in table_files(table, r.n_samples):
        (write_csv if name == "samples.csv" else write_parquet)(r, out / name)
        _interrupt.check()
    atomic_write_bytes(out / "summary.json", json_bytes(r.summary(), sort_keys=True))
    _interrupt.check()
    atomic_write_bytes(out / "envelope.png", plot_envelope(r, title))
    _interrupt.check()
    atomic_write_bytes(out / "histograms.png", plot_histograms(r, title))
    _interrupt.check()
    if save_trajectories:
        write_trajectories(r, out / "trajectories.npz")


class SweepInterrupted(KeyboardInterrupt):
    """Ctrl-C during a sweep; its message says what was kept and how to go on."""


def default_batch_size(devices) -> int:
    """The microbatch per device for these devices' platform (`BATCH_SIZE_BY_PLATFORM`)."""
    platform = devices[0].platform if devices else "cpu"
    return BATCH_SIZE_BY_PLATFORM.get(platform, DEFAULT_BATCH_SIZE)


def sweep(
    config: str | os.PathLike | Scenario,
    uncertain: dict | UncertainSpec | None = None,
    *,
    n_samples: int | None = None,
    seed: int | None = None,
    chunk_size: int | None = None,
    batch_size: int | None = None,
    n_traj: int | None = None,
    out: str | os.PathLike | None = None,
    resume: bool = False,
    force: bool = False,
    save_trajectories: bool = False,
    devices=None,
    progress: bool | None = None,
    on_chunk: Callable[[int, int], None] | None = None,
    title: str = "",
    job_config: str | os.PathLike | None = None,
    table: str = "auto",
) -> SweepResult | SweepView:
    """Run a Monte Carlo sweep and return the table as numpy arrays.

    **Arguments:**
    - `config`: a sweep TOML file (scenario tables + `[uncertain]`), or a `Scenario`.
    - `uncertain`: the `[uncertain]` table as a dict (or a parsed `UncertainSpec`); required
      with a `Scenario`, and overrides the file's table when given with a path.
    - `n_samples`: N ≥ 1 samples, indices 0 … N−1 (< 2³²); required unless resuming.
    - `seed`: the one seed all samples derive from (integer ≥ 0; default 0).
    - `chunk_size`: samples per checkpointed chunk (default 256).
    - `batch_size`: samples vmapped together per device (default `default_batch_size(devices)`:
      256 on CPU, 2048 on GPU/TPU, `BATCH_SIZE_BY_PLATFORM`; part of the config).
    - `n_traj`: points of the coarse θ(t), u(t) grid kept per sample (≥ 2; default 101).
    On resume every one of these five left out (None) is taken from the manifest, and one
    given must equal the manifest's (else a `ValueError` naming it).
    - `out`: a directory to write chunks and the final files to (in streaming passes over the
      chunks, `jaxfin._sweep.stream`); `None` keeps all in memory.
    - `resume`, `force`: see the module docs. `save_trajectories`: also write trajectories.npz.
    - `devices`: the devices to shard over (default `jax.devices()`).
    - `progress`: True: a progress bar on stderr; False: silent; None (default): a bar on a
      terminal, else a progress line every 30 s or 5 % (a batch job's log). Either way the
      measured rate and the estimated time and disk use are printed after the first
      microbatch that follows compilation.
    - `on_chunk(k, n_done)`: called after chunk k is finished (and written).
    - `job_config`: the config path recorded in the job marker (default: `config` if a path).

    - `table`: the per-sample table, "auto" (samples.csv up to 100 000 samples, samples.parquet
      above), "csv", "parquet" (needs pyarrow, `jaxfin[parquet]`) or "both".

    **Returns:** without `out`, a `SweepResult` (every row in memory); with `out`, a
    `SweepView` of the directory (the chunks on disk are the result, read lazily: memory
    stays flat in N). Both have `run_stats` (timing and resume statistics). In a
    multi-process run, the other processes get the view where they share the directory's
    file system, else None.

    **Raises:** `SweepInterrupted` (a `KeyboardInterrupt`) on Ctrl-C, saying how many
    samples and chunks were kept.

    **Raises:** `ValueError` / `TypeError` for bad inputs (before any compilation);
    `FileExistsError` for a non-empty `out` without `resume`/`force`; `ValueError` when
    `resume` meets a different config.
    """
    if isinstance(config, Scenario):
        if uncertain is None:
            raise TypeError("sweep(scenario, uncertain): with a Scenario, give the uncertain table as `uncertain=`")
        scenario = config
        spec = uncertain if isinstance(uncertain, UncertainSpec) else parse_uncertain(uncertain, scenario)
    elif isinstance(config, (str, os.PathLike)):
        if uncertain is None:
            scenario, spec = load_sweep_config(config)
        else:
            scenario, _ = read_scenario_tables(config, extra_tables=("uncertain",))
            spec = uncertain if isinstance(uncertain, UncertainSpec) else parse_uncertain(uncertain, scenario)
    else:
        raise TypeError(f"config = {config!r} is invalid: must be a sweep TOML path or a jaxfin.Scenario")
    if job_config is None and isinstance(config, (str, os.PathLike)):
        job_config = config
    job_config = str(Path(job_config).resolve()) if job_config is not None else None
    for name, v in (("resume", resume), ("force", force), ("save_trajectories", save_trajectories)):
        if not isinstance(v, bool):
            raise TypeError(f"{name} = {v!r} is invalid: must be True or False")
    # Bad values are errors before anything in `out` is touched.
    for name, v, low, high in (("n_samples", n_samples, 1, 2**32 - 1), ("seed", seed, 0, 2**63 - 1),
                               ("batch_size", batch_size, 1, 1 << 20), ("n_traj", n_traj, 2, 100_000),
                               ("chunk_size", chunk_size, 1, None)):
        if v is not None:
            check_int(name, v, low=low, high=high)
    out_path = Path(out) if out is not None else None
    writer = _dist.is_writer()
    old = None
    if out_path is not None and (writer or resume):
        # Only process 0 checks and cleans the directory; the others (resuming) read its
        # manifest for the settings left out.
        old = _prepare_out(out_path, resume=resume, force=force) if writer else _read_manifest(out_path)
    # The fixed settings of a sweep: on resume, each one left out is the manifest's, and
    # each one given must equal it.
    given = {"n_samples": n_samples, "seed": seed, "batch_size": batch_size, "n_traj": n_traj, "chunk_size": chunk_size}
    if old is not None:
        for name, v in given.items():
            if name not in old:
                continue
            if v is None:
                given[name] = old[name]
            elif v != old[name]:
                flag = "--" + name.replace("_", "-")
                raise ValueError(
                    f"cannot resume in {str(out_path)!r}: {name} = {v} differs from the {old[name]} this sweep was "
                    f"started with; leave {flag} out (resume takes it from the manifest) or give {old[name]}"
                )
    devices = list(jax.devices() if devices is None else devices)
    if not devices:
        raise ValueError("devices is empty: give at least one jax device")
    defaults = {"seed": 0, "batch_size": default_batch_size(devices), "n_traj": 101}
    for name, v in defaults.items():
        if given[name] is None:
            given[name] = v
    if given["n_samples"] is None:
        raise TypeError("n_samples is required (except on resume, which takes it from the manifest)")
    n_samples, seed, batch_size, n_traj, chunk_size = (given[k] for k in ("n_samples", "seed", "batch_size", "n_traj", "chunk_size"))
    check_int("n_samples", n_samples, low=1, high=2**32 - 1)
    check_int("seed", seed, low=0, high=2**63 - 1)
    check_int("batch_size", batch_size, low=1, high=1 << 20)
    check_int("n_traj", n_traj, low=2, high=100_000)
    if chunk_size is not None:
        check_int("chunk_size", chunk_size, low=1)
    table_files(table, n_samples)  # a bad `table` is an error before any work
    if out_path is not None and writer and "samples.parquet" in table_files(table, n_samples):
        import_pyarrow()
    config_hash, config_dict = hash_config(
        scenario, spec, seed=seed, n_samples=n_samples, batch_size=batch_size, n_traj=n_traj
    )
    nominal_cert = scenario.spr()
    if not bool(nominal_cert.stable):
        warn("the nominal plant is unstable: unstable samples will be integrated at full cost (no stable stand-in)")

    reused: dict[int, dict] = {}
    n_recomputed = 0
    error = None
    if writer and out_path is not None:
        # A Ctrl-C from here on, wherever it lands, is reported from what the directory holds.
        _interrupt.finished(lambda: _kept_message(out_path))
    if writer:
        try:
            chunk_size, reused, n_recomputed = _open_out(
                out_path, old, chunk_size=chunk_size, n_samples=n_samples, config_hash=config_hash,
                config_dict=config_dict, seed=seed, batch_size=batch_size, n_traj=n_traj, job_config=job_config,
            )
        except (ValueError, TypeError, OSError) as e:
            if not _dist.is_multiprocess():
                raise
            error = e
    if _dist.is_multiprocess():
        chunk_size, reused, n_recomputed, message = _share_plan(chunk_size, reused, n_recomputed, error, config_hash)
        if error is not None:
            raise error
        if message is not None:
            raise ValueError(f"process 0 stopped the sweep: {message}")
    n_chunks = -(-n_samples // chunk_size)

    engine = _Engine(scenario, spec, seed, n_traj, batch_size, devices)
    keep = out_path is None  # in memory: every chunk is kept; with `out`, the chunks on disk are the result
    chunks: list[dict] = []
    reused_sizes = [int(np.sum(chunk_indices(k, chunk_size, n_samples) >= 0)) for k in reused]
    n_reused, n_skipped = len(reused), sum(reused_sizes)
    n_done = n_skipped
    t_start = time.perf_counter()
    bar = Progress(n_samples, label="sweep", unit="samples", enabled=progress if writer else False,
                   initial=n_skipped, announce=False)
    estimate = _Estimate(bar, n_samples, n_skipped, engine.batches.width, len(devices), out_path)
    try:
        with bar:
            for k in range(n_chunks):
                expected = chunk_indices(k, chunk_size, n_samples)
                idx = expected[expected >= 0]
                if k not in reused:
                    try:
                        arrays = {"index": expected, **estimate.run(engine, expected)}
                    except _dist.ProcessLostError as e:
                        kept = f"the finished chunks are kept in {str(out_path)!r}: " if out_path is not None else ""
                        raise _dist.ProcessLostError(f"{e}; {kept}rerun every process with --resume") from None
                    path = None
                    if out_path is not None and writer:
                        # Through the module, so that a test can wrap `jaxfin._study.chunks.write_chunk`.
                        path = chunk_path(out_path, k)
                        chunk_format.write_chunk(path, arrays, config_hash)
                    bar.update(idx.size)  # after the writing: the rate holds it
                    estimate.chunk_done(path, expected.size)
                    n_done += idx.size
                    if keep:
                        chunks.append(arrays)
                    del arrays
                _interrupt.check()
                if on_chunk is not None:
                    on_chunk(k, int(idx[-1]) + 1)
            elapsed = time.perf_counter() - t_start
            first = estimate.t_compile if estimate.t_compile is not None else float("nan")
            stats = RunStats(elapsed_s=elapsed, samples_computed=n_samples - n_skipped, chunks_reused=n_reused,
                             chunks_recomputed=n_recomputed, n_devices=len(devices), first_microbatch_s=first,
                             samples_per_s=bar.rate)
            if keep:
                t = np.linspace(0.0, float(scenario.options.T), n_traj)
                return _from_chunks(chunks, names=spec.names, t=t, config_hash=config_hash, seed=seed, run_stats=stats)
            if not writer:
                # The other processes of a multi-process run: the directory's view where
                # they share its file system, else None.
                return SweepView(out_path, run_stats=stats) if (out_path / "manifest.json").is_file() else None
            view = SweepView(out_path, run_stats=stats)
            write_outputs(view, out_path, save_trajectories=save_trajectories, title=title, table=table)
            _interrupt.finished(f"interrupted after {n_samples}/{n_samples} samples ({n_chunks} chunk{'s' * (n_chunks != 1)} "
                                f"kept in {str(out_path)!r}); every output is written")
            _interrupt.check()
            return view
    except KeyboardInterrupt:
        if out_path is None:
            raise SweepInterrupted(f"interrupted after {n_done}/{n_samples} samples (nothing is kept without an output "
                                   "directory)") from None
        raise SweepInterrupted(_kept_message(out_path)) from None


def _kept_message(out: Path) -> str:
    """What an interrupted sweep left in `out` (a chunk file is complete or absent: atomic
    renames), read from the directory itself."""
    m = _read_manifest(out)
    if m is None:
        return f"interrupted before the sweep started: nothing is kept in {str(out)!r}"
    n, c, n_chunks = int(m["n_samples"]), int(m["chunk_size"]), int(m["n_chunks"])
    kept = [j for j in range(n_chunks) if chunk_path(out, j).is_file()]
    n_kept = sum(int(np.sum(chunk_indices(j, c, n) >= 0)) for j in kept)
    return (f"interrupted after {n_kept}/{n} samples ({len(kept)} chunk{'s' * (len(kept) != 1)} kept in "
            f"{str(out)!r}); rerun with --resume")


class _Estimate:
    """Times the first microbatch (the compilation and one run: the first computed chunk is
    run in two pieces, the microbatches unchanged) and, once the progress bar has a rate,
    prints it, the estimated time for the rest and the disk use (from the first chunk file's
    size) once, on the progress stream. The rate is the bar's (`Progress.rate`): it counts
    from the end of the first chunk, which holds the compilation and the nominal's extra,
    mostly padded microbatch, so it is the steady cost of a chunk — its microbatches and its
    writing."""

    def __init__(self, bar: Progress, n_samples, n_skipped, width, n_devices, out):
        self.bar, self.width, self.n_devices, self.out = bar, width, n_devices, out
        self.n_samples = n_samples
        self.t_compile = None  # wall time of the first microbatch [s] (compilation and one run)
        self.done = False

    def run(self, engine: _Engine, expected: np.ndarray) -> dict:
        if self.t_compile is not None:
            return engine.run(expected)
        t0 = self.bar.clock()
        first = engine.run(expected[: self.width])
        self.t_compile = self.bar.clock() - t0
        if expected.size <= self.width:
            return first
        _interrupt.check()
        rest = engine.run(expected[self.width :])
        return {k: np.concatenate([first[k], rest[k]]) for k in first}

    def chunk_done(self, path: Path | None, rows: int) -> None:
        """After a chunk is written and counted on the bar: the estimate, once there is a rate."""
        if self.done or not self.bar.measured or self.bar.done >= self.bar.total:
            return
        self.done = True
        disk = ""
        if path is not None:
            size = path.stat().st_size / max(rows, 1) * self.n_samples
            disk = f", about {fmt_bytes(size * 1.3)} on disk (chunks and final files)"
        self.bar.write(self.bar.estimate_line(f" ({self.n_devices} device{'s' * (self.n_devices != 1)}){disk}"))
