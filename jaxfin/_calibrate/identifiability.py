"""What the data pin down at the optimum: the Gauss–Newton covariance over the identifiable
directions of the scaled Jacobian (its singular value decomposition), and the directions of small
singular value named in words (docs/calibration.md, *Identifiability*)."""

from __future__ import annotations

import math

import numpy as np

COMBINATION_MIN = 0.1  # a parameter takes part in a direction where |v_j| ≥ this (unit vector)


def covariance(J_x: np.ndarray, scale: np.ndarray, threshold: float):
    """The Gauss–Newton analysis at the optimum (docs/calibration.md): J_x (N, p) the
    Jacobian of the weighted residuals in the parameters' units, `scale` (p,) |x̂| (box width
    where x̂ = 0). **Returns** (cov (p, p) from the pseudo-inverse over the identifiable
    directions, singular values (p,) of J_s = J_x·diag(scale), V (p, p) their right singular
    vectors (columns), mask of the identifiable directions)."""
    Js = J_x * scale[None, :]
    if not np.all(np.isfinite(Js)):  # a failed or overflowing solve: no analysis (reported as failed)
        p = Js.shape[1]
        return np.full((p, p), np.nan), np.zeros(p), np.eye(p), np.zeros(p, dtype=bool)
    _, s, vt = np.linalg.svd(Js, full_matrices=False)
    V = vt.T
    keep = s >= max(threshold, 1e-10 * (s[0] if s.size else 0.0))
    inv = np.zeros_like(s)
    inv[keep] = 1.0 / s[keep] ** 2
    cov_s = (V * inv[None, :]) @ V.T
    return cov_s * np.outer(scale, scale), s, V, keep


def name_combination(names, v, s, threshold) -> dict:
    """A direction of small singular value, in words: which parameters, with which weights."""
    idx = [j for j in np.argsort(-np.abs(v)) if abs(v[j]) >= COMBINATION_MIN]
    sign = 1.0 if v[idx[0]] > 0 else -1.0
    parts = {names[j]: float(sign * v[j]) for j in idx}
    expr = " ".join(f"{'+' if c >= 0 else '-'} {abs(c):.2f}·ln {n}" for n, c in parts.items()).lstrip("+ ")
    if len(idx) == 1:
        text = (f"{names[idx[0]]} is not identifiable from this data: changing it by a factor e barely changes the fit "
                f"(singular value {s:.3g} < {threshold:g}); fix it or add data that depend on it")
    else:
        who = ", ".join(names[j] for j in idx[:-1]) + f" and {names[idx[-1]]}"
        text = (f"{who} are not separately identifiable from this data: the combination {expr} moves the fit by "
                f"{s:.3g} (< {threshold:g}) per unit, so they enter (almost) only through the other combinations: fix one "
                "of them or add data that separate them")
    return {"parameters": [names[j] for j in idx], "direction": parts, "singular_value": float(s),
            "std_log": float(1.0 / s) if s > 0 else math.inf, "text": text}
