"""Value + derivatives of the ensemble mean ISE w.r.t. (μ, log Γ₁₁, log Γ₂₂, log Γ₃₃), by
every route, side by side on the same samples (the paper's 10-s case, `_common`'s ensemble).

Routes (ms per sample, compile apart, the fastest of `--repeats` warm calls):
- forward, per sample: `vmap(simulate_metrics(forward_mode(s)))` (the tuner's primal);
- forward, batch: `simulate_metrics_batch` (the lane loop; absent on a tree without it);
- value + `jax.vmap(jax.jacfwd(one))`: a user's first way (`vs_peers.py`);
- value + `jax.jacfwd` of the mean over `vmap(one)`: the tuner's `value_and_jacfwd`;
- value + `jax.jacfwd` through `simulate_metrics_batch` (`docs/gradients.md`);
- `jax.value_and_grad` through `vmap(simulate_metrics)` with the default reverse adjoint
  (the checkpointed loop), and through `simulate` + `compute_metrics` (`--simulate`).
Each Jacobian is checked against central differences of the per-sample forward (ε = 1e-4).
Run it on two trees (PYTHONPATH) with `--tag` to compare them: the JSON keeps the gradients.

Usage: python -m benchmarks.ensemble_gradient [--smoke] [--n 16] [--tag TAG] [--no-reverse]
"""

from __future__ import annotations

import argparse

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from benchmarks import _common as C
import jaxfin
from benchmarks.gradient import with_gains

try:
    from jaxfin._ensemble_metrics import simulate_metrics_batch
except ImportError:  # a tree without the batch route (the baseline)
    simulate_metrics_batch = None


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--smoke", action="store_true")
    ap.add_argument("--n", type=int, default=16)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--tag", default="")
    ap.add_argument("--no-reverse", action="store_true")
    ap.add_argument("--simulate", action="store_true", help="also jax.grad through simulate + compute_metrics")
    a = ap.parse_args(argv)
    T, N, rep = (0.5, 2, 1) if a.smoke else (10.0, a.n, a.repeats)
    sc = C.nominal(T=T)
    p = {k: jnp.asarray(v) for k, v in C.sample_params(N).items()}
    theta = jnp.array([0.5, np.log(5e6), np.log(5e6), np.log(5e6)])

    def scenario(th, q, mode=jaxfin.forward_mode):
        return mode(with_gains(C.with_params(sc, q), th))

    one = lambda th, q: jaxfin.simulate_metrics(scenario(th, q), 2).metrics.ise_theta
    mean_each = lambda th: jnp.mean(jax.vmap(lambda q: one(th, q))(p))
    one_rev = lambda th, q: jaxfin.simulate_metrics(scenario(th, q, lambda s: s), 2).metrics.ise_theta
    routes = {
        "forward, per sample (vmap)": jax.jit(mean_each),
        "value + vmap(jacfwd(one))": jax.jit(lambda th: (mean_each(th), jnp.mean(
            jax.vmap(jax.jacfwd(one), in_axes=(None, 0))(th, p), axis=0))),
        "value + jacfwd(mean of vmap) (tuner)": jax.jit(lambda th: (mean_each(th), jax.jacfwd(mean_each)(th))),
    }
    if simulate_metrics_batch is not None:
        batch = lambda th: jnp.mean(simulate_metrics_batch(
            eqx.filter_vmap(lambda q: scenario(th, q))(p), 2).metrics.ise_theta)
        routes["forward, batch (simulate_metrics_batch)"] = jax.jit(batch)
        routes["value + jacfwd(simulate_metrics_batch)"] = jax.jit(lambda th: (batch(th), jax.jacfwd(batch)(th)))
    if not a.no_reverse:
        routes["value_and_grad, reverse (vmap simulate_metrics)"] = jax.jit(
            jax.value_and_grad(lambda th: jnp.mean(jax.vmap(lambda q: one_rev(th, q))(p))))
    if a.simulate:
        sim_one = lambda th, q: jaxfin.compute_metrics(jaxfin.simulate(with_gains(C.with_params(sc, q), th))).ise_theta
        routes["forward, simulate (reverse adjoint)"] = jax.jit(lambda th: jnp.mean(jax.vmap(lambda q: sim_one(th, q))(p)))
        routes["value_and_grad, reverse (vmap simulate)"] = jax.jit(
            jax.value_and_grad(lambda th: jnp.mean(jax.vmap(lambda q: sim_one(th, q))(p))))

    rows, grads = [], {}
    for name, fn in routes.items():
        c, t, out = C.time_call(fn, theta, repeats=rep, reduce=min)
        row = dict(route=name, per_sample_ms=t / N * 1e3, compile_s=c)
        if isinstance(out, tuple):
            grads[name] = np.asarray(out[1]).tolist()
            row["value"] = float(out[0])
        else:
            row["value"] = float(out)
        rows.append(row)
        print(f"{name}: {row['per_sample_ms']:.3f} ms/sample, compile {c:.1f} s", flush=True)
    f = routes["forward, per sample (vmap)"]
    eps = 1e-4
    fd = np.array([(f(theta + eps * e) - f(theta - eps * e)) / (2 * eps) for e in np.eye(4)])
    fwd = {"forward, per sample (vmap)": rows[0]["per_sample_ms"]}
    if simulate_metrics_batch is not None:
        fwd["forward, batch (simulate_metrics_batch)"] = next(
            r["per_sample_ms"] for r in rows if r["route"] == "forward, batch (simulate_metrics_batch)")
    for r in rows:
        r["ratio_vs_forward_per_sample"] = r["per_sample_ms"] / fwd["forward, per sample (vmap)"]
        if r["route"] in grads:
            r["rel_err_vs_fd"] = float(np.max(np.abs(np.asarray(grads[r["route"]]) - fd) / np.abs(fd)))
    C.print_table(rows, ["route", "per_sample_ms", "compile_s", "ratio_vs_forward_per_sample", "rel_err_vs_fd"])
    print("central FD:", fd)
    out = dict(N=N, T=T, tag=a.tag, jaxfin_file=jaxfin.__file__, rows=rows, grads=grads, fd=fd.tolist(), fd_eps=eps)
    print("wrote", C.write_json("ensemble_gradient" + (f"_{a.tag}" if a.tag else ""), out, a.smoke))


if __name__ == "__main__":
    main()
