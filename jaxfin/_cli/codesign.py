"""`jaxfin codesign`: structure–control co-design by gradient → codesign.json, codesign.png."""

from __future__ import annotations

from ._common import add_config, add_out, out_dir
from .sweep import _int_at_least


def add_parser(sub):
    p = sub.add_parser(
        "codesign",
        help="optimize the structure (thicknesses, length, ...) and the gains together by gradient",
        description="Co-design: move the [design] table's registry parameters (designable keys: beam.L, beam.b, "
        "beam.h_b, beam.h_p, beam.J_f, controller.mu, controller.Gamma, controller.Gamma_p; each with low, high) "
        "to optimize the [codesign] objective (any scalar run metric, mean or quantile over the [uncertain] "
        "ensemble) under SPR (mu <= mu* - spr_margin_min on every sample), peak |u| <= u_max, field "
        "max(peak |u|, static voltage holding the command)/h_p <= field_max [V/m] and optional mass / "
        "first-frequency limits, by an augmented Lagrangian "
        "with projected Adam steps and forward-mode derivatives through the FEM, the eigenproblem and the closed "
        "loop. The result is re-evaluated on a held-out validation ensemble and certified by a tight Kvaerno5 "
        "re-simulation of every validation sample; a uniform random search with the same number of closed-loop "
        "solves is reported beside it ([codesign] certify = false, baseline = false: skip them). Writes "
        "codesign.json (design, initial, objective, constraints {value, limit, satisfied}, feasible, history, "
        "certificate, baseline) and codesign.png; exits 1 "
        "when the returned design is not feasible (and certified) on every validation sample. "
        "Without --config: the paper's case at a 3 deg command, h_p in [0.1, 1] mm, h_b in [0.3, 0.8] mm, "
        "mu in [0.05, 2] 1/s, minimizing the mean ISE of theta under a 2 kV/mm field limit "
        "(jaxfin._codesign.DEFAULT_DESIGN, DEFAULT_CODESIGN).",
    )
    add_config(p, required=False, what="scenario + [design] + [codesign] (+ [uncertain])")
    p.add_argument("--steps", type=_int_at_least(1), default=None, metavar="K", help="optimizer steps ≥ 1 (overrides codesign.steps)")
    p.add_argument("--n-samples", type=_int_at_least(1), default=None, metavar="N",
                   help="training samples (overrides codesign.n_samples)")
    p.add_argument("--n-val", type=_int_at_least(1), default=None, metavar="N",
                   help="validation samples (overrides codesign.n_val)")
    p.add_argument("--seed", type=_int_at_least(0), default=None, metavar="S", help="seed of the ensembles (overrides codesign.seed)")
    add_out(p, "codesign")
    return p


def report(run) -> str:
    """The summary `jaxfin codesign` prints, from a `jaxfin._codesign.CodesignRun`."""
    o = run.objective
    lines = [f"objective {o['statistic']} {o['name']} ({o['direction']}): training {o['initial']:.5g} -> {o['final']:.5g}; "
             f"validation {o['initial_val']:.5g} -> {o['final_val']:.5g}"]
    lines += [f"  {k}: {run.initial[k]:.5g} -> {run.design[k]:.5g} {run.design_vars[k]['unit']}" for k in run.design]
    for name, c in run.constraints.items():
        c0 = run.constraints_initial[name]
        lines.append(f"  constraint {name} {c['sense']} {c['limit']:.5g} {c['unit']}: validation {c0['value']:.5g} -> "
                     f"{c['value']:.5g} ({'holds' if c['satisfied'] else 'VIOLATED'})")
    f = run.failures["val"]
    verdict = "feasible on every validation sample" if run.feasible else "NOT feasible on the validation set"
    lines.append(f"{verdict}; limiting: {', '.join(run.limiting) or 'none'}; failed samples {f['n_failed']}/{f['n']}, "
                 f"uncertifiable {f['n_uncertifiable']}")
    c = run.certificate
    if c is not None:
        d, i = c["design"], c["initial"]
        rel = [d["objective_relative_difference"]] + [v["relative_difference"] for v in d["constraints"].values()]
        lines.append(f"certificate ({c['solver']}, rtol {c['rtol']:g}, atol {c['atol']:g}, {c['n_samples']} validation samples): "
                     f"{'certified' if c['certified'] else 'NOT certified'}; objective {i['objective']:.5g} -> "
                     f"{d['objective']:.5g} ({'beats' if c['beats_initial'] else 'does not beat'} the initial design); "
                     f"largest relative difference from the optimizer's numbers {max(abs(r) for r in rel):.1e}")
        lines.append("  " + "; ".join(f"{n} {v['value']:.5g} {v['unit']} ({'holds' if v['satisfied'] else 'VIOLATED'})"
                                      for n, v in d["constraints"].items()))
    b = run.baseline
    if b is not None:
        cmp = b["comparison"]
        design = ", ".join(f"{k.split('.')[-1]} {v:.4g}" for k, v in b["design"].items())
        lines.append(f"baseline (random search, {b['budget']['baseline']} solves = the optimizer's budget, "
                     f"{b['budget']['designs']} designs): {design}; validation {b['objective_val']:.5g} "
                     f"({'feasible' if b['feasible'] else 'NOT feasible'}); {cmp['result']} "
                     f"(baseline {cmp['relative_difference']:+.1%} vs the optimizer)")
    return "\n".join(lines)


def run(args) -> int:
    import sys

    from .._codesign import (
        DEFAULT_CODESIGN,
        DEFAULT_DESIGN,
        DEFAULT_THETA_CMD_DEG,
        Codesigner,
        codesign_config_from_dict,
        parse_design,
        run_codesign,
    )
    from .._codesign.outputs import write_outputs
    from .._io import load_scenario
    from .._scenario import Scenario

    if args.config:
        sc, extras = load_scenario(args.config, extra_tables=("design", "codesign", "uncertain"))
        if "design" not in extras:
            raise ValueError(f"{args.config}: no [design] table: name the parameters to optimize, e.g. "
                             "h_p = { low = 1e-4, high = 1e-3 }")
        design, table = extras["design"], extras.get("codesign", {})
    else:
        sc, extras = Scenario.paper(theta_cmd_deg=DEFAULT_THETA_CMD_DEG), {}
        design, table = DEFAULT_DESIGN, DEFAULT_CODESIGN
    overrides = dict(steps=args.steps, n_samples=args.n_samples, n_val=args.n_val, seed=args.seed)
    cfg = codesign_config_from_dict(table, **overrides)
    dvars = parse_design(design, sc)
    designer = Codesigner(sc, dvars, cfg, extras.get("uncertain"))
    out = out_dir(args, "codesign")
    result = run_codesign(designer, progress=None, log=lambda msg: print(msg, file=sys.stderr))
    json_path, figure_path = write_outputs(result, out)
    print(report(result))
    print(f"wrote {json_path} and {figure_path}")
    # An infeasible end is not a success: exit 1, the report names the failing constraint.
    return 0 if result.feasible else 1
