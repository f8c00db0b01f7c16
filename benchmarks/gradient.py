"""Forward vs reverse-mode gradient cost of the ensemble tuning loss.

loss(μ, Γ) = mean over samples of ∫ (θ − θ_cmd)² dt (trapezoid on the save grid), Γ scalar
(Γ·I₃). Gradient by `jax.value_and_grad` through the checkpointed RODAS4 loop; checked
against central finite differences.
Usage: python benchmarks/gradient.py [--smoke] [--n N]
"""

from __future__ import annotations

import argparse

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import _common as C
import jaxfin


def make_loss(sc, p):
    def one(theta, q):
        mu, log_gamma = theta[0], theta[1]
        s = C.with_params(sc, q)
        s = eqx.tree_at(lambda s: (s.controller.mu, s.controller.Gamma), s, (mu, jnp.exp(log_gamma) * jnp.eye(3)))
        sol = jaxfin.simulate(s)
        e = (sol.theta - sol.theta_cmd) ** 2
        return jnp.sum(0.5 * (e[1:] + e[:-1]) * jnp.diff(sol.t))

    return lambda theta: jnp.mean(jax.vmap(lambda q: one(theta, q))(p))


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--smoke", action="store_true")
    ap.add_argument("--n", type=int, default=256)
    ap.add_argument("--repeats", type=int, default=2)
    a = ap.parse_args(argv)
    T, n_save = (0.5, 51) if a.smoke else (10.0, 1001)
    N, rep = (2, 1) if a.smoke else (a.n, a.repeats)
    sc = C.nominal(T=T, n_save=n_save)
    loss = make_loss(sc, C.sample_params(N))
    theta = jnp.array([0.5, np.log(5e6)])
    fwd = jax.jit(loss)
    vg = jax.jit(jax.value_and_grad(loss))
    cf, tf, v = C.time_call(fwd, theta, repeats=rep)
    cg, tg, (v2, g) = C.time_call(vg, theta, repeats=rep)
    eps = np.array([1e-4, 1e-4])
    fd = [float((fwd(theta.at[i].add(eps[i])) - fwd(theta.at[i].add(-eps[i]))) / (2 * eps[i])) for i in range(2)]
    rows = [dict(what="forward", N=N, seconds=tf, compile_s=cf), dict(what="value_and_grad", N=N, seconds=tg, compile_s=cg, ratio=tg / tf)]
    C.print_table(rows, ["what", "N", "seconds", "compile_s", "ratio"])
    print("grad (mu, log Gamma):", np.asarray(g), " central FD:", fd)
    print("wrote", C.write_json("gradient", dict(N=N, T=T, n_save=n_save, forward_s=tf, grad_s=tg, ratio=tg / tf,
                                                 compile_forward_s=cf, compile_grad_s=cg, loss=float(v),
                                                 grad=np.asarray(g).tolist(), fd=fd), a.smoke))


if __name__ == "__main__":
    main()
