"""The files of `jaxfin codesign --pareto`: `pareto.json` (`ParetoRun.to_dict()`),
`pareto.csv` (`ParetoRun.table()`), `pareto.png` and each point's `point_K/codesign.json`
(`CodesignRun.to_dict()`) and `point_K/design.toml` (its design as a scenario). All of them are rewritten after every point, so that an
interrupted study keeps its finished points (`complete` false in pareto.json). Not imported
by `jaxfin._codesign` itself: it draws with matplotlib."""

from __future__ import annotations

from pathlib import Path

from .._io import ensure_writable_dir, write_csv, write_json
from .._plot.pareto import plot_pareto
from .outputs import CODESIGN_JSON, write_design
from .pareto import ParetoRun
from .result import CodesignRun

PARETO_JSON = "pareto.json"
PARETO_CSV = "pareto.csv"
PARETO_FIGURE = "pareto.png"


class ParetoWriter:
    """Writes a study into `out` as it runs: `point(partial, run)` (the `on_point` of
    `run_pareto`) after each point, `finish(result)` at the end."""

    def __init__(self, out, source: str = "the default setup"):
        self.out = Path(out)
        self.source = source

    def point(self, partial: ParetoRun, run: CodesignRun) -> None:
        p = partial.points[-1]
        d = ensure_writable_dir(self.out / p.dir)
        write_json(d / CODESIGN_JSON, run.to_dict())
        write_design(run, d, f"{self.source} (Pareto point {p.dir}, {partial.limit} = {p.limit:.6g} {partial.unit})")
        self.summary(partial)

    def summary(self, result: ParetoRun) -> list[Path]:
        paths = [self.out / PARETO_JSON, self.out / PARETO_CSV, self.out / PARETO_FIGURE]
        write_json(paths[0], result.to_dict())
        write_csv(paths[1], result.table())
        plot_pareto(result, paths[2])
        return paths

    def finish(self, result: ParetoRun) -> list[Path]:
        return self.summary(result)
