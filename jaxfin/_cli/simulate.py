"""`jaxfin simulate`: one scenario → trajectory.npz, metrics.json, trajectory.png, scenario.toml."""

from __future__ import annotations

from ._common import add_config, add_horizon, add_out, fmt_s, out_dir

TRAJECTORY_KEYS = ("t", "theta", "theta_dot", "u", "nu", "eta", "eta_dot", "x_m", "y_m", "y_tilde", "theta_ref")


def add_parser(sub):
    p = sub.add_parser(
        "simulate",
        help="simulate one scenario file",
        description="Simulate a scenario TOML file (a sweep, tuning or comparison file is accepted too: its scenario "
        "part is simulated, the other tables are ignored with a note). Writes trajectory.npz (t, theta, theta_dot, u, "
        "nu (n_t, 3), eta, eta_dot (n_t, 2n), x_m, y_m, y_tilde, theta_ref; SI units), metrics.json (strict JSON: "
        "null for a time never reached or a non-finite value), trajectory.png and scenario.toml (the scenario as run). "
        "Without --config, the paper's case at α = −10°.",
    )
    add_config(p, required=False)
    add_horizon(p)
    add_out(p, "simulate")
    return p


def run(args) -> int:
    import numpy as np

    from .._io import read_scenario, scenario_to_dict, write_json, write_npz, write_scenario_toml
    from .._metrics import compute_metrics, metrics_to_dict
    from .._modal import warn_if_unsafe
    from .._plot.case import plot_case
    from .._online import forward_mode
    from .._scenario import Scenario, simulate
    from ._common import with_horizon

    sc = read_scenario(args.config) if args.config else Scenario.paper()
    sc = with_horizon(sc, args.T)
    out = out_dir(args, "simulate")
    cert = sc.spr()
    warn_if_unsafe(cert)
    sol = simulate(forward_mode(sc))  # no derivatives: the cheaper plain loop
    ok = bool(sol.ok)
    if not ok:  # the failure first: nothing below is a result
        print(f"jaxfin simulate: the solver failed: {sol.result} after {int(sol.num_steps)} steps; "
              f"the files in {out} record the failed run")
    write_npz(out / "trajectory.npz", {k: np.asarray(getattr(sol, k)) for k in TRAJECTORY_KEYS})
    m = metrics_to_dict(compute_metrics(sol))
    write_json(
        out / "metrics.json",
        {
            "metrics": m,
            "solver_ok": ok,
            "solver_result": str(sol.result),
            "num_steps": int(sol.num_steps),
            "mu_star": float(cert.mu_star),
            "spr_margin": float(cert.margin),
            "spr_ok": bool(cert.ok),
            "scenario": scenario_to_dict(sc),
        },
    )
    write_scenario_toml(out / "scenario.toml", sc, header=f"jaxfin simulate --config {out / 'scenario.toml'}\n"
                        f"The scenario simulated by `jaxfin simulate` from {args.config or 'the paper defaults'}.")
    plot_case(sol, out / "trajectory.png", title=f"jaxfin simulate: {args.config or 'paper case'}"
              + ("" if ok else " (SOLVER FAILED)"), reference=sc.controller.reference, mu=float(sc.controller.mu))
    if not ok:
        print(f"wrote {out}")
        return 1
    print(
        f"θ(T) = {m['theta_final_deg']:.4f}°, settling {fmt_s(m['settling_time'])}, peak |u| = {m['peak_voltage']:.1f} V, "
        f"SPR {'ok' if bool(cert.ok) else 'VIOLATED'} (margin {float(cert.margin):+.4g} 1/s); wrote {out}"
    )
    return 0
