"""The files of `jaxfin codesign`: `codesign.json` (`CodesignRun.to_dict()`) and
`codesign.png`. Not imported by `jaxfin._codesign` itself: it draws with matplotlib."""

from __future__ import annotations

from pathlib import Path

from .._io import write_json
from .._plot.codesign import plot_codesign
from .result import CodesignRun

CODESIGN_JSON = "codesign.json"
CODESIGN_FIGURE = "codesign.png"


def write_outputs(run: CodesignRun, out) -> list[Path]:
    """Write `codesign.json` and `codesign.png` into `out`; **returns** their paths."""
    out = Path(out)
    write_json(out / CODESIGN_JSON, run.to_dict())
    plot_codesign(run, out / CODESIGN_FIGURE)
    return [out / CODESIGN_JSON, out / CODESIGN_FIGURE]
