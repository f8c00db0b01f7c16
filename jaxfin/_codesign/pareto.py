"""The Pareto study of co-design: the optimum re-solved over a range of one limit
(`jaxfin codesign --pareto field_max=0.5e6:4e6:8`, or a `[pareto]` table), warm-started,
with one compilation of the step for the whole front (docs/codesign.md, "Pareto study").

**Order: from the tightest limit to the loosest, warm-started.** A design that met a
tighter limit on the training set (with the back-off) meets every looser one: so each point
after the first starts from the best design evaluated so far in the study (every iterate of
every earlier point: its training objective and worst-sample constraint values are in the
history, no re-evaluation) that meets *this* point's limits with the back-off; when there
is none, from the previous point's returned design. The previous point's returned design is
among those candidates whenever that point is training-feasible, and `run_codesign` counts
its start among the iterates it returns the best of (the best training-feasible iterate),
so a looser limit never gives a worse training objective than a tighter one: the front is
monotone in the training objective from the first training-feasible point on (up to the
rounding of one re-evaluation, ~1e-15 relative). The reverse order would start every point
outside its own feasible set and guarantee nothing. Each point's multipliers restart at 0
(its first steps explore; the start remains a candidate). The validation objective (the
held-out estimate, what `pareto.png` draws) is not selected on, so it is not guaranteed
monotone. For the guarantee the SPR constraint's scale (its normalizer, which also sets the
back-off slack 5 %·μ*) is the first point's initial mean μ* for every point, not each
point's own start. The first point gets `[codesign] steps` (the cold start); later points
get `[pareto] steps` (default: the same).

"Tight" is the small end of an upper limit (`field_max` [V/m], `u_max` [V], `mass_max` [kg])
and the large end of a lower one (`omega1_min` [rad/s], `spr_margin_min` [1/s]).

**One compilation.** The limits, the SPR scale, the start and the multipliers are array
arguments of the compiled step (`optimizer`); the swept constraint is on at every point,
so every point has the same constraint names and the same `DesignSpec`: the step and the forward
evaluation compile once for the study (each point's `step_traces` is 0 after the first).
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
from dataclasses import dataclass
from typing import Any, Callable, NamedTuple

import equinox as eqx
import numpy as np

from .. import _interrupt
from .._progress import Progress
from .._scenario import Scenario
from .._validate import check_field_unit, check_table, did_you_mean
from .config import (
    DEFAULT_CODESIGN,
    DEFAULT_DESIGN,
    CodesignConfig,
    codesign_config_from_dict,
)
from .._plot.labels import OBJECTIVE_UNITS
from .._study.param_box import BoxedParameter, parse_param_box
from .optimizer import TRACES, Codesigner
from .problem import Constraint, constraints_of, normalized
from .result import CodesignRun
from .run import read_tables, run_codesign


class Limit(eqx.Module):
    """A limit of `[codesign]` that a Pareto study can sweep. **Fields:** `name` (the
    `[codesign]` key), `constraint` (the constraint it bounds, `problem.constraints_of`),
    `sense` ("<=": an upper limit, tight at its small end; ">=": a lower limit, tight at its
    large end), `unit`, `strict` (the valid range is value > 0; else value ≥ 0)."""

    name: str = eqx.field(static=True)
    constraint: str = eqx.field(static=True)
    sense: str = eqx.field(static=True)
    unit: str = eqx.field(static=True)
    strict: bool = eqx.field(static=True)

    def range_text(self) -> str:
        return f"{'> 0' if self.strict else '≥ 0'} [{self.unit}]"


LIMITS = {
    "field_max": Limit("field_max", "field", "<=", "V/m", True),
    "u_max": Limit("u_max", "peak_voltage", "<=", "V", True),
    "mass_max": Limit("mass_max", "mass", "<=", "kg", True),
    "omega1_min": Limit("omega1_min", "omega1", ">=", "rad/s", True),
    "spr_margin_min": Limit("spr_margin_min", "spr_margin", ">=", "1/s", False),
}
FLAG_SYNTAX = "LIMIT=LOW:HIGH:N (e.g. field_max=0.5e6:4e6:8)"


class ParetoConfig(eqx.Module):
    """The `[pareto]` table (or `--pareto LIMIT=LOW:HIGH:N`).

    **Fields:** `limit` (a key of `LIMITS`), `low` < `high` (in the limit's unit, within its
    valid range: `LIMITS[limit].range_text()`), `n` ≥ 2 points, linearly spaced,
    `np.linspace(low, high, n)`; `steps` (optimizer steps of every point after the first;
    None: `[codesign] steps`).
    """

    limit: str = eqx.field(static=True)
    low: float = eqx.field(static=True)
    high: float = eqx.field(static=True)
    n: int = eqx.field(static=True)
    steps: int | None = eqx.field(default=None, static=True)

    def __check_init__(self):
        if self.limit not in LIMITS:
            raise ValueError(f"pareto.limit = {self.limit!r}{did_you_mean(str(self.limit), LIMITS)}: must be one of "
                             f"{', '.join(map(repr, LIMITS))} (an optional limit of [codesign])")
        lim = LIMITS[self.limit]
        for name in ("low", "high"):
            v = getattr(self, name)
            ok = math.isfinite(v) and (v > 0 if lim.strict else v >= 0)
            if not ok:
                raise ValueError(f"pareto.{name} = {v!r}: {self.limit} must be finite and {lim.range_text()}")
        if not self.low < self.high:
            raise ValueError(f"pareto: low = {self.low!r} must be < high = {self.high!r} ({self.limit} [{lim.unit}])")
        if isinstance(self.n, bool) or not isinstance(self.n, int) or self.n < 2:
            raise ValueError(f"pareto.n = {self.n!r}: must be an integer ≥ 2 (points of the front)")
        if self.steps is not None and (isinstance(self.steps, bool) or not isinstance(self.steps, int) or self.steps < 1):
            raise ValueError(f"pareto.steps = {self.steps!r}: must be an integer ≥ 1 (steps of each point after the first)")

    @property
    def spec(self) -> Limit:
        return LIMITS[self.limit]

    def values(self) -> np.ndarray:
        """The limits in the order they are solved: from the tightest to the loosest (module doc)."""
        v = np.linspace(self.low, self.high, self.n)
        return v if self.spec.sense == "<=" else v[::-1]

    def to_dict(self) -> dict:
        return {"limit": self.limit, "low": self.low, "high": self.high, "n": self.n, "steps": self.steps}


_KEYS = ("limit", "low", "high", "n", "steps")


def pareto_config_from_dict(table: dict) -> ParetoConfig:
    """Validate a `[pareto]` table {limit, low, high, n[, steps]}: unknown or missing keys,
    wrong types and values outside the valid range are one-line errors naming the key."""
    data = check_table("pareto", table, _KEYS, ints=("n", "steps"), strs=("limit",))
    missing = [k for k in ("limit", "low", "high", "n") if k not in data]
    if missing:
        raise ValueError(f"[pareto] needs limit, low, high and n; missing: {', '.join(missing)} "
                         f"(e.g. limit = \"field_max\", low = 0.5e6, high = 4e6, n = 8)")
    cfg = ParetoConfig(**data)
    if cfg.limit == "field_max":  # V/m, not kV/mm
        check_field_unit("pareto field_max low", cfg.low)
    return cfg


def parse_pareto_flag(text: str) -> dict:
    """`--pareto LIMIT=LOW:HIGH:N` → the `[pareto]` table {limit, low, high, n} (validated
    by `pareto_config_from_dict`)."""
    name, eq, rest = str(text).partition("=")
    parts = rest.split(":")
    if not eq or len(parts) != 3 or not name.strip():
        raise ValueError(f"--pareto {text!r}: must be {FLAG_SYNTAX}")
    try:
        low, high = float(parts[0]), float(parts[1])
    except ValueError:
        raise ValueError(f"--pareto {text!r}: LOW and HIGH must be numbers ({FLAG_SYNTAX})") from None
    try:
        n = int(parts[2])
    except ValueError:
        raise ValueError(f"--pareto {text!r}: N = {parts[2]!r} must be an integer ≥ 2 ({FLAG_SYNTAX})") from None
    return {"limit": name.strip(), "low": low, "high": high, "n": n}


@dataclass(frozen=True)
class ParetoPoint:
    """One point of the front (one re-solve of the co-design at one limit).

    **Fields:** `index` (solve order, 0 = the tightest), `limit` (the swept limit's value),
    `steps`; `initial` (the warm start: the previous point's design; point 0: the
    scenario's) and `design` {key: value}; `objective` {train, val, initial_train,
    initial_val} (the returned design on the training and validation sets; at the start);
    `feasible` (every constraint on every validation sample, as `CodesignRun.feasible`),
    `feasible_train`; `limiting` (the constraints active on the training set or violated on
    validation, `CodesignRun.limiting`), `swept_limiting` (the swept limit's constraint is
    among them); `constraints` {name: {value, limit, unit, sense, satisfied}} on validation;
    `n_failed` (validation samples that failed or are SPR-uncertifiable); `time_s`,
    `step_traces` (compilations of the step during this point: 0 after the first);
    `dir` (where `jaxfin codesign --pareto` writes its `codesign.json`).
    """

    index: int
    limit: float
    steps: int
    start: dict[str, int | None] | None
    initial: dict[str, float]
    design: dict[str, float]
    objective: dict[str, float]
    feasible: bool
    feasible_train: bool
    limiting: list[str]
    swept_limiting: bool
    constraints: dict[str, dict]
    n_failed: int
    time_s: float
    step_traces: int
    dir: str

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def point_of(k: int, value: float, run: CodesignRun, lim: Limit, time_s: float, start: dict | None) -> ParetoPoint:
    o, f = run.objective, run.failures["val"]
    keep = ("value", "limit", "unit", "sense", "satisfied")
    return ParetoPoint(
        index=k, limit=float(value), steps=int(run.config["steps"]), start=start, initial=dict(run.initial),
        design=dict(run.design),
        objective={"train": o["final"], "val": o["final_val"], "initial_train": o["initial"], "initial_val": o["initial_val"]},
        feasible=bool(run.feasible), feasible_train=bool(run.feasible_train), limiting=list(run.limiting),
        swept_limiting=lim.constraint in run.limiting,
        constraints={n: {k2: c[k2] for k2 in keep} for n, c in run.constraints.items()},
        n_failed=int(f["n_failed"] + f["n_uncertifiable"]), time_s=float(time_s),
        step_traces=int(run.timing["step_traces"]), dir=f"point_{k}")


@dataclass(frozen=True)
class ParetoRun:
    """What `run_pareto` returns; `to_dict()` is exactly `pareto.json`.

    **Fields:** `limit` (the swept `[codesign]` key), `constraint` (the constraint it
    bounds), `unit`, `sense`, `order` ("tightest to loosest"); `pareto` (the `[pareto]`
    table), `config` (the `[codesign]` configuration of point 0, every field), `design_vars`
    {key: {low, high, scale, unit}}, `objective` {name, statistic, direction}; `spr_scale`
    [1/s] (the SPR constraint's normalizer, fixed for the study); `points` (`ParetoPoint`,
    in solve order); `complete` (False while points are missing: a study written point by
    point, or interrupted); `timing` {total_s, step_traces (compilations of the step in
    the study: 0 or 1), first_step_incl_compile_s}. `runs` (each point's `CodesignRun`,
    written as `point_K/codesign.json`) is not in the JSON.
    """

    limit: str
    constraint: str
    unit: str
    sense: str
    order: str
    pareto: dict[str, Any]
    config: dict[str, Any]
    design_vars: dict[str, dict]
    objective: dict[str, str]
    spr_scale: float
    points: list[ParetoPoint]
    complete: bool
    timing: dict[str, float]
    runs: list[CodesignRun]

    def to_dict(self) -> dict:
        """The contents of `pareto.json` (no per-point runs: those are `point_K/codesign.json`)."""
        return {
            "limit": self.limit, "constraint": self.constraint, "unit": self.unit, "sense": self.sense,
            "order": self.order, "pareto": self.pareto, "config": self.config, "design_vars": self.design_vars,
            "objective": self.objective, "spr_scale": self.spr_scale, "complete": self.complete,
            "n_points": len(self.points), "n_feasible": sum(p.feasible for p in self.points),
            "points": [p.to_dict() for p in self.points], "timing": self.timing,
        }

    def table(self) -> dict[str, np.ndarray]:
        """One row per point (the columns of `pareto.csv`): `index`, the limit (named by
        it), `objective_train`, `objective_val`, `feasible`, `feasible_train`, `limiting`
        (names joined by ";"), each validation constraint's value, then the design."""
        pts = self.points
        cols: dict[str, np.ndarray] = {
            "index": np.asarray([p.index for p in pts], dtype=int),
            self.limit: np.asarray([p.limit for p in pts], dtype=float),
            "objective_train": np.asarray([p.objective["train"] for p in pts], dtype=float),
            "objective_val": np.asarray([p.objective["val"] for p in pts], dtype=float),
            "feasible": np.asarray([p.feasible for p in pts], dtype=bool),
            "feasible_train": np.asarray([p.feasible_train for p in pts], dtype=bool),
            "limiting": np.asarray([";".join(p.limiting) for p in pts], dtype=object),
        }
        for name in (pts[0].constraints if pts else {}):
            cols[name] = np.asarray([p.constraints[name]["value"] for p in pts], dtype=float)
        for key in self.design_vars:
            cols[key] = np.asarray([p.design[key] for p in pts], dtype=float)
        return cols


class Candidate(NamedTuple):
    """A design evaluated on the training set during the study: its objective, its worst
    sample's constraint values {name: value}, where it was evaluated (`point`, `step`; step
    None: the point's returned design)."""

    objective: float
    values: dict[str, float]
    design: dict[str, float]
    point: int
    step: int | None


def candidates_of(k: int, run: CodesignRun) -> list[Candidate]:
    """Every iterate of point k's history with every training sample solved, and its
    returned design."""
    out = [Candidate(e["objective"], e["constraints"], e["design"], k, e["step"]) for e in run.history
           if e["n_failed"] == 0 and math.isfinite(e["objective"])]
    if run.failures["train"]["n_failed"] == 0:
        out.append(Candidate(run.objective["final"], {n: c["value"] for n, c in run.constraints_train.items()},
                             run.design, k, None))
    return out


def best_start(pool: list[Candidate], cons: tuple[Constraint, ...], backoff: float, direction: str) -> Candidate | None:
    """The best candidate (by training objective) that meets every constraint of `cons`
    with the back-off, g_j + backoff ≤ 0 as the step enforces it; None if none does."""
    ok = [c for c in pool if all(normalized(c.values[x.name], x.limit, x.scale, x.sense) + backoff <= 0.0 for x in cons)]
    sign = 1.0 if direction == "minimize" else -1.0
    return min(ok, key=lambda c: sign * c.objective) if ok else None


def _warm(dvars: tuple[BoxedParameter, ...], design: dict[str, float]) -> tuple[BoxedParameter, ...]:
    """The design variables started at `design` (clipped onto each box: the returned
    design is inside it up to the rounding of z ↔ x)."""
    return tuple(dataclasses.replace(v, init=min(max(float(design[v.key]), v.low), v.high)) for v in dvars)


def run_pareto(base: Scenario, dvars: tuple[BoxedParameter, ...], cfg: CodesignConfig, uncertain: dict | None,
               pcfg: ParetoConfig, *, progress: bool | str | None = None, log: Callable[[str], None] | None = None,
               on_point: Callable[[ParetoRun, CodesignRun], None] | None = None) -> ParetoRun:
    """Re-solve the co-design at each limit of `pcfg` (tightest first, warm-started: module
    doc). `on_point(partial, run)` is called after each point with the study so far
    (`complete` False) and that point's `CodesignRun` (the CLI writes its files there, so
    that an interrupted study keeps its finished points). **Returns** a `ParetoRun`.
    **Raises:** `ValueError` before tracing for a configuration of any point that is
    invalid."""
    log = log or (lambda msg: None)
    lim = pcfg.spec
    values = pcfg.values()
    steps_later = pcfg.steps if pcfg.steps is not None else cfg.steps
    # Every point's configuration, validated before anything is traced.
    # Each point is certified by the Kvaerno5 re-simulation (unless certify = false); the
    # random-search baseline is a single run's comparison, skipped in a study.
    cfgs = [dataclasses.replace(cfg, **{pcfg.limit: float(v)}, steps=cfg.steps if k == 0 else steps_later, baseline=False)
            for k, v in enumerate(values)]
    # The ensembles and the checks of the design against [uncertain], once, before tracing.
    Codesigner(base, dvars, cfgs[0], uncertain)
    t_start = time.perf_counter()
    traces0 = TRACES["step"]
    bar = Progress(total=len(values), label=f"pareto {pcfg.limit}", unit="points", enabled=progress, announce=False)
    say = bar.write if bar.mode != "off" else log
    meta = dict(limit=pcfg.limit, constraint=lim.constraint, unit=lim.unit, sense=lim.sense, order="tightest to loosest",
                pareto=pcfg.to_dict(), config={k: getattr(cfgs[0], k) for k in CodesignConfig.__dataclass_fields__},
                design_vars={v.key: {"low": v.low, "high": v.high, "scale": v.scale, "unit": v.unit} for v in dvars},
                objective={"name": cfg.objective, "statistic": cfg.statistic, "direction": cfg.direction})
    points: list[ParetoPoint] = []
    runs: list[CodesignRun] = []
    spr_scale: float | None = None
    dv, start = dvars, None
    pool: list[Candidate] = []
    t_compile = math.nan

    def study(complete: bool) -> ParetoRun:
        return ParetoRun(**meta, spr_scale=spr_scale, points=list(points), complete=complete, runs=list(runs),
                         timing={"total_s": time.perf_counter() - t_start, "step_traces": TRACES["step"] - traces0,
                                 "first_step_incl_compile_s": t_compile})

    ounit = f" {OBJECTIVE_UNITS[cfg.objective]}" if OBJECTIVE_UNITS.get(cfg.objective) else ""
    try:
        for k, (value, cfg_k) in enumerate(zip(values, cfgs)):
            t0 = time.perf_counter()
            # The point's "compiling …" (first point only) and "stopped: …" lines.
            point_log = lambda m: say(m if m.startswith("compiling") else f"pareto point_{k}: {m}") \
                if m.startswith(("compiling", "stopped")) else None
            run = run_codesign(Codesigner(base, dv, cfg_k, uncertain), progress=False, mu_star_ref=spr_scale, log=point_log)
            if k == 0:
                spr_scale = float(run.constraints_train["spr_margin"]["scale"])
                t_compile = float(run.timing["first_step_incl_compile_s"])
            point = point_of(k, value, run, lim, time.perf_counter() - t0, start)
            points.append(point)
            runs.append(run)
            say(f"pareto point_{k} ({k + 1}/{len(values)}): {pcfg.limit} = {value:.6g} {lim.unit}: {cfg.objective} "
                f"{point.objective['train']:.5g}{ounit} (training), {point.objective['val']:.5g}{ounit} (validation); "
                f"{'feasible' if point.feasible else 'NOT feasible'}; limiting: {', '.join(point.limiting) or 'none'}")
            if on_point is not None:
                on_point(study(False), run)
            bar.update(1)
            _interrupt.check()  # a Ctrl-C swallowed during the point stops here, its files written
            if k + 1 < len(values):  # the next (looser) point's start (module doc)
                pool += candidates_of(k, run)
                best = best_start(pool, constraints_of(cfgs[k + 1], base, spr_scale), cfg.backoff, cfg.direction)
                best = best or Candidate(math.nan, {}, run.design, k, None)
                dv, start = _warm(dvars, best.design), {"point": best.point, "step": best.step}
    finally:
        bar.close()
    return study(True)


def pareto(scenario: Scenario | str | os.PathLike | None = None, design: dict | None = None, codesign: dict | None = None,
           uncertain: dict | None = None, pareto: dict | ParetoConfig | None = None, *, progress: bool | None = False,
           log=None, on_point=None) -> ParetoRun:
    """A Pareto study from Python: the scenario (or a co-design file's path) and the tables
    as dicts, as `codesign(...)` (None: the file's, else the documented defaults,
    `DEFAULT_DESIGN`, `DEFAULT_CODESIGN` on the paper's case at a 3° command), and `pareto`
    the `[pareto]` table {limit, low, high, n[, steps]} (or a `ParetoConfig`; required,
    from the file if it has one). Bad input raises `ValueError`/`TypeError` naming the key
    before anything is traced."""
    scenario, design, codesign, uncertain, pareto = read_tables(scenario, design, codesign, uncertain, pareto)
    if pareto is None:
        raise ValueError("pareto = None: give the [pareto] table, e.g. {'limit': 'field_max', 'low': 0.5e6, 'high': 4e6, 'n': 8}")
    pcfg = pareto if isinstance(pareto, ParetoConfig) else pareto_config_from_dict(pareto)
    sc = scenario
    dvars = parse_param_box(DEFAULT_DESIGN if design is None else design, sc)
    cfg = codesign_config_from_dict(DEFAULT_CODESIGN if codesign is None else codesign)
    return run_pareto(sc, dvars, cfg, uncertain, pcfg, progress=progress, log=log, on_point=on_point)
