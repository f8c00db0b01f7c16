"""Per-sample cost of the online-metrics path (what sweeps run) vs batch size N and vs
n_elements (model size), peak RSS; and whole sweeps (the `jaxfin sweep` command, default flags, written
to a temporary folder) up to N = 10⁶: samples/s per device after compilation, wall time of
the sweep and of its final files, peak RSS (`/usr/bin/time -v`), disk.

Each configuration runs in a fresh subprocess so that peak RSS is its own.
Usage: python -m benchmarks.scaling [--smoke] [--ns 1,16,256,4096] [--elements 2,5,10,20]
       python -m benchmarks.scaling --sweep-ns 1000,10000,100000,1000000
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from benchmarks import _common as C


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
    """`jaxfin sweep --n-samples N` with default flags, the command users run, under
    `/usr/bin/time -v` (peak RSS of the whole process, the final files included)."""
    import re
    import shutil
    import tempfile
    import time

    jaxfin_cmd = shutil.which("jaxfin") or sys.executable
    cmd = [jaxfin_cmd] if jaxfin_cmd != sys.executable else [sys.executable, "-m", "jaxfin"]
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        res = subprocess.run(["/usr/bin/time", "-v", *cmd, "sweep", "--n-samples", str(N), "--out", d],
                             capture_output=True, text=True)
        wall = time.perf_counter() - t0
        if res.returncode:
            raise RuntimeError(res.stderr[-3000:])
        disk = sum(f.stat().st_size for f in Path(d).rglob("*") if f.is_file())
        # `jaxfin.load` of the finished directory, in a process of its own (its own peak RSS).
        probe = ("import time, jaxfin; t0 = time.perf_counter(); v = jaxfin.load(%r); "
                 "print('LOAD', time.perf_counter() - t0, v.n_samples)" % d)
        lres = subprocess.run(["/usr/bin/time", "-v", sys.executable, "-c", probe], capture_output=True, text=True)
        if lres.returncode:
            raise RuntimeError(lres.stderr[-3000:])
        load_s = float(re.search(r"LOAD ([\d.e+-]+)", lres.stdout).group(1))
        load_rss = int(re.search(r"Maximum resident set size \(kbytes\): (\d+)", lres.stderr).group(1)) / 1024.0
    rss_kib = int(re.search(r"Maximum resident set size \(kbytes\): (\d+)", res.stderr).group(1))
    m = re.search(r"computed (\d+) samples in ([\d.]+) s \(([\d.e+]+) samples/s, (\d+) device\(s\)", res.stdout)
    after = re.search(r"; ([\d.e+]+) samples/s after the first microbatch's ([\d.]+) s", res.stdout)
    n_dev = int(m.group(4))
    rate = float(after.group(1)) if after else float("nan")
    return dict(N=N, devices=n_dev, platform="cpu", command=" ".join(["jaxfin", "sweep", "--n-samples", str(N)]),
                wall_s=wall, sweep_s=float(m.group(2)), files_s=wall - float(m.group(2)),
                first_microbatch_s=float(after.group(2)) if after else float("nan"),
                samples_per_s=rate, samples_per_s_per_device=rate / n_dev, peak_rss_mib=rss_kib / 1024.0,
                disk_mib=disk / 2**20, load_s=load_s, load_peak_rss_mib=load_rss, stdout=res.stdout.strip().splitlines())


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
        rows = []
        for N in (int(x) for x in a.sweep_ns.split(",")):
            rows.append(one_sweep(N))
            print(json.dumps({k: v for k, v in rows[-1].items() if k != "stdout"}), flush=True)
        C.print_table(rows, ["N", "platform", "devices", "samples_per_s_per_device", "first_microbatch_s", "sweep_s",
                             "files_s", "wall_s", "peak_rss_mib", "disk_mib", "load_s", "load_peak_rss_mib"])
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
        cmd = [sys.executable, "-m", "benchmarks.scaling", "--child", f"{N},{e}"] + (["--smoke"] if a.smoke else [])
        res = subprocess.run(cmd, cwd=C.ROOT, capture_output=True, text=True)
        if res.returncode:
            raise RuntimeError(res.stderr[-3000:])
        rows.append(json.loads([l for l in res.stdout.splitlines() if l.startswith("RESULT")][0][6:]))
    C.print_table(rows, ["N", "n_elements", "n_state", "per_sample_ms", "samples_per_s", "steps_mean", "compile_s", "peak_rss_mib", "ok"])
    print("wrote", C.write_json("scaling", dict(T=T, n_save=n_save, rows=rows), a.smoke))


if __name__ == "__main__":
    main()
