"""The files of `jaxfin codesign`: `codesign.json` (`CodesignRun.to_dict()`), `codesign.png`
and `design.toml` (the scenario at the returned design, which every command reads). Not imported by `jaxfin._codesign` itself: it draws with matplotlib."""

from __future__ import annotations

from pathlib import Path

from .._io import write_run_files, write_scenario_toml
from .._plot.codesign import plot_codesign
from .._version import __version__
from .result import CodesignRun

CODESIGN_JSON = "codesign.json"
CODESIGN_FIGURE = "codesign.png"
DESIGN_TOML = "design.toml"


def design_header(run: CodesignRun, source: str) -> str:
    """The comment lines on top of `design.toml`: where it came from and what holds."""
    design = ", ".join(f"{k} = {v:.6g} {run.design_vars[k]['unit']}" for k, v in run.design.items())
    verdict = "feasible and certified" if run.feasible else "NOT feasible (see codesign.json)"
    return (f"Written by jaxfin {__version__} codesign from {source}: the scenario at the returned design\n"
            f"({design}), {verdict} on the validation set; the horizon is the co-design's.\n"
            "Run it like any scenario: jaxfin simulate --config THIS_FILE (also modal, sweep with an [uncertain] table).")


def write_design(run: CodesignRun, out, source: str) -> Path:
    """`out/design.toml`: `run.scenario` with `design_header`; **returns** its path."""
    path = Path(out) / DESIGN_TOML
    write_scenario_toml(path, run.scenario, header=design_header(run, source))
    return path


def write_outputs(run: CodesignRun, out, source: str = "the default setup") -> list[Path]:
    """Write `codesign.json`, `codesign.png` and `design.toml` into `out`; **returns** their paths.
    `source`: what the co-design read (the config file), for the header of `design.toml`."""
    paths = write_run_files(out, run, json_name=CODESIGN_JSON, figure_name=CODESIGN_FIGURE, plot=plot_codesign)
    return paths + [write_design(run, out, source)]
