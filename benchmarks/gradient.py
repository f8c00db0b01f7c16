"""Gradient cost of the ensemble tuning loss: forward mode (what the tuner runs) vs forward.

loss(μ, log Γ₁₁, log Γ₂₂, log Γ₃₃) = mean over the ensemble of ∫(θ − θ_cmd)² dt, computed
online (`jaxfin.simulate_metrics` with the solver in forward mode, `jaxfin.forward_mode`),
differentiated with `jax.jacfwd` (4 tangent directions batched with vmap, the primal shared),
as `jaxfin._study.optim.value_and_jacfwd` does for the tuner. Checked against central finite differences.
`--reverse` also times `jax.value_and_grad` through `simulate` + `compute_metrics` (the
checkpointed reverse-mode loop that plain `jax.grad` of `simulate` uses).
Usage: PYTHONPATH=. python benchmarks/gradient.py [--smoke] [--n N] [--reverse]
"""

from __future__ import annotations

import argparse

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import _common as C
import jaxfin


def with_gains(s, theta):
    return eqx.tree_at(lambda s: (s.controller.mu, s.controller.Gamma), s, (theta[0], jnp.diag(jnp.exp(theta[1:]))))


def make_loss(sc, p, reverse=False):
    def one(theta, q):
        s = with_gains(C.with_params(sc, q), theta)
        if reverse:
            return jaxfin.compute_metrics(jaxfin.simulate(s)).ise_theta
        return jaxfin.simulate_metrics(jaxfin.forward_mode(s), 2).metrics.ise_theta

    return lambda theta: jnp.mean(jax.vmap(lambda q: one(theta, q))(p))


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--smoke", action="store_true")
    ap.add_argument("--n", type=int, default=64)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--reverse", action="store_true")
    a = ap.parse_args(argv)
    T = 0.5 if a.smoke else 10.0
    N, rep = (2, 1) if a.smoke else (a.n, a.repeats)
    sc = C.nominal(T=T)
    p = C.sample_params(N)
    loss = make_loss(sc, p)
    theta = jnp.array([0.5, np.log(5e6), np.log(5e6), np.log(5e6)])
    fwd = jax.jit(loss)
    jac = jax.jit(lambda th: (loss(th), jax.jacfwd(loss)(th)))
    cf, tf, v = C.time_call(fwd, theta, repeats=rep)
    cg, tg, (v2, g) = C.time_call(jac, theta, repeats=rep)
    eps = np.array([1e-4, 1e-4, 1e-4, 1e-4])
    fd = [float((fwd(theta.at[i].add(eps[i])) - fwd(theta.at[i].add(-eps[i]))) / (2 * eps[i])) for i in range(4)]
    rel = float(np.max(np.abs(np.asarray(g) - fd) / np.maximum(np.abs(fd), 1e-300)))
    rows = [dict(what="forward (online metrics)", N=N, seconds=tf, compile_s=cf, ratio=1.0),
            dict(what="value + jacfwd, 4 params", N=N, seconds=tg, compile_s=cg, ratio=tg / tf)]
    out = dict(N=N, T=T, forward_s=tf, grad_s=tg, ratio=tg / tf, compile_forward_s=cf, compile_grad_s=cg,
               loss=float(v), grad=np.asarray(g).tolist(), fd=fd, max_rel_err_vs_fd=rel)
    if a.reverse:
        vg = jax.jit(jax.value_and_grad(make_loss(sc, p, reverse=True)))
        cr, tr, _ = C.time_call(vg, theta, repeats=rep)
        rows.append(dict(what="value_and_grad via simulate (reverse)", N=N, seconds=tr, compile_s=cr, ratio=tr / tf))
        out.update(reverse_s=tr, compile_reverse_s=cr, reverse_ratio=tr / tf)
    C.print_table(rows, ["what", "N", "seconds", "compile_s", "ratio"])
    print("grad:", np.asarray(g), " central FD:", fd, f" max rel err {rel:.2e}")
    print("wrote", C.write_json("gradient", out, a.smoke))


if __name__ == "__main__":
    main()
