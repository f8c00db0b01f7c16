"""Per-sample cost of the online-metrics path (what sweeps run) vs batch size N and vs
n_elements (model size), peak RSS; and whole sweeps (`jaxfin.sweep`, default flags, written
to a temporary folder) up to N = 10⁶: samples/s per device after compilation, peak RSS.

Each configuration runs in a fresh subprocess so that peak RSS is its own.
Usage: python benchmarks/scaling.py [--smoke] [--ns 1,16,256,4096] [--elements 2,5,10,20]
       python benchmarks/scaling.py --sweep-ns 1000,10000,100000,1000000
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys

import numpy as np

import _common as C


def one(N, n_el, T, n_save, rep):
    import equinox as eqx

    import jaxfin

    sc = C.nominal(T=T, n_save=n_save)
    sc = eqx.tree_at(lambda s: s.beam, sc, jaxfin.Beam(n_elements=n_el))
    comp, t, out = C.time_call(C.batched_metrics(sc), C.sample_params(N), repeats=rep)
    return dict(N=N, n_elements=n_el, n_state=4 * n_el + 4, compile_s=comp, batch_s=t, per_sample_ms=t / N * 1e3,
                samples_per_s=N / t, steps_max=int(np.max(out["num_steps"])), steps_mean=float(np.mean(out["num_steps"])),
                ok=bool(np.all(out["result"] == 0)), peak_rss_mib=C.peak_rss_mib())


def one_sweep(N):
    import tempfile

    import jax

    import jaxfin
    from jaxfin._sweep import DEFAULT_UNCERTAIN

    with tempfile.TemporaryDirectory() as d:
        r = jaxfin.sweep(jaxfin.Scenario.paper(), DEFAULT_UNCERTAIN, n_samples=N, out=d, progress=False)
        st = r.run_stats
    n_dev = len(jax.devices())
    return dict(N=N, devices=n_dev, platform=jax.devices()[0].platform, elapsed_s=st.elapsed_s,
                first_microbatch_s=st.first_microbatch_s, samples_per_s=st.samples_per_s,
                samples_per_s_per_device=st.samples_per_s / n_dev, peak_rss_mib=C.peak_rss_mib())


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--smoke", action="store_true")
    ap.add_argument("--ns", default="1,8,64,256,1024,4096")
    ap.add_argument("--elements", default="2,5,10,20")
    ap.add_argument("--n-for-elements", type=int, default=256)
    ap.add_argument("--sweep-ns", default=None, help="whole sweeps of these sizes instead (comma-separated)")
    ap.add_argument("--child", default=None)
    a = ap.parse_args(argv)
    if a.sweep_ns:
        if a.child:
            print("RESULT" + json.dumps(one_sweep(int(a.child))))
            return
        rows = []
        for N in (int(x) for x in a.sweep_ns.split(",")):
            res = subprocess.run([sys.executable, __file__, "--sweep-ns", a.sweep_ns, "--child", str(N)], capture_output=True, text=True)
            if res.returncode:
                raise RuntimeError(res.stderr[-3000:])
            rows.append(json.loads([l for l in res.stdout.splitlines() if l.startswith("RESULT")][0][6:]))
        C.print_table(rows, ["N", "platform", "devices", "samples_per_s_per_device", "first_microbatch_s", "elapsed_s", "peak_rss_mib"])
        print("wrote", C.write_json("scaling_sweep", dict(rows=rows), False))
        return
    T, n_save, rep = (0.5, 51, 1) if a.smoke else (10.0, 1001, 1)
    if a.child:
        N, n_el = map(int, a.child.split(","))
        print("RESULT" + json.dumps(one(N, n_el, T, n_save, rep)))
        return
    ns = [2] if a.smoke else [int(x) for x in a.ns.split(",")]
    els = [] if a.smoke else [int(x) for x in a.elements.split(",")]
    Ne = 2 if a.smoke else a.n_for_elements
    cfgs = [(n, 5) for n in ns] + [(Ne, e) for e in els if e != 5 or Ne not in ns]
    rows = []
    for N, e in cfgs:
        cmd = [sys.executable, __file__, "--child", f"{N},{e}"] + (["--smoke"] if a.smoke else [])
        res = subprocess.run(cmd, capture_output=True, text=True)
        if res.returncode:
            raise RuntimeError(res.stderr[-3000:])
        rows.append(json.loads([l for l in res.stdout.splitlines() if l.startswith("RESULT")][0][6:]))
    C.print_table(rows, ["N", "n_elements", "n_state", "per_sample_ms", "samples_per_s", "steps_mean", "compile_s", "peak_rss_mib", "ok"])
    print("wrote", C.write_json("scaling", dict(T=T, n_save=n_save, rows=rows), a.smoke))


if __name__ == "__main__":
    main()
