"""Gain and phase margins of a SISO loop L(s)·e^{−sτ} (python-control's `margin` semantics,
the delay exact on the jω axis): bracketing on a grid, bisection to machine precision.
Concrete NumPy."""

from __future__ import annotations

import math

import equinox as eqx
import numpy as np

from .._state_space import StateSpace

class Margins(eqx.Module):
    """Gain and phase margins of a loop transfer function L(s) in negative feedback, with
    python-control's `margin` semantics.

    **Fields:**
    - `gm`: gain margin 1/|L(jω_pc)| at the phase crossover ω_pc (L real and negative) whose
      margin is nearest 1 (smallest |log gm|); inf when L never crosses the negative real axis.
    - `pm`: phase margin ∠L(jω_gc) + 180° [deg] (mapped to (−180, 180]) at the gain crossover
      |L(jω_gc)| = 1 with the smallest |pm|; inf when |L| never crosses 1.
    - `wcg`: ω_pc [rad/s] (nan when none); `wcp`: ω_gc [rad/s] (nan when none).
    - `gm_all`, `pm_all`, `wcg_all`, `wcp_all`: every crossover found on the grid.
    """

    gm: float
    pm: float
    wcg: float
    wcp: float
    gm_all: np.ndarray
    pm_all: np.ndarray
    wcg_all: np.ndarray
    wcp_all: np.ndarray


def _bisect(f, lo: np.ndarray, hi: np.ndarray, iters: int = 60) -> np.ndarray:
    """Vectorized bisection of f on brackets [lo, hi] with a sign change (log-spaced midpoints)."""
    flo = f(lo)
    for _ in range(iters):
        mid = np.sqrt(lo * hi)
        fm = f(mid)
        left = np.sign(fm) == np.sign(flo)
        lo, flo = np.where(left, mid, lo), np.where(left, fm, flo)
        hi = np.where(left, hi, mid)
    return np.sqrt(lo * hi)


def _loop_response(A: np.ndarray, B: np.ndarray, C: np.ndarray, D: np.ndarray, w: np.ndarray, delay: float) -> np.ndarray:
    """(C (jωI − A)⁻¹ B + D)[0, 0] · e^{−jωτ} at each ω of `w` (NumPy, batched LU solves)."""
    w = np.atleast_1d(np.asarray(w, dtype=float))
    eye = np.eye(A.shape[0])
    out = np.empty(w.shape, dtype=complex)
    for i in range(0, w.size, 2048):  # chunks: (2048, n, n) complex matrices at a time
        wk = w[i:i + 2048]
        M = 1j * wk[:, None, None] * eye[None] - A[None]
        x = np.linalg.solve(M, np.broadcast_to(B[:, :1], (wk.size, *B[:, :1].shape)))
        out[i:i + 2048] = (x[:, :, 0] @ C[0]) + D[0, 0]
    return out * np.exp(-1j * w * delay)


def stability_margins(loop: StateSpace, w: np.ndarray | None = None, *, delay: float = 0.0) -> Margins:
    """Margins of the SISO loop L(s) = `loop`(s)·e^{−sτ}, τ = `delay` [s] ≥ 0 (negative
    feedback), python-control's `margin` semantics (see `Margins`). The delay is exact on the
    jω axis (|e^{−jωτ}| = 1, phase −ωτ), not a Padé approximant. Crossovers are bracketed on
    the grid `w` [rad/s] (default: a `frequency_grid`-like grid over the loop's poles, plus,
    with a delay, points every π/(8τ) rad/s so that the delay's phase moves by at most 22.5°
    between two of them, up to 4000 such points: 500 turns of the delay) and refined by bisection to machine
    precision; a crossover between two grid points that cancel out (two crossings in one
    interval) is missed, as in any frequency-data method. Concrete values (not jittable).
    """
    if len(loop.inputs) != 1 or len(loop.outputs) != 1:
        raise ValueError(f"stability_margins needs a SISO loop, got {len(loop.outputs)} outputs x {len(loop.inputs)} inputs")
    delay = float(delay)
    if not (math.isfinite(delay) and delay >= 0):
        raise ValueError(f"stability_margins: delay = {delay:g} s is invalid: must be finite and >= 0")
    A, B, C, D = (np.asarray(x, dtype=float) for x in (loop.A, loop.B, loop.C, loop.D))
    if w is None:
        lam = np.linalg.eigvals(A)
        wn = np.abs(lam)
        wn = wn[wn > 0]
        zeta = np.clip(-lam.real[np.abs(lam) > 0] / wn, 1e-6, 1.0)
        lo, hi = (wn.min() / 1e3, wn.max() * 1e3) if wn.size else (1e-3, 1e3)
        x = np.linspace(-6.0, 6.0, 41)
        w = np.concatenate([np.logspace(np.log10(lo), np.log10(hi), int(100 * np.log10(hi / lo)) + 1),
                            (wn[:, None] * (1 + np.minimum(zeta, 1 / 12)[:, None] * x)).ravel()])
        if delay > 0:
            step = math.pi / (8.0 * delay)
            w = np.concatenate([w, step * np.arange(1, min(4000, int(hi / step)) + 1)])
        w = np.unique(w[w > 0])

    def L(x):
        return _loop_response(A, B, C, D, x, delay)

    G = L(w)
    # Gain crossovers: |L| − 1 changes sign.
    fmag = lambda x: np.abs(L(x)) - 1.0
    i = np.flatnonzero(np.diff(np.sign(np.abs(G) - 1.0)) != 0)
    wc = _bisect(fmag, w[i], w[i + 1]) if i.size else np.zeros(0)
    # Phase crossovers: L crosses the negative real axis (Im L changes sign where Re L < 0).
    fim = lambda x: L(x).imag
    j = np.flatnonzero((np.diff(np.sign(G.imag)) != 0) & ((G.real[:-1] < 0) | (G.real[1:] < 0)))
    w180 = _bisect(fim, w[j], w[j + 1]) if j.size else np.zeros(0)
    w180 = w180[L(w180).real < 0] if w180.size else w180
    with np.errstate(divide="ignore"):
        gm_all = 1.0 / np.abs(L(w180)) if w180.size else np.zeros(0)
    pm_all = np.remainder(np.angle(L(wc), deg=True), 360.0) - 180.0 if wc.size else np.zeros(0)
    if gm_all.size:
        k = int(np.argmin(np.abs(np.log(gm_all))))
        gm, wcg = float(gm_all[k]), float(w180[k])
    else:
        gm, wcg = math.inf, math.nan
    if pm_all.size:
        k = int(np.argmin(np.abs(pm_all)))
        pm, wcp = float(pm_all[k]), float(wc[k])
    else:
        pm, wcp = math.inf, math.nan
    return Margins(gm=gm, pm=pm, wcg=wcg, wcp=wcp, gm_all=gm_all, pm_all=pm_all, wcg_all=w180, wcp_all=wc)
