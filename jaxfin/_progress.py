"""Progress of a long run on stderr: a tqdm bar on a terminal, log lines in a batch job's log.

```python
with Progress(total=10_000, label="sweep", unit="samples") as bar:
    for chunk in chunks:
        ...
        bar.update(len(chunk))
```

- On a terminal (or `mode="bar"`): a `tqdm` bar with done/total, rate and ETA.
- Not a terminal (a batch job's log, `mode="log"`): one line every `log_interval_s` seconds
  (30) or every `log_fraction` of the total (5 %), whichever comes first, and a last line:
  `sweep: 5000/100000 samples (5 %), 480 samples/s, ETA 0:03:18, elapsed 0:00:10`.
- `mode="off"`: nothing.

One rate, everywhere (the bar, the log lines, the announcement, a sweep's final line): the
units done since the end of the first counted update, over the wall time since then, so it
holds everything a unit costs after compilation — the solves and the host work between
updates (a sweep's chunk writing) — but not the first update, which pays for the
compilation. Before a second update there is no rate (NaN, the ETA unknown). The ETA is the
units left over that rate. After the second counted update the run announces what it will
cost (`announce`; the sweep announces it itself after its first chunk is written, with the
disk use). Work found already done (finished chunks on `--resume`) is given as `initial`
and never counts toward the rate. `clock` (default `time.perf_counter`) is the time source.

`compile_notice` is the other half: a block that compiles says so once on stderr,
`jaxfin: compiling the closed loop …`, when it is still running after a few seconds, so that
a long silent wait is explained, and at its end how long compiling took and whether JAX's
persistent compilation cache served it (jax.monitoring's compile and cache events).

tqdm (a runtime dependency) draws the bar: it handles terminal widths, notebooks and
redraw throttling, which a hand-written bar did not.
"""

from __future__ import annotations

import contextlib
import dataclasses
import sys
import threading
import time

from tqdm import tqdm

MODES = ("auto", "bar", "log", "off")


def fmt_time(s: float) -> str:
    """Seconds as H:MM:SS (`--:--:--` when unknown)."""
    if s != s or s in (float("inf"), float("-inf")) or s < 0:
        return "--:--:--"
    h, rem = divmod(int(round(s)), 3600)
    m, sec = divmod(rem, 60)
    return f"{h:d}:{m:02d}:{sec:02d}"


def fmt_rate(r: float) -> str:
    """A rate to 3 significant digits (`—` when unknown)."""
    return f"{r:.3g}" if r == r and r not in (float("inf"), float("-inf")) else "—"


def fmt_bytes(n: float) -> str:
    """A byte count in B, KiB, MiB, GiB."""
    for unit in ("B", "KiB", "MiB", "GiB"):
        if abs(n) < 1024 or unit == "GiB":
            return f"{n:.3g} {unit}" if unit != "B" else f"{int(n)} B"
        n /= 1024
    return f"{n:.3g} GiB"


def resolve_mode(enabled: bool | str | None, stream=None) -> str:
    """`True` → "bar", `False` → "off", `None` / "auto" → "bar" on a terminal, else "log"."""
    if enabled is True:
        return "bar"
    if enabled is False:
        return "off"
    if enabled in (None, "auto"):
        stream = sys.stderr if stream is None else stream
        try:
            tty = bool(stream.isatty())
        except (AttributeError, ValueError):
            tty = False
        return "bar" if tty else "log"
    if enabled not in MODES:
        raise ValueError(f"progress = {enabled!r} is invalid: must be True, False, None or one of {MODES}")
    return enabled


class Progress:
    """**Arguments:** `total` units of work; `label` shown in front; `unit` name of a unit;
    `stream` (default `sys.stderr`); `enabled`: True (bar), False (off), None (bar on a
    terminal, log lines otherwise) or a mode of `MODES`; `initial` units already done (not
    counted in the rate); `log_interval_s`, `log_fraction`: the log lines' cadence;
    `announce`: print the rate and the estimated total after the second counted update;
    `clock`: a function giving seconds (a fake one in tests)."""

    def __init__(self, total: int, *, label: str = "", unit: str = "it", stream=None, enabled: bool | str | None = None,
                 initial: int = 0, log_interval_s: float = 30.0, log_fraction: float = 0.05, announce: bool = True,
                 clock=time.perf_counter):
        self.total = max(int(total), 0)
        self.label, self.unit = label, unit
        self.stream = sys.stderr if stream is None else stream
        self.mode = resolve_mode(enabled, self.stream)
        self.log_interval_s, self.log_fraction, self.announce = log_interval_s, log_fraction, announce
        self.initial = self.done = int(initial)
        self.clock = clock
        self._t0 = clock()
        self._last_log_t, self._last_log_done = self._t0, self.done
        self._first = None  # (time, done) at the first counted update
        self._bar = None
        if self.mode == "bar":
            # tqdm's own rate (smoothed, compilation included) is left out: the postfix shows this
            # object's rate and ETA, the same numbers as the log lines and the final report.
            self._bar = tqdm(total=self.total, initial=self.initial, desc=label or None, unit=f" {unit}",
                             file=self.stream, dynamic_ncols=True, leave=True,
                             bar_format="{l_bar}{bar}| {n_fmt}/{total_fmt} [{elapsed}{postfix}]")
            self._bar.set_postfix_str(self._rate_eta(), refresh=False)

    @property
    def elapsed(self) -> float:
        return self.clock() - self._t0

    @property
    def measured(self) -> bool:
        """Whether there is a rate: a counted update after the first."""
        return self._first is not None and self.done > self._first[1]

    @property
    def rate(self) -> float:
        """Units per second after the first counted update: the units done since it over
        the wall time since it (the solves and the host work between updates; not the first
        update's compilation, not the `initial` units). NaN before a second update."""
        if not self.measured:
            return float("nan")
        dt = self.clock() - self._first[0]
        return (self.done - self._first[1]) / dt if dt > 0 else float("inf")

    @property
    def eta(self) -> float:
        """Seconds left at `rate` (0 when done, inf while there is no rate)."""
        left = self.total - self.done
        if left <= 0:
            return 0.0
        r = self.rate
        return left / r if r == r and r > 0 else float("inf")

    def _rate_eta(self) -> str:
        return f"{fmt_rate(self.rate)} {self.unit}/s, ETA {fmt_time(self.eta)}"

    def write(self, text: str) -> None:
        """A message line that does not break the bar (nothing in mode "off")."""
        if self.mode == "off":
            return
        if self._bar is not None:
            self._bar.write(text, file=self.stream)
        else:
            self.stream.write(text + "\n")
            self.stream.flush()

    def skip(self, n: int) -> None:
        """Advance without counting toward the rate (work found already done)."""
        self.done += n
        self.initial += n
        if self._first is not None:
            self._first = (self._first[0], self._first[1] + n)
        if self._bar is not None:
            self._bar.update(n)

    def update(self, n: int = 1) -> None:
        first = self.done == self.initial
        second = self._first is not None and self._first[1] == self.done  # the first update after the first
        self.done += n
        if first:
            self._first = (self.clock(), self.done)
        if self._bar is not None:
            self._bar.set_postfix_str(self._rate_eta(), refresh=False)
            self._bar.update(n)
        if second and self.announce and self.done < self.total:
            self.write(self.estimate_line())
        if self.mode == "log" and not first:  # one update gives no rate yet (it may hold a compilation)
            now = self.clock()
            step = max(1, int(self.total * self.log_fraction))
            if now - self._last_log_t >= self.log_interval_s or self.done - self._last_log_done >= step:
                self._log_line(now)

    def estimate_line(self, extra: str = "") -> str:
        """`sweep: 480 samples/s after the first 256 samples (compilation left out); estimated
        0:03:18 for the remaining 95000 samples`, then `extra`."""
        return (f"{self.label}: {fmt_rate(self.rate)} {self.unit}/s after the first {self._first[1] - self.initial} "
                f"{self.unit} (compilation left out); estimated {fmt_time(self.eta)} for the remaining "
                f"{self.total - self.done} {self.unit}{extra}")

    def line(self) -> str:
        pct = 100.0 * self.done / self.total if self.total else 100.0
        return (f"{self.label + ': ' if self.label else ''}{self.done}/{self.total} {self.unit} ({pct:.0f} %), "
                f"{self._rate_eta()}, elapsed {fmt_time(self.elapsed)}")

    def _log_line(self, now: float) -> None:
        self._last_log_t, self._last_log_done = now, self.done
        self.write(self.line())

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None
        elif self.mode == "log" and self.done != self._last_log_done:
            self._log_line(self.clock())
        self.mode = "off"

    def __enter__(self) -> "Progress":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# What `compile_notice` has announced in this process (each said once).
_ANNOUNCED: set[str] = set()
COMPILE_NOTICE_AFTER_S = 3.0

# jax.monitoring events (jax/_src/dispatch.py, compiler.py): the durations of tracing, lowering
# and the backend's compilation (a persistent-cache hit is timed as a backend compilation too:
# it replaces one), and the persistent cache's hits and writes.
_DURATIONS = {"/jax/core/compile/jaxpr_trace_duration": "trace_s",
              "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower_s",
              "/jax/core/compile/backend_compile_duration": "backend_s",
              "/jax/compilation_cache/cache_retrieval_time_sec": "retrieval_s",
              "/jax/compilation_cache/compile_time_saved_sec": "saved_s"}
_COUNTS = {"/jax/compilation_cache/cache_hits": "hits", "/jax/compilation_cache/cache_misses": "writes"}


@dataclasses.dataclass
class CompileStats:
    """What compiling cost: seconds of tracing, lowering and backend compilation (cache
    loads included), the persistent cache's hits, the seconds its loads took and saved, and
    the programs it stored (`writes`). Differences of two snapshots give a block's share."""

    trace_s: float = 0.0
    lower_s: float = 0.0
    backend_s: float = 0.0
    retrieval_s: float = 0.0
    saved_s: float = 0.0
    hits: int = 0
    writes: int = 0

    def __sub__(self, other: "CompileStats") -> "CompileStats":
        return CompileStats(**{f.name: getattr(self, f.name) - getattr(other, f.name) for f in dataclasses.fields(self)})

    @property
    def seconds(self) -> float:
        """The compilation's wall time: tracing, lowering, and compiling or loading from the cache."""
        return self.trace_s + self.lower_s + self.backend_s


_TOTALS: CompileStats | None = None


def compile_stats() -> CompileStats:
    """The process's compilation totals so far (counted from the first call on: the first
    call starts listening to jax.monitoring)."""
    global _TOTALS
    if _TOTALS is None:
        import jax

        _TOTALS = CompileStats()

        def duration(event, secs, **_):
            if event in _DURATIONS:
                setattr(_TOTALS, _DURATIONS[event], getattr(_TOTALS, _DURATIONS[event]) + float(secs))

        def count(event, **_):
            if event in _COUNTS:
                setattr(_TOTALS, _COUNTS[event], getattr(_TOTALS, _COUNTS[event]) + 1)

        jax.monitoring.register_event_duration_secs_listener(duration)
        jax.monitoring.register_event_listener(count)
    return dataclasses.replace(_TOTALS)


def persistent_cache_dir() -> str | None:
    """The persistent compilation cache's directory, None when it is off."""
    import jax

    if not jax.config.jax_enable_compilation_cache:
        return None
    return jax.config.jax_compilation_cache_dir or None


def compile_summary(what: str, st: CompileStats, cache: str | None) -> str:
    """One line: how long compiling `what` took and whether the persistent cache served it.

    - all from the cache: `jaxfin: the closed loop: loaded from the compilation cache in 1.9 s
      (3 programs, 14 s of compilation saved; tracing included)`;
    - compiled: `jaxfin: compiled the closed loop in 15.2 s (stored in the compilation cache
      DIR for the next run)`; with the cache off, `(the compilation cache is off)`."""
    if st.hits and not st.writes:
        return (f"jaxfin: {what}: loaded from the compilation cache in {st.seconds:.1f} s ({st.hits} program"
                f"{'s' * (st.hits != 1)}, {max(st.saved_s, 0.0):.0f} s of compilation saved; tracing included)")
    if cache is None:
        where = "the compilation cache is off"
    elif st.writes:
        where = (f"{st.hits} program{'s' * (st.hits != 1)} from the compilation cache, " if st.hits else "") + \
            f"stored in the compilation cache {cache} for the next run"
    else:
        where = "nothing long enough to store in the compilation cache"
    return f"jaxfin: compiled {what} in {st.seconds:.1f} s ({where})"


@contextlib.contextmanager
def compile_notice(what: str = "the closed loop", *, after_s: float = COMPILE_NOTICE_AFTER_S, stream=None,
                   enabled: bool = True):
    """Around a block whose first run compiles: when it is still running after `after_s`
    seconds, one line on `stream` (stderr), `jaxfin: compiling WHAT …`; at its end, when it
    compiled for `after_s` or more or loaded programs from the persistent cache, how long that
    took and whether the cache served it (`compile_summary`). Once per `what` in a process (a
    program compiled in this process returns at once and says nothing). A timer thread writes
    the first line, so the block itself is not touched.

    ```python
    with compile_notice("the closed loop"):
        run = run_case(scenario)
    ```
    """
    if not enabled or what in _ANNOUNCED:
        yield
        return
    out = sys.stderr if stream is None else stream
    cache = persistent_cache_dir()
    said = []

    def say():
        said.append(True)
        _ANNOUNCED.add(what)
        out.write(f"jaxfin: compiling {what}{' (or loading it from the compilation cache)' if cache else ''} …\n")
        out.flush()

    before = compile_stats()
    timer = threading.Timer(after_s, say)
    timer.daemon = True
    timer.start()
    try:
        yield
    finally:
        timer.cancel()
    st = compile_stats() - before
    if said or st.hits or st.seconds >= after_s:
        _ANNOUNCED.add(what)
        out.write(compile_summary(what, st, cache) + "\n")
        out.flush()
