"""`jaxfin compare`: the paper's law against the robust modifications on one scenario
(typically a maneuver with voltage saturation): compare.png (θ, u, ν̂) and compare.json."""

from __future__ import annotations

from ._common import add_config, add_horizon, add_out, out_dir, print_table, with_horizon


def add_parser(sub):
    p = sub.add_parser(
        "compare",
        help="overlay the paper's adaptive law and the robust modifications on one scenario",
        description="Simulate one scenario (e.g. a maneuver with saturation) under the paper's adaptive law and under "
        "σ-modification, e-modification, smooth projection and σ-modification with anti-windup (the scenario's u_max, "
        "amplifier lag, command schedule, maneuver and measurement apply to all). Writes compare.png (θ, u, ν̂) and "
        "compare.json (metrics per law). An optional [compare] table sets sigma, e_sigma, proj_radius, aw_gain. "
        "Without --config: the paper's case (α = −10°, no voltage limit, T = 10 s) with the default [compare] "
        "values (jaxfin._runs.COMPARE_KEYS); examples/compare_maneuver.toml is the saturated maneuver.",
    )
    add_config(p, required=False)
    add_horizon(p)
    add_out(p, "compare")
    return p


def run(args) -> int:
    import numpy as np

    from .._io import read_scenario_tables
    from .._runs import compare_table, run_case, variants, write_compare
    from .._scenario import Scenario

    if args.config:
        sc, extra = read_scenario_tables(args.config, extra_tables=("compare",))
    else:
        sc, extra = Scenario.paper(), {}
    sc = with_horizon(sc, args.T)
    params = compare_table(extra)
    out = out_dir(args, "compare")
    runs = {name: run_case(v, warn=False) for name, v in variants(sc, params).items()}
    failed = [name for name, r in runs.items() if not r.ok]
    if failed:  # the failure first
        print(f"jaxfin compare: {len(failed)} of {len(runs)} laws did not reach T: "
              + "; ".join(f"{n}: {runs[n].failure()}" for n in failed))
    write_compare(out, runs, sc, params, title=f"jaxfin compare: {args.config or 'the paper case'}")
    rows = []
    for name, r in runs.items():
        m, nu = r.metrics, r.peak_nu  # peaks of the continuous solution
        rows.append([
            name, f"{m['iae_theta']:.4f}", f"{m['peak_voltage']:.0f}", f"{m['time_saturated']:.2f}",
            f"{nu[0]:.3g}", f"{np.max(nu[1:]):.3g}", r.solution.outcome,
        ])
    print_table(rows, ["law", "IAE θ [rad·s]", "peak |u| [V]", "saturated [s]", "max|ν̂₁|", "max|ν̂₂,₃|", "solver"])
    print(f"wrote {out / 'compare.png'} and {out / 'compare.json'}")
    return 1 if failed else 0
