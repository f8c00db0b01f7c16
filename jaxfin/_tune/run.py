"""`run_tuning`: tune, then evaluate on the held-out validation ensemble, with timing and a
progress bar."""

from __future__ import annotations

import math
import time

import jax
import numpy as np

from .._progress import Progress, compile_notice
from .._study.scenarios import CALIB_OFFSET
from .config import TuneConfig, _objective
from .params import gains_to_user, params_for_gains
from .result import TuneTiming, TuneTrajectories, TuningRun
from .tuner import EnsembleEval, Tuner


def _summary(ev: EnsembleEval, mu: float) -> dict:
    ok = np.asarray(ev.terms.ok)
    m = ev.metrics

    def stats(x):
        """Mean and 95th percentile over the finished samples; a time never reached (NaN
        settling, see `jaxfin.Metrics`) is counted apart in `n_not_reached`, not averaged."""
        x = np.asarray(x, dtype=float)[ok]
        reached = x[np.isfinite(x)]
        out = {"mean": float("nan"), "p95": float("nan")}
        if reached.size:
            out = {"mean": float(np.mean(reached)), "p95": float(np.percentile(reached, 95))}
        if reached.size < x.size:
            out["n_not_reached"] = int(x.size - reached.size)
        return out

    mu_star = np.asarray(ev.mu_star)
    cert = np.asarray(ev.certifiable)
    margin = mu_star - mu
    return {
        "n": int(ok.size),
        "n_failed": int((~ok).sum()),
        "loss_terms": {"E": stats(ev.terms.E), "U": stats(ev.terms.U)},
        "J_mean": float(np.mean(np.asarray(ev.J)[ok])) if ok.any() else float("nan"),
        "ise_theta": stats(m.ise_theta),
        "ise_ref": stats(m.ise_ref),
        "settling_time": stats(m.settling_time),
        "peak_voltage": stats(m.peak_voltage),
        "ise_u": stats(m.ise_u),
        "spr": {
            "mu": mu,
            "min_mu_star": float(mu_star.min()),
            "min_margin": float(margin.min()),
            "n_spr_ok": int(((margin > 0) & cert).sum()),
            "n_not_certifiable": int((~cert).sum()),
        },
    }


class _LossBar:
    """The sweep's progress bar (`jaxfin._progress.Progress`, stderr, only on a TTY) with
    the current loss in its label."""

    def __init__(self, total: int, enabled: bool | None = None):
        self.bar = Progress(total=total, label="tune", unit="steps", enabled=enabled)

    def update(self, loss: float) -> None:
        self.bar.label = f"tune loss {loss:.6g}"
        self.bar.update(1)

    def close(self) -> None:
        self.bar.close()


def run_tuning(tuner: Tuner, *, progress: bool | None = None, log=None) -> TuningRun:
    """Tune, then evaluate on the held-out validation ensemble. **Returns** a `TuningRun`
    (`to_dict()`: the contents of `tune.json`; `trajectories`: the figure's nominal runs).
    `progress`: the loss bar (None: on a TTY; False: off); `log`: a callable for progress
    messages (None: silent)."""
    cfg = tuner.cfg
    log = log or (lambda *a: None)
    train = tuner.train_batch(0)
    val = tuner.val_batch()
    calib = None
    if cfg.n_calib > 0:  # μ_max also from a larger draw; the penalty covers the rest
        calib = tuner.samples(CALIB_OFFSET, cfg.n_calib)
    with compile_notice("the tuner's ensemble and its gradient"):  # init compiles the forward and the step
        params0, consts, opt_state = tuner.init(train, calib=calib)
    chunk = cfg.n_samples

    gains0 = tuner.gains(params0, consts)
    scenario_gains = {
        "mu": tuner.base.controller.mu,
        "Gamma": tuner.base.controller.Gamma,
        "nu0": tuner.base.controller.nu0,
        "Gamma_p": tuner.base.controller.Gamma_p,
    }
    log(f"ensemble: {tuner.sample_source}; mu_max = {float(consts.mu_max):.6g} 1/s; evaluating validation before tuning")
    val_scn = tuner.evaluate(*params_for_gains(cfg, consts, scenario_gains), val, chunk)
    val0 = tuner.evaluate(params0, consts, val, chunk)
    nom0 = tuner.nominal_run(params0, consts)  # the figure's trajectories, on the save grid

    losses, penalties, failed, times, gains_hist = [], [], [], [], []
    params, best = params0, None
    bar = _LossBar(cfg.steps, enabled=progress) if progress is not False else None
    t_compile = None
    for k in range(cfg.steps):
        batch = train if not cfg.resample else tuner.train_batch(k)
        t0 = time.perf_counter()
        new_params, opt_state, info = tuner.step(params, opt_state, consts, batch)
        jax.block_until_ready((new_params, info.loss))
        dt = time.perf_counter() - t0
        if k == 0:
            t_compile = dt
        else:
            times.append(dt)
        params_last = params
        loss = float(info.loss)
        losses.append(loss)
        penalties.append(float(info.penalty))
        failed.append(int(info.n_failed))
        gains_hist.append(gains_to_user(info.gains))
        if math.isfinite(loss) and (best is None or loss < best[0]):
            best = (loss, params)
        params = new_params
        if bar is not None:
            bar.update(loss)
    if bar is not None:
        bar.close()
    # Forward cost, measured like the step time: after compilation, on the same training
    # batch, at the gains of the last step (the ODE's cost depends on them), median of 3.
    reps = []
    for _ in range(3):
        t0 = time.perf_counter()
        jax.block_until_ready(tuner.forward(params_last, consts, batch))
        reps.append(time.perf_counter() - t0)
    t_forward = float(np.median(reps[1:]))  # the first may compile the forward program
    # The final parameters' loss (the last update is not yet evaluated by a step).
    final_loss = tuner.loss(params, consts, train) if not cfg.resample else float("nan")
    if best is not None and math.isfinite(final_loss) and best[0] < final_loss:
        params = best[1]  # keep the best iterate seen on the training ensemble
        final_loss = best[0]
    gains1 = tuner.gains(params, consts)
    val1 = tuner.evaluate(params, consts, val, chunk)
    nom1 = tuner.nominal_run(params, consts)
    # What the SPR cap costs: the tuned Γ with μ doubled past the cap (a forward probe).
    probe_gains = dict(gains1, mu=2.0 * consts.mu_max)
    probe = tuner.evaluate(*params_for_gains(cfg, consts, probe_gains), val, chunk) if cfg.tune_mu else None

    t_step = float(np.median(times)) if times else float("nan")
    mu0, mu1 = float(gains0["mu"]), float(gains1["mu"])
    validation = {
        "scenario_gains": _summary(val_scn, float(scenario_gains["mu"])),
        "before": _summary(val0, mu0),
        "after": _summary(val1, mu1),
        "spr_relaxed_probe": _summary(probe, 2.0 * float(consts.mu_max)) if probe is not None else None,
    }
    for name in ("before", "after"):
        validation[name]["loss"] = validation[name]["J_mean"]
    return TuningRun(
        config={k: getattr(cfg, k) for k in TuneConfig.__dataclass_fields__},
        objective=_objective(cfg, tuner.base),
        reference=tuner.base.controller.reference,
        ensemble=tuner.sample_source,
        uncertain=tuner.spec.describe(),
        mu_max=float(consts.mu_max),
        spr_box=tuner.spr_box.to_json(),
        spr_over=("the [uncertain] box (exact: zeta at its lowest value)" if tuner.spr_box.exact else
                  "the [uncertain] box (zeta at its lowest value, the other parameters by a search) and the training "
                  "samples"),
        normalizers={"E0": float(consts.E0), "U0": float(consts.U0)},
        scenario_gains=gains_to_user(scenario_gains),
        initial=gains_to_user(gains0),
        tuned=gains_to_user(gains1),
        loss_per_step=losses,
        penalty_per_step=penalties,
        failed_per_step=failed,
        gains_per_step=gains_hist,
        final_train_loss=final_loss,
        validation=validation,
        timing=TuneTiming(
            forward_ensemble_s=t_forward,  # after compilation, the last step's gains and batch
            step_s=t_step,  # median over steps 2..K (step 1 includes compilation)
            first_step_incl_compile_s=t_compile,
            gradient_forward_ratio=t_step / t_forward if t_forward > 0 else float("nan"),
            n_samples=cfg.n_samples,
            step_traces=tuner.trace_count,
        ),
        trajectories=TuneTrajectories(
            t=np.asarray(nom0.t),
            theta_before=np.asarray(nom0.theta),
            u_before=np.asarray(nom0.u),
            theta_after=np.asarray(nom1.theta),
            u_after=np.asarray(nom1.u),
            theta_cmd=float(tuner.base.controller.theta_cmd),
        ),
    )

