"""The `jaxfin` command. Each subcommand lives in its own module with `add_parser` and `run`.

Exit codes: 0 success; 1 a run finished but some solve failed (see its output); 2 bad input
(one line naming the parameter, the value and what is valid; `--debug` shows the traceback);
130 interrupted (Ctrl-C; finished work is kept); 3 a multi-process run lost a process (one line;
finished chunks are kept: rerun every process with --resume).
"""

from __future__ import annotations

import argparse
import difflib
import importlib
import os
import re
import signal
import sys

from .. import _interrupt
from .._distributed import ProcessLostError
from .._version import __version__

# Subcommand modules, in the order `jaxfin --help` lists them.
COMMANDS = ("reproduce", "simulate", "modal", "tune", "codesign", "calibrate", "sweep", "compare", "sensitivity", "worst_case")


class _OneLineParser(argparse.ArgumentParser):
    """Bad flags (`--n-samples 0`) exit 2 with one line, like every other input error."""

    def error(self, message: str):
        message = " ".join(message.split())
        # A mistyped choice (`jaxfin simulat`, `--table cvs`): name the closest valid one. The
        # pattern reads argparse's wording with and without quotes around the choices (3.11-3.14).
        bad = re.search(r"invalid choice: '?([^' ]*)'? \(choose from (.*)\)$", message)
        if bad:
            choices = [c.strip(" '") for c in bad.group(2).split(",")]
            close = difflib.get_close_matches(bad.group(1), choices, n=1, cutoff=0.6)
            head = (f"unknown command '{bad.group(1)}'" if message.startswith("argument COMMAND:")
                    else message[: bad.start()] + f"invalid choice: '{bad.group(1)}'")
            message = head + (f": did you mean '{close[0]}'?" if close else "") + f" (choose from {', '.join(choices)})"
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")

    def parse_args(self, args=None, namespace=None):
        # Unrecognized flags are found by the top-level parser after the subcommand's parser
        # has run: name the subcommand's help (`jaxfin simulate --help`), not `jaxfin --help`.
        args, extras = self.parse_known_args(args, namespace)
        if extras:
            sub = getattr(self, "_subcommands", {}).get(getattr(args, "command", None), self)
            sub.error(f"unrecognized arguments: {' '.join(extras)}")
        return args


_NO_CACHE_HELP = ("do not use the persistent compilation cache ($JAXFIN_CACHE_DIR, else $XDG_CACHE_HOME/jaxfin or "
                  "~/.cache/jaxfin; JAXFIN_NO_CACHE=1 does the same)")


def build_parser() -> argparse.ArgumentParser:
    parser = _OneLineParser(
        prog="jaxfin",
        description="Differentiable simulator of a piezoelectric smart fin under CGT adaptive control.",
    )
    parser.add_argument("--debug", action="store_true", help="show full tracebacks on errors")
    parser.add_argument("--version", action="version", version=f"jaxfin {__version__}")
    parser.add_argument("--no-cache", action="store_true", help=_NO_CACHE_HELP)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    parser._subcommands = {}
    for name in COMMANDS:
        module = importlib.import_module(f"{__name__}.{name}")  # worst_case registers "worst-case"
        p = module.add_parser(sub)
        parser._subcommands[p.prog.split()[-1]] = p
        p.set_defaults(_run=module.run)
        p.add_argument("--debug", action="store_true", default=argparse.SUPPRESS, help="show full tracebacks on errors")
        p.add_argument("--no-cache", action="store_true", default=argparse.SUPPRESS, help=_NO_CACHE_HELP)
    return parser


def _one_line_warnings(command: str):
    """Show jaxfin's warnings (legal but dangerous inputs) as one line each on stderr."""
    import warnings

    from .._validate import JaxfinWarning

    default = warnings.showwarning

    def show(message, category, filename, lineno, file=None, line=None):
        if issubclass(category, JaxfinWarning):
            print(f"jaxfin {command}: warning: {' '.join(str(message).split())}", file=sys.stderr)
        else:
            default(message, category, filename, lineno, file, line)

    ctx = warnings.catch_warnings()
    ctx.__enter__()
    warnings.showwarning = show
    return ctx


def _interrupted(args, e: BaseException, argv) -> int:
    """Exit 130 after Ctrl-C, saying what was kept (the sweep: `interrupted after 256/2000
    samples (2 chunks kept …); rerun with --resume`)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # a second Ctrl-C must not break this exit
    what = (str(e) if isinstance(e, KeyboardInterrupt) and str(e) else _interrupt.done_message()
            or "interrupted; finished work is kept (use --resume where offered)")
    print(f"jaxfin {args.command}: {what}", file=sys.stderr)
    sys.stdout.flush()
    sys.stderr.flush()
    if argv is None:
        # Skip the interpreter's teardown: XLA's compiler threads may still be running, and
        # tearing down under them crashed (a segfault, exit 139, in 2 of 8 Ctrl-C tries).
        # (In-process callers, main(argv), get 130 back.)
        os._exit(130)
    return 130


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    ctx = _one_line_warnings(args.command)
    from ._common import setup_compilation_cache

    setup_compilation_cache(args.no_cache)  # before anything compiles
    try:
        # A command-line process (argv None) ignores Ctrl-C once its command is done.
        with _interrupt.catching(restore=argv is not None):
            try:
                rc = int(args._run(args) or 0)
                _interrupt.check()  # a Ctrl-C swallowed late in the run still stops with 130
                return rc
            except KeyboardInterrupt as e:
                return _interrupted(args, e, argv)
            except Exception as e:
                if _interrupt.requested():  # the KeyboardInterrupt came out as another error
                    return _interrupted(args, e, argv)
                raise
    except ProcessLostError as e:
        if getattr(args, "debug", False):
            raise
        print(f"jaxfin {args.command}: error: {' '.join(str(e).split())}", file=sys.stderr)
        # Skip the interpreter's exit: jax.distributed's shutdown barrier would wait for the
        # lost process and then abort this one.
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(3)
    except (ValueError, TypeError, OSError) as e:
        if getattr(args, "debug", False):
            raise
        # One line: the message names the parameter, the value and what is valid.
        print(f"jaxfin {args.command}: error: {' '.join(str(e).split())}", file=sys.stderr)
        return 2
    finally:
        ctx.__exit__(None, None, None)


if __name__ == "__main__":
    sys.exit(main())
