"""The certificate of `jaxfin codesign` (as `jaxfin worst-case` certifies
its point): the returned design and the initial one re-simulated on every validation sample
with an independent solver at tight tolerances, diffrax Kvaerno5 at `jaxfin._scenario.TIGHT`
(`tight_options`), instead of the optimizer's RODAS4 at its defaults.

The re-simulation is the same per-sample evaluation as the optimizer's (`sample_quantities`
through `simulate_metrics`: ISE θ and the other metrics by quadrature over each accepted
step's dense output, peak |u| the maximum over its Lobatto nodes, never a save grid; μ*, ω_1
and the static voltage from the eigenproblem and the static solve, which no solver changes),
so the objective and every constraint are recomputed from the Kvaerno5 run's continuous
solution with the same functions (`report`). `certified`: every constraint holds on every
validation sample, every solve succeeded and every sample is SPR-certifiable, under the tight
run. The relative differences from the optimizer's own validation numbers measure how much
the default solver's error could have moved the verdict.
"""

from __future__ import annotations

import math
import time

import equinox as eqx

from .._scenario import TIGHT, Scenario, tight_options
from .optimizer import Codesigner
from .report import report

SOLVER = "kvaerno5"  # the [simulation] solver name of `tight_options`' DiffraxSolver()


def tight_batch(batch: Scenario) -> Scenario:
    """The batched scenario with the certificate's solver and tolerances (same T)."""
    return eqx.tree_at(lambda s: s.options, batch, tight_options(batch.options))


def _rel(a: float, b: float) -> float:
    """(a − b)/|b| (NaN when undefined)."""
    return (a - b) / abs(b) if b != 0 and math.isfinite(a) and math.isfinite(b) else math.nan


def _entry(tight: tuple, optimizer: tuple[float, dict]) -> dict:
    F, cons, feasible, failures = tight
    F_o, cons_o = optimizer
    return {
        "objective": F,
        "objective_optimizer": F_o,
        "objective_relative_difference": _rel(F, F_o),
        "constraints": {n: {"value": c["value"], "limit": c["limit"], "unit": c["unit"], "sense": c["sense"],
                            "satisfied": c["satisfied"], "value_optimizer": cons_o[n]["value"],
                            "relative_difference": _rel(c["value"], cons_o[n]["value"])} for n, c in cons.items()},
        "feasible": feasible,
        "failures": failures,
    }


def certify(designer: Codesigner, z_design, z_initial, val: Scenario, chunk: int, *,
            design_val: tuple[float, dict], initial_val: tuple[float, dict]) -> dict:
    """Re-simulate `z_design` and `z_initial` on the validation batch `val` at tight
    tolerances (module doc), after `designer.set_constraints`. `design_val`, `initial_val`:
    the optimizer's (objective, constraints) of each on `val`. **Returns:** the
    `certificate` entry of `codesign.json`."""
    t0 = time.perf_counter()
    tb = tight_batch(val)
    design = _entry(report(designer.evaluate(z_design, tb, chunk), designer), design_val)
    initial = _entry(report(designer.evaluate(z_initial, tb, chunk), designer), initial_val)
    sign = 1.0 if designer.cfg.direction == "minimize" else -1.0
    return {
        "solver": SOLVER,
        **TIGHT,
        "n_samples": design["failures"]["n"],
        "certified": design["feasible"],
        "beats_initial": bool(sign * design["objective"] < sign * initial["objective"]),
        "design": design,
        "initial": initial,
        "time_s": time.perf_counter() - t0,
    }
