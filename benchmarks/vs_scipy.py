"""jaxfin (batched, structured RODAS4) vs a scipy loop on the same samples.

The scipy side is the independent numpy/scipy model of tests/reference.py
(`closed_loop_modal_numpy`: precomputed affine part, analytic Jacobian), run with Radau
(analytic Jacobian) and LSODA at tolerances that meet the accuracy standard. Both sides
are checked against a tight scipy Radau reference (rtol 1e-10) on the scipy samples.
Usage: python benchmarks/vs_scipy.py [--smoke] [--n N] [--n-scipy M]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

import numpy as np

import _common as C

sys.path.insert(0, str(C.ROOT / "tests"))
import reference as R  # noqa: E402


def scipy_run(p, i, ts, method, rtol, atol):
    pp = R.params(zeta=float(p["zeta"][i]), E_b=float(p["E_b"][i]))
    return R.closed_loop_modal_numpy(pp, float(p["m_a0"][i]), float(p["p_a"][i]), None, ts, rtol=rtol, atol=atol, method=method)


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--smoke", action="store_true")
    ap.add_argument("--n", type=int, default=1024)
    ap.add_argument("--n-scipy", type=int, default=6)
    ap.add_argument("--repeats", type=int, default=3)
    a = ap.parse_args(argv)
    T, n_save = (0.5, 51) if a.smoke else (10.0, 1001)
    N, M, rep = (2, 1, 1) if a.smoke else (a.n, a.n_scipy, a.repeats)
    ts = np.linspace(0.0, T, n_save)
    p = C.sample_params(N)
    sc = C.nominal(T=T, n_save=n_save)
    f = C.batched_simulate(sc)
    compile_s, jax_s, out = C.time_call(f, p, repeats=rep)
    per_jax = jax_s / N
    # tight reference + scipy loops on the first M samples
    ref = [scipy_run(p, i, ts, "Radau", 1e-10, 1e-12) for i in range(M)]
    th_ref = np.stack([r["theta"] for r in ref])
    u_ref = np.stack([r["u"] for r in ref])
    e_th, e_u, umax = C.errors(out["theta"][:M], out["u"][:M], th_ref, u_ref)
    rows = [dict(side="jaxfin RODAS4 (batched)", per_sample_ms=per_jax * 1e3, max_theta_err_deg=float(e_th.max()),
                 max_u_err_V=float(e_u.max()), accuracy_ok=C.accuracy_ok(e_th, e_u, umax),
                 steps_mean=float(np.mean(out["num_steps"])), rejected_mean=float(np.mean(out["num_rejected"])))]
    for method, rtol, atol in (("Radau", 1e-5, 1e-8), ("LSODA", 1e-7, 1e-10)):
        times, th, u = [], [], []
        for i in range(M):
            t0 = time.perf_counter()
            r = scipy_run(p, i, ts, method, rtol, atol)
            times.append(time.perf_counter() - t0)
            th.append(r["theta"])
            u.append(r["u"])
        es_th, es_u, _ = C.errors(np.stack(th), np.stack(u), th_ref, u_ref)
        per = statistics.median(times)
        rows.append(dict(side=f"scipy {method} rtol={rtol:g} (loop)", per_sample_ms=per * 1e3, speedup=per / per_jax,
                         max_theta_err_deg=float(es_th.max()), max_u_err_V=float(es_u.max()),
                         accuracy_ok=C.accuracy_ok(es_th, es_u, umax)))
    # Every sample of the ensemble: against the same solver at tight tolerances (itself checked
    # against the scipy tight reference on the first M samples above).
    import jaxfin

    tight_sc = C.nominal(T=T, n_save=n_save, solver=jaxfin.RosenbrockSolver(rtol=1e-8, atol=1e-11, capacity=8192),
                         max_steps=40_000)
    tight = C.batched_simulate(tight_sc)(p)
    et_th, et_u, _ = C.errors(tight["theta"][:M], tight["u"][:M], th_ref, u_ref)
    ea_th, ea_u, a_umax = C.errors(out["theta"], out["u"], tight["theta"], tight["u"])
    ensemble = dict(N=N, tight_vs_scipy_theta_deg=float(et_th.max()), tight_vs_scipy_u_V=float(et_u.max()),
                    max_theta_err_deg=float(ea_th.max()), max_u_err_V=float(ea_u.max()),
                    worst_u_err_over_tol=float(np.max(ea_u / (1e-5 * a_umax + 1e-3))),
                    worst_theta_err_over_tol=float(np.max(ea_th / 1e-4)),
                    accuracy_ok=C.accuracy_ok(ea_th, ea_u, a_umax), tight_ok=bool(np.all(tight["result"] == 0)))
    print("whole ensemble vs tight RODAS4 (rtol 1e-8, atol 1e-11):", ensemble)
    best = min(r["per_sample_ms"] for r in rows[1:])
    rows[0]["speedup"] = 1.0
    C.print_table(rows, ["side", "per_sample_ms", "speedup", "max_theta_err_deg", "max_u_err_V", "accuracy_ok"])
    print(f"compile (first call) {compile_s:.1f} s; N = {N}; speed-up vs the best scipy loop: {best / (per_jax * 1e3):.1f}x")
    path = C.write_json("vs_scipy", dict(N=N, n_scipy=M, T=T, n_save=n_save, compile_s=compile_s, batch_s=jax_s,
                                         rows=rows, ensemble_accuracy=ensemble,
                                         speedup_vs_best_scipy=best / (per_jax * 1e3)), a.smoke)
    print("wrote", path)


if __name__ == "__main__":
    main()
