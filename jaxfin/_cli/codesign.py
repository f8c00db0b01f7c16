"""`jaxfin codesign`: structure–control co-design by gradient → codesign.json, codesign.png,
design.toml;
with `--pareto` (or a `[pareto]` table) the Pareto study over one limit → pareto.json,
pareto.csv, pareto.png, point_K/codesign.json, point_K/design.toml."""

from __future__ import annotations

from ._common import OUT_ROOT, add_config, add_out, add_study_sizes, out_dir, print_table
from ._types import positive_seconds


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
        "certificate, baseline, stop_reason, holds_over, spr_box), codesign.png and design.toml (the scenario at the "
        "design, for simulate/modal/sweep); SPR is imposed over the whole [uncertain] box (zeta at its lowest, the "
        "other parameters by a worst-case search), the other constraints on the samples; the step count is a cap "
        "(the run stops once converged); exits 1 "
        "when the returned design is not feasible (and certified) on every validation sample. A [pareto] table (or "
        "--pareto) makes it a Pareto study over one limit. "
        "Without --config: the paper's case at a 3 deg command, h_p in [0.1, 1] mm, h_b in [0.3, 0.8] mm, "
        "mu in [0.05, 2] 1/s, minimizing the mean ISE of theta under a 2e6 V/m (2 kV/mm) field limit "
        "(jaxfin._codesign.DEFAULT_DESIGN, DEFAULT_CODESIGN).",
    )
    add_config(p, required=False, what="scenario + [design] + [codesign] (+ [uncertain])")
    add_study_sizes(p, "codesign", samples="training samples", val="validation samples",
                    steps="the step cap ≥ 1; the run stops earlier once converged (codesign.xtol, ftol, patience)")
    p.add_argument("--T", type=positive_seconds, default=None, metavar="SECONDS",
                   help="the horizon of every closed-loop run (overrides codesign.T, else [simulation] T)")
    p.add_argument("--pareto", default=None, metavar="LIMIT=LOW:HIGH:N",
                   help="a Pareto study: re-solve at N limits linearly spaced in [LOW, HIGH] of one [codesign] limit "
                   "(field_max [V/m], u_max [V], mass_max [kg], omega1_min [rad/s], spr_margin_min [1/s]), from the tightest to the loosest, each "
                   "point warm-started from the best design found so far that meets its limits, so that a looser "
                   "limit never gives a worse training objective (e.g. field_max=0.5e6:4e6:8; replaces a "
                   "[pareto] table's limit, low, high and n). Writes pareto.json, pareto.csv, pareto.png and "
                   "point_K/codesign.json and point_K/design.toml, each point as soon as it is done; exits 1 when no point is feasible "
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
    from .._plot.labels import OBJECTIVE_UNITS

    u = OBJECTIVE_UNITS.get(o["name"]) or "-"
    print_table(rows, [f"{result.limit} [{result.unit}]", f"objective (train) [{u}]", f"objective (val) [{u}]", "feasible", "limiting",
                       *[f"{k} [{result.design_vars[k]['unit']}]" for k in keys]])


def _q(v, unit: str, digits: int = 5) -> str:
    """A number with its unit (every number of the text output has one)."""
    return f"{v:.{digits}g} {unit}".rstrip()


def baseline_verdict(cmp: dict) -> str:
    """The baseline comparison (`jaxfin._codesign.baseline.compare`, the `comparison` entry)
    in words, naming whose design each number is; `relative_difference` > 0: the baseline's
    objective is worse."""
    import math

    rel, result = cmp["relative_difference"], cmp["result"]
    gap = (f"the baseline's validation objective is {100 * abs(rel):.1f} % {'worse' if rel > 0 else 'better'} than the returned "
           "design's" if math.isfinite(rel) else "the objectives cannot be compared")
    if result == "neither feasible":
        return f"neither the returned design nor the baseline's is feasible on the validation set ({gap})"
    if result == "equal":
        return f"the returned design and the baseline's are equal ({gap})"
    winner, loser = (("the returned design", "the baseline's") if result == "optimizer better" else
                     ("the baseline's design", "the returned design"))
    if bool(cmp["feasible_optimizer"]) != bool(cmp["feasible_baseline"]):  # feasibility decided it
        return f"{winner} is better: it is feasible on the validation set, {loser} is not ({gap})"
    return f"{winner} is better: both are feasible on the validation set, and {gap}"


def report(run) -> str:
    """The summary `jaxfin codesign` prints, from a `jaxfin._codesign.CodesignRun`. Units: SI
    throughout (m, V, V/m, 1/s, the objective's own), next to every number."""
    from .._plot.labels import OBJECTIVE_UNITS

    o = run.objective
    u = OBJECTIVE_UNITS.get(o["name"], "")
    sel = run.selection
    lines = [f"returned design: {sel['why']}" if sel else "returned design: the optimizer's",
             "each 'A -> B' below: A the initial design, B the returned design",
             f"objective {o['statistic']} {o['name']} ({o['direction']}): training {_q(o['initial'], u)} -> {_q(o['final'], u)}; "
             f"validation {_q(o['initial_val'], u)} -> {_q(o['final_val'], u)}"]
    lines += [f"  {k}: {_q(run.initial[k], run.design_vars[k]['unit'])} -> {_q(run.design[k], run.design_vars[k]['unit'])}"
              for k in run.design]
    for name, c in run.constraints.items():
        c0 = run.constraints_initial[name]
        lines.append(f"  constraint {name} {c['sense']} {_q(c['limit'], c['unit'])}: validation {_q(c0['value'], c['unit'])} -> "
                     f"{_q(c['value'], c['unit'])} ({'holds' if c['satisfied'] else 'VIOLATED'} over {run.holds_over[name]})")
    b = run.spr_box["design"]
    at = ", ".join(f"{k} {v:.4g}" for k, v in b["params"].items())
    lines.append(f"  SPR over the [uncertain] box: smallest mu* {_q(b['mu_star'], '1/s')} at {at} "
                 f"({'exact' if b['exact'] else 'by a search'}); margin mu* - mu = {_q(b['margin'], '1/s', 4)}")
    f = run.failures["val"]
    verdict = ("the returned design is feasible on every validation sample" if run.feasible else
               "the returned design is NOT feasible on the validation set")
    limiting = "; ".join(f"{n} ({run.limiting_reasons.get(n, 'active')})" for n in run.limiting) or "none"
    lines.append(f"{verdict}; limiting: {limiting}; failed samples {f['n_failed']}/{f['n']}, uncertifiable {f['n_uncertifiable']}")
    lines.append(f"stopped: {run.stop_reason}")
    c = run.certificate
    if c is not None:
        d, i = c["design"], c["initial"]
        rel = [d["objective_relative_difference"]] + [v["relative_difference"] for v in d["constraints"].values()]
        if not i["feasible"]:
            versus = "the initial design is infeasible, so there is no feasible design to beat"
        else:
            versus = "beats the initial design" if c["beats_initial"] else "does not beat the initial design"
        lines.append(f"certificate ({c['solver']}, rtol {c['rtol']:g}, atol {c['atol']:g}, {c['n_samples']} validation samples): "
                     f"{'certified' if c['certified'] else 'NOT certified'}; objective {_q(i['objective'], u)} -> "
                     f"{_q(d['objective'], u)} ({versus}); largest relative difference from the optimizer's numbers "
                     f"{max(abs(r) for r in rel):.1e}")
        lines.append("  " + "; ".join(f"{n} {_q(v['value'], v['unit'])} ({'holds' if v['satisfied'] else 'VIOLATED'})"
                                      for n, v in d["constraints"].items()))
    b = run.baseline
    if b is not None:
        cmp = b["comparison"]
        design = ", ".join(f"{k.split('.')[-1]} {_q(v, run.design_vars[k]['unit'], 4)}" for k, v in b["design"].items())
        lines.append(f"baseline (random search, {b['budget']['baseline']} solves = the optimizer's budget, "
                     f"{b['budget']['designs']} designs): {design}; the baseline's design on the validation set: "
                     f"objective {_q(b['objective_val'], u)}, {'feasible' if b['feasible'] else 'NOT feasible'}")
        lines.append("  " + baseline_verdict(cmp))
    return "\n".join(lines)


def run(args) -> int:
    import sys

    from .._codesign import (
        DEFAULT_CODESIGN,
        DEFAULT_DESIGN,
        DEFAULT_THETA_CMD_DEG,
        Codesigner,
        codesign_config_from_dict,
        parse_param_box,
        run_codesign,
    )
    from .. import _interrupt
    from .._codesign.outputs import write_outputs
    from .._codesign.run import CODESIGN_TABLES
    from .._io import read_scenario_tables
    from .._scenario import Scenario

    # Ctrl-C: a co-design writes its files only at the end; say so.
    _interrupt.finished("interrupted: no result was written (a co-design writes its files at the end, and codesign has "
                        "no --resume); rerun with a smaller --steps cap for a shorter run")
    if args.config:
        sc, extras = read_scenario_tables(args.config, extra_tables=CODESIGN_TABLES)
        if "design" not in extras:
            raise ValueError(f"{args.config}: no [design] table: name the parameters to optimize, e.g. "
                             "h_p = { low = 1e-4, high = 1e-3 }")
        design, table = extras["design"], extras.get("codesign", {})
    else:
        sc, extras = Scenario.paper(theta_cmd_deg=DEFAULT_THETA_CMD_DEG), {}
        design, table = DEFAULT_DESIGN, DEFAULT_CODESIGN
    overrides = dict(steps=args.steps, n_samples=args.n_samples, n_val=args.n_val, seed=args.seed, T=args.T)
    cfg = codesign_config_from_dict(table, **overrides)
    dvars = parse_param_box(design, sc)
    pcfg = _pareto_config(args, extras)
    if pcfg is not None:
        return _run_pareto(args, sc, dvars, cfg, extras.get("uncertain"), pcfg)
    designer = Codesigner(sc, dvars, cfg, extras.get("uncertain"))
    out = out_dir(args, "codesign")
    result = run_codesign(designer, progress=None, log=lambda msg: print(msg, file=sys.stderr))
    json_path, figure_path, design_path = write_outputs(result, out, source=args.config or "the default setup")
    print(report(result))
    print(f"wrote {json_path}, {figure_path} and {design_path} (the scenario at the design: jaxfin simulate --config "
          f"{design_path})")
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
    writer = ParetoWriter(out, source=args.config or "the default setup")

    def on_point(partial, run):
        writer.point(partial, run)
        k = len(partial.points)
        _interrupt.finished(f"interrupted after {k}/{pcfg.n} Pareto points (kept in {str(out)!r}: pareto.json, "
                            f"pareto.csv, pareto.png, point_0..point_{k - 1}: codesign.json, design.toml); the point under way is lost")

    result = run_pareto(sc, dvars, cfg, uncertain, pcfg, progress=None, log=lambda msg: print(msg, file=sys.stderr),
                        on_point=on_point)
    paths = writer.finish(result)
    print_pareto(result)
    print(f"wrote {', '.join(str(p) for p in paths)} and point_0..point_{len(result.points) - 1}/codesign.json, design.toml")
    # An infeasible point is an answer (no design meets that limit); a front without any
    # feasible point is not a success.
    return 0 if any(p.feasible for p in result.points) else 1
