"""`run_codesign`: the augmented-Lagrangian loop, the choice of the returned design, the
training and validation reports, with a progress bar; `codesign(...)`: the one-call API."""

from __future__ import annotations

import math
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from .._study import spr_box as _spr_box
from .._io import read_scenario_tables
from .._progress import Progress, compile_stats, compile_summary, persistent_cache_dir
from .._scenario import Scenario
from .._study.scenarios import stack_scenarios
from .baseline import random_search
from .certificate import certify
from .config import (
    DEFAULT_CODESIGN,
    DEFAULT_DESIGN,
    DEFAULT_THETA_CMD_DEG,
    CodesignConfig,
    codesign_config_from_dict,
)
from .._plot.labels import OBJECTIVE_UNITS
from .._study.param_box import apply_values, from_unit_box, parse_param_box
from .optimizer import TRACES, Codesigner
from .problem import Q_NAMES, objective_value
from .report import report as _report
from .result import CodesignRun, CodesignTrajectories
from .selection import describe as describe_selection, select as select_design

CODESIGN_TABLES = ("design", "codesign", "uncertain", "pareto")  # the tables of a co-design file besides the scenario's
ACTIVE_TOL = 0.02  # a constraint within 2 % (normalized) of its training boundary is reported as limiting
_COMPILED: set = set()  # structures whose programs this process has compiled (the "compiling" line, once)


def stationarity(zs: list, bests: list, window: int) -> tuple[float, float]:
    """The stationarity measures over the last `window` steps: how far the
    design moved, max_k ‖z_k − z_now‖_∞ in box coordinates, and the relative improvement of
    the best training-feasible objective, (best_then − best_now)/|best_now| (inf while no
    feasible iterate is that old). The loop stops when both are small."""
    if len(zs) <= window:
        return math.inf, math.inf
    z_now = np.asarray(zs[-1])
    moved = float(max(np.max(np.abs(np.asarray(zk) - z_now)) for zk in zs[-window - 1:]))
    then, now = bests[-window - 1], bests[-1]
    improved = (then - now) / abs(now) if math.isfinite(then) and math.isfinite(now) and now != 0 else math.inf
    return moved, float(improved)


def _objective_unit(name: str) -> str:
    u = OBJECTIVE_UNITS.get(name, "")
    return f" {u}" if u else ""


class _Bar:
    def __init__(self, total: int, enabled):
        self.bar = Progress(total=total, label="codesign", unit="steps", enabled=enabled)

    def update(self, F: float, viol: float) -> None:
        self.bar.label = f"codesign objective {F:.5g} violation {viol:.3g}"
        self.bar.update(1)

    def close(self) -> None:
        self.bar.close()


def run_codesign(designer: Codesigner, *, progress: bool | None = None, log=None, mu_star_ref: float | None = None) -> CodesignRun:
    """Optimize, then certify on the validation ensemble. **Returns** a `CodesignRun`.
    `progress`: the bar (None: on a TTY; False: off); `log`: a callable for messages;
    `mu_star_ref` [1/s]: the SPR constraint's scale (None: the initial design's mean μ* on
    the training set; a Pareto study fixes it for all its points, `pareto.run_pareto`)."""
    cfg, dvars = designer.cfg, designer.dvars
    log = log or (lambda *a: None)
    t_start = time.perf_counter()
    traces0 = TRACES["step"]
    train, val = designer.train_batch(), designer.val_batch()
    chunk = cfg.n_samples
    z0 = designer.z0()
    structure = (designer.spec.without_constraints(), chunk, float(designer.base.options.T), designer.base.beam.n_elements)
    first_compile = structure not in _COMPILED
    stats0 = compile_stats()
    if first_compile:  # say so once, before the silent minute; after the first step, how long it took
        _COMPILED.add(structure)
        log("compiling the co-design step and evaluation …")
    designer.update_box_points(z0)
    ev0 = designer.evaluate(z0, train, chunk)
    ok0 = np.asarray(ev0.ok)
    if not ok0.any():
        raise ValueError("every training sample failed to solve at the initial design")
    if mu_star_ref is None:
        mu_star_ref = float(np.mean(np.asarray(ev0.Q)[ok0, Q_NAMES.index("mu_star")]))
    designer.set_constraints(mu_star_ref)
    F0 = float(objective_value(jnp.where(jnp.asarray(ok0)[:, None], jnp.asarray(ev0.Q), 0.0), jnp.asarray(ok0), designer.spec))
    f0 = abs(F0) if abs(F0) > 0 and math.isfinite(F0) else 1.0
    n_c = len(designer.constraints)
    lam = np.zeros(n_c)
    rho = float(cfg.rho)
    unit = _objective_unit(cfg.objective)
    log(f"ensemble: {designer.sample_source}; constraints: {', '.join(c.name for c in designer.constraints)}; "
        f"initial {cfg.objective} ({cfg.statistic}) = {F0:.6g}{unit}")

    opt_state = designer.init_optimizer(z0)
    z = z0
    history, candidates, times = [], [], []
    t_compile = float("nan")
    last_viol = math.inf
    bar = None
    sign = 1.0 if cfg.direction == "minimize" else -1.0
    stop_reason, k = None, -1
    zs, bests = [], []  # iterates and the best training-feasible (signed) objective so far
    for k in range(cfg.steps):
        # Cosine decay of the learning rate to lr_final·learning_rate at the step cap.
        frac = k / max(cfg.steps - 1, 1)
        lr = cfg.learning_rate * (cfg.lr_final + (1.0 - cfg.lr_final) * 0.5 * (1.0 + math.cos(math.pi * frac)))
        opt_state.hyperparams["learning_rate"] = jnp.asarray(lr, dtype=jnp.float64)
        t0 = time.perf_counter()
        z_new, opt_state, info = designer.step(z, opt_state, lam, rho, f0, train)
        jax.block_until_ready(z_new)
        dt = time.perf_counter() - t0
        if k == 0:
            t_compile = dt
            if first_compile:
                log(compile_summary("the co-design step and evaluation", compile_stats() - stats0, persistent_cache_dir()))
        else:
            times.append(dt)
        g = np.asarray(info.terms.g)
        F = float(info.terms.objective)
        viol = float(np.max(np.maximum(g, 0.0))) if n_c else 0.0
        n_failed = int(info.n_failed)
        feasible_k = viol <= 0.0 and n_failed == 0 and math.isfinite(F)
        zs.append(np.asarray(z))
        prev = bests[-1] if bests else math.inf
        bests.append(min(prev, sign * F) if feasible_k else prev)
        moved, improved = stationarity(zs, bests, cfg.patience)
        x = np.asarray(from_unit_box(z, designer.spec, designer.box))
        history.append({
            "step": k,
            "design": {v.key: float(x[i]) for i, v in enumerate(dvars)},
            "objective": F,
            "constraints": {c.name: float(info.terms.values[j]) for j, c in enumerate(designer.constraints)},
            "max_violation": viol,
            "moved": moved,
            "improved": improved,
            "lagrangian": float(info.terms.lagrangian),
            "multipliers": lam.tolist(),
            "rho": rho,
            "learning_rate": lr,
            "n_failed": n_failed,
        })
        if n_failed == 0 and math.isfinite(F):
            candidates.append((viol, sign * F, k, z))
        # Multipliers (PHR): λ ← max(0, λ + ρ g) every `dual_every` steps; ρ grows when the
        # worst violation did not halve since the last update that saw one. The SPR
        # constraint's box points follow the design (a box search, `jaxfin._study.spr_box`).
        if (k + 1) % cfg.dual_every == 0 and n_c:
            lam = np.maximum(0.0, lam + rho * g)
            if viol > 0.0 and viol > 0.5 * last_viol:
                rho = min(rho * cfg.rho_growth, cfg.rho_max)
            last_viol = viol if viol > 0.0 else math.inf
            designer.update_box_points(z_new)
        z = z_new
        if k == 0 and progress is not False:
            # The bar starts after the compiling step: its estimate counts only compiled steps.
            bar = _Bar(cfg.steps, progress)
            bar.bar.skip(1)
        elif bar is not None:
            bar.update(F, viol)
        # Convergence: a training-feasible iterate (with the back-off), and over
        # the last `patience` steps the design moved less than xtol and the best feasible
        # objective improved by less than ftol.
        if feasible_k and moved <= cfg.xtol and improved <= cfg.ftol:
            stop_reason = (f"converged at step {k + 1} of at most {cfg.steps}: feasible on the training set with the "
                           f"back-off, and over the last {cfg.patience} steps the design moved {moved:.2g} <= xtol "
                           f"{cfg.xtol:g} (box coordinates) and the best feasible objective improved by {improved:.2g} "
                           f"<= ftol {cfg.ftol:g} (relative)")
            break
    if bar is not None:
        bar.close()
    n_steps = k + 1
    if stop_reason is None:
        last = history[-1]
        if not any(math.isfinite(b) for b in bests):
            why = f"no iterate was feasible on the training set (last worst normalized violation {last['max_violation']:.3g}, back-off included)"
        else:
            why = (f"still moving: over the last {cfg.patience} steps the design moved {last['moved']:.2g} (xtol {cfg.xtol:g}) "
                   f"and the best feasible objective improved by {last['improved']:.2g} (ftol {cfg.ftol:g})")
        stop_reason = f"step cap reached: {cfg.steps} steps without converging ({why}); raise [codesign] steps or --steps"
    log(f"stopped: {stop_reason}")
    # The last update's design, evaluated (training set) as a candidate too.
    evz = designer.evaluate(z, train, chunk)
    Fz, cz, feas_z, fz = _report(evz, designer)
    if fz["n_failed"] == 0:
        vz = max([0.0] + [max(c["normalized"] + cfg.backoff, 0.0) for c in cz.values()])
        candidates.append((vz, sign * Fz, n_steps, z))
    # The returned design: the best training-ranked iterate that holds on the validation set,
    # the initial design included (`selection`): a feasible start never ends infeasible.
    def feasible_on_validation(c) -> bool:
        designer.update_box_points(c[3], starts=2 * _spr_box.STARTS, steps=2 * _spr_box.STEPS)
        return _report(designer.evaluate(c[3], val, chunk), designer)[2]

    initial = next((c for c in candidates if c[2] == 0), None)
    best, why_selected = select_design(candidates, initial, feasible_on_validation, n_steps=n_steps)
    z_best = best[3]
    log(f"returned design: {why_selected}")

    # SPR over the box at the initial and the returned design (a finer search; both answers
    # stay among the box points of every evaluation below: any point of the box counts).
    box0 = designer.update_box_points(z0, starts=2 * _spr_box.STARTS, steps=2 * _spr_box.STEPS)
    box1 = designer.update_box_points(z_best, starts=2 * _spr_box.STARTS, steps=2 * _spr_box.STEPS)
    ev_train = designer.evaluate(z_best, train, chunk)
    ev_val0 = designer.evaluate(z0, val, chunk)
    ev_val = designer.evaluate(z_best, val, chunk)
    F_tr, cons_tr, feas_tr, fail_tr = _report(ev_train, designer)
    F_v0, cons_v0, _, _ = _report(ev_val0, designer)
    F_v, cons_v, feas_v, fail_v = _report(ev_val, designer)
    # Limiting: active on the training set (within ACTIVE_TOL of its back-off boundary) or
    # violated on the validation set.
    limiting = [n for n in cons_v if cons_tr[n]["normalized"] + cfg.backoff > -ACTIVE_TOL or not cons_v[n]["satisfied"]]
    why = {n: ("violated on the validation set" if not cons_v[n]["satisfied"] else
               f"the training back-off binds: training keeps {cfg.backoff:.0%} of the limit; validation "
               f"{cons_v[n]['value']:.4g} {cons_v[n]['unit']} against the limit {cons_v[n]['limit']:.4g} {cons_v[n]['unit']}")
           for n in limiting}
    t_optimizer = time.perf_counter() - t_start
    holds_over = {c.name: ("the [uncertain] box (exact: zeta at its lowest value)" if box1.exact else
                           "the [uncertain] box (zeta at its lowest value, the other parameters by a search) and "
                           f"the {fail_v['n']} validation samples")
                  if c.name == "spr_margin" else f"the {fail_v['n']} validation samples" for c in designer.constraints}
    # The certificate (tight Kvaerno5 re-simulation on every validation sample) and the
    # random-search baseline with the optimizer's number of solves (certificate.py, baseline.py).
    certificate = baseline = None
    if cfg.certify:
        certificate = certify(designer, z_best, z0, val, chunk, design_val=(F_v, cons_v), initial_val=(F_v0, cons_v0))
        certificate["holds_over"] = holds_over
        for n, c in certificate["design"]["constraints"].items():
            if not c["satisfied"]:
                why[n] = "violated under the certificate's tight re-simulation"
                limiting += [n] if n not in limiting else []
    if cfg.baseline:
        baseline = random_search(designer, train, val, chunk, objective_val=F_v, feasible_val=feas_v, optimizer_s=t_optimizer)

    nominal = stack_scenarios([designer.base] * chunk)
    nom0 = designer.evaluate(z0, nominal, chunk)
    nom1 = designer.evaluate(z_best, nominal, chunk)
    x0 = np.asarray(from_unit_box(z0, designer.spec, designer.box))
    x1 = np.asarray(from_unit_box(z_best, designer.spec, designer.box))
    field_c = [c for c in designer.constraints if c.name == "field"]
    ts = np.linspace(0.0, float(designer.base.options.T), cfg.n_traj)
    ih = Q_NAMES.index("h_p")
    trajectories = CodesignTrajectories(
        t=ts, theta_initial=np.asarray(nom0.theta[0]), theta_final=np.asarray(nom1.theta[0]),
        u_initial=np.asarray(nom0.u[0]), u_final=np.asarray(nom1.u[0]),
        h_p_initial=float(nom0.Q[0, ih]), h_p_final=float(nom1.Q[0, ih]),
        u_static_initial=float(nom0.Q[0, Q_NAMES.index("u_static")]), u_static_final=float(nom1.Q[0, Q_NAMES.index("u_static")]),
        theta_cmd=float(designer.base.controller.theta_cmd),
        field_max=field_c[0].limit if field_c else math.inf,
    )
    t_step = float(np.median(times)) if times else float("nan")
    spr_box = {"design": {**box1.to_json(), "mu": float(nom1.Q[0, Q_NAMES.index("mu")]),
                          "margin": box1.mu_star - float(nom1.Q[0, Q_NAMES.index("mu")])},
               "initial": {**box0.to_json(), "mu": float(nom0.Q[0, Q_NAMES.index("mu")]),
                           "margin": box0.mu_star - float(nom0.Q[0, Q_NAMES.index("mu")])}}
    nominal_q = lambda ev: {n: float(ev.Q[0, i]) for i, n in enumerate(Q_NAMES) if n not in ("objective", "mu_star_spr")}
    return CodesignRun(
        config={k: getattr(cfg, k) for k in CodesignConfig.__dataclass_fields__},
        design_vars={v.key: {"low": v.low, "high": v.high, "scale": v.scale, "unit": v.unit} for v in dvars},
        ensemble=designer.sample_source,
        uncertain=designer.spec_table.describe(),
        initial={v.key: float(x0[i]) for i, v in enumerate(dvars)},
        design={v.key: float(x1[i]) for i, v in enumerate(dvars)},
        objective={"name": cfg.objective, "statistic": cfg.statistic, "direction": cfg.direction,
                   "initial": F0, "final": F_tr, "initial_val": F_v0, "final_val": F_v},
        constraints=cons_v,
        constraints_train=cons_tr,
        constraints_initial=cons_v0,
        feasible=feas_v and (certificate is None or certificate["certified"]),
        feasible_train=feas_tr,
        limiting=limiting,
        limiting_reasons=why,
        holds_over=holds_over,
        spr_box=spr_box,
        stop_reason=stop_reason,
        n_steps=n_steps,
        nominal={"initial": {cfg.objective: float(nom0.Q[0, 0]), **nominal_q(nom0)},
                 "design": {cfg.objective: float(nom1.Q[0, 0]), **nominal_q(nom1)}},
        failures={"train": fail_tr, "val": fail_v},
        history=history,
        timing={"step_s": t_step, "first_step_incl_compile_s": t_compile,
                "total_s": time.perf_counter() - t_start, "step_traces": TRACES["step"] - traces0},
        trajectories=trajectories,
        scenario=apply_values(designer.base, jnp.asarray(x1), designer.spec),
        certificate=certificate,
        baseline=baseline,
        selection={**describe_selection(best, n_steps), "why": why_selected},
    )


def read_tables(scenario, design, codesign, uncertain, pareto=None):
    """(scenario, design, codesign, uncertain, pareto) for the Python API: `scenario` a
    `Scenario`, None (the paper's case at a 3° command) or a co-design file's path, whose
    tables fill the ones not given (None). **Raises:** `ValueError` for a file without
    `[design]` when none is given."""
    if isinstance(scenario, (str, os.PathLike)):
        sc, extras = read_scenario_tables(scenario, extra_tables=CODESIGN_TABLES)
        if design is None and "design" not in extras:
            raise ValueError(f"{os.fspath(scenario)}: no [design] table: name the parameters to optimize, e.g. "
                             "h_p = { low = 1e-4, high = 1e-3 }")
        pick = lambda given, name, default=None: extras.get(name, default) if given is None else given
        return sc, pick(design, "design"), pick(codesign, "codesign", {}), pick(uncertain, "uncertain"), pick(pareto, "pareto")
    sc = Scenario.paper(theta_cmd_deg=DEFAULT_THETA_CMD_DEG) if scenario is None else scenario
    return sc, design, codesign, uncertain, pareto


def codesign(scenario: Scenario | str | os.PathLike | None = None, design: dict | None = None, codesign: dict | None = None,
             uncertain: dict | None = None, *, progress: bool | None = False, log=None) -> CodesignRun:
    """Co-design from Python. `scenario`: a `Scenario`, or the path of a co-design TOML file
    (its scenario and its `[design]`, `[codesign]`, `[uncertain]` tables, as `jaxfin codesign
    --config` reads it; the dicts given here replace the file's tables); None: the paper's
    case at a 3° command. `design` (the `[design]` table), `codesign` (the `[codesign]`
    table) and `uncertain` (the sweep's syntax) as dicts; None: the file's, else the
    documented defaults (`DEFAULT_DESIGN`, `DEFAULT_CODESIGN`). Bad input raises
    `ValueError`/`TypeError` naming the key before anything is traced."""
    sc, design, codesign, uncertain, _ = read_tables(scenario, design, codesign, uncertain)
    dvars = parse_param_box(DEFAULT_DESIGN if design is None else design, sc)
    cfg = codesign_config_from_dict(DEFAULT_CODESIGN if codesign is None else codesign)
    return run_codesign(Codesigner(sc, dvars, cfg, uncertain), progress=progress, log=log)
