"""The user's sweep path (`jaxfin.sweep`, the engine `jaxfin sweep` runs) vs a scipy loop.

jaxfin side: `jaxfin.sweep(scenario, uncertain, ...)` in memory, with the benchmark's four
uncertain parameters (ζ, p_a, m_a0, E_b; `_common.UNCERTAIN`), at two sizes in one process:
the *marginal* cost per sample is (t(N2) − t(N1)) / (N2 − N1), so compilation, start-up and the
fixed per-sweep work cancel. Compilation is timed apart (the first, tiny sweep).

scipy side: the independent numpy/scipy model of `tests/reference.py` (`closed_loop_modal_numpy`:
precomputed affine part, analytic Jacobian) on the *same* drawn parameters (the sweep's first
M samples), with Radau (analytic Jacobian) and LSODA at tolerances that meet the accuracy
standard. Both sides are checked against scipy Radau at rtol 1e-10 on those samples, on the
sweep's coarse θ(t), u(t) grid.

Usage: python -m benchmarks.vs_scipy [--smoke] [--n1 N1] [--n2 N2] [--n-scipy M]
       [--batch-size B]
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from benchmarks import _common as C
import jaxfin
from jaxfin._sweep import DEFAULT_BATCH_SIZE
from tests import reference as R


def scipy_run(p, i, ts, method, rtol, atol):
    pp = R.params(zeta=float(p["zeta"][i]), E_b=float(p["E_b"][i]))
    return R.closed_loop_modal_numpy(pp, float(p["m_a0"][i]), float(p["p_a"][i]), None, ts, rtol=rtol, atol=atol, method=method)


def timed_sweep(sc, n, batch_size, n_traj, seed=0):
    t0 = time.perf_counter()
    r = jaxfin.sweep(sc, C.UNCERTAIN, n_samples=n, seed=seed, batch_size=batch_size, n_traj=n_traj, progress=False)
    return time.perf_counter() - t0, r


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--smoke", action="store_true")
    ap.add_argument("--n1", type=int, default=256)
    ap.add_argument("--n2", type=int, default=2304)
    ap.add_argument("--n-scipy", type=int, default=6)
    ap.add_argument("--batch-size", type=int, default=None, help="default: the sweep's own default")
    a = ap.parse_args(argv)
    T, n_traj = (0.5, 51) if a.smoke else (10.0, 101)
    n1, n2, M = (4, 8, 1) if a.smoke else (a.n1, a.n2, a.n_scipy)
    sc = C.nominal(T=T)
    B = a.batch_size or DEFAULT_BATCH_SIZE
    compile_s, _ = timed_sweep(sc, 1, B, n_traj)  # compiles the microbatch program
    t1, _ = timed_sweep(sc, n1, B, n_traj)
    t2, r = timed_sweep(sc, n2, B, n_traj)
    per_jax = (t2 - t1) / (n2 - n1)
    ok = r.status <= 1
    p = {k: np.asarray(v) for k, v in r.params.items()}
    ts = np.asarray(r.t)
    ref = [scipy_run(p, i, ts, "Radau", 1e-10, 1e-12) for i in range(M)]
    th_ref = np.stack([x["theta"] for x in ref])
    u_ref = np.stack([x["u"] for x in ref])
    e_th, e_u, umax = C.errors(r.theta[:M], r.u[:M], th_ref, u_ref)
    rows = [dict(side=f"jaxfin sweep (batch {B}, marginal {n1}->{n2})", per_sample_ms=per_jax * 1e3,
                 max_theta_err_deg=float(e_th.max()), max_u_err_V=float(e_u.max()),
                 accuracy_ok=C.accuracy_ok(e_th, e_u, umax), steps_mean=float(np.mean(r.num_steps)))]
    for method, rtol, atol in (("Radau", 1e-5, 1e-8), ("LSODA", 1e-7, 1e-10)):
        times, th, u = [], [], []
        for i in range(M):
            t0 = time.perf_counter()
            x = scipy_run(p, i, ts, method, rtol, atol)
            times.append(time.perf_counter() - t0)
            th.append(x["theta"])
            u.append(x["u"])
        es_th, es_u, _ = C.errors(np.stack(th), np.stack(u), th_ref, u_ref)
        per = statistics.median(times)
        rows.append(dict(side=f"scipy {method} rtol={rtol:g} (loop)", per_sample_ms=per * 1e3, speedup=per / per_jax,
                         max_theta_err_deg=float(es_th.max()), max_u_err_V=float(es_u.max()),
                         accuracy_ok=C.accuracy_ok(es_th, es_u, umax)))
    best = min(x["per_sample_ms"] for x in rows[1:] if x["accuracy_ok"]) if any(x["accuracy_ok"] for x in rows[1:]) else float("nan")
    rows[0]["speedup"] = 1.0
    C.print_table(rows, ["side", "per_sample_ms", "speedup", "max_theta_err_deg", "max_u_err_V", "accuracy_ok"])
    ratio = best / (per_jax * 1e3)
    print(f"compile (first sweep, 1 sample) {compile_s:.1f} s; sweep N={n1}: {t1:.2f} s, N={n2}: {t2:.2f} s; "
          f"all {n2} samples ok: {bool(ok.all())}; speed-up vs the best scipy loop meeting the standard: {ratio:.0f}x")
    path = C.write_json("vs_scipy", dict(n1=n1, n2=n2, n_scipy=M, T=T, n_traj=n_traj, batch_size=B, compile_s=compile_s,
                                         sweep_n1_s=t1, sweep_n2_s=t2, marginal_ms_per_sample=per_jax * 1e3,
                                         all_ok=bool(ok.all()), rows=rows, speedup_vs_best_scipy=ratio), a.smoke)
    print("wrote", path)


if __name__ == "__main__":
    main()
