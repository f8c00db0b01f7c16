"""`jaxfin compare`: the paper's law against the robust modifications on one scenario
(typically a maneuver with voltage saturation): compare.png (θ, u, ν̂) and compare.json."""

from __future__ import annotations

from ._common import add_config, add_horizon, add_out, out_dir, print_table, with_horizon

# [compare] table: key -> (type, default, help). Values for the modified laws' parameters.
COMPARE_KEYS = {
    "sigma": (float, 3e-8, "σ of the σ-modification"),
    "e_sigma": (float, 1e-5, "σ of the e-modification"),
    "proj_radius": (list, [500.0, 2.0e4, 2.0e4], "semi-axes of the projection ellipsoid (centre 0)"),
    "aw_gain": (float, 4.4e-4, "k_Δ of the augmented-error anti-windup"),
}


def add_parser(sub):
    p = sub.add_parser(
        "compare",
        help="overlay the paper's adaptive law and the robust modifications on one scenario",
        description="Simulate one scenario (e.g. a maneuver with saturation) under the paper's adaptive law and under "
        "σ-modification, e-modification, smooth projection and σ-modification with anti-windup (the scenario's u_max, "
        "amplifier lag, command schedule, maneuver and measurement apply to all). Writes compare.png (θ, u, ν̂) and "
        "compare.json (metrics per law). An optional [compare] table sets sigma, e_sigma, proj_radius, aw_gain.",
    )
    add_config(p)
    add_horizon(p)
    add_out(p, "compare")
    return p


def _compare_table(extra: dict) -> dict:
    from .._io.scenario_file import _check_keys, _check_type

    t = dict(extra.get("compare", {}))
    _check_keys("[compare]", t, COMPARE_KEYS)
    out = {}
    for k, (typ, default, _) in COMPARE_KEYS.items():
        v = t.get(k, default)
        _check_type(f"compare.{k}", v, (int, float) if typ is float else typ)
        out[k] = v
    return out


def variants(sc, params: dict) -> dict:
    """name -> scenario. The paper's law keeps the scenario's limits, lag, schedules, noise."""
    import dataclasses

    c0 = dataclasses.replace(sc.controller, modification="none", projection="none", anti_windup="none")
    laws = {
        "paper law (eq 38)": c0,
        f"σ-mod (σ={params['sigma']:g})": dataclasses.replace(c0, modification="sigma", sigma=params["sigma"]),
        f"e-mod (σ={params['e_sigma']:g})": dataclasses.replace(c0, modification="e", sigma=params["e_sigma"]),
        "projection (ellipsoid)": dataclasses.replace(c0, projection="ellipsoid", proj_radius=params["proj_radius"]),
        "σ-mod + anti-windup": dataclasses.replace(
            c0, modification="sigma", sigma=params["sigma"], anti_windup="augmented", aw_gain=params["aw_gain"]
        ),
    }
    return {name: dataclasses.replace(sc, controller=c) for name, c in laws.items()}


def run(args) -> int:
    import numpy as np

    from .._io import load_scenario, scenario_to_dict, write_json
    from .._metrics import compute_metrics, metrics_to_dict
    from .._online import forward_mode
    from .._scenario import simulate

    sc, extra = load_scenario(args.config, extra_tables=("compare",))
    sc = with_horizon(sc, args.T)
    params = _compare_table(extra)
    out = out_dir(args, "compare")
    sols, summary, rows, status = {}, {}, [], 0
    for name, v in variants(sc, params).items():
        s = simulate(forward_mode(v))  # no derivatives: the cheaper plain loop
        sols[name] = s
        m = metrics_to_dict(compute_metrics(s))
        nu = np.asarray(s.nu)
        summary[name] = {
            "metrics": m,
            "solver_ok": bool(s.ok),
            "num_steps": int(s.num_steps),
            "max_abs_nu": np.max(np.abs(nu), axis=0).tolist(),
            "nu_final": nu[-1].tolist(),
            "controller": scenario_to_dict(v)["controller"],
        }
        status |= 0 if bool(s.ok) else 1
        rows.append(
            [
                name,
                f"{m['iae_theta']:.4f}",
                f"{m['peak_voltage']:.0f}",
                f"{m['time_saturated']:.2f}",
                f"{np.max(np.abs(nu[:, 0])):.3g}",
                f"{np.max(np.abs(nu[:, 1:])):.3g}",
                "ok" if bool(s.ok) else str(s.result),
            ]
        )
    failed = [name for name, s in sols.items() if not bool(s.ok)]
    if failed:  # the failure first
        print(f"jaxfin compare: the solver failed for {len(failed)} of {len(sols)} laws: "
              + "; ".join(f"{n}: {sols[n].result}" for n in failed))
    from .._plot.compare import plot_compare

    plot_compare(sols, out / "compare.png", title=f"jaxfin compare: {args.config}")
    write_json(out / "compare.json", {"laws": summary, "compare": params, "scenario": scenario_to_dict(sc)})
    print_table(rows, ["law", "IAE θ [rad·s]", "peak |u| [V]", "saturated [s]", "max|ν̂₁|", "max|ν̂₂,₃|", "solver"])
    print(f"wrote {out / 'compare.png'} and {out / 'compare.json'}")
    return status
