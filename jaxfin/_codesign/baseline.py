"""The random-search baseline of `jaxfin codesign`: designs drawn uniformly
in the box coordinates z ∈ [0, 1]^d, as many closed-loop solves on the same training samples
as the optimizer spent, the best training-feasible one kept (the optimizer's rule) and
evaluated on the validation set like the optimizer's design.

**The budget** is counted in closed-loop solves on the training set. The optimizer spends
N·(steps·(d + 1) + 2) of them: the initial evaluation (N), `steps` forward-mode passes over N
samples whose d tangents ride on the primal solve (one `jax.jvp` per design variable, the
primal shared), each counted as d + 1 solves, and the last iterate's evaluation (N). This is
generous to the baseline: on this machine a step's pass (4 samples, 3 tangents) costs about
1.8 forward evaluations of the same samples, not 4 (docs/codesign.md); the wall-clock times of
both are reported too. The validation evaluations are not counted: both get the same one. The random
search gets m = steps·(d + 1) + 2 designs, each solved on the N training samples, m·N solves
in all, in one batched program (`Codesigner.evaluate_candidates`: vmap over designs of vmap
over samples, `CANDIDATE_CHUNK` designs per call). Its stream is the jax PRNG key of the
`[codesign]` seed folded with `BASELINE_STREAM`: reproducible, and independent of the
ensemble's stream.

**The choice** is the optimizer's: among the designs whose every training sample solved, the
best objective among those that keep the back-off on every constraint (max_j (g_j + backoff)
≤ 0); if none does, the least violating one.

**The comparison** is made on the validation set, both designs evaluated alike (the default
solver): the better is the feasible one; if both are feasible, the better objective, "equal"
within `EQUAL_TOL` (relative).
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np

from .config import CodesignConfig
from .optimizer import Codesigner
from .._study.param_box import from_unit_box
from .report import report

CANDIDATE_CHUNK = 16  # designs per compiled call (× n_samples lanes)
BASELINE_STREAM = 21  # folded into the seed's key: the baseline's draws
EQUAL_TOL = 1e-3  # relative difference of the validation objectives reported as "equal"


def optimizer_budget(cfg: CodesignConfig, d: int) -> int:
    """Closed-loop solves of the optimizer on the training set, N·(steps·(d + 1) + 2) (module doc)."""
    return cfg.n_samples * (cfg.steps * (d + 1) + 2)


def compare(sign: float, F_opt: float, feas_opt: bool, F_base: float, feas_base: bool) -> tuple[str, float]:
    """("optimizer better" | "baseline better" | "equal" | "neither feasible", the relative
    difference ±(F_base − F_opt)/|F_opt|, > 0: the baseline is worse)."""
    rel = sign * (F_base - F_opt) / abs(F_opt) if F_opt != 0 and np.isfinite(F_opt) and np.isfinite(F_base) else float("nan")
    if feas_opt != feas_base:
        return ("optimizer better" if feas_opt else "baseline better"), rel
    if not feas_opt:
        return "neither feasible", rel
    if not np.isfinite(rel):
        return ("optimizer better" if np.isfinite(F_opt) else "baseline better"), rel
    return ("equal" if abs(rel) <= EQUAL_TOL else "optimizer better" if rel > 0 else "baseline better"), rel


def random_search(designer: Codesigner, train, val, chunk: int, *, objective_val: float, feasible_val: bool,
                  optimizer_s: float) -> dict:
    """The baseline (module doc), after `designer.set_constraints`. `objective_val`,
    `feasible_val`: the optimizer's design on the validation set; `optimizer_s`: the
    optimizer's wall time [s]. **Returns:** the `baseline` entry of `codesign.json`."""
    cfg, dvars = designer.cfg, designer.dvars
    d = len(dvars)
    budget = optimizer_budget(cfg, d)
    m = budget // cfg.n_samples
    t0 = time.perf_counter()
    key = jax.random.fold_in(jax.random.key(cfg.seed), BASELINE_STREAM)
    Z = np.asarray(jax.random.uniform(key, (m, d), dtype=jnp.float64))
    terms = designer.evaluate_candidates(Z, train, CANDIDATE_CHUNK)
    sign = 1.0 if cfg.direction == "minimize" else -1.0
    viol = np.max(np.maximum(terms.g, 0.0), axis=1) if terms.g.shape[1] else np.zeros(m)
    usable = (terms.n_failed == 0) & np.isfinite(terms.objective)
    feasible = usable & (viol <= 0.0)
    score = np.where(usable, sign * terms.objective, np.inf)
    if feasible.any():
        k = int(np.argmin(np.where(feasible, score, np.inf)))
    elif usable.any():
        k = int(np.lexsort((score, np.where(usable, viol, np.inf)))[0])
    else:
        raise ValueError(f"random-search baseline: every one of its {m} designs had a failed training sample")
    x = np.asarray(from_unit_box(jnp.asarray(Z[k]), designer.spec, designer.box))
    designer.update_box_points(Z[k])  # its SPR over the box, as the optimizer's design gets
    F, cons, feas, fail = report(designer.evaluate(Z[k], val, chunk), designer)
    result, rel = compare(sign, objective_val, feasible_val, F, feas)
    return {
        "method": "uniform random search in the box coordinates, the optimizer's choice rule (jaxfin._codesign.baseline)",
        "budget": {"unit": "closed-loop solves on the training set", "optimizer": budget, "baseline": m * cfg.n_samples,
                   "designs": m, "rule": "N·(steps·(d + 1) + 2): a forward-mode pass with d tangents counts d + 1 solves"},
        "seed": cfg.seed,
        "design": {v.key: float(x[i]) for i, v in enumerate(dvars)},
        "objective_train": float(terms.objective[k]),
        "constraints_train": {c.name: float(terms.values[k, j]) for j, c in enumerate(designer.constraints)},
        "n_train_feasible": int(feasible.sum()),
        "n_failed_designs": int((~usable).sum()),
        "objective_val": F,
        "constraints": cons,
        "feasible": feas,
        "failures": fail,
        "comparison": {"result": result, "relative_difference": rel, "objective_val_optimizer": objective_val,
                       "objective_val_baseline": F, "feasible_optimizer": feasible_val, "feasible_baseline": feas,
                       "equal_tol": EQUAL_TOL},
        "timing": {"baseline_s": time.perf_counter() - t0, "optimizer_s": optimizer_s},
    }
