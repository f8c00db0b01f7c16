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
