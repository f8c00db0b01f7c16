"""Goodness of fit of a calibration: is the model, at the estimate, consistent with the data
at the noise the file gives? (docs/calibration.md, "Goodness of fit").

At the optimum of a correct model with the right noise, each weighted residual is a standard
normal draw less what the fit absorbed: ‖r‖² is χ² with N − p degrees of freedom (N residuals,
p parameters), and a channel's part (one signal over all experiments, or the targets) is
approximately χ² with n_c − p·n_c/N (its share of the fitted degrees of freedom, the same
share as the noise estimate's). A channel or the whole fails the test when its χ² exceeds the
1 − `ALPHA` quantile: the model misses the data by more than the noise explains (data in
another unit, a wrong scenario, a parameter that should be free, noise understated). With
estimated noise the data channels' χ² equals its degrees of freedom by construction: only
the targets and priors are tested, and the report says so.

The χ² tail is the regularized upper incomplete gamma function Q(k/2, x/2)
(`jax.scipy.special.gammaincc`, float64); its quantile by bisection on it.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np
from jax.scipy.special import gammaincc

ALPHA = 1e-3  # a channel fails where P(χ²_dof ≥ its χ²) < ALPHA


def chi2_sf(x: float, dof: float) -> float:
    """P(χ²_dof ≥ x)."""
    if x <= 0:
        return 1.0
    return float(gammaincc(jnp.float64(0.5 * dof), jnp.float64(0.5 * x)))


def chi2_ppf(q: float, dof: float) -> float:
    """The q quantile of χ²_dof (bisection on `chi2_sf` to 1e-12 relative)."""
    lo, hi = 0.0, max(1.0, dof)
    while 1.0 - chi2_sf(hi, dof) < q:
        hi *= 2.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if 1.0 - chi2_sf(mid, dof) < q:
            lo = mid
        else:
            hi = mid
        if hi - lo <= 1e-12 * hi:
            break
    return 0.5 * (lo + hi)


def channel_test(name: str, chi2: float, n: int, dof: float, *, tested: bool = True) -> dict:
    """One channel's test: {name, chi2, n, dof, rms_sigma (√(χ²/n): the residual RMS in units of
    its σ), p_value, quantile (the 1 − ALPHA quantile of χ²_dof), tested, passed}. Not tested
    (None p-value, passed True) where dof ≤ 0 or `tested` is False."""
    ok_dof = dof > 0
    p = chi2_sf(chi2, dof) if ok_dof and tested else None
    q = chi2_ppf(1.0 - ALPHA, dof) if ok_dof and tested else None
    return {"name": name, "chi2": float(chi2), "n": int(n), "dof": float(dof),
            "rms_sigma": math.sqrt(chi2 / n) if n else None, "p_value": p, "quantile": q,
            "tested": bool(ok_dof and tested), "passed": bool(p is None or p >= ALPHA)}


def goodness_of_fit(r, w_shape: tuple, n_targets: int, tw_mask, w_mask, pw_mask, signals, p: int,
                    noise_estimated: bool) -> dict:
    """The test at the optimum from the weighted residuals `r` (data (E, 3, m) flattened, then
    targets (E, K), then priors (p,)) and the masks of the entries that are residuals (weight
    > 0). **Returns** {channels: [channel_test, ...] (each measured signal, "targets",
    "priors"), overall: channel_test over every residual, passed, noise_estimated, note}."""
    r = np.asarray(r, dtype=np.float64)
    nd = int(np.prod(w_shape))
    data = r[:nd].reshape(w_shape)
    tg = r[nd:nd + n_targets]
    pr = r[nd + n_targets:]
    w_mask = np.asarray(w_mask).reshape(w_shape)
    tw_mask = np.asarray(tw_mask).reshape(-1)
    pw_mask = np.asarray(pw_mask).reshape(-1)
    parts = []
    for j, s in enumerate(signals):
        m = w_mask[:, j, :]
        if m.any():
            parts.append((s, float(np.sum(data[:, j, :][m] ** 2)), int(m.sum()), not noise_estimated))
    if tw_mask.any():
        parts.append(("targets", float(np.sum(tg[tw_mask] ** 2)), int(tw_mask.sum()), True))
    if pw_mask.any():
        parts.append(("priors", float(np.sum(pr[pw_mask] ** 2)), int(pw_mask.sum()), True))
    N = sum(n for _, _, n, _ in parts)
    chans = [channel_test(name, c2, n, n - p * n / N, tested=t) for name, c2, n, t in parts]
    total = sum(c2 for _, c2, _, _ in parts)
    overall = channel_test("overall", total, N, N - p, tested=not noise_estimated)
    passed = overall["passed"] and all(c["passed"] for c in chans)
    note = None
    if noise_estimated:
        note = ("the noise was estimated from the residuals: the data channels' χ² equals its degrees of freedom by "
                "construction, so only the targets and priors are tested (a model error is counted as noise)")
    if N - p <= 0:
        note = (note + "; " if note else "") + (f"{N} residuals for {p} parameters: no degrees of freedom left, the fit "
                                                "cannot be tested")
    return {"channels": chans, "overall": overall, "passed": bool(passed), "noise_estimated": bool(noise_estimated),
            "alpha": ALPHA, "note": note}


def misfit_line(gof: dict) -> str:
    """One line naming the channels that fail, with their RMS in σ and χ² against the dof."""
    bad = [c for c in gof["channels"] + [gof["overall"]] if c["tested"] and not c["passed"]]
    parts = []
    for c in bad:
        p = c["p_value"]
        ptxt = f"p = {p:.2g}" if p and p > 1e-300 else "p < 1e-300"
        parts.append(f"{c['name']}: residual RMS {c['rms_sigma']:.3g} σ, χ² {c['chi2']:.4g} on {c['dof']:.4g} dof "
                     f"({ptxt}; its {100 * (1 - ALPHA):g} % quantile is {c['quantile']:.4g})")
    return "MISFIT: the model at the estimate does not fit the data at the given noise: " + "; ".join(parts)
