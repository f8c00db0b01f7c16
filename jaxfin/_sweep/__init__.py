"""Monte Carlo robustness sweeps: batched, chunked, sharded across devices, resumable.

**The batched path.** Per sample: draw the uncertain parameters (`_distributions`), map
them into the scenario with `eqx.tree_at`, then FE assembly → modal model → SPR
certificate → closed-loop solve (`throw=False`) → metrics. That function is `vmap`ped over
a *microbatch* of `batch_size` samples per device, and every device runs that same
compiled program on its own microbatch (`jaxfin._study.device.DeviceBatches`). Each device runs its own solver loop;
there are no collectives in the time loop. Only the metrics and coarse θ(t), u(t) (on `n_traj` points)
leave the device.

**Status per sample** (`Status`, its words `STATUS`, column `status`; precedence top to bottom):
- `invalid_sample`: a drawn value is outside its parameter's valid range (e.g. E_b ≤ 0).
- `unstable_plant`: some modal ω² ≤ 0 (p_a overwhelms the stiffness).
- `diverged`: the closed loop blew up: a signal crossed the divergence bound
  (`ClosedLoop.diverged`: |θ| > 1 rad or |u_cmd| > 1e6 V) and the solve stopped there.
- `solver_failed`: the solver returned a failure code (max_steps exhausted, step size collapsed).
- `nonfinite`: the solve "succeeded" but a metric or the trajectory is not finite.
- `spr_violated`: the run is fine but the SPR certificate fails (μ ≥ μ*, or some
  c₀ᵢb₁ᵢ ≤ 0): the adaptive law's stability proof does not cover it.
- `ok`.
Invalid and unstable samples are not integrated as drawn: the nominal scenario is
integrated in their place (so one diverging lane cannot stall its microbatch) and their
metrics are NaN. The metrics of `diverged` / `solver_failed` / `nonfinite` samples are NaN too. The
summary statistics skip all of them, so no NaN reaches a percentile.

**Chunks, files and resume.** Samples are processed in chunks of `chunk_size` (the unit
of checkpointing and of host memory). With `out=DIR`, each finished chunk is written to
`DIR/chunks/chunk_<k>.bin` atomically (temporary file, fsync, rename) with a SHA-256 of
its payload in the header. `DIR/manifest.json` records the config hash (scenario,
`[uncertain]`, seed, N, batch size, coarse grid, jaxfin version), the seed, N and the
chunk size. `resume=True` verifies every chunk (checksum, config hash, index range),
keeps the good ones and recomputes missing, partial or corrupt ones; it refuses a
directory made by a different config. A non-empty `DIR` needs `resume=True` or
`force=True` (which deletes the previous sweep's files there, nothing else).

**Determinism.** Sample i's parameters depend only on (seed, i). Its computation runs in
a microbatch of exactly `batch_size` lanes whatever the chunk size and device count, and a
lane's result does not depend on its neighbours, so the final files — `samples.csv`,
`summary.json`, `envelope.png`, `histograms.png`, `trajectories.npz` — are byte-identical
for any chunk size, any number of devices and any interruption/resume (same machine type,
same `batch_size`; a different `batch_size` changes results only by rounding). They hold
no timestamps. `samples.parquet` holds the same values for any chunk size (its row groups,
one per chunk, follow the chunk size). `manifest.json` and `chunks/` describe how the run
was made.

**Devices and hosts.** All of `jax.devices()` are used (or `devices=`). On one host with
CPUs only, `XLA_FLAGS=--xla_force_host_platform_device_count=K` splits the CPU into K
devices (one solver loop per core). Across processes or hosts, join them first with
`jaxfin._distributed.initialize` (the CLI's `--distributed` or `--coordinator-address`,
`--num-processes`, `--process-id`) and run the same sweep in every process: every process
computes the microbatch slices of its own devices, results are all-gathered, and only process
0 writes to `out` (it broadcasts the chunk size and the finished chunks of a resume to the
others). A lost process makes the others raise `jaxfin._distributed.ProcessLostError` at
their next collective.

**Memory.** With `out`, the chunks on disk are the result: the loop holds one chunk, and
the final files are built in streaming passes over the chunks (`stream`: a column of 8
bytes per sample at a time for the statistics, a block of time points of θ/u per pass for
the exact envelope percentiles, chunk by chunk for the tables), so host memory is flat in N
up to those columns (8 MB each at N = 10⁶) and the 128 MiB envelope block. `sweep()`
returns a lazy `SweepView` of the directory. Without `out`, every row is kept in memory
(`SweepResult`, (2·n_traj + 30)·8 bytes per sample, ≈ 1.9 kB). Device memory: one
microbatch (default size per platform, `BATCH_SIZE_BY_PLATFORM`).

**Progress and Ctrl-C.** A tqdm bar on a terminal, a line every 30 s or 5 % otherwise; after
the first microbatch that follows compilation, the measured rate and the estimated time and
disk use. Ctrl-C raises `SweepInterrupted` at the next microbatch, chunk or final file (a
`jaxfin._interrupt` handler remembers a SIGINT that Python swallowed in a gc callback), saying
how many samples and chunks are kept.

**Layout.** The study layer (`jaxfin._study`) holds what the sweep shares with the other
studies: the `Status` codes (`status`), the per-sample computation (`evaluate.evaluate_params`),
the per-device dispatch (`device.DeviceBatches`), the chunk format and the config hash
(`chunks`) and the sweep file reader (`inputs.load_sweep_config`). Here: `engine`: the sweep's
`_Engine` over sample indices. `result`: `SweepResult`, `RunStats` and the summary statistics.
`store`: the manifest and resume. `stream`: `SweepView` and the streamed final files. `api`:
`sweep()`, the default
ensemble (`DEFAULT_SWEEP_UNCERTAIN`) and the final files (the figures are `jaxfin._plot.sweep`; every file is written
by `jaxfin._io`).
"""

from .._study.device import DeviceBatches
from .._study.evaluate import evaluate_params
from .._study.inputs import load_sweep_config
from .._study.status import DIVERGED, INVALID, NONFINITE, OK, SOLVER_FAILED, SPR_VIOLATED, STATUS, UNSTABLE, Status
from .api import DEFAULT_SWEEP_UNCERTAIN, SweepInterrupted, default_batch_size, sweep, write_outputs
from .engine import BATCH_SIZE_BY_PLATFORM, DEFAULT_BATCH_SIZE, _Engine, _one_sample, _run_on_one_device
from .result import ENVELOPE_PERCENTILES, FLAG_COLUMNS, PERCENTILES, RunStats, SweepResult, _from_chunks, _metric_stats, _stats, _summary
from .stream import CSV_MAX_SAMPLES, TABLE_FORMATS, SweepView, table_files
from .store import FINAL_FILES, FORMAT, _config_difference

# The name the README and earlier releases use for the sweep's default ensemble.
DEFAULT_UNCERTAIN = DEFAULT_SWEEP_UNCERTAIN

__all__ = [
    "DEFAULT_BATCH_SIZE", "DEFAULT_SWEEP_UNCERTAIN", "DEFAULT_UNCERTAIN", "FINAL_FILES", "FORMAT", "INVALID", "NONFINITE", "OK",
    "PERCENTILES", "RunStats", "DIVERGED", "SweepInterrupted", "SweepView", "SOLVER_FAILED", "SPR_VIOLATED", "STATUS", "Status",
    "SweepResult", "UNSTABLE", "DeviceBatches",
    "evaluate_params", "load_sweep_config", "sweep", "write_outputs",
]
