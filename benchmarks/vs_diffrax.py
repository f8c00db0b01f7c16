"""jaxfin's structured RODAS4 vs plain diffrax Kvaerno5 (vmapped, and a per-sample loop).

Same samples, same save grid; Kvaerno5 at SimulationOptions' default tolerances (1e-7, 1e-9).
Usage: python -m benchmarks.vs_diffrax [--smoke] [--n N] [--n-loop M]
"""

from __future__ import annotations

import argparse
import time

import jax
import numpy as np

from benchmarks import _common as C
import jaxfin


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--smoke", action="store_true")
    ap.add_argument("--n", type=int, default=256)
    ap.add_argument("--n-loop", type=int, default=4)
    ap.add_argument("--repeats", type=int, default=2)
    a = ap.parse_args(argv)
    T, n_save = (0.5, 51) if a.smoke else (10.0, 1001)
    N, M, rep = (2, 1, 1) if a.smoke else (a.n, a.n_loop, a.repeats)
    p = C.sample_params(N)
    rows = []
    ref = None
    for name, solver in (("jaxfin RosenbrockSolver (vmap)", jaxfin.RosenbrockSolver()),
                         ("diffrax Kvaerno5 (vmap)", jaxfin.DiffraxSolver())):
        sc = C.nominal(T=T, n_save=n_save, solver=solver)
        comp, t, out = C.time_call(C.batched_simulate(sc), p, repeats=rep)
        if ref is None:
            ref = out
        rows.append(dict(side=name, per_sample_ms=t / N * 1e3, compile_s=comp,
                         steps_mean=float(np.mean(out["num_steps"])), rejected_mean=float(np.mean(out["num_rejected"]))))
        kv = out
    e_th, e_u, umax = C.errors(ref["theta"], ref["u"], kv["theta"], kv["u"])
    rows[0]["max_theta_diff_deg"] = float(e_th.max())
    rows[0]["max_u_diff_V"] = float(e_u.max())
    # per-sample loop of the jitted single-sample Kvaerno5 solve
    sc = C.nominal(T=T, n_save=n_save, solver=jaxfin.DiffraxSolver())
    one = jax.jit(lambda q: jaxfin.simulate(C.with_params(sc, q)).theta)
    one({k: v[0] for k, v in p.items()}).block_until_ready()
    t0 = time.perf_counter()
    for i in range(M):
        one({k: v[i] for k, v in p.items()}).block_until_ready()
    rows.append(dict(side="diffrax Kvaerno5 (python loop)", per_sample_ms=(time.perf_counter() - t0) / M * 1e3))
    base = rows[0]["per_sample_ms"]
    for r in rows:
        r["slowdown_vs_jaxfin"] = r["per_sample_ms"] / base
    C.print_table(rows, ["side", "per_sample_ms", "slowdown_vs_jaxfin", "compile_s", "steps_mean", "rejected_mean"])
    print("jaxfin vs Kvaerno5: max |dθ| [deg]", rows[0]["max_theta_diff_deg"], " max |du| [V]", rows[0]["max_u_diff_V"])
    print("wrote", C.write_json("vs_diffrax", dict(N=N, n_loop=M, T=T, n_save=n_save, rows=rows), a.smoke))


if __name__ == "__main__":
    main()
