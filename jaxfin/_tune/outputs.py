"""The files of `jaxfin tune`: `tune.json` (`TuningRun.to_dict()`) and `tuning.png`.

Not imported by `jaxfin._tune` itself: it draws with matplotlib (`jaxfin._plot.tune`), which
importing jaxfin should not load.
"""

from __future__ import annotations

from pathlib import Path

from .._io import write_json
from .._plot.tune import plot_tuning
from .result import TuningRun

TUNE_JSON = "tune.json"
TUNE_FIGURE = "tuning.png"


def write_outputs(run: TuningRun, out) -> list[Path]:
    """Write `tune.json` and `tuning.png` into the directory `out`; **returns** their paths."""
    out = Path(out)
    write_json(out / TUNE_JSON, run.to_dict())
    plot_tuning(run, out / TUNE_FIGURE)
    return [out / TUNE_JSON, out / TUNE_FIGURE]
