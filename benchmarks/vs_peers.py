"""`jaxfin sweep` and the tuner's gradient vs compiled peers (CasADi 3.8), side by side.

Peers: CasADi's `rosenbrock` integrator (an 8-stage order-5 ROW method, exact Jacobian) and
`cvodes` with `max_order = 2` (BDF orders 3–5 are unstable at large steps on the lightly damped
high modes, so only order-2 BDF competes), on the **sweep's own drawn samples**. The model is
the independent numpy model of `tests/reference.py` (`closed_loop_modal_numpy`, modal form,
state (η, η̇, ν̂, x_m), 4n + 4 = 24 states for n = 5) re-expressed in CasADi SX, with the
per-sample modal data (ω, ζ, b₁, d, c₀, from `reference.modal`) and the gains
(μ, log Γ₁₁, log Γ₂₂, log Γ₃₃) as integrator parameters, so one integrator serves all samples:
`F.map(n)` (1 thread) and `F.map(n, "thread", 2)`.

Timings are the fastest of `--repeats` calls (the least disturbed on a shared machine).
Each peer runs at its loosest tolerance (rtol on a ladder, atol = 1e-3·rtol) that meets the
accuracy standard (`_common.accuracy_ok`) on **every** sample, against scipy Radau at rtol 1e-10
(the independent model) on the sweep's coarse grid. jaxfin's side is `jaxfin.sweep` (the engine
`jaxfin sweep` runs), marginal cost per sample between N1 and N2 (compilation apart), and its
errors on the same samples.

Gradient: value + Jacobian of the ensemble mean ISE ∫(θ − θ_cmd)² dt w.r.t.
(μ, log Γ₁₁, log Γ₂₂, log Γ₃₃): jaxfin's tuner path (`simulate_metrics` in forward mode,
`jax.jacfwd`, as `benchmarks/gradient.py`) vs CasADi's forward sensitivities (nfwd = 4,
`jtimes` through the rosenbrock integrator, the ISE a quadrature state) at the tolerance
chosen above, both checked against central differences of CasADi rosenbrock at rtol 1e-10.

Usage: python -m benchmarks.vs_peers [--smoke] [--n N] [--n1 N1] [--n2 N2]
Needs casadi (`pip install .[bench]`); a benchmark, not run by the test suite.
"""

from __future__ import annotations

import argparse
import math
import statistics
import time

import casadi as ca
import jax
import jax.numpy as jnp
import numpy as np

from benchmarks import _common as C
from benchmarks import gradient as G
import jaxfin
from jaxfin._sweep import DEFAULT_BATCH_SIZE
from tests import reference as R
from benchmarks.vs_scipy import scipy_run, timed_sweep

LADDER = (1e-2, 3e-3, 1e-3, 3e-4, 1e-4, 3e-5, 1e-5, 3e-6, 1e-6, 3e-7, 1e-7, 3e-8, 1e-8)
JAXFIN_LADDER = (1e-4, 3e-4, 1e-3, 3e-3)  # jaxfin's default rtol first
THETA0 = np.array([0.5, math.log(5e6), math.log(5e6), math.log(5e6)])  # the paper's μ, log Γ_ii


# ---------------------------------------------------------------------------------------
# The CasADi model (tests/reference.py `_Loop`, modal form, paper reference, no Γ_p/deadzone).


def modal_data(p, i) -> np.ndarray:
    """Sample i's (ω, ζ, b₁, d, c₀), stacked, from the independent model (`reference.modal`)."""
    md = R.modal(R.params(zeta=float(p["zeta"][i]), E_b=float(p["E_b"][i])), float(p["m_a0"][i]), float(p["p_a"][i]))
    return np.concatenate([md["omega"], md["zeta"], md["b1"], md["d"], md["c0"]])


class Model:
    """The closed loop as a CasADi DAE: x = (η, η̇, ν̂, x_m), p = (modal data, μ, log Γ_ii),
    quadrature ISE = ∫(θ − θ_cmd)² dt."""

    def __init__(self, n_modes: int):
        c = R._ctrl(None)
        N = self.N = n_modes
        self.A_m, self.B_m, self.C_m = float(c["A_m"]), float(c["B_m"]), float(c["C_m"])
        self.th_cmd = math.radians(float(c["theta_cmd_deg"]))
        self.nu0 = np.asarray(c["nu0"], dtype=float)
        x = ca.SX.sym("x", 2 * N + 4)
        p = ca.SX.sym("p", 5 * N + 4)
        om, ze, b1, d, c0 = (p[k * N:(k + 1) * N] for k in range(5))
        mu, G = p[5 * N], ca.exp(p[5 * N + 1:5 * N + 4])
        eta, v, nu, xm = x[:N], x[N:2 * N], x[2 * N:2 * N + 3], x[2 * N + 3]
        th, thd = ca.dot(c0, eta), ca.dot(c0, v)
        u_m = mu * self.th_cmd  # paper reference: u_m = μ θ_cmd, y_m = C_m x_m
        yt = self.C_m * xm - (thd + mu * th)  # ỹ = y_m − y, y = θ̇ + μθ
        phi = ca.vertcat(yt, xm, u_m)
        u = ca.dot(nu, phi)
        rhs = ca.vertcat(v, -om**2 * eta - 2 * ze * om * v + b1 * u + d, G * phi * yt, self.A_m * xm + self.B_m * u_m)
        self.dae = dict(x=x, p=p, ode=rhs, quad=(th - self.th_cmd) ** 2)

    def x0(self) -> np.ndarray:
        x = np.zeros(2 * self.N + 4)
        x[2 * self.N:2 * self.N + 3] = self.nu0
        return x

    def outputs(self, X, P):
        """θ [rad], u [V] at the grid from the states X (n_x, n_t) and parameters P."""
        N = self.N
        c0, mu = P[4 * N:5 * N], P[5 * N]
        th, thd = c0 @ X[:N], c0 @ X[N:2 * N]
        xm = X[2 * N + 3]
        yt = self.C_m * xm - (thd + mu * th)
        u = X[2 * N] * yt + X[2 * N + 1] * xm + X[2 * N + 2] * mu * self.th_cmd
        return th, u


def integrator(model: Model, plugin: str, ts, rtol: float):
    opts = dict(reltol=rtol, abstol=1e-3 * rtol, max_num_steps=1_000_000)
    if plugin == "cvodes":
        opts["max_order"] = 2
    return ca.integrator("F", plugin, model.dae, 0.0, list(ts[1:]), opts)


def run_peer(model, F, P, threads: int):
    """All samples through F.map: states on the grid (n, n_x, n_t) and the ISE (n,); seconds."""
    n = P.shape[1]
    Fm = F.map(n, "thread", threads) if threads > 1 else F.map(n)
    X0 = np.repeat(model.x0()[:, None], n, axis=1)
    t0 = time.perf_counter()
    r = Fm(x0=X0, p=P)
    dt = time.perf_counter() - t0
    nt = F.size2_out("xf")
    xf = np.asarray(r["xf"]).reshape(-1, n, nt).transpose(1, 0, 2)
    xs = np.concatenate([np.repeat(X0.T[:, :, None], 1, axis=2), xf], axis=2)
    ise = np.asarray(r["qf"]).reshape(n, nt)[:, -1]
    return xs, ise, dt


def peer_errors(model, xs, P, th_ref, u_ref):
    th = np.stack([model.outputs(xs[i], P[:, i])[0] for i in range(xs.shape[0])])
    u = np.stack([model.outputs(xs[i], P[:, i])[1] for i in range(xs.shape[0])])
    return C.errors(th, u, th_ref, u_ref)


def timed(fn, repeats):
    """(last output, the fastest of `repeats` calls): on a shared machine the minimum is the
    least disturbed estimate."""
    out, times = None, []
    for _ in range(repeats):
        out = fn()
        times.append(out[-1])
    return out, min(times)


def time_min(fn, x, repeats):
    """(compile + first call seconds, the fastest of `repeats` warm calls, the output)."""
    t0 = time.perf_counter()
    out = C.block(fn(x))
    first = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = C.block(fn(x))
        times.append(time.perf_counter() - t0)
    return first, min(times), out


def marginal(sc, n1, n2, B, n_traj, repeats):
    """Marginal seconds per sample between N1 and N2 samples (the fastest of `repeats` pairs),
    and the N2 result."""
    best, r = None, None
    for _ in range(repeats):
        t1, _ = timed_sweep(sc, n1, B, n_traj)
        t2, r = timed_sweep(sc, n2, B, n_traj)
        best = (t1, t2) if best is None or t2 - t1 < best[1] - best[0] else best
    return (best[1] - best[0]) / (n2 - n1), best, r


def ladder(model, plugin, ts, P, th_ref, u_ref):
    """The loosest rtol of LADDER meeting the standard on every sample (mapped on 2 threads)."""
    tried = []
    for rtol in LADDER:
        F = integrator(model, plugin, ts, rtol)
        xs, _, dt = run_peer(model, F, P, 2)
        e_th, e_u, umax = peer_errors(model, xs, P, th_ref, u_ref)
        ok = C.accuracy_ok(e_th, e_u, umax)
        tried.append(dict(rtol=rtol, ok=ok, max_theta_err_deg=float(e_th.max()), max_u_err_V=float(e_u.max())))
        if ok:
            return F, rtol, (e_th, e_u), tried
    raise RuntimeError(f"{plugin}: no tolerance of the ladder meets the standard: {tried}")


def casadi_gradient_fn(model, F):
    """(ISE, ∂ISE/∂(μ, log Γ_ii)) per sample: forward sensitivities, 4 directions at once."""
    x0, p = ca.MX.sym("x0", F.size1_in("x0")), ca.MX.sym("p", F.size1_in("p"))
    ise = F(x0=x0, p=p)["qf"][-1]
    seed = np.zeros((p.shape[0], 4))
    seed[-4:, :] = np.eye(4)
    jac = ca.jtimes(ise, p, ca.DM(seed))  # forward mode: one integrator call with nfwd = 4
    return ca.Function("g", [x0, p], [ise, jac])


def with_gains(P, theta):
    P = P.copy()
    P[-4:, :] = np.asarray(theta)[:, None]
    return P


# ---------------------------------------------------------------------------------------


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--smoke", action="store_true")
    ap.add_argument("--n", type=int, default=64, help="samples the peers run (the sweep's first n)")
    ap.add_argument("--n1", type=int, default=256)
    ap.add_argument("--n2", type=int, default=2304)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--no-gradient", action="store_true", help="the forward rows only (skip the gradient section)")
    a = ap.parse_args(argv)
    T, n_traj = (0.5, 51) if a.smoke else (10.0, 101)
    n, n1, n2, rep = (2, 4, 8, 1) if a.smoke else (a.n, a.n1, a.n2, a.repeats)
    sc = C.nominal(T=T)
    B = DEFAULT_BATCH_SIZE

    # jaxfin sweep at its default tolerances: compile apart, then the marginal cost N1 -> N2.
    compile_s, _ = timed_sweep(sc, 1, B, n_traj)
    per_jax, (t1, t2), r = marginal(sc, n1, n2, B, n_traj, rep)
    p = {k: np.asarray(v)[:n] for k, v in r.params.items()}
    ts = np.asarray(r.t)

    # Reference: scipy Radau rtol 1e-10 (the independent model) on the same samples.
    t0 = time.perf_counter()
    ref = [scipy_run(p, i, ts, "Radau", 1e-10, 1e-12) for i in range(n)]
    ref_s = time.perf_counter() - t0
    th_ref, u_ref = np.stack([x["theta"] for x in ref]), np.stack([x["u"] for x in ref])
    e_th, e_u, umax = C.errors(r.theta[:n], r.u[:n], th_ref, u_ref)
    rows = [dict(side=f"jaxfin sweep (batch {B}, marginal {n1}->{n2})", rtol=1e-4, per_sample_ms=per_jax * 1e3,
                 max_theta_err_deg=float(e_th.max()), max_u_err_V=float(e_u.max()),
                 accuracy_ok=C.accuracy_ok(e_th, e_u, umax) and bool(np.all(r.status <= 1)))]
    # jaxfin at matched accuracy: its loosest rtol (atol = 1e-4·rtol, as the defaults) meeting
    # the standard on the same samples, then the same marginal timing.
    jax_ladder = []
    for rtol in JAXFIN_LADDER:
        rr = r if rtol == 1e-4 else timed_sweep(C.nominal(T=T, rtol=rtol, atol=1e-4 * rtol), n, B, n_traj)[1]
        j_th, j_u, _ = C.errors(rr.theta[:n], rr.u[:n], th_ref, u_ref)
        ok = C.accuracy_ok(j_th, j_u, umax) and bool(np.all(rr.status <= 1))
        jax_ladder.append(dict(rtol=rtol, ok=ok, max_theta_err_deg=float(j_th.max()), max_u_err_V=float(j_u.max()),
                               steps_mean=float(np.mean(rr.num_steps))))
        if not ok:
            break
    good = [x for x in jax_ladder if x["ok"]]
    if good and good[-1]["rtol"] != 1e-4:
        x = good[-1]
        sc_r = C.nominal(T=T, rtol=x["rtol"], atol=1e-4 * x["rtol"])
        per_m, _, _ = marginal(sc_r, n1, n2, B, n_traj, rep)
        rows.append(dict(side=f"jaxfin sweep at matched accuracy (marginal {n1}->{n2})", rtol=x["rtol"],
                         per_sample_ms=per_m * 1e3, max_theta_err_deg=x["max_theta_err_deg"],
                         max_u_err_V=x["max_u_err_V"], accuracy_ok=True))

    # Peers at their loosest tolerance meeting the standard, 1 and 2 threads.
    model = Model(len(modal_data(p, 0)) // 5)
    P = with_gains(np.stack([np.concatenate([modal_data(p, i), np.zeros(4)]) for i in range(n)], axis=1), THETA0)
    ladders, chosen = {}, {}
    for plugin in ("rosenbrock", "cvodes"):
        F, rtol, (pe_th, pe_u), ladders[plugin] = ladder(model, plugin, ts, P, th_ref, u_ref)
        chosen[plugin] = (F, rtol)
        name = plugin + (" max_order=2" if plugin == "cvodes" else "")
        for threads in (1, 2):
            _, dt = timed(lambda: run_peer(model, F, P, threads), rep)
            rows.append(dict(side=f"casadi {name}, {threads} thread{'s' if threads > 1 else ''}", rtol=rtol,
                             per_sample_ms=dt / n * 1e3, max_theta_err_deg=float(pe_th.max()),
                             max_u_err_V=float(pe_u.max()), accuracy_ok=True))
    for method, rtol, atol in (("Radau", 3e-5, 3e-8),):
        times, x = [], []
        for i in range(min(n, 6)):
            t0 = time.perf_counter()
            x.append(scipy_run(p, i, ts, method, rtol, atol))
            times.append(time.perf_counter() - t0)
        es_th, es_u, _ = C.errors(np.stack([y["theta"] for y in x]), np.stack([y["u"] for y in x]), th_ref[:6], u_ref[:6])
        rows.append(dict(side=f"scipy {method} (loop, first {min(n, 6)})", rtol=rtol, per_sample_ms=statistics.median(times) * 1e3,
                         max_theta_err_deg=float(es_th.max()), max_u_err_V=float(es_u.max()),
                         accuracy_ok=C.accuracy_ok(es_th, es_u, umax[:6])))
    best_jax = min(x["per_sample_ms"] for x in rows if x["side"].startswith("jaxfin"))
    for x in rows:
        x["ratio_vs_jaxfin"] = x["per_sample_ms"] / best_jax
    best_ros = min(x["per_sample_ms"] for x in rows if x["side"].startswith("casadi rosenbrock"))

    if a.no_gradient:
        C.print_table(rows, ["side", "rtol", "per_sample_ms", "ratio_vs_jaxfin", "max_theta_err_deg", "max_u_err_V",
                             "accuracy_ok"])
        print(f"\njaxfin sweep (best row) vs best casadi rosenbrock: {best_ros / best_jax:.2f}x "
              f"(default rtol: {best_ros / (per_jax * 1e3):.2f}x); compile: sweep {compile_s:.1f} s")
        out = dict(n=n, n1=n1, n2=n2, T=T, n_traj=n_traj, batch_size=B, compile_sweep_s=compile_s, reference_s=ref_s,
                   sweep_n1_s=t1, sweep_n2_s=t2, marginal_ms_per_sample=per_jax * 1e3, rows=rows, ladders=ladders,
                   speedup_vs_best_rosenbrock=best_ros / best_jax, speedup_default_rtol=best_ros / (per_jax * 1e3),
                   jaxfin_ladder=jax_ladder, gradient=None, casadi=ca.__version__)
        print("wrote", C.write_json("vs_peers", out, a.smoke))
        return

    # Gradient of the ensemble mean ISE: jaxfin (tuner's forward mode) vs CasADi nfwd = 4.
    loss = G.make_loss(sc, {k: jnp.asarray(v) for k, v in p.items()})
    fwd = jax.jit(loss)
    jac = jax.jit(lambda th: (loss(th), jax.jacfwd(loss)(th)))
    theta = jnp.asarray(THETA0)
    cf, tf, v_j = time_min(fwd, theta, rep)
    cg, tg, (v_j2, g_j) = time_min(jac, theta, rep)
    F_ros, rtol_ros = chosen["rosenbrock"]
    Gf = casadi_gradient_fn(model, F_ros)
    Gm = Gf.map(n, "thread", 2)
    X0 = np.repeat(model.x0()[:, None], n, axis=1)
    Fm2 = F_ros.map(n, "thread", 2)

    def cas_grad():
        t0 = time.perf_counter()
        out = Gm(X0, P)
        return out, time.perf_counter() - t0

    def cas_fwd():
        t0 = time.perf_counter()
        out = Fm2(x0=X0, p=P)
        return out, time.perf_counter() - t0

    (cgo, _), tcg = timed(cas_grad, rep)
    _, tcf = timed(cas_fwd, rep)
    v_c = float(np.mean(np.asarray(cgo[0])))
    g_c = np.asarray(cgo[1]).reshape(n, 4).mean(axis=0)
    # Central differences of a tight CasADi rosenbrock (rtol 1e-10) on the ensemble mean.
    Ft = integrator(model, "rosenbrock", ts, 1e-10).map(n, "thread", 2)
    nt = F_ros.size2_out("xf")
    mean_ise = lambda th: float(np.mean(np.asarray(Ft(x0=X0, p=with_gains(P, th))["qf"]).reshape(n, nt)[:, -1]))
    eps = 1e-4
    fd = np.array([(mean_ise(THETA0 + eps * e) - mean_ise(THETA0 - eps * e)) / (2 * eps) for e in np.eye(4)])
    v_ref = mean_ise(THETA0)
    rel = lambda g: float(np.max(np.abs(np.asarray(g) - fd) / np.abs(fd)))
    grad_rows = [
        dict(side="jaxfin forward (online ISE)", per_sample_ms=tf / n * 1e3, compile_s=cf, ratio_vs_own_forward=1.0),
        dict(side="jaxfin value + jacfwd (tuner)", per_sample_ms=tg / n * 1e3, compile_s=cg, ratio_vs_own_forward=tg / tf,
             rel_err_vs_fd=rel(g_j)),
        dict(side=f"casadi rosenbrock forward, 2 threads (rtol {rtol_ros:g})", per_sample_ms=tcf / n * 1e3, ratio_vs_own_forward=1.0),
        dict(side="casadi rosenbrock value + fwd sens nfwd=4, 2 threads", per_sample_ms=tcg / n * 1e3,
             ratio_vs_own_forward=tcg / tcf, rel_err_vs_fd=rel(g_c)),
    ]
    for x in grad_rows:
        x["ratio_vs_jaxfin_grad"] = x["per_sample_ms"] / grad_rows[1]["per_sample_ms"]

    C.print_table(rows, ["side", "rtol", "per_sample_ms", "ratio_vs_jaxfin", "max_theta_err_deg", "max_u_err_V", "accuracy_ok"])
    print()
    C.print_table(grad_rows, ["side", "per_sample_ms", "compile_s", "ratio_vs_own_forward", "ratio_vs_jaxfin_grad", "rel_err_vs_fd"])
    print(f"\ncompile: sweep (1 sample) {compile_s:.1f} s, forward {cf:.1f} s, value + jacfwd {cg:.1f} s; "
          f"reference (scipy Radau 1e-10, {n} samples) {ref_s:.1f} s")
    print(f"ensemble ISE: jaxfin {float(v_j):.8g}, casadi {v_c:.8g}, tight reference {v_ref:.8g}")
    print(f"gradient: jaxfin {np.asarray(g_j)}, casadi {g_c}, central FD {fd}")
    print(f"jaxfin sweep (best row) vs best casadi rosenbrock: {best_ros / best_jax:.2f}x "
          f"(default rtol: {best_ros / (per_jax * 1e3):.2f}x); "
          f"gradient vs casadi nfwd=4: {(tcg / n) / (tg / n):.2f}x")
    out = dict(n=n, n1=n1, n2=n2, T=T, n_traj=n_traj, batch_size=B, compile_sweep_s=compile_s, reference_s=ref_s,
               sweep_n1_s=t1, sweep_n2_s=t2, marginal_ms_per_sample=per_jax * 1e3, rows=rows, ladders=ladders,
               speedup_vs_best_rosenbrock=best_ros / best_jax, speedup_default_rtol=best_ros / (per_jax * 1e3),
               jaxfin_ladder=jax_ladder, gradient=grad_rows,
               ise=dict(jaxfin=float(v_j), casadi=v_c, reference=v_ref),
               grad=dict(jaxfin=np.asarray(g_j).tolist(), casadi=g_c.tolist(), fd=fd.tolist(), fd_eps=eps),
               casadi=ca.__version__)
    print("wrote", C.write_json("vs_peers", out, a.smoke))


if __name__ == "__main__":
    main()
