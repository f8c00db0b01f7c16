"""`jaxfin codesign`: structure–control co-design by gradient → codesign.json, codesign.png;
with `--pareto` (or a `[pareto]` table) the Pareto study over one limit → pareto.json,
pareto.csv, pareto.png, point_K/codesign.json."""

from __future__ import annotations

from ._common import OUT_ROOT, add_config, add_out, out_dir, print_table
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
        "when the returned design is not feasible (and certified) on every validation sample. A [pareto] table (or "
        "--pareto) makes it a Pareto study over one limit. "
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
    p.add_argument("--pareto", default=None, metavar="LIMIT=LOW:HIGH:N",
                   help="a Pareto study: re-solve at N limits linearly spaced in [LOW, HIGH] of one [codesign] limit "
                   "(field_max, u_max, mass_max, omega1_min, spr_margin_min), from the tightest to the loosest, each "
                   "point warm-started from the best design found so far that meets its limits, so that a looser "
                   "limit never gives a worse training objective (e.g. field_max=0.5e6:4e6:8; replaces a "
                   "[pareto] table's limit, low, high and n). Writes pareto.json, pareto.csv, pareto.png and "
                   "point_K/codesign.json, each point as soon as it is done; exits 1 when no point is feasible "
                   "(default --out: jaxfin-out/codesign_pareto)")
    add_out(p, "codesign")
    return p


PARETO_COMMAND = "codesign --pareto"  # the job marker of a Pareto study's directory (jaxfin.load tells them apart)


def print_pareto(result) -> None:
    """The summary `jaxfin codesign --pareto` prints, from a `ParetoRun`: a line, then one
    row per point (by limit)."""
    keys = list(result.design_vars)
    o = result.objective
    n_ok = sum(p.feasible for p in result.points)
    print(f"Pareto front of {o['statistic']} {o['name']} ({o['direction']}) over {result.limit}, solved {result.order}: "
          f"{n_ok}/{len(result.points)} points feasible on every validation sample")
    rows = [[f"{p.limit:.5g}", f"{p.objective['train']:.5g}", f"{p.objective['val']:.5g}",
             "yes" if p.feasible else "NO", ", ".join(p.limiting) or "none", *[f"{p.design[k]:.4g}" for k in keys]]
            for p in sorted(result.points, key=lambda p: p.limit)]
    print_table(rows, [f"{result.limit} [{result.unit}]", "objective (train)", "objective (val)", "feasible", "limiting",
                       *[f"{k} [{result.design_vars[k]['unit']}]" for k in keys]])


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
        sc, extras = load_scenario(args.config, extra_tables=("design", "codesign", "uncertain", "pareto"))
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
    pcfg = _pareto_config(args, extras)
    if pcfg is not None:
        return _run_pareto(args, sc, dvars, cfg, extras.get("uncertain"), pcfg)
    designer = Codesigner(sc, dvars, cfg, extras.get("uncertain"))
    out = out_dir(args, "codesign")
    result = run_codesign(designer, progress=None, log=lambda msg: print(msg, file=sys.stderr))
    json_path, figure_path = write_outputs(result, out)
    print(report(result))
    print(f"wrote {json_path} and {figure_path}")
    # An infeasible end is not a success: exit 1, the report names the failing constraint.
    return 0 if result.feasible else 1


def _pareto_config(args, extras):
    """The study's `ParetoConfig` (the `[pareto]` table, its limit/low/high/n replaced by
    `--pareto`), or None; validated before anything is traced."""
    from .._codesign.pareto import parse_pareto_flag, pareto_config_from_dict

    table = extras.get("pareto")
    if table is not None:
        pareto_config_from_dict(table)  # the file's table is checked even when the flag replaces it
    if args.pareto is not None:
        table = {**({"steps": table["steps"]} if table and "steps" in table else {}), **parse_pareto_flag(args.pareto)}
    return None if table is None else pareto_config_from_dict(table)


def _run_pareto(args, sc, dvars, cfg, uncertain, pcfg) -> int:
    import sys

    from .. import _interrupt
    from .._codesign.pareto import run_pareto
    from .._codesign.pareto_outputs import ParetoWriter

    if args.out == f"{OUT_ROOT}/codesign":  # the default --out: a study has its own
        args.out = f"{OUT_ROOT}/codesign_pareto"
    out = out_dir(args, PARETO_COMMAND)
    writer = ParetoWriter(out)

    def on_point(partial, run):
        writer.point(partial, run)
        k = len(partial.points)
        _interrupt.finished(f"interrupted after {k}/{pcfg.n} Pareto points (kept in {str(out)!r}: pareto.json, "
                            f"pareto.csv, pareto.png, point_0..point_{k - 1})")

    result = run_pareto(sc, dvars, cfg, uncertain, pcfg, progress=None, log=lambda msg: print(msg, file=sys.stderr),
                        on_point=on_point)
    paths = writer.finish(result)
    print_pareto(result)
    print(f"wrote {', '.join(str(p) for p in paths)} and point_0..point_{len(result.points) - 1}/codesign.json")
    # An infeasible point is an answer (no design meets that limit); a front without any
    # feasible point is not a success.
    return 0 if any(p.feasible for p in result.points) else 1
