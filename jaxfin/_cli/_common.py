"""Shared pieces of the subcommands."""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from ._types import int_at_least

# Every command writes to its own directory by default, jaxfin-out/COMMAND.
OUT_ROOT = "jaxfin-out"


# JAX's persistent compilation cache, on by default for the command line: a second run of the
# same structure loads its compiled programs instead of compiling them again (seconds instead
# of tens of seconds). The API never turns it on (a library must not write to the user's disk
# unasked); the tests keep it off (tests/conftest.py sets JAXFIN_NO_CACHE).
CACHE_DIR_ENV, NO_CACHE_ENV = "JAXFIN_CACHE_DIR", "JAXFIN_NO_CACHE"
# Every program is stored, not only those above JAX's default 1 s: besides the closed loop, a
# `simulate` compiles ~100 small programs (eager array operations, 0.01-0.1 s each, 5-10 s in
# all), and loading one from disk is faster than compiling it (the whole cache is ~1 MB).
CACHE_MIN_COMPILE_S = 0.0


def cache_dir() -> Path:
    """Where the command line keeps compiled programs: `$JAXFIN_CACHE_DIR`, else
    `$XDG_CACHE_HOME/jaxfin`, else `~/.cache/jaxfin`."""
    if os.environ.get(CACHE_DIR_ENV):
        return Path(os.environ[CACHE_DIR_ENV]).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base).expanduser() / "jaxfin"


def cache_disabled(no_cache: bool = False) -> bool:
    """`--no-cache`, or `JAXFIN_NO_CACHE` set to anything but "", "0", "false", "no"."""
    return bool(no_cache) or os.environ.get(NO_CACHE_ENV, "").strip().lower() not in ("", "0", "false", "no")


def setup_compilation_cache(no_cache: bool = False) -> str | None:
    """Turn on JAX's persistent compilation cache in `cache_dir()` before anything compiles.
    **Returns** the directory in use, or None when the cache is off. Off: `--no-cache` /
    `JAXFIN_NO_CACHE=1` (jax's configuration is then left as it is). A cache directory already
    set in JAX (`JAX_COMPILATION_CACHE_DIR`) is kept. A directory that cannot be made is a
    warning, not an error: the run goes on without the cache."""
    if cache_disabled(no_cache):
        return None
    import warnings

    import jax

    from .._validate import JaxfinWarning

    if jax.config.jax_compilation_cache_dir:
        return jax.config.jax_compilation_cache_dir
    d = cache_dir()
    try:
        d.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        warnings.warn(f"the compilation cache {str(d)!r} cannot be made ({e.strerror or e}); running without it "
                      f"(set {CACHE_DIR_ENV} to move it, {NO_CACHE_ENV}=1 or --no-cache to silence this)", JaxfinWarning)
        return None
    jax.config.update("jax_compilation_cache_dir", str(d))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", CACHE_MIN_COMPILE_S)
    return str(d)


def add_out(p: argparse.ArgumentParser, command: str | None = None, *, default: str | None = None) -> None:
    """`--out` (default jaxfin-out/COMMAND) and `--force`. (`default=` alone: the old form.)"""
    default = default or f"{OUT_ROOT}/{command or ''}".rstrip("/")
    p.add_argument("--out", default=default, metavar="DIR",
                   help=f"output directory (default: {default}); a non-empty directory that another job made is "
                   "refused unless --force")
    p.add_argument("--force", action="store_true", help="write into --out even if another job's files are there")


def add_config(p: argparse.ArgumentParser, *, required: bool = True, what: str = "scenario") -> None:
    p.add_argument("--config", required=required, metavar="FILE.toml", help=f"{what} file (TOML)")


def add_study_sizes(p: argparse.ArgumentParser, table: str, *, samples: str, val: str, steps: str = "optimizer steps ≥ 1") -> None:
    """`--steps`, `--n-samples`, `--n-val`, `--seed` of a gradient study (`tune`, `codesign`),
    each overriding the key of the same name in its `[table]`."""
    p.add_argument("--steps", type=int_at_least(1), default=None, metavar="K", help=f"{steps} (overrides {table}.steps)")
    p.add_argument("--n-samples", type=int_at_least(1), default=None, metavar="N",
                   help=f"{samples} (overrides {table}.n_samples)")
    p.add_argument("--n-val", type=int_at_least(1), default=None, metavar="N", help=f"{val} (overrides {table}.n_val)")
    p.add_argument("--seed", type=int_at_least(0), default=None, metavar="S", help=f"seed of the ensembles (overrides {table}.seed)")


def add_horizon(p: argparse.ArgumentParser) -> None:
    p.add_argument("--T", type=float, default=None, metavar="SECONDS",
                   help="override the horizon [simulation] T (e.g. a short trial run)")


def with_horizon(sc, T: float | None):
    """The scenario with its horizon replaced (`--T`), validated like [simulation] T
    (`Scenario.replace`: a measurement model's noise is redrawn for the new horizon)."""
    if T is None:
        return sc
    from .._validate import check_range

    check_range("--T", T, low=0.0)
    return sc.replace(T=float(T))


def print_table(rows: list[list[str]], header: list[str]) -> None:
    widths = [max(len(str(r[i])) for r in [header, *rows]) for i in range(len(header))]
    line = "  ".join(h.ljust(w) for h, w in zip(header, widths))
    print(line.rstrip())
    print("  ".join("-" * w for w in widths))
    for r in rows:
        print("  ".join(str(c).ljust(w) for c, w in zip(r, widths)).rstrip())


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


# Without --config, the sweep-like commands (sweep, sensitivity, worst-case) study this.
DEFAULT_STUDY = ("the paper's scenario and the default ensemble jaxfin._sweep.DEFAULT_UNCERTAIN (zeta uniform "
                 "0.003..0.008, p_a and m_a0 normal ±10 %, E_b truncated normal ±5 %), as in examples/sweep_paper.toml")


def load_cli_study(config: str | None):
    """(scenario, spec) of a sweep file, or of the default study (`DEFAULT_STUDY`) without one;
    validated before any tracing."""
    from .._study.inputs import load_sweep_config
    from .._sweep import DEFAULT_SWEEP_UNCERTAIN

    if config:
        return load_sweep_config(config)
    from .._distributions import parse_uncertain
    from .._scenario import Scenario

    scenario = Scenario.paper()
    return scenario, parse_uncertain(DEFAULT_SWEEP_UNCERTAIN, scenario, source="the default ensemble")


# Spellings of --solver before the names became the [simulation] solver names.
_OLD_SOLVER_NAMES = {"diffrax": "kvaerno5", "default": None}


def _solver_name(text: str) -> str:
    from .._io.scenario_file import SOLVERS

    if text in SOLVERS:
        return text
    if text in _OLD_SOLVER_NAMES:
        new = _OLD_SOLVER_NAMES[text]
        hint = f"it is now spelled {new!r}" if new else "leave --solver out for the scenario's own solver"
        raise argparse.ArgumentTypeError(f"{text!r} is no longer accepted: {hint} (the [simulation] solver names)")
    raise argparse.ArgumentTypeError(f"{text!r} is invalid: must be one of {', '.join(SOLVERS)}")


def add_solver(p: argparse.ArgumentParser, *, extra: str = "") -> None:
    """`--solver NAME`: the [simulation] solver names (`jaxfin._io.scenario_file.SOLVERS`)."""
    from .._io.scenario_file import SOLVERS

    p.add_argument("--solver", type=_solver_name, default=None, metavar="{" + ",".join(SOLVERS) + "}",
                   help="override the scenario's [simulation] solver: rosenbrock (the structured RODAS4, "
                   "RosenbrockSolver, much faster under vmap) or kvaerno5 (diffrax Kvaerno5)" + extra)


def with_solver(sc, name: str | None):
    """The scenario with its time integrator replaced (`--solver`)."""
    if name is None:
        return sc
    import equinox as eqx

    from .._io.scenario_file import solver_from_name

    return eqx.tree_at(lambda s: s.options.solver, sc, solver_from_name(name))


def read_scenario_part(config: str | None, *, uses: tuple[str, ...] = ()):
    """The scenario part of any jaxfin file (the paper's case without one); the skipped tables
    (not those in `uses`, which the command reads itself) are named by a
    `jaxfin.IgnoredTablesWarning` (one `warning:` line on stderr)."""
    import warnings

    from .._io import read_scenario
    from .._scenario import Scenario
    from .._validate import IgnoredTablesWarning

    if not config:
        return Scenario.paper()
    return read_scenario(config, note=lambda msg: warnings.warn(msg, IgnoredTablesWarning, stacklevel=2), uses=uses)
