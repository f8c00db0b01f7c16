"""Ctrl-C that cannot be lost: a SIGINT handler that remembers the request.

Python delivers SIGINT as a `KeyboardInterrupt` at the next bytecode, which may be inside
a garbage-collector callback or a `__del__`, where it is printed and *ignored* (seen with
XLA's gc callback during a sweep). Under `catching()` (the CLI installs it for a command's
run) the handler also records the request, so long runs call `check()` at safe points (the
sweep: after every microbatch, chunk and final file) and stop there if an interrupt was
swallowed. After the first SIGINT further ones are ignored: the run is already stopping.
"""

from __future__ import annotations

import signal
import threading
from contextlib import contextmanager

_state = {"requested": False, "done": ""}


def _handler(signum, frame):
    _state["requested"] = True
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    raise KeyboardInterrupt


def requested() -> bool:
    """Whether a SIGINT arrived under `catching()`."""
    return _state["requested"]


def check() -> None:
    """Raise `KeyboardInterrupt` if a SIGINT arrived (and was perhaps swallowed)."""
    if _state["requested"]:
        raise KeyboardInterrupt


def finished(message) -> None:
    """What an interrupt from now on would find done: a string, or a callable that says it
    when asked (the sweep: what its directory holds, `interrupted after 256/2000 samples (1
    chunk kept in 'DIR'); rerun with --resume`)."""
    _state["done"] = message


def done_message() -> str:
    m = _state["done"]
    return m() if callable(m) else m


@contextmanager
def catching(restore: bool = True):
    """Install the recording SIGINT handler (main thread only; elsewhere a no-op). On exit
    the previous handler comes back, or with `restore=False` (a `jaxfin` process whose
    command has finished) SIGINT is ignored from then on: every output is written, and the
    interpreter's teardown resets a Python handler to the default action, which would end
    the process by the signal (exit -2, silently) instead of its exit code."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    _state["requested"], _state["done"] = False, ""
    previous = signal.signal(signal.SIGINT, _handler)
    try:
        yield
    finally:
        if not _state["requested"]:
            signal.signal(signal.SIGINT, previous if restore else signal.SIG_IGN)
