"""`run_codesign`: the augmented-Lagrangian loop, the choice of the returned design, the
training and validation reports, with a progress bar; `codesign(...)`: the one-call API."""

from __future__ import annotations

import math
import time

import jax
import jax.numpy as jnp
import numpy as np

from .._progress import Progress
from .._scenario import Scenario
from .._tune.ensemble import stack_scenarios
from .baseline import random_search
from .certificate import certify
from .config import (
    DEFAULT_CODESIGN,
    DEFAULT_DESIGN,
    DEFAULT_THETA_CMD_DEG,
    CodesignConfig,
    codesign_config_from_dict,
    parse_design,
)
from .optimizer import TRACES, Codesigner
from .problem import Q_NAMES, objective_value, to_design
from .report import report as _report
from .result import CodesignRun, CodesignTrajectories

ACTIVE_TOL = 0.02  # a constraint within 2 % (normalized) of its training boundary is reported as limiting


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
    log(f"ensemble: {designer.sample_source}; constraints: {', '.join(c.name for c in designer.constraints)}; "
        f"initial {cfg.objective} ({cfg.statistic}) = {F0:.6g}")

    opt_state = designer.init_optimizer(z0)
    z = z0
    history, candidates, times = [], [], []
    t_compile = float("nan")
    last_viol = math.inf
    bar = _Bar(cfg.steps, progress) if progress is not False else None
    sign = 1.0 if cfg.direction == "minimize" else -1.0
    for k in range(cfg.steps):
        # Cosine decay of the learning rate to lr_final·learning_rate at the last step.
        frac = k / max(cfg.steps - 1, 1)
        lr = cfg.learning_rate * (cfg.lr_final + (1.0 - cfg.lr_final) * 0.5 * (1.0 + math.cos(math.pi * frac)))
        opt_state.hyperparams["learning_rate"] = jnp.asarray(lr, dtype=jnp.float64)
        t0 = time.perf_counter()
        z_new, opt_state, info = designer.step(z, opt_state, lam, rho, f0, train)
        jax.block_until_ready(z_new)
        dt = time.perf_counter() - t0
        if k == 0:
            t_compile = dt
        else:
            times.append(dt)
        g = np.asarray(info.terms.g)
        F = float(info.terms.objective)
        viol = float(np.max(np.maximum(g, 0.0))) if n_c else 0.0
        n_failed = int(info.n_failed)
        x = np.asarray(to_design(z, designer.spec, designer.box))
        history.append({
            "step": k,
            "design": {v.key: float(x[i]) for i, v in enumerate(dvars)},
            "objective": F,
            "constraints": {c.name: float(info.terms.values[j]) for j, c in enumerate(designer.constraints)},
            "max_violation": viol,
            "lagrangian": float(info.terms.lagrangian),
            "multipliers": lam.tolist(),
            "rho": rho,
            "learning_rate": lr,
            "n_failed": n_failed,
        })
        if n_failed == 0 and math.isfinite(F):
            candidates.append((viol, sign * F, k, z))
        # Multipliers (PHR): λ ← max(0, λ + ρ g) every `dual_every` steps; ρ grows when the
        # worst violation did not halve since the last update that saw one.
        if (k + 1) % cfg.dual_every == 0 and n_c:
            lam = np.maximum(0.0, lam + rho * g)
            if viol > 0.0 and viol > 0.5 * last_viol:
                rho = min(rho * cfg.rho_growth, cfg.rho_max)
            last_viol = viol if viol > 0.0 else math.inf
        z = z_new
        if bar is not None:
            bar.update(F, viol)
    if bar is not None:
        bar.close()
    # The last update's design, evaluated (training set) as a candidate too.
    evz = designer.evaluate(z, train, chunk)
    Fz, cz, feas_z, fz = _report(evz, designer)
    if fz["n_failed"] == 0:
        vz = max([0.0] + [max(c["normalized"] + cfg.backoff, 0.0) for c in cz.values()])
        candidates.append((vz, sign * Fz, cfg.steps, z))
    if not candidates:
        raise ValueError("every iterate had a failed training sample: no design to report (see the history)")
    feasible_c = [c for c in candidates if c[0] <= 0.0]
    best = min(feasible_c, key=lambda c: c[1]) if feasible_c else min(candidates, key=lambda c: (c[0], c[1]))
    z_best = best[3]

    ev_train = designer.evaluate(z_best, train, chunk)
    ev_val0 = designer.evaluate(z0, val, chunk)
    ev_val = designer.evaluate(z_best, val, chunk)
    F_tr, cons_tr, feas_tr, fail_tr = _report(ev_train, designer)
    F_v0, cons_v0, _, _ = _report(ev_val0, designer)
    F_v, cons_v, feas_v, fail_v = _report(ev_val, designer)
    # Limiting: active on the training set (within ACTIVE_TOL of its back-off boundary) or
    # violated on the validation set.
    limiting = [n for n in cons_v if cons_tr[n]["normalized"] + cfg.backoff > -ACTIVE_TOL or not cons_v[n]["satisfied"]]
    t_optimizer = time.perf_counter() - t_start
    # The certificate (tight Kvaerno5 re-simulation on every validation sample) and the
    # random-search baseline with the optimizer's number of solves (certificate.py, baseline.py).
    certificate = baseline = None
    if cfg.certify:
        certificate = certify(designer, z_best, z0, val, chunk, design_val=(F_v, cons_v), initial_val=(F_v0, cons_v0))
        limiting += [n for n, c in certificate["design"]["constraints"].items() if not c["satisfied"] and n not in limiting]
    if cfg.baseline:
        baseline = random_search(designer, train, val, chunk, objective_val=F_v, feasible_val=feas_v, optimizer_s=t_optimizer)

    nominal = stack_scenarios([designer.base] * chunk)
    nom0 = designer.evaluate(z0, nominal, chunk)
    nom1 = designer.evaluate(z_best, nominal, chunk)
    x0 = np.asarray(to_design(z0, designer.spec, designer.box))
    x1 = np.asarray(to_design(z_best, designer.spec, designer.box))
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
        failures={"train": fail_tr, "val": fail_v},
        history=history,
        timing={"step_s": t_step, "first_step_incl_compile_s": t_compile,
                "total_s": time.perf_counter() - t_start, "step_traces": TRACES["step"] - traces0},
        trajectories=trajectories,
        certificate=certificate,
        baseline=baseline,
    )


def codesign(scenario: Scenario | None = None, design: dict | None = None, codesign: dict | None = None,
             uncertain: dict | None = None, *, progress: bool | None = False, log=None) -> CodesignRun:
    """Co-design from Python: `design` (the `[design]` table), `codesign` (the `[codesign]`
    table) and `uncertain` (the sweep's syntax) as dicts; None: the documented defaults
    (`DEFAULT_DESIGN`, `DEFAULT_CODESIGN` on the paper's case at a 3° command). Bad input
    raises `ValueError`/`TypeError` naming the key before anything is traced."""
    sc = Scenario.paper(theta_cmd_deg=DEFAULT_THETA_CMD_DEG) if scenario is None else scenario
    dvars = parse_design(DEFAULT_DESIGN if design is None else design, sc)
    cfg = codesign_config_from_dict(DEFAULT_CODESIGN if codesign is None else codesign)
    return run_codesign(Codesigner(sc, dvars, cfg, uncertain), progress=progress, log=log)
