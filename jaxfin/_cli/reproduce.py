"""`jaxfin reproduce`: the paper's Figs 2-3 (θ_cmd = 10°, α = ∓10°, T = 10 s, paper gains)."""

from __future__ import annotations

import math

import time

from ._common import add_horizon, add_out, fmt_s, out_dir, print_table

# What the paper reports (Section IV-A) and what docs/model.md §7 expects of this model.
PAPER_REPORTED = {-10.0: "~1800 V", 10.0: "just above 2000 V"}


def add_parser(sub):
    p = sub.add_parser(
        "reproduce",
        help="reproduce the paper's Figs 2-3 (summary.json + one PNG per case)",
        description="Simulate the paper's two cases (fin angle command 10°, angle of attack −10° and +10°, "
        "T = 10 s, Γ = 5e6·I, μ = 0.5, ν̂(0) = (−10, 0, 0)) and write summary.json and fig_alpha_*.png.",
    )
    add_out(p, "reproduce")
    add_horizon(p)
    p.add_argument("--alpha", type=float, nargs="+", default=[-10.0, 10.0], metavar="DEG", help="angles of attack [deg]")
    return p


def run(args) -> int:
    import numpy as np

    from .._io import scenario_to_dict, write_json
    from .._metrics import compute_metrics, metrics_to_dict
    from .._modal import warn_if_unsafe
    from .._plot.case import plot_case
    from .._online import forward_mode
    from .._scenario import Scenario, simulate

    from .._validate import check_finite, check_range

    check_finite("--alpha", np.asarray(args.alpha, dtype=float))  # before the output directory is made
    if args.T is not None:
        check_finite("--T", args.T)
        check_range("--T", args.T, low=0.0)
    horizon = {} if args.T is None else {"T": float(args.T)}
    out = out_dir(args, "reproduce")
    cases, rows, status = [], [], 0
    for alpha in args.alpha:
        sc = Scenario.paper(alpha_deg=alpha, **horizon)
        cert = sc.spr()
        warn_if_unsafe(cert)
        t0 = time.perf_counter()
        sol = simulate(forward_mode(sc))  # no derivatives: the cheaper plain loop
        sol.theta.block_until_ready()
        wall = time.perf_counter() - t0
        m = metrics_to_dict(compute_metrics(sol))
        if not bool(sol.ok):
            status = 1
            print(f"jaxfin reproduce: α = {alpha:+g}°: the solver failed: {sol.result} after {int(sol.num_steps)} steps")
        fig = out / f"fig_alpha_{alpha:+g}.png"
        cmd_deg = math.degrees(float(sc.controller.theta_cmd))
        plot_case(sol, fig, title=f"Adaptive control: fin angle command {cmd_deg:g}°, angle of attack {alpha:+g}°",
                  reference=sc.controller.reference, mu=float(sc.controller.mu))
        case = {
            "alpha_deg": alpha,
            "theta_cmd_deg": cmd_deg,
            "theta_at_6s_deg": m["theta_6s_deg"],
            "theta_final_deg": m["theta_final_deg"],
            "settling_time_s": m["settling_time"],  # null: never within the 2 % band at T
            "settled": m["settled"],
            "peak_voltage_V": m["peak_voltage"],
            "final_voltage_V": m["final_voltage"],
            "mu_star": float(cert.mu_star),
            "spr_margin": float(cert.margin),
            "spr_ok": bool(cert.ok),
            "omega_rad_s": np.asarray(sc.modal().omega).tolist(),
            "solver_ok": bool(sol.ok),
            "num_steps": int(sol.num_steps),
            "wall_time_s": wall,
            "figure": fig.name,
            "metrics": m,
            "scenario": scenario_to_dict(sc),
        }
        cases.append(case)
        rows.append(
            [
                f"{alpha:+g}",
                f"{m['theta_6s_deg']:.3f}",
                f"{m['theta_final_deg']:.3f}",
                fmt_s(m["settling_time"], 2),
                f"{m['peak_voltage']:.0f}",
                f"{m['final_voltage']:.0f}",
                PAPER_REPORTED.get(alpha, "-"),
                f"{float(cert.mu_star):.4f}",
                f"{float(cert.margin):+.4f}",
            ]
        )
    write_json(
        out / "summary.json",
        {
            "paper_reported": {
                "convergence": "fin angle converges in less than 6 s",
                "voltage": {"-10": "around 1800 V", "+10": "just above 2000 V"},
                "modal_overshoot": "none",
            },
            "cases": cases,
        },
    )
    print(f"jaxfin reproduce: θ_cmd = {cmd_deg:g}°, T = {sc.options.T:g} s, 'paper' reference reading (docs/model.md §6)")
    print_table(
        rows,
        ["alpha[deg]", "θ(6s)[deg]", "θ(T)[deg]", "t_settle", "peak|u|[V]", "u(T)[V]", "paper u", "mu*", "SPR margin"],
    )
    print("paper: 'converges in less than 6 s'. The ~1.19 kV static voltage of this model vs the paper's")
    print("1.8-2.0 kV is a documented, unexplained gap (README, 'The reproduction, and the honest gap to the paper').")
    print(f"wrote {out / 'summary.json'} and {len(cases)} figures")
    if status:
        print("jaxfin reproduce: some solves FAILED (see above and summary.json)")
    return status
