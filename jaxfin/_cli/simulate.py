"""`jaxfin simulate`: one scenario file → trajectory.npz, metrics.json, trajectory.png."""

from __future__ import annotations

from ._common import add_config, add_out, out_dir


def add_parser(sub):
    p = sub.add_parser(
        "simulate",
        help="simulate one scenario file",
        description="Simulate a scenario TOML file. Writes trajectory.npz (t, theta, theta_dot, u, nu (n_t, 3), "
        "eta, eta_dot (n_t, 2n), x_m, y_m, y_tilde, theta_ref; SI units), metrics.json and trajectory.png.",
    )
    add_config(p)
    add_out(p)
    return p


def run(args) -> int:
    import io

    import numpy as np

    from .._io import atomic_write_bytes, load_scenario, scenario_to_dict, write_json
    from .._metrics import compute_metrics, metrics_to_dict
    from .._modal import warn_if_unsafe
    from .._plot import plot_case
    from .._scenario import simulate

    sc, _ = load_scenario(args.config)
    out = out_dir(args.out)
    cert = sc.spr()
    warn_if_unsafe(cert)
    sol = simulate(sc)
    arrays = {
        k: np.asarray(getattr(sol, k))
        for k in ("t", "theta", "theta_dot", "u", "nu", "eta", "eta_dot", "x_m", "y_m", "y_tilde", "theta_ref")
    }
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    atomic_write_bytes(out / "trajectory.npz", buf.getvalue())
    m = metrics_to_dict(compute_metrics(sol))
    write_json(
        out / "metrics.json",
        {
            "metrics": m,
            "solver_ok": bool(sol.ok),
            "solver_result": str(sol.result),
            "num_steps": int(sol.num_steps),
            "mu_star": float(cert.mu_star),
            "spr_margin": float(cert.margin),
            "spr_ok": bool(cert.ok),
            "scenario": scenario_to_dict(sc),
        },
    )
    plot_case(sol, out / "trajectory.png", title=f"jaxfin simulate: {args.config}")
    print(
        f"θ(T) = {m['theta_final_deg']:.4f}°, settling {m['settling_time']:.3f} s, peak |u| = {m['peak_voltage']:.1f} V, "
        f"SPR {'ok' if bool(cert.ok) else 'VIOLATED'} (margin {float(cert.margin):+.4g} 1/s); wrote {out}"
    )
    if not bool(sol.ok):
        print(f"jaxfin simulate: the solver failed: {sol.result}")
        return 1
    return 0
