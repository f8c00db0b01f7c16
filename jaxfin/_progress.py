"""A tiny dependency-free progress bar: done/total, rate, ETA, on stderr when it is a terminal.

```python
with Progress(total=10_000, label="sweep", unit="samples") as bar:
    for chunk in chunks:
        ...
        bar.update(len(chunk))
```

It draws only when its stream is a TTY (or `enabled=True`), and redraws at most every
`min_interval` seconds, so it costs nothing in logs and CI. Work counted through `skip`
(e.g. chunks verified on `--resume`) advances the bar but not the rate.
"""

from __future__ import annotations

import sys
import time


def _fmt_time(s: float) -> str:
    if s != s or s == float("inf"):
        return "--:--"
    s = int(round(s))
    h, rem = divmod(s, 3600)
    m, sec = divmod(rem, 60)
    return f"{h:d}:{m:02d}:{sec:02d}" if h else f"{m:02d}:{sec:02d}"


class Progress:
    """**Arguments:** `total` units of work; `label` shown in front; `unit` name of a unit;
    `stream` (default `sys.stderr`); `enabled` (default: `stream.isatty()`); `width` of the
    bar in characters; `min_interval` seconds between redraws."""

    def __init__(self, total: int, *, label: str = "", unit: str = "it", stream=None, enabled: bool | None = None,
                 width: int = 28, min_interval: float = 0.2):
        self.total = max(int(total), 0)
        self.label, self.unit, self.width, self.min_interval = label, unit, width, min_interval
        self.stream = sys.stderr if stream is None else stream
        if enabled is None:
            try:
                enabled = bool(self.stream.isatty())
            except (AttributeError, ValueError):
                enabled = False
        self.enabled = enabled
        self.done = 0
        self._counted = 0  # units done in this session (for the rate)
        self._t0 = time.perf_counter()
        self._last = 0.0

    @property
    def rate(self) -> float:
        """Units per second done in this session (skipped units excluded)."""
        dt = time.perf_counter() - self._t0
        return self._counted / dt if dt > 0 else 0.0

    def skip(self, n: int) -> None:
        """Advance without counting toward the rate (work found already done)."""
        self.done += n
        self._draw(force=True)

    def update(self, n: int = 1) -> None:
        self.done += n
        self._counted += n
        self._draw()

    def line(self) -> str:
        frac = self.done / self.total if self.total else 1.0
        fill = int(round(frac * self.width))
        rate = self.rate
        left = self.total - self.done
        eta = left / rate if rate > 0 else float("inf")
        head = f"{self.label} " if self.label else ""
        return (
            f"{head}[{'#' * fill}{'.' * (self.width - fill)}] {self.done}/{self.total} {self.unit} "
            f"{rate:.3g} {self.unit}/s ETA {_fmt_time(eta if left else 0.0)} elapsed {_fmt_time(time.perf_counter() - self._t0)}"
        )

    def _draw(self, force: bool = False) -> None:
        if not self.enabled:
            return
        now = time.perf_counter()
        if not force and now - self._last < self.min_interval and self.done < self.total:
            return
        self._last = now
        self.stream.write("\r" + self.line() + "\x1b[K")
        self.stream.flush()

    def close(self) -> None:
        if self.enabled:
            self._draw(force=True)
            self.stream.write("\n")
            self.stream.flush()
            self.enabled = False

    def __enter__(self) -> "Progress":
        self._draw(force=True)
        return self

    def __exit__(self, *exc) -> None:
        self.close()
