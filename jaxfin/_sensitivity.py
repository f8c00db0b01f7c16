"""Global sensitivity: Sobol indices (Saltelli sampling) and derivative-based measures (DGSM).

The estimators are pure functions of model outputs, so they are tested on analytic models
(Ishigami, linear) without any ODE; `sensitivity` applies them to the fin through the
ensemble runner (`_study.points.run_points`) and `_study.evaluate.evaluate_params`.

**Sampling** (Saltelli 2002/2010). Two independent N × d matrices A, B of uniform variates
are mapped through each input's inverse CDF (`Distribution.icdf`); AB⁽ⁱ⁾ is A with column i
taken from B. The model runs on A, B and the d matrices AB⁽ⁱ⁾: N·(d + 2) runs.

**Estimators**, with V the variance of f over the rows of A and B (f centred by its mean there):
- first order  S1ᵢ = (1/N) Σ f(B)(f(AB⁽ⁱ⁾) − f(A)) / V          (Saltelli et al. 2010, eq (b) of Table 2);
- total effect STᵢ = (1/2N) Σ (f(A) − f(AB⁽ⁱ⁾))² / V            (Jansen 1999; Saltelli 2010 eq (f)).
Confidence intervals: percentile bootstrap over the N rows (the d + 2 runs of a row stay
together). A row with any failed run (non-finite output) is dropped from every estimator,
and the number dropped is reported.

**DGSM** (Sobol' & Kucherenko 2009): νᵢ = E[(∂f/∂xᵢ)²] on the rows of A. Reported as
`dgsm` = νᵢ·Var(Xᵢ)/V (dimensionless, comparable with ST) and `st_bound` = Cᵢ·νᵢ/V, an
upper bound on STᵢ by the Poincaré inequality, with Cᵢ the input's Poincaré constant:
(b − a)²/π² for uniform on [a, b], σ² for a normal; for a normal truncated to [a, b]
min(σ², (b − a)²/π²) (Bakry–Émery for a strongly log-concave density on a convex set, and
Payne–Weinberger for a log-concave one on an interval); none for a lognormal (its tails
are too heavy for a Poincaré inequality): `st_bound` is null there.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Callable, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._distributions import Distribution, UncertainSpec
from ._io import ensure_writable_dir, write_figure, write_json
from ._plot.studies import sensitivity_figure
from ._scenario import Scenario
from ._study.gradients import FinValues, fin_gradients
from ._study.inputs import DEFAULT_METRICS, METRIC_NAMES, check_metrics, load_study, run_key
from ._study.points import run_points
from ._study.status import SPR_VIOLATED, STATUS
from ._validate import check_int, warn

LEVEL = 0.95


def saltelli_points(dists: Sequence[Distribution], n_base: int, seed: int) -> np.ndarray:
    """The Saltelli design: rows [A; B; AB⁽¹⁾; …; AB⁽ᵈ⁾], shape (N·(d + 2), d), in the inputs' units."""
    d = len(dists)
    u = np.asarray(jax.random.uniform(jax.random.key(seed), (n_base, 2 * d), dtype=jnp.float64))
    u = np.clip(u, 1e-15, 1.0 - 1e-15)  # keep icdf finite at the ends
    icdf = lambda cols: np.stack([np.asarray(dist.icdf(jnp.asarray(cols[:, i]))) for i, dist in enumerate(dists)], axis=1)
    a, b = icdf(u[:, :d]), icdf(u[:, d:])
    ab = []
    for i in range(d):
        m = a.copy()
        m[:, i] = b[:, i]
        ab.append(m)
    return np.concatenate([a, b, *ab])


def _estimate(fa, fb, fab):
    """S1, ST (…, d) and V (…,) from fa, fb (…, N) and fab (…, d, N)."""
    both = np.concatenate([fa, fb], axis=-1)
    v = np.var(both, axis=-1, ddof=1)
    # Centring leaves both estimators unbiased (E[f(AB⁽ⁱ⁾) − f(A)] = 0) and removes the
    # variance that a large mean would add to S1's product.
    mu = np.mean(both, axis=-1, keepdims=True)
    fa, fb, fab = fa - mu, fb - mu, fab - mu[..., None, :]
    with np.errstate(divide="ignore", invalid="ignore"):
        s1 = np.mean(fb[..., None, :] * (fab - fa[..., None, :]), axis=-1) / v[..., None]
        st = 0.5 * np.mean((fa[..., None, :] - fab) ** 2, axis=-1) / v[..., None]
    return s1, st, v


def sobol_indices(y: np.ndarray, d: int, *, n_boot: int = 1000, seed: int = 0, level: float = LEVEL) -> dict:
    """Sobol S1 and ST with bootstrap CIs from the outputs `y` (N·(d + 2),) on `saltelli_points`.

    **Returns:** {"S1", "ST": (d,), "S1_ci", "ST_ci": (d, 2), "variance", "n_used", "n_dropped"};
    NaN indices when fewer than 2 rows remain or the output does not vary (V = 0).
    """
    y = np.asarray(y, dtype=np.float64)
    n = y.shape[0] // (d + 2)
    if y.shape != (n * (d + 2),) or n < 1:
        raise ValueError(f"y has shape {y.shape}: expected (N·(d + 2),) = (N·{d + 2},) outputs")
    rows = y.reshape(d + 2, n)
    good = np.all(np.isfinite(rows), axis=0)
    rows = rows[:, good]
    fa, fb, fab = rows[0], rows[1], rows[2:]
    nan = np.full(d, np.nan)
    out = {"S1": nan, "ST": nan, "S1_ci": np.full((d, 2), np.nan), "ST_ci": np.full((d, 2), np.nan),
           "variance": math.nan, "n_used": int(good.sum()), "n_dropped": int((~good).sum())}
    if good.sum() < 2:
        return out
    s1, st, v = _estimate(fa, fb, fab)
    if not v > 0:
        return {**out, "variance": float(v)}
    rng = np.random.default_rng(seed)
    boots_s1, boots_st = [], []
    m = fa.shape[0]
    for start in range(0, n_boot, 100):  # blocks bound the memory: 100·(d + 2)·N floats
        idx = rng.integers(0, m, size=(min(100, n_boot - start), m))
        b1, bt, _ = _estimate(fa[idx], fb[idx], np.moveaxis(fab[:, idx], 0, 1))
        boots_s1.append(b1)
        boots_st.append(bt)
    q = 100 * np.array([(1 - level) / 2, (1 + level) / 2])
    ci = lambda b: np.percentile(np.concatenate(b), q, axis=0).T
    return {**out, "S1": s1, "ST": st, "S1_ci": ci(boots_s1), "ST_ci": ci(boots_st), "variance": float(v)}


def poincare_constant(dist: Distribution) -> float | None:
    """The Poincaré constant C of the input (Var g ≤ C·E[g'²]); None where none is known."""
    if dist.kind == "uniform":
        return dist.scale**2 / math.pi**2
    if dist.kind == "normal":
        return dist.scale**2
    if dist.kind == "truncnormal":
        width = dist.high - dist.low
        return min(dist.scale**2, width**2 / math.pi**2) if math.isfinite(width) else dist.scale**2
    return None


def dgsm(grads: np.ndarray, dists: Sequence[Distribution], variance: float) -> dict:
    """DGSM from the gradients `grads` (N, d) at the rows of A (non-finite rows dropped).

    **Returns:** {"nu": (d,) E[(∂f/∂xᵢ)²], "dgsm": νᵢ·Var(Xᵢ)/V, "st_bound": Cᵢ·νᵢ/V (NaN
    without a Poincaré constant), "n_used"}.
    """
    g = np.asarray(grads, dtype=np.float64)
    g = g[np.all(np.isfinite(g), axis=1)]
    nu = np.mean(g**2, axis=0) if g.shape[0] else np.full(len(dists), np.nan)
    var_x = np.array([dist.moments()[1] ** 2 for dist in dists])
    c = np.array([np.nan if poincare_constant(dist) is None else poincare_constant(dist) for dist in dists])
    with np.errstate(divide="ignore", invalid="ignore"):
        return {"nu": nu, "dgsm": nu * var_x / variance, "st_bound": c * nu / variance, "n_used": int(g.shape[0])}


def analyze(f: Callable, dists: Sequence[Distribution], *, n_base: int, seed: int = 0, n_boot: int = 1000,
            grad: Callable | None = None) -> dict:
    """Sobol indices (and DGSM with `grad`) of a vectorised model `f(X (n, d)) -> (n,)`.

    `grad(X (n, d)) -> (n, d)` gives ∂f/∂x. Non-finite outputs count as failed runs.
    """
    x = saltelli_points(dists, n_base, seed)
    out = sobol_indices(np.asarray(f(x)), len(dists), n_boot=n_boot, seed=seed)
    if grad is not None:
        out.update(dgsm(np.asarray(grad(x[:n_base])), dists, out["variance"]))
    return out


# ---------------------------------------------------------------------------------------
# The fin.




class SensitivityResult(eqx.Module):
    """Sobol and DGSM indices of every metric for every uncertain parameter.

    **Fields:** `n_base` N; `n_runs` N·(d + 2) value runs; `n_gradient_runs` (N, or 0
    without DGSM); `names` the parameters; `metrics` the metric names; `indices`
    {metric: {param: {"S1", "S1_ci", "ST", "ST_ci", "dgsm", "st_bound", "nu"}}} (None where
    undefined); `dropped` {metric: rows of the design dropped for a failed run};
    `status_counts` {status word: runs}; `variance` {metric: V}.
    """

    n_base: int
    n_runs: int
    n_gradient_runs: int
    names: tuple[str, ...]
    metrics: tuple[str, ...]
    indices: dict
    dropped: dict
    status_counts: dict
    variance: dict

    def to_json(self) -> dict:
        return {"n_base": self.n_base, "n_runs": self.n_runs, "n_gradient_runs": self.n_gradient_runs,
                "indices": self.indices, "dropped_rows": self.dropped, "status_counts": self.status_counts,
                "variance": self.variance, "confidence_level": LEVEL}


def _num(v) -> float | None:
    v = float(v)
    return v if math.isfinite(v) else None


def warn_wide_intervals(indices: dict, n_base: int) -> None:
    """One warning line when a 95 % CI is wider than the indices' range [0, 1] (too few base
    samples: the estimate says nothing), naming the widest and how many there are."""
    wide = []
    for m, per in indices.items():
        for p, e in per.items():
            for k in ("S1", "ST"):
                lo, hi = e[f"{k}_ci"]
                if lo is not None and hi is not None and hi - lo > 1.0:
                    wide.append((hi - lo, m, p, k, lo, hi))
    if wide:
        w, m, p, k, lo, hi = max(wide)
        warn(f"{len(wide)} Sobol index interval(s) are wider than the indices' range [0, 1], e.g. {k} of {p} for {m}: "
             f"95 % CI [{lo:.3g}, {hi:.3g}]: N = {n_base} base samples is too few to estimate them; raise --n-base")


def sensitivity(
    config: str | os.PathLike | Scenario,
    uncertain: dict | UncertainSpec | None = None,
    *,
    n_base: int = 256,
    seed: int = 0,
    metrics: Sequence[str] = DEFAULT_METRICS,
    n_boot: int = 1000,
    gradients: bool = True,
    batch_size: int = 8,
    devices=None,
    out: str | os.PathLike | None = None,
    progress: bool | None = None,
) -> SensitivityResult:
    """Sobol S1/ST (Saltelli design, N·(d + 2) runs, bootstrap 95 % CIs) and DGSM of the
    fin's metrics over the uncertain parameters (treated as independent).

    **Arguments:** `config` a sweep TOML (scenario + `[uncertain]`) or a `Scenario` with
    `uncertain=`; `n_base` N ≥ 2; `seed`; `metrics` (default `DEFAULT_METRICS`; any of
    `METRIC_NAMES`); `n_boot` bootstrap resamples; `gradients` compute the DGSM (N gradient
    runs through the solve); `batch_size` points vmapped per device; `devices`; `out` a
    directory: the runs are checkpointed under `out/runs/` (a rerun resumes) and
    `sensitivity.json`, `sensitivity.png` are written there; `progress` bars on stderr.

    **Returns:** a `SensitivityResult`. **Raises:** `ValueError`/`TypeError` on bad input,
    before any compilation.
    """
    scenario, spec = load_study(config, uncertain)
    spec.require_independent('the sensitivity study (Sobol indices)')
    metrics = check_metrics(metrics)
    check_int("n_base", n_base, low=2, high=2**24)
    check_int("seed", seed, low=0, high=2**63 - 1)
    check_int("n_boot", n_boot, low=10, high=10**6)
    if not isinstance(gradients, bool):
        raise TypeError(f"gradients = {gradients!r} is invalid: must be True or False")
    d, names = len(spec.names), spec.names
    x = saltelli_points(spec.dists, n_base, seed)
    store = None if out is None else Path(out) / "runs"
    kw = dict(batch_size=batch_size, devices=devices, progress=progress)

    def run(fn, pts, tag):
        key = run_key(scenario, spec, fn, seed=seed, n=pts.shape[0], batch_size=batch_size)
        return run_points(fn, scenario, {n: pts[:, i] for i, n in enumerate(names)}, store=None if store is None
                          else store / tag, key=key, label=tag, **kw)

    vals = run(FinValues(metrics), x, "values")
    status = vals["status"].astype(int)
    finished = status <= SPR_VIOLATED
    y = np.where(finished[:, None], vals["values"], np.nan)
    grads = None
    if gradients:
        g = fin_gradients(metrics, lambda fn: run(fn, x[:n_base], "gradients"))
        g_all = np.stack([g[f"grad:{n}"] for n in names], axis=-1)  # (N, m, d)
        grads = np.where((g["status"] <= SPR_VIOLATED)[:, None, None], g_all, np.nan)
    indices, dropped, variance = {}, {}, {}
    for k, m in enumerate(metrics):
        s = sobol_indices(y[:, k], d, n_boot=n_boot, seed=seed)
        g = dgsm(grads[:, k, :], spec.dists, s["variance"]) if grads is not None else None
        dropped[m], variance[m] = s["n_dropped"], _num(s["variance"])
        indices[m] = {
            n: {"S1": _num(s["S1"][i]), "S1_ci": [_num(c) for c in s["S1_ci"][i]], "ST": _num(s["ST"][i]),
                "ST_ci": [_num(c) for c in s["ST_ci"][i]], "dgsm": None if g is None else _num(g["dgsm"][i]),
                "st_bound": None if g is None else _num(g["st_bound"][i]), "nu": None if g is None else _num(g["nu"][i])}
            for i, n in enumerate(names)
        }
    counts = {w: int(np.sum(status == i)) for i, w in enumerate(STATUS)}
    warn_wide_intervals(indices, n_base)
    result = SensitivityResult(n_base=n_base, n_runs=int(x.shape[0]), n_gradient_runs=n_base if gradients else 0,
                               names=names, metrics=metrics, indices=indices, dropped=dropped,
                               status_counts=counts, variance=variance)
    if out is not None:
        out = ensure_writable_dir(out)
        write_json(out / "sensitivity.json", result.to_json())
        write_figure(out / "sensitivity.png", sensitivity_figure(result))
    return result


def table_rows(r: SensitivityResult) -> list[list[str]]:
    f = lambda v: "—" if v is None else f"{v:.3f}"
    ci = lambda c: "—" if None in c else f"[{c[0]:.3f}, {c[1]:.3f}]"
    return [[m, n, f(e["S1"]), ci(e["S1_ci"]), f(e["ST"]), ci(e["ST_ci"]), f(e["dgsm"]), f(e["st_bound"])]
            for m in r.metrics for n, e in r.indices[m].items()]


TABLE_HEADER = ["metric", "param", "S1", "S1 95% CI", "ST", "ST 95% CI", "DGSM", "ST bound"]
