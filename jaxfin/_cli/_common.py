"""Shared pieces of the subcommands."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_out(p: argparse.ArgumentParser, default: str = "jaxfin-out") -> None:
    p.add_argument("--out", default=default, metavar="DIR", help=f"output directory (default: {default})")


def add_config(p: argparse.ArgumentParser, *, required: bool = True, what: str = "scenario") -> None:
    p.add_argument("--config", required=required, metavar="FILE.toml", help=f"{what} file (TOML)")


def print_table(rows: list[list[str]], header: list[str]) -> None:
    widths = [max(len(str(r[i])) for r in [header, *rows]) for i in range(len(header))]
    line = "  ".join(h.ljust(w) for h, w in zip(header, widths))
    print(line)
    print("  ".join("-" * w for w in widths))
    for r in rows:
        print("  ".join(str(c).ljust(w) for c, w in zip(r, widths)))


def out_dir(path: str) -> Path:
    from .._io import ensure_writable_dir

    return ensure_writable_dir(path)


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
