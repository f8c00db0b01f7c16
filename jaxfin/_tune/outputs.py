"""The files of `jaxfin tune`: `tune.json` (`TuningRun.to_dict()`) and `tuning.png`.

Not imported by `jaxfin._tune` itself: it draws with matplotlib (`jaxfin._plot.tune`), which
importing jaxfin should not load.
"""

from __future__ import annotations

from pathlib import Path

from .._io import write_run_files
from .._plot.tune import plot_tuning
from .result import TuningRun

TUNE_JSON = "tune.json"
TUNE_FIGURE = "tuning.png"


def write_outputs(run: TuningRun, out) -> list[Path]:
    """Write `tune.json` and `tuning.png` into the directory `out`; **returns** their paths."""
    return write_run_files(out, run, json_name=TUNE_JSON, figure_name=TUNE_FIGURE, plot=plot_tuning)
