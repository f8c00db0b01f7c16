"""Worst case over the uncertainty box: multi-start projected gradient ascent, with certificates.

**The box** (`uncertainty_box`): a uniform input's bounds; a truncnormal's truncation (an
open side: mean ± 3σ); a normal's mean ± 3σ; a lognormal's exp(ln(median) ± 3σ).

**The search** (`projected_ascent`) runs in box-normalised coordinates z ∈ [0, 1]ᵈ,
x = lo + z·(hi − lo), so one learning rate fits parameters of any unit. K starts (uniform
in the box) move together (`vmap`ped): each step evaluates f and ∇f at the K points, takes an
Adam step (optax) uphill and projects back onto the box (clip). A point whose value or
gradient is not finite (a failed run) stays where it is. The best finite value met on any
path is the result; the best of the K starting points is kept for comparison. One search
costs K·(steps + 1) evaluations (`n_evals`), each with its gradient.

**The certificates** (`worst_case`, the fin): a plain Monte Carlo over the same box with
`n_evals` runs gives `mc_best`, which the search should beat; the worse of the search's best
point and the Monte Carlo's is re-simulated at tight tolerances (`TIGHT`) and reported
(`found_by` says which found it) with its status and SPR margin.
"""

from __future__ import annotations

import dataclasses
import math
import os

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from ._distributions import apply_parameters, parameters_valid
from ._io import ensure_writable_dir, write_figure, write_json
from ._plot.studies import worst_case_figure
from ._progress import compile_notice
from ._metrics import CERTIFICATE_METRICS
from ._modal import spr_certificate
from ._scenario import TIGHT, tight_options
from ._online import T_THETA_6S
from ._study.box import projected_ascent, uncertainty_box
from ._study.evaluate import evaluate_params
from ._study.gradients import FinValues, fin_gradients
from ._study.inputs import check_metrics, load_study, run_key
from ._study.points import run_points
from ._study.status import INVALID, OK, SPR_VIOLATED, STATUS, UNSTABLE
from ._validate import check_int, check_range

# Metrics whose small values are the bad ones; every other metric is worst when largest.
SMALLER_IS_WORSE = ("mu_star", "spr_margin", "theta_6s_deg", "theta_final_deg")



class CertificateGradients(eqx.Module):
    """Per-point function for `mu_star` / `spr_margin`: value, gradient and status from the
    modal model's SPR certificate alone (no time integration is needed for these)."""

    metric: str = eqx.field(static=True)

    def __call__(self, scenario, params):
        def f(p):
            c = spr_certificate(apply_parameters(scenario, p).modal(), scenario.controller.mu)
            valid = parameters_valid(p)
            status = jnp.where(~valid, INVALID, jnp.where(~c.stable, UNSTABLE, jnp.where(c.ok, OK, SPR_VIOLATED)))
            v = jnp.where(status <= SPR_VIOLATED, getattr(c, "mu_star" if self.metric == "mu_star" else "margin"), jnp.nan)
            return v[None], (v[None], status.astype(jnp.int8))

        g, (v, status) = jax.jacfwd(f, has_aux=True)(params)
        return {"values": v, "status": status, **{f"grad:{n}": g[n] for n in params}}


class WorstCaseResult(eqx.Module):
    """**Fields:** `metric`, `direction` ("max"/"min"); `value` (tight re-simulation),
    `params` {name: SI value}, `status`, `spr_margin` [1/s]: the worst point found by either
    the search or the Monte Carlo (the worse of their own values, then re-simulated at tight
    tolerances), `found_by` ("search" or "monte carlo") which of the two found it;
    `value_search` (the search's own value), `search_params` (the search's point),
    `start_value` (best of the K starts); `mc_best`, `mc_params` (a plain Monte Carlo over the
    box with `n_evals` runs); `n_evals`; `n_failed`; `box` {name: [lo, hi]}; `history` (steps + 1, K) the
    metric at each start's point along the search; `mu` [1/s] the controller's μ;
    `damping`, `nominal_damping` (2n,) the modal damping rates 2ζᵢωᵢ [1/s] at the worst point
    and the nominal (whose minimum is μ*); `t`, `theta`, `u`, `nominal_theta`, `nominal_u`
    (the worst and the nominal trajectories on a coarse grid)."""

    metric: str
    direction: str
    value: float
    value_search: float
    params: dict
    status: str
    spr_margin: float
    start_value: float
    mc_best: float
    mc_params: dict
    n_evals: int
    n_failed: int
    box: dict
    t: np.ndarray
    theta: np.ndarray
    u: np.ndarray
    nominal_theta: np.ndarray
    nominal_u: np.ndarray
    found_by: str = "search"
    search_params: dict = eqx.field(default_factory=dict)
    history: np.ndarray = eqx.field(default_factory=lambda: np.zeros((0, 0)))
    mu: float = math.nan
    damping: np.ndarray = eqx.field(default_factory=lambda: np.zeros(0))
    nominal_damping: np.ndarray = eqx.field(default_factory=lambda: np.zeros(0))

    @property
    def beats_mc(self) -> bool:
        """The search's own value is at least as bad as the Monte Carlo's best."""
        s = 1.0 if self.direction == "max" else -1.0
        return bool(np.isfinite(self.value_search) and not s * self.mc_best > s * self.value_search)

    def to_json(self) -> dict:
        f = lambda v: float(v) if math.isfinite(float(v)) else None
        return {"metric": self.metric, "direction": self.direction, "value": f(self.value), "found_by": self.found_by,
                "params": {k: float(v) for k, v in self.params.items()}, "mc_best": f(self.mc_best),
                "n_evals": self.n_evals, "status": self.status, "spr_margin": f(self.spr_margin),
                "value_search": f(self.value_search), "start_value": f(self.start_value), "beats_mc": self.beats_mc,
                "search_params": {k: float(v) for k, v in self.search_params.items()},
                "mc_params": {k: float(v) for k, v in self.mc_params.items()}, "n_failed": self.n_failed,
                "box": {k: [float(a), float(b)] for k, (a, b) in self.box.items()},
                "certificate": {"solver": "kvaerno5", **TIGHT}}  # the [simulation] solver name


def worst_case(
    config,
    uncertain=None,
    *,
    metric: str = "spr_margin",
    direction: str | None = None,
    starts: int = 8,
    steps: int = 30,
    seed: int = 0,
    learning_rate: float = 0.05,
    batch_size: int = 8,
    devices=None,
    out: str | os.PathLike | None = None,
    progress: bool | None = None,
) -> WorstCaseResult:
    """The point of the uncertainty box that maximises (`direction="max"`) or minimises
    `metric`, by multi-start projected gradient ascent, certified (see the module docs).

    **Arguments:** `config` a sweep TOML or a `Scenario` with `uncertain=`; `metric` one of
    `_study.inputs.METRIC_NAMES`; `direction` "max"/"min" (default: "min" for
    `SMALLER_IS_WORSE`, else "max"); `starts` K; `steps` ascent steps; `seed`;
    `learning_rate` (Adam, in box units); `batch_size`, `devices`, `progress` as in `sweep`;
    `out`: write `worst_case.json`, `worst_case.png` there (and the Monte Carlo's chunks).
    """
    scenario, spec = load_study(config, uncertain)
    spec.require_independent('the worst-case search (a box of the inputs)')
    (metric,) = check_metrics((metric,))
    if metric == "theta_6s_deg" and scenario.options.T < T_THETA_6S:
        raise ValueError(f"metric 'theta_6s_deg' is not reached: the horizon T = {scenario.options.T:g} s is shorter "
                         f"than {T_THETA_6S:g} s (θ(6 s) is NaN); use a horizon T ≥ {T_THETA_6S:g} s or another metric")
    direction = direction or ("min" if metric in SMALLER_IS_WORSE else "max")
    if direction not in ("max", "min"):
        raise ValueError(f"direction = {direction!r} is invalid: must be 'max' or 'min'")
    check_int("starts", starts, low=1, high=1 << 16)
    check_int("steps", steps, low=0, high=1 << 16)
    check_int("seed", seed, low=0, high=2**63 - 1)
    check_range("learning_rate", learning_rate, low=0.0, high=1.0)
    names = spec.names
    lo, hi = uncertainty_box(spec)
    kw = dict(batch_size=batch_size, devices=devices, progress=False)
    to_x = lambda z: {n: lo[i] + z[:, i] * (hi[i] - lo[i]) for i, n in enumerate(names)}
    cert = metric in CERTIFICATE_METRICS

    def value_and_grad(z):
        if cert:
            r = run_points(CertificateGradients(metric), scenario, to_x(z), **kw)
        else:
            r = fin_gradients((metric,), lambda fn: run_points(fn, scenario, to_x(z), **kw))
        ok = r["status"] <= SPR_VIOLATED
        grad = np.stack([r[f"grad:{n}"][:, 0] for n in names], axis=-1)
        return np.where(ok, r["values"][:, 0], np.nan), grad * (hi - lo)

    z0 = np.asarray(jax.random.uniform(jax.random.key(seed), (starts, len(names)), dtype=jnp.float64))
    res = projected_ascent(value_and_grad, z0, steps=steps, learning_rate=learning_rate, maximize=direction == "max")
    n = res["n_evals"]
    # The Monte Carlo baseline: as many plain runs over the same box (another seed stream).
    zm = np.asarray(jax.random.uniform(jax.random.fold_in(jax.random.key(seed), 1), (n, len(names)), dtype=jnp.float64))
    fn = CertificateGradients(metric) if cert else FinValues((metric,))
    mc = run_points(fn, scenario, to_x(zm), store=None if out is None else os.path.join(out, "runs", "monte_carlo"),
                    key=run_key(scenario, spec, fn, seed=seed, n=n, batch_size=batch_size), label="monte carlo",
                    batch_size=batch_size, devices=devices, progress=progress)
    mv = np.where(mc["status"] <= SPR_VIOLATED, mc["values"][:, 0], np.nan)
    sign = 1.0 if direction == "max" else -1.0
    k = int(np.nanargmax(sign * mv)) if np.isfinite(mv).any() else 0
    # The worst point found by either: the Monte Carlo's when its value is strictly worse than
    # the search's own (or the search found nothing finite). The certificate: that point (and
    # the nominal, for the figure) re-simulated at tight tolerances.
    tight = dataclasses.replace(scenario, options=tight_options(scenario.options))
    best = {n: float(lo[i] + res["z"][i] * (hi[i] - lo[i])) for i, n in enumerate(names)}
    mc_params = {n: float(to_x(zm[k : k + 1])[n][0]) for n in names}
    v_search = float(res["value"])
    mc_wins = bool(np.isfinite(mv[k]) and (not np.isfinite(v_search) or sign * mv[k] > sign * v_search))
    worst = mc_params if mc_wins else best
    nominal = dict(zip(names, spec.nominal))
    points = {n: jnp.array([worst[n], nominal[n]]) for n in names}
    with compile_notice("the tight-tolerance re-simulation (kvaerno5)"):
        r = jax.tree.map(np.asarray, _tight_eval(tight, points))
    value = float(r["metrics"][metric][0]) if metric in r["metrics"] else float(
        np.where(r["status"][0] <= SPR_VIOLATED, r[metric][0], np.nan))
    damping = np.asarray(_damping(scenario, points))
    result = WorstCaseResult(
        metric=metric, direction=direction, value=value, value_search=v_search, params=worst,
        status=STATUS[int(r["status"][0])], spr_margin=float(r["spr_margin"][0]), start_value=float(res["start_value"]),
        mc_best=float(mv[k]), mc_params=mc_params, n_evals=n, n_failed=res["n_failed"],
        box={n: (float(lo[j]), float(hi[j])) for j, n in enumerate(names)},
        t=np.linspace(0.0, float(scenario.options.T), r["theta"].shape[1]), theta=r["theta"][0], u=r["u"][0],
        nominal_theta=r["theta"][1], nominal_u=r["u"][1], found_by="monte carlo" if mc_wins else "search",
        search_params=best, history=np.asarray(res["history"]), mu=float(scenario.controller.mu), damping=damping[0],
        nominal_damping=damping[1],
    )
    if out is not None:
        out = ensure_writable_dir(out)
        write_json(out / "worst_case.json", result.to_json())
        write_figure(out / "worst_case.png", worst_case_figure(result))
    return result


@eqx.filter_jit
def _damping(scenario, params):
    """2ζᵢωᵢ [1/s] of each point's modal model (the terms whose minimum is μ*, eq 28)."""
    return jax.vmap(lambda p: apply_parameters(scenario, p).modal().damping)(params)


@eqx.filter_jit
def _tight_eval(scenario, params):
    return jax.vmap(lambda p: evaluate_params(scenario, p, 201))(params)
