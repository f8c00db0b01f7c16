"""`jaxfin sweep`: a Monte Carlo robustness sweep over a scenario's uncertain parameters."""

from __future__ import annotations

from .._sweep.engine import BATCH_SIZE_BY_PLATFORM
from ._common import (
    DEFAULT_STUDY,
    add_config,
    add_distributed,
    add_horizon,
    add_solver,
    load_cli_study,
    start_distributed,
    with_horizon,
    with_solver,
)
from ._types import nonneg_int, positive_int


def add_parser(sub):
    p = sub.add_parser(
        "sweep",
        help="Monte Carlo robustness sweep over uncertain parameters",
        description="Sample the [uncertain] table of a sweep file (a scenario TOML plus [uncertain]), simulate every "
        "sample (batched, sharded over all devices) and write samples.csv, summary.json, envelope.png, "
        "histograms.png (and trajectories.npz with --save-trajectories) to --out. Finished chunks are kept on disk: "
        "after an interruption, rerun with --resume to continue; the final files are identical to an uninterrupted run. "
        f"Without --config: {DEFAULT_STUDY}.",
    )
    add_config(p, required=False, what="sweep")
    p.add_argument("--n-samples", type=positive_int, default=None, metavar="N",
                   help="number of samples (required, except on --resume: the manifest's)")
    p.add_argument("--seed", type=nonneg_int, default=None, metavar="S", help="random seed (default 0; on --resume, the manifest's)")
    p.add_argument("--chunk-size", type=positive_int, default=None, metavar="C",
                   help="samples per checkpointed chunk (default 256; on --resume, the manifest's)")
    p.add_argument("--batch-size", type=positive_int, default=None, metavar="B",
                   help=f"samples vmapped together per device (default {BATCH_SIZE_BY_PLATFORM['cpu']} on CPU, {BATCH_SIZE_BY_PLATFORM['gpu']} on GPU/TPU; part of the sweep's identity; on --resume, "
                   "the manifest's)")
    p.add_argument("--n-traj", type=positive_int, default=None, metavar="K",
                   help="points of the coarse θ(t), u(t) grid kept per sample (default 101; on --resume, the manifest's)")
    p.add_argument("--out", default="jaxfin-out/sweep", metavar="DIR", help="output directory (default: jaxfin-out/sweep)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--resume", action="store_true", help="continue an interrupted sweep in --out")
    g.add_argument("--force", action="store_true", help="overwrite a previous sweep in --out")
    p.add_argument("--save-trajectories", action="store_true", help="also write trajectories.npz")
    p.add_argument("--table", choices=("auto", "csv", "parquet", "both"), default="auto",
                   help="the per-sample table: samples.csv, samples.parquet (pyarrow, one row group per chunk) or both "
                   "(default auto: CSV up to 100000 samples, Parquet above)")
    add_solver(p, extra="; part of the sweep's identity")
    add_horizon(p)
    p.add_argument("--progress", choices=("auto", "always", "never"), default="auto",
                   help="progress on stderr (default auto: a bar on a terminal, otherwise a line every 30 s or 5 %%)")
    add_distributed(p)
    return p


def run(args) -> int:
    if args.n_traj is not None and args.n_traj < 2:
        raise ValueError(f"--n-traj = {args.n_traj} is invalid: must be an integer >= 2")
    if args.n_samples is None and not args.resume:
        raise ValueError("--n-samples is required (except with --resume, which takes it from the manifest)")
    start_distributed(args)  # before anything initializes a JAX backend
    import jax

    from .._sweep import sweep

    scenario, spec = load_cli_study(args.config)  # validate before any tracing
    scenario = with_solver(with_horizon(scenario, args.T), args.solver)
    progress = {"auto": None, "always": True, "never": False}[args.progress]
    r = sweep(
        scenario,
        spec,
        n_samples=args.n_samples,
        seed=args.seed,
        chunk_size=args.chunk_size,
        batch_size=args.batch_size,
        n_traj=args.n_traj,
        out=args.out,
        resume=args.resume,
        force=args.force,
        save_trajectories=args.save_trajectories,
        progress=progress,
        title=f"jaxfin sweep {args.config or '(paper scenario, default ensemble)'}",
        job_config=args.config,
        table=args.table,
    )
    if jax.process_index() != 0:
        return 0
    s = r.summary()
    counts = ", ".join(f"{k} {v}" for k, v in s["status_counts"].items() if v)
    st = r.run_stats
    computed, el = st.samples_computed, st.elapsed_s
    mu = float(scenario.controller.mu)
    print(f"{r.n_samples} samples: {counts}")
    n_invalid = s["status_counts"]["invalid_sample"]
    print(f"SPR violated (mu = {mu:g}) in {s['spr_violated_fraction']:.1%} of the {s['n_valid_samples']} valid samples"
          + (f" ({n_invalid} invalid sample(s) not counted)" if n_invalid else ""))
    unsettled = s["metrics_incl_spr_violated"]["settling_time"].get("n_not_reached", 0)
    if unsettled:
        print(f"{unsettled} finished sample(s) never settle within T (settling_time NaN; statistics over the others)")
    reused = st.chunks_reused
    print(
        # One rate, the progress bar's: after the first chunk (compilation), writing included.
        f"computed {computed} samples in {el:.1f} s on {st.n_devices} device(s)"
        + (f" (the first microbatch {st.first_microbatch_s:.1f} s with compilation" if st.first_microbatch_s == st.first_microbatch_s else "")
        + (f"; {st.samples_per_s:.3g} samples/s after the first chunk, writing included" if st.samples_per_s == st.samples_per_s else "")
        + (")" if st.first_microbatch_s == st.first_microbatch_s else "")
        + (f"; {reused} finished chunk(s) reused" if reused else "")
        + (f"; {st.chunks_recomputed} corrupt/partial chunk(s) recomputed" if st.chunks_recomputed else "")
    )
    if s["status_counts"]["diverged"]:
        print(f"{s['status_counts']['diverged']} sample(s) DIVERGED (the closed loop blew up; not a solver failure): "
              "status 'diverged' in samples.csv")
    if s["status_counts"]["solver_failed"] or s["status_counts"]["nonfinite"]:
        print("some solves FAILED: see the status column of samples.csv")
    from .._sweep import table_files

    print(f"wrote {args.out}/{', '.join(table_files(args.table, r.n_samples))}, summary.json, envelope.png, histograms.png"
          + (", trajectories.npz" if args.save_trajectories else ""))
    return 0
