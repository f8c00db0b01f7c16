"""`jaxfin reproduce`: the paper's Figs 2-3 (θ_cmd = 10°, α = ∓10°, T = 10 s, paper gains)."""

from __future__ import annotations

import math

from ._common import add_horizon, add_out, fmt_s, out_dir, print_table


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

    from .._runs import PAPER_REPORTED, reproduce_case, write_reproduce
    from .._validate import check_finite, check_range

    check_finite("--alpha", np.asarray(args.alpha, dtype=float))  # before the output directory is made
    if args.T is not None:
        check_finite("--T", args.T)
        check_range("--T", args.T, low=0.0)
    out = out_dir(args, "reproduce")
    records, rows, status = [], [], 0
    for alpha in args.alpha:
        r, rec = reproduce_case(out, alpha, T=args.T)
        if not r.ok:
            status = 1
            what = "" if r.diverged else "the solver failed: "
            print(f"jaxfin reproduce: α = {alpha:+g}°: {what}{r.failure()}")
        records.append(rec)
        m = r.metrics
        rows.append([
            f"{alpha:+g}", f"{m['theta_6s_deg']:.3f}", f"{m['theta_final_deg']:.3f}", fmt_s(m["settling_time"], 2),
            f"{m['peak_voltage']:.0f}", f"{m['final_voltage']:.0f}", PAPER_REPORTED["voltage"].get(f"{alpha:+g}", "-"),
            f"{float(r.cert.mu_star):.4f}", f"{float(r.cert.margin):+.4f}",
        ])
    write_reproduce(out, records)
    sc = r.scenario
    cmd_deg = math.degrees(float(sc.controller.theta_cmd))
    print(f"jaxfin reproduce: θ_cmd = {cmd_deg:g}°, T = {sc.options.T:g} s, 'paper' reference reading (docs/model.md §6)")
    print_table(
        rows,
        ["alpha[deg]", "θ(6s)[deg]", "θ(T)[deg]", "t_settle", "peak|u|[V]", "u(T)[V]", "paper u", "mu*", "SPR margin"],
    )
    print("paper: 'converges in less than 6 s'. The ~1.19 kV static voltage of this model vs the paper's")
    print("1.8-2.0 kV is a documented, unexplained gap (README, 'The reproduction, and the honest gap to the paper').")
    print(f"wrote {out / 'summary.json'} and {len(records)} figures")
    if status:
        print("jaxfin reproduce: some solves FAILED (see above and summary.json)")
    return status
