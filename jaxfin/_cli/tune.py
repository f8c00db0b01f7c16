"""`jaxfin tune`: optax tuning of μ and Γ over an uncertain ensemble → tune.json, tuning.png."""

from __future__ import annotations

from ._common import add_config, add_distributed, add_horizon, add_out, add_study_sizes, out_dir, start_distributed, with_horizon


def add_parser(sub):
    p = sub.add_parser(
        "tune",
        help="tune mu and Gamma by gradient descent over an uncertain ensemble",
        description="Tune the CGT gains (mu, Gamma; optionally nu0, Gamma_p) of a scenario file by differentiating "
        "through the ODE solve (optax), over a training ensemble drawn from its [uncertain] table (the sweep's "
        "syntax; a default ensemble if absent), under the SPR constraint mu < mu*(1 - margin) for every training "
        "sample. The [tune] table sets the objective, weights, horizon and optimizer (see jaxfin._tune.TuneConfig). "
        "Writes tune.json (initial/tuned gains, loss per step, held-out validation metrics before/after, SPR "
        "margins, timings) and tuning.png. Without --config: the paper's scenario, the default [tune] settings "
        "(TuneConfig) and the default ensemble (zeta ±20 %, J_f ±10 %, alpha in [-10, 10] deg).",
    )
    add_config(p, required=False, what="scenario + [tune] (+ [uncertain])")
    add_study_sizes(p, "tune", samples="training samples per step", val="held-out validation samples")
    add_horizon(p)
    add_out(p, "tune")
    add_distributed(p)
    return p


def report(result) -> str:
    """The summary `jaxfin tune` prints, from a `jaxfin._tune.TuningRun`."""
    v0, v1 = result.validation["before"], result.validation["after"]
    i, f = result.initial, result.tuned
    e = "ise_theta" if result.objective == "command" else "ise_ref"
    g = lambda d: "[" + ", ".join(f"{x:.3g}" for x in d["Gamma_diag"]) + "]"
    sg = result.scenario_gains
    # "before" is the tuner's start; say so where it is not the file's gains (μ above the cap).
    start = "" if sg["mu"] == i["mu"] and g(sg) == g(i) else (
        f" (before: the tuner's start, not the file's mu = {sg['mu']:.5g} 1/s, Gamma diag {g(sg)}"
        + (f": the file's mu is not below mu_max" if sg["mu"] >= result.mu_max else "") + ")")
    return "\n".join(
        [
            f"objective {result.objective} (reference {result.reference!r}); mu_max = {result.mu_max:.5g} 1/s",
            f"mu {i['mu']:.5g} -> {f['mu']:.5g} 1/s; Gamma diag {g(i)} -> {g(f)}{start}",
            f"validation loss {v0['loss']:.5g} -> {v1['loss']:.5g}; {e} mean {v0[e]['mean']:.4g} -> {v1[e]['mean']:.4g} rad^2 s; "
            f"peak |u| mean {v0['peak_voltage']['mean']:.4g} -> {v1['peak_voltage']['mean']:.4g} V",
            f"SPR over validation: {v1['spr']['n_spr_ok']}/{v1['n']} ok, min margin {v1['spr']['min_margin']:+.4g} 1/s; "
            f"over {result.spr_over}: smallest mu* {result.spr_box['mu_star']:.5g} 1/s, so mu <= mu_max",
            timing_line(result.timing),
        ]
    )


def timing_line(tm) -> str:
    """The timing line of the report, from a `jaxfin._tune.TuneTiming`. The step time is the
    median of steps 2..K (step 1 compiles): with one step there is none to report. Both times
    are per step (one training batch) after compilation."""
    import math

    if math.isfinite(tm.step_s):
        ratio = tm.gradient_forward_ratio
        step = (f"time per step {tm.step_s:.3g} s vs forward ensemble {tm.forward_ensemble_s:.3g} s, both per "
                f"training batch after compilation (gradient/forward "
                + (f"{ratio:.3g})" if math.isfinite(ratio) else "n/a: the forward time is 0)"))
    else:
        step = (f"time per step n/a (one step: it includes compilation, {tm.first_step_incl_compile_s:.3g} s; "
                f"give --steps 2 or more for a step time); forward ensemble {tm.forward_ensemble_s:.3g} s")
    return f"{step}; step traced {tm.step_traces}x"


def run(args) -> int:
    import sys

    start_distributed(args)  # before anything initializes a JAX backend
    from .._distributed import is_writer
    from .._io import read_scenario_tables
    from .._scenario import Scenario
    from .._tune import Tuner, run_tuning, tune_config_from_dict
    from .._tune.outputs import write_outputs

    if args.config:
        sc, extras = read_scenario_tables(args.config, extra_tables=("tune", "uncertain"))
    else:
        sc, extras = Scenario.paper(), {}
    sc = with_horizon(sc, args.T)  # --T: the horizon of every training and validation run
    overrides = dict(steps=args.steps, n_samples=args.n_samples, seed=args.seed)
    if args.n_val is not None:
        overrides["n_val"] = args.n_val
    cfg = tune_config_from_dict(extras.get("tune", {}), **overrides)
    writer = is_writer()  # in a multi-process run only process 0 writes and reports
    out = out_dir(args, "tune") if writer else None
    tuner = Tuner(sc, cfg, extras.get("uncertain"))
    result = run_tuning(tuner, progress=None if writer else False, log=lambda msg: print(msg, file=sys.stderr) if writer else None)
    if not writer:
        return 0
    json_path, figure_path = write_outputs(result, out)
    print(report(result))
    print(f"wrote {json_path} and {figure_path}")
    return 1 if result.validation["after"]["n_failed"] else 0
