"""Shared pieces of the subcommands."""

from __future__ import annotations

import argparse
from pathlib import Path

# Every command writes to its own directory by default, jaxfin-out/COMMAND.
OUT_ROOT = "jaxfin-out"


def add_out(p: argparse.ArgumentParser, command: str | None = None, *, default: str | None = None) -> None:
    """`--out` (default jaxfin-out/COMMAND) and `--force`. (`default=` alone: the old form.)"""
    default = default or f"{OUT_ROOT}/{command or ''}".rstrip("/")
    p.add_argument("--out", default=default, metavar="DIR",
                   help=f"output directory (default: {default}); a non-empty directory that another job made is "
                   "refused unless --force")
    p.add_argument("--force", action="store_true", help="write into --out even if another job's files are there")


def add_config(p: argparse.ArgumentParser, *, required: bool = True, what: str = "scenario") -> None:
    p.add_argument("--config", required=required, metavar="FILE.toml", help=f"{what} file (TOML)")


def add_horizon(p: argparse.ArgumentParser) -> None:
    p.add_argument("--T", type=float, default=None, metavar="SECONDS",
                   help="override the horizon [simulation] T (e.g. a short trial run)")


def with_horizon(sc, T: float | None):
    """The scenario with its horizon replaced (`--T`), validated like [simulation] T."""
    if T is None:
        return sc
    import dataclasses

    from .._validate import check_range

    check_range("--T", T, low=0.0)
    return dataclasses.replace(sc, options=dataclasses.replace(sc.options, T=float(T)))


def print_table(rows: list[list[str]], header: list[str]) -> None:
    widths = [max(len(str(r[i])) for r in [header, *rows]) for i in range(len(header))]
    line = "  ".join(h.ljust(w) for h, w in zip(header, widths))
    print(line)
    print("  ".join("-" * w for w in widths))
    for r in rows:
        print("  ".join(str(c).ljust(w) for c, w in zip(r, widths)))


def out_dir(args, command: str | None = None) -> Path:
    """Make and mark the output directory of this job (`jaxfin._io.prepare_out_dir`).

    Given a path instead of the parsed arguments (the old form), only checks that it can be
    written: a command still calling it so is not protected against overwriting."""
    from .._io import ensure_writable_dir, prepare_out_dir

    if isinstance(args, (str, Path)):
        return ensure_writable_dir(args)
    return prepare_out_dir(args.out, command=command, config=getattr(args, "config", None), force=args.force)


def fmt_s(v: float, digits: int = 3) -> str:
    """A time that may be NaN (never reached): '—' then."""
    import math

    return f"{v:.{digits}f} s" if math.isfinite(v) else "not reached"


def add_distributed(p: argparse.ArgumentParser) -> None:
    """`--distributed` and the three explicit `jax.distributed` settings (multi-process runs)."""
    g = p.add_argument_group("multi-process (jax.distributed; run the same command in every process)")
    g.add_argument("--distributed", action="store_true",
                   help="join a multi-process run with the cluster's settings, detected by JAX (SLURM, Open MPI)")
    g.add_argument("--coordinator-address", metavar="HOST:PORT", default=None,
                   help="address of process 0 and a free port on it (implies --distributed)")
    g.add_argument("--num-processes", type=int, metavar="K", default=None, help="number of processes K")
    g.add_argument("--process-id", type=int, metavar="I", default=None, help="this process's id, 0 .. K-1")


def start_distributed(args) -> None:
    """Join the multi-process run the flags ask for (before anything initializes a backend)."""
    explicit = (args.coordinator_address, args.num_processes, args.process_id)
    if not args.distributed and all(v is None for v in explicit):
        return
    from .._distributed import initialize

    initialize(auto=args.distributed, coordinator_address=args.coordinator_address,
               num_processes=args.num_processes, process_id=args.process_id)
