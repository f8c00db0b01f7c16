"""`jaxfin simulate`: one scenario → trajectory.npz, metrics.json, trajectory.png, scenario.toml."""

from __future__ import annotations

from ._common import add_config, add_horizon, add_out, fmt_s, out_dir, read_scenario_part

def add_parser(sub):
    p = sub.add_parser(
        "simulate",
        help="simulate one scenario file",
        description="Simulate a scenario TOML file (a sweep, tuning or comparison file is accepted too: its scenario "
        "part is simulated, the other tables are skipped with a warning line naming them). Writes trajectory.npz (t, theta, theta_dot, u, "
        "nu (n_t, 3), eta, eta_dot (n_t, 2n), x_m, y_m, y_tilde, theta_ref; SI units), metrics.json (strict JSON: "
        "null for a time never reached or a non-finite value), trajectory.png and scenario.toml (the scenario as run). "
        "Without --config, the paper's case at α = −10°.",
    )
    add_config(p, required=False)
    add_horizon(p)
    p.add_argument("--csv", action="store_true",
                   help="also write trajectory.csv: the arrays of trajectory.npz, one column each (nu1..nu3, eta1.., eta_dot1..)")
    add_out(p, "simulate")
    return p


def run(args) -> int:
    from .._runs import run_case, write_simulate
    from ._common import with_horizon

    sc = read_scenario_part(args.config)
    sc = with_horizon(sc, args.T)
    out = out_dir(args, "simulate")
    r = run_case(sc)
    if not r.ok:  # the failure first: nothing below is a result
        what = "" if r.diverged else "the solver failed: "
        print(f"jaxfin simulate: {what}{r.failure()}; the files in {out} record the run up to there")
    write_simulate(out, r, source=args.config, csv=args.csv)
    if not r.ok:
        print(f"wrote {out}")
        return 1
    m, cert = r.metrics, r.cert
    print(
        f"θ(T) = {m['theta_final_deg']:.4f}°, settling {fmt_s(m['settling_time'])}, peak |u| = {m['peak_voltage']:.1f} V, "
        f"SPR {'ok' if bool(cert.ok) else 'VIOLATED'} (margin {float(cert.margin):+.4g} 1/s); wrote {out}"
    )
    return 0
