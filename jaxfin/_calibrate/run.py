"""`run_calibration`: the multi-start fit, the noise estimate, the Gauss–Newton covariance and
the identifiability analysis; `calibrate(...)`: the one-call API."""

from __future__ import annotations

import dataclasses
import math
import os
import time
import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .. import _interrupt
from .._io import scenario_from_dict
from .._online import forward_mode
from .._params import BY_TOML
from .._study.scenarios import stack_scenarios
from .._study.param_box import logit
from .._validate import JaxfinWarning
from .config import Calibration, parse_calibration, read_calibration
from .data import SIGNAL_UNITS, SIGNALS
from .gof import goodness_of_fit
from .identifiability import covariance, name_combination
from .problem import FAILED_RESIDUAL, FINAL_VALUES, Arrays, Box, CalibrationSpec, dx_dw, residuals_x, solve, to_x
from .result import CalibrationRun
from .quasi_random import sobol_sequence

Z_95 = 1.959963984540054  # the 97.5 % quantile of the standard normal
STATIONARY = 0.01  # the largest Gauss–Newton step left along an identifiable direction, in its standard errors
PROFILE_SE = (1.0, 2.0, 3.0)  # the profile's grid on each side of x̂, in standard errors
PROFILE_AGREE = 0.2  # the quadratic interval is trusted where each profile end lies within 20 % of it
MAX_ELEMENTS = int(BY_TOML["beam.n_elements"].high)  # no finer mesh to check against beyond the registry's largest
MESH_SHIFT = 1.0  # the mesh check warns where a parameter moves by more than this many standard errors
UNIT_RATIO = 10.0  # a signal whose data RMS is this far (either way) from the model's at the start gets a unit hint
_COMPILED: set = set()
_start_residuals = eqx.filter_jit(residuals_x)


def build(cal: Calibration, sigma: dict[str, float]) -> tuple[CalibrationSpec, Arrays]:
    """The static spec and the data arrays of `cal`, with the noise stds `sigma` per signal."""
    exps = cal.experiments
    T = float(cal.base.options.T)
    metrics = tuple(sorted({k for e in exps for k in e.targets}))
    has_data = any(e.data for e in exps)
    spec = CalibrationSpec(paths=tuple(v.path for v in cal.params), scales=tuple(v.scale for v in cal.params), metrics=metrics,
                has_data=has_data, has_targets=bool(metrics), final_only=bool(metrics) and set(metrics) <= set(FINAL_VALUES),
                rtol=cal.config.rtol, atol=cal.config.atol,
                max_steps=cal.config.max_steps)
    try:
        batch = stack_scenarios([forward_mode(e.scenario) for e in exps])
    except ValueError:
        raise ValueError("the experiments' scenarios differ in structure (a schedule of another length, a maneuver in "
                         "one only, ...): every experiment must share the scenario's structure (one compiled program)") from None
    m = max([1] + [len(e.t) for e in exps])
    E, K = len(exps), len(metrics)
    ts, y, w = np.full((E, m), T), np.zeros((E, 3, m)), np.zeros((E, 3, m))
    tv, tw = np.zeros((E, K)), np.zeros((E, K))
    for i, e in enumerate(exps):
        n = len(e.t)
        ts[i, :n] = e.t
        for s, vals in e.data.items():
            j = SIGNALS.index(s)
            y[i, j, :n] = vals
            w[i, j, :n] = 1.0 / sigma[s]
        for k, (v, sd) in e.targets.items():
            tv[i, metrics.index(k)], tw[i, metrics.index(k)] = v, 1.0 / sd
    pm = np.array([p.mean if p else 0.0 for p in cal.priors])
    pw = np.array([1.0 / p.std if p else 0.0 for p in cal.priors])
    box = Box(low=jnp.asarray([v.low for v in cal.params]), high=jnp.asarray([v.high for v in cal.params]))
    f = lambda a: jnp.asarray(a, dtype=jnp.float64)
    p = len(cal.params)
    return spec, Arrays(batch=batch, ts=f(ts), y=f(y), w=f(w), tv=f(tv), tw=f(tw), pm=f(pm), pw=f(pw), box=box,
                        pinned=jnp.zeros(p, dtype=bool), w_pinned=jnp.zeros(p))


def starts(cal: Calibration, n: int) -> np.ndarray:
    """(n, p) box coordinates z of the starts: the initial values, then Sobol points 1, 2, …"""
    z0 = np.array([v.to_unit(v.init) for v in cal.params])
    if n == 1:
        return z0[None]
    return np.vstack([z0[None], sobol_sequence(n - 1, len(cal.params), skip=1)])


def unpack(r, arrays: Arrays):
    """The model's values from the weighted residuals: the (E, 3, m) table of θ, θ̇, u at the
    measurement times (NaN where nothing was measured) and the (E, K) target metrics (NaN
    where no target): y + r/w (the residuals are (model − data)·w)."""
    r = np.asarray(r)
    w, tw = np.asarray(arrays.w), np.asarray(arrays.tw)
    nd, nt = w.size, tw.size
    with np.errstate(invalid="ignore", divide="ignore"):
        tab = np.where(w > 0, np.asarray(arrays.y) + r[:nd].reshape(w.shape) / w, np.nan)
        mv = np.where(tw > 0, np.asarray(arrays.tv) + r[nd:nd + nt].reshape(tw.shape) / tw, np.nan)
    return tab, mv


def _fit_starts(spec, arrays, zs):
    out = []
    for z in zs:
        fit = solve(jnp.asarray(logit(z)), arrays, spec)
        out.append(jax.device_get(fit))
        _interrupt.check()  # a Ctrl-C swallowed during the compilation (in a gc callback) stops here
    return out


# The unit mistakes a hint names, per signal: (the data's RMS over the model's, the guess).
_UNIT_GUESSES = {"theta": ((180.0 / math.pi, "theta in degrees? (the theta column is read in rad: name it theta_deg)"),),
                 "theta_dot": ((180.0 / math.pi, "theta_dot in deg/s? (it is read in rad/s)"),),
                 "u": ((1e-3, "u in kV? (it is read in V)"), (1e3, "u in mV? (it is read in V)"))}


def unit_hints(cal: Calibration, tab0) -> list[str]:
    """The signals whose measured magnitude (RMS over all experiments) is more than UNIT_RATIO
    from the model's at the start point (`tab0`, (E, 3, m)), each with a guess at the unit
    mistake where the ratio is within a factor 3 of one (`_UNIT_GUESSES`)."""
    out = []
    for s in SIGNALS:
        d, m = [], []
        for i, e in enumerate(cal.experiments):
            if s in e.data:
                d.append(e.data[s])
                m.append(np.asarray(tab0[i, SIGNALS.index(s), : len(e.t)]))
        if not d:
            continue
        d, m = np.concatenate(d), np.concatenate(m)
        if not np.all(np.isfinite(m)):
            continue
        rd, rm = math.sqrt(float(np.mean(d**2))), math.sqrt(float(np.mean(m**2)))
        if rm == 0.0 or rd == 0.0:
            continue
        ratio = rd / rm
        if 1.0 / UNIT_RATIO <= ratio <= UNIT_RATIO:
            continue
        guess = [g for f, g in _UNIT_GUESSES.get(s, ()) if abs(math.log(ratio / f)) < math.log(3.0)]
        out.append(f"{s}: the data's RMS {rd:.4g} {SIGNAL_UNITS[s]} is {ratio:.3g}× the model's {rm:.4g} {SIGNAL_UNITS[s]} "
                   "at the start point: " + (guess[0] if guess else "a unit or scale factor in the data, or a start far "
                                             "from the rig?"))
    return out


def refined(cal: Calibration, n_elements: int, x) -> Calibration:
    """`cal` at `n_elements` finite elements, started at x (the mesh check's refit)."""
    def with_n(tables):
        t = {k: dict(v) for k, v in tables.items()}
        t.setdefault("beam", {})["n_elements"] = n_elements
        return t

    base, _ = scenario_from_dict(with_n(cal.tables), source=cal.source)
    exps = []
    for e in cal.experiments:
        t = with_n(cal.tables)
        for full, v in e.overrides.items():
            tab, k = full.split(".")
            t.setdefault(tab, {})[k] = v
        exps.append(dataclasses.replace(e, scenario=scenario_from_dict(t, source=cal.source)[0]))
    params = tuple(dataclasses.replace(v, init=float(xj)) for v, xj in zip(cal.params, x))
    return dataclasses.replace(cal, base=base, experiments=tuple(exps), params=params)


def mesh_check(cal: Calibration, sigma: dict, fit, std: np.ndarray, ok_j: np.ndarray, names) -> dict:
    """Refit from the estimate at n_elements + 1 and compare (LM from the estimate: a few steps,
    in the program of a fit at that mesh, the same step cap):
    **returns** {n_elements, from_n, estimate {name: x}, shift_se {name: (x_fine − x̂)/σ̂, None
    where x̂ has no interval}, max_shift_se, cost, steps, passed (every |shift| ≤ MESH_SHIFT),
    failed_solve}."""
    n0 = int(cal.base.beam.n_elements)
    fine = refined(cal, n0 + 1, np.asarray(fit.x))
    spec, arrays = build(fine, sigma)
    f = jax.device_get(solve(jnp.asarray(fit.w), arrays, spec))
    x, x_hat = np.asarray(f.x), np.asarray(fit.x)
    failed = bool(np.any(np.asarray(f.r) == FAILED_RESIDUAL))
    shift = {n: (float((x[j] - x_hat[j]) / std[j]) if ok_j[j] and std[j] > 0 and not failed else None)
             for j, n in enumerate(names)}
    mx = max((abs(v) for v in shift.values() if v is not None), default=0.0)
    return {"n_elements": n0 + 1, "from_n": n0, "estimate": {n: float(v) for n, v in zip(names, x)}, "shift_se": shift,
            "max_shift_se": mx, "cost": 0.5 * float(np.asarray(f.r) @ np.asarray(f.r)), "steps": int(f.steps),
            "passed": bool(mx <= MESH_SHIFT and not failed), "failed_solve": failed}


def _initial_sigma(cal: Calibration) -> dict[str, float]:
    """The first round's σ per signal with noise = "estimate": 1 % of the signal's spread (only
    the relative weighting of the first round depends on it)."""
    out = {}
    for s in SIGNALS:
        vals = np.concatenate([e.data[s] for e in cal.experiments if s in e.data] or [np.zeros(0)])
        if vals.size:
            out[s] = max(0.01 * float(np.std(vals)), 1e-12 + 1e-6 * float(np.max(np.abs(vals))))
    return out


def _signal_rss(cal: Calibration, tab, sigma) -> dict[str, tuple[float, int]]:
    """Σ (model − data)² and the count per signal (unweighted, in the signal's unit)."""
    out = {}
    for s in SIGNALS:
        rss, n = 0.0, 0
        for i, e in enumerate(cal.experiments):
            if s in e.data:
                d = np.asarray(tab[i, SIGNALS.index(s), : len(e.t)]) - e.data[s]
                rss += float(d @ d)
                n += len(e.t)
        if n:
            out[s] = (rss, n)
    return out


def profile_likelihood(cal: Calibration, spec: CalibrationSpec, arrays: Arrays, fit, std: np.ndarray, which) -> dict:
    """The profile likelihood of each parameter j in `which` (docs/calibration.md): x_j held at
    x̂_j ± c·σ̂_j for c in PROFILE_SE (inside the box), the others refitted by LM from the
    previous point outward (one compiled program: the pin is data), and the deviance
    D(x_j) = ‖r‖² − ‖r̂‖² (= 2Δcost). Where the Gauss–Newton interval holds, D = c²; the profile's
    95 % interval is where D ≤ χ²₁(0.95) = 1.96², located by linear interpolation of √D
    between grid points. **Returns** {name: {"values", "deviance", "ci95" ([low, high], an end
    None where D stays below 3.84 out to 3σ̂ or the bound), "quadratic_ci95", "agrees" (both
    ends found, each within PROFILE_AGREE of the quadratic one in σ̂ units), "lower_cost"
    (a point of lower cost than x̂ was found: x̂ is not the optimum)}}."""
    names = [v.key.split(".")[-1] for v in cal.params]
    x_hat = np.asarray(fit.x)
    r2_hat = float(np.asarray(fit.r) @ np.asarray(fit.r))
    out = {}
    for j in which:
        v = cal.params[j]
        rows = [(0.0, float(x_hat[j]), 0.0)]
        ends = []
        for side in (-1.0, 1.0):
            w_prev, c_prev, rd_prev, end = np.asarray(fit.w), 0.0, 0.0, None
            for c in PROFILE_SE:
                x = float(x_hat[j] + side * c * std[j])
                z = v.to_unit(x)
                if not 1e-9 < z < 1 - 1e-9:
                    break  # beyond the box: the profile ends there
                wj = float(logit(z))
                a = eqx.tree_at(lambda a: (a.pinned, a.w_pinned), arrays,
                                (jnp.arange(len(names)) == j, jnp.zeros(len(names)).at[j].set(wj)))
                f = jax.device_get(solve(jnp.asarray(w_prev).at[j].set(wj), a, spec))
                r = np.asarray(f.r)
                if np.any(r == FAILED_RESIDUAL):
                    break  # a solve failed there: no profile beyond
                D = float(r @ r) - r2_hat
                rows.append((side * c, x, D))
                rd = math.sqrt(max(D, 0.0))
                if end is None and rd >= Z_95:
                    c_end = c_prev + (Z_95 - rd_prev) * (c - c_prev) / (rd - rd_prev)
                    end = float(x_hat[j] + side * c_end * std[j])
                w_prev, c_prev, rd_prev = np.asarray(f.w), c, rd
                if end is not None:
                    break
            ends.append(end)
        rows.sort()
        quad = [float(x_hat[j] - Z_95 * std[j]), float(x_hat[j] + Z_95 * std[j])]
        agrees = all(e is not None for e in ends) and all(
            abs(abs(e - x_hat[j]) / std[j] - Z_95) <= PROFILE_AGREE * Z_95 for e in ends)
        out[names[j]] = {"values": [x for _, x, _ in rows], "se_units": [c for c, _, _ in rows],
                         "deviance": [d for _, _, d in rows], "ci95": ends, "quadratic_ci95": quad,
                         "agrees": bool(agrees), "lower_cost": bool(min(d for _, _, d in rows) < -1e-6 * max(r2_hat, 1.0))}
    return out


def run_calibration(cal: Calibration, *, log=None) -> CalibrationRun:
    """Fit, estimate the noise (if asked), and analyse the optimum. **Returns** a `CalibrationRun`."""
    log = log or (lambda *a: None)
    t_start = time.perf_counter()
    cfg = cal.config
    names = [v.key.split(".")[-1] for v in cal.params]
    # "estimate" with no time series (targets only): nothing to estimate, the targets carry their std.
    estimate_noise = cfg.noise == "estimate" and any(e.data for e in cal.experiments)
    sigma = _initial_sigma(cal) if cfg.noise == "estimate" else dict(cfg.noise)
    for note in cal.notes:
        log(f"note: {note}")
    spec, arrays = build(cal, sigma)
    zs = starts(cal, cfg.n_starts)
    hints = []
    if spec.has_data:
        # The data's magnitude against the model's at the start, before the fit: a column in
        # another unit (θ in degrees, u in kV) fits to nonsense at the bounds, or not at all.
        r_start = jax.device_get(_start_residuals(to_x(jnp.asarray(logit(zs[0])), spec, arrays.box), arrays, spec))
        _interrupt.check()
        hints = unit_hints(cal, unpack(r_start, arrays)[0])
        for h in hints:
            warnings.warn(f"unit check: {h}", JaxfinWarning, stacklevel=2)
    structure = (spec, arrays.ts.shape, len(cal.experiments), float(cal.base.options.T), cal.base.beam.n_elements)
    if structure not in _COMPILED:
        _COMPILED.add(structure)
        log("compiling the calibration's Levenberg–Marquardt program (forward-mode Jacobians through the closed loop; "
            "first run of this structure) …")
    fits = _fit_starts(spec, arrays, zs)
    cost = lambda f: 0.5 * float(np.sum(np.asarray(f.r) ** 2))
    best = min(range(len(fits)), key=lambda i: cost(fits[i]))
    per_start = [{"start": {n: float(x) for n, x in zip(names, np.asarray(to_x(jnp.asarray(logit(z)), spec, arrays.box)))},
                  "estimate": {n: float(x) for n, x in zip(names, np.asarray(f.x))}, "cost": cost(f),
                  "steps": int(f.steps), "converged": bool(f.ok)} for z, f in zip(zs, fits)]
    fit = fits[best]
    noise_rounds = []
    if estimate_noise:
        # σ_s² = RSS_s / (n_s − p·n_s/N_data): the residual variance per signal, its degrees of
        # freedom shared in proportion to the signal's count; refit from the last estimate.
        n_data = sum(len(e.t) * len(e.data) for e in cal.experiments)
        p = len(names)
        for k in range(cfg.noise_iterations):
            tab, _ = unpack(fit.r, arrays)
            stats = _signal_rss(cal, tab, sigma)
            new = {s: math.sqrt(rss / max(n - p * n / n_data, 1.0)) for s, (rss, n) in stats.items()}
            change = max(abs(new[s] / sigma[s] - 1.0) for s in new)
            sigma = {**sigma, **new}
            noise_rounds.append({"round": k + 1, "sigma": dict(new), "relative_change": change})
            _, arrays = build(cal, sigma)
            fit = jax.device_get(solve(jnp.asarray(fit.w), arrays, spec))
            _interrupt.check()
            if change < 1e-3:
                break
    r0 = np.asarray(fits[0].r0)  # the first start is the initial values
    x_hat = np.asarray(fit.x)
    dxdw = np.asarray(dx_dw(jnp.asarray(fit.w), spec, arrays.box))
    z_hat = np.array([v.to_unit(float(x)) for v, x in zip(cal.params, x_hat)])
    bound = (z_hat < 1e-6) | (z_hat > 1 - 1e-6) | (dxdw == 0.0)
    at_bound = [n for n, b in zip(names, bound) if b]
    free = ~bound
    p_all = len(names)
    # The analysis is over the free parameters, those on a bound held there: the box mapping
    # saturates (∂x/∂w → 0), so their columns say nothing about the data, and a parameter
    # the data push out of the box is not a parameter the data cannot see.
    J_x = np.zeros_like(np.asarray(fit.J))
    J_x[:, free] = np.asarray(fit.J)[:, free] / dxdw[None, free]
    scale = np.where(x_hat != 0, np.abs(x_hat), np.array([v.high - v.low for v in cal.params]))
    names_free = [n for n, f in zip(names, free) if f]
    cov = np.zeros((p_all, p_all))
    V = np.zeros((p_all, int(free.sum())))
    if free.any():
        cov_f, s, V_f, keep = covariance(J_x[:, free], scale[free], cfg.identifiability)
        cov[np.ix_(free, free)] = cov_f
        V[free, :] = V_f
    else:
        s, V_f, keep = np.zeros(0), np.zeros((0, 0)), np.zeros(0, dtype=bool)
    # Stationary along the identifiable directions: the Gauss–Newton step along v_k is
    # (u_kᵀr)/s_k, i.e. |u_kᵀr| standard errors of that combination (u_k the left singular
    # vectors of J_s); along a non-identifiable direction the optimizer may wander without
    # changing the fit, and its tolerance on the step is never met (docs/calibration.md).
    Js_free = J_x[:, free] * scale[None, free]
    if keep.any() and np.all(np.isfinite(Js_free)):
        U = np.linalg.svd(Js_free, full_matrices=False)[0]
        gn_step = float(np.max(np.abs(U[:, keep].T @ np.asarray(fit.r)), initial=0.0))
    else:
        gn_step = 0.0 if np.all(np.isfinite(Js_free)) else math.inf
    stationary = gn_step <= STATIONARY
    weak = [name_combination(names_free, V_f[:, i], s[i], cfg.identifiability) for i in range(len(s)) if not keep[i]]
    unmeaningful = {n for c in weak for n in c["parameters"]} | set(at_bound)
    std = np.sqrt(np.maximum(np.diag(cov), 0.0))
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = cov / np.outer(std, std)
    ok_j = np.array([n not in unmeaningful for n in names])
    corr = np.where(np.outer(ok_j, ok_j), corr, np.nan)
    np.fill_diagonal(corr, 1.0)
    tab, mv = unpack(fit.r, arrays)
    stats = _signal_rss(cal, tab, sigma)
    rms = {s_: math.sqrt(rss / n) for s_, (rss, n) in stats.items()}
    targets = {e.name: {k: {"value": v, "std": sd, "model": float(mv[i, spec.metrics.index(k)]),
                            "residual": (float(mv[i, spec.metrics.index(k)]) - v) / sd}
                        for k, (v, sd) in e.targets.items()} for i, e in enumerate(cal.experiments) if e.targets}
    profile = None
    if cfg.profile:
        which = [j for j, n in enumerate(names) if ok_j[j]]
        log(f"profile likelihood: {len(which)} parameter(s), up to {2 * len(PROFILE_SE)} refits each …")
        profile = profile_likelihood(cal, spec, arrays, fit, std, which)
    n_res = int(np.sum(np.asarray(arrays.w) > 0) + np.sum(np.asarray(arrays.tw) > 0) + np.sum(np.asarray(arrays.pw) > 0))
    failed = bool(np.any(np.asarray(fit.r) == FAILED_RESIDUAL)) or not np.all(np.isfinite(np.asarray(fit.J)))
    # The goodness of fit at the given noise (gof.py), with the fitted degrees of freedom
    # the number of identifiable directions.
    gof = None if failed else goodness_of_fit(
        fit.r, arrays.w.shape, arrays.tw.size, np.asarray(arrays.tw) > 0, np.asarray(arrays.w) > 0,
        np.asarray(arrays.pw) > 0, SIGNALS, int(np.sum(keep)), estimate_noise)
    mesh = None
    if cfg.mesh_check and not failed and gof["passed"] and int(cal.base.beam.n_elements) < MAX_ELEMENTS:
        log(f"mesh check: refitting from the estimate at n_elements = {int(cal.base.beam.n_elements) + 1} "
            "(another compiled program) …")
        mesh = mesh_check(cal, sigma, fit, std, ok_j, names)
        _interrupt.check()
        if not mesh["passed"]:
            moved = ", ".join(f"{n} {v:+.2f} σ̂" for n, v in mesh["shift_se"].items() if v is not None and abs(v) > MESH_SHIFT)
            warnings.warn(f"mesh check: refitted at n_elements = {mesh['n_elements']}, the estimate moves by "
                          + (moved or "a failed solve") + f" (more than {MESH_SHIFT:g} standard error): the intervals leave "
                          f"out the discretization error of n_elements = {mesh['from_n']}; refine [beam] n_elements",
                          JaxfinWarning, stacklevel=2)
    units = {n: v.unit for n, v in zip(names, cal.params)}
    est = {n: float(x) for n, x in zip(names, x_hat)}
    se = {n: (float(std[j]) if ok_j[j] else None) for j, n in enumerate(names)}
    ci = {n: ([float(x_hat[j] - Z_95 * std[j]), float(x_hat[j] + Z_95 * std[j])] if ok_j[j] else None)
          for j, n in enumerate(names)}
    tab0, _ = unpack(fits[0].r0, arrays if not estimate_noise else build(cal, _initial_sigma(cal))[1])
    trajectories = {"t": [np.asarray(e.t) for e in cal.experiments], "model": [np.asarray(tab[i]) for i in range(len(cal.experiments))],
                    "initial": [np.asarray(tab0[i]) for i in range(len(cal.experiments))]}
    return CalibrationRun(
        parameters={n: {"key": v.key, "unit": v.unit, "low": v.low, "high": v.high, "scale": v.scale, "init": v.init,
                        "prior": None if p is None else {"mean": p.mean, "std": p.std}}
                    for n, v, p in zip(names, cal.params, cal.priors)},
        estimate=est, std_error=se, ci95=ci,
        correlation={a: {b: (None if not np.isfinite(corr[i, j]) else float(corr[i, j])) for j, b in enumerate(names)}
                     for i, a in enumerate(names)},
        covariance=[[float(c) for c in row] for row in cov],
        singular_values=[float(v) for v in s],
        singular_vectors=[[float(c) for c in V[:, i]] for i in range(len(s))],
        identifiability_threshold=cfg.identifiability,
        not_identifiable=weak, at_bound=at_bound,
        cost={"initial": 0.5 * float(r0 @ r0), "final": 0.5 * float(np.asarray(fit.r) @ np.asarray(fit.r))},
        n_residuals=n_res, residual_rms=rms, noise={"mode": "estimate" if estimate_noise else ("given" if sigma else "none"), "sigma": sigma,
                                                      "rounds": noise_rounds},
        targets=targets, converged=(bool(fit.ok) or stationary) and not failed, gn_step=gn_step, lm_converged=bool(fit.ok), failed_solve=failed, n_starts=cfg.n_starts,
        best_start=best, starts=per_start, units=units,
        experiments=[{"name": e.name, "data": e.source, "signals": list(e.data), "n": len(e.t), "overrides": e.overrides,
                      "targets": list(e.targets)} for e in cal.experiments],
        timing={"total_s": time.perf_counter() - t_start},
        source=cal.source, config={k: getattr(cfg, k) for k in cfg.__dataclass_fields__},
        trajectories=trajectories, data=[{"t": e.t, **e.data} for e in cal.experiments], calibration=cal,
        profile=profile, goodness_of_fit=gof, unit_hints=hints, mesh_check=mesh, notes=list(cal.notes),
    )


def calibrate(config, *, log=None, **overrides) -> CalibrationRun:
    """Calibrate from Python. `config`: the path of a calibration TOML file (as `jaxfin
    calibrate --config` reads it) or its parsed dict (data paths then relative to the working
    directory). `overrides`: `[calibrate]` settings (`n_starts`, `noise`, ...). Bad input
    raises `ValueError`/`TypeError`/`OSError` naming the key, before anything is traced.
    **Returns** a `CalibrationRun` (`to_dict()` is `calibrate.json`)."""
    if isinstance(config, (str, os.PathLike)):
        cal = read_calibration(config, **overrides)
    elif isinstance(config, dict):
        cal = parse_calibration(config, **overrides)
    elif isinstance(config, Calibration):
        cal = config
    else:
        raise TypeError(f"calibrate: config = {config!r}: must be a TOML path, a dict or a Calibration")
    return run_calibration(cal, log=log)
