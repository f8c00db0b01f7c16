"""`jaxfin tune`: optax tuning of μ and Γ over an uncertain ensemble → tune.json, tuning.png."""

from __future__ import annotations

from ._common import add_config, add_distributed, add_out, out_dir, start_distributed
from .sweep import _int_at_least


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
    p.add_argument("--steps", type=_int_at_least(1), default=None, metavar="K", help="optimizer steps ≥ 1 (overrides tune.steps)")
    p.add_argument("--n-samples", type=_int_at_least(1), default=None, metavar="N",
                   help="training samples per step (overrides tune.n_samples)")
    p.add_argument("--n-val", type=_int_at_least(1), default=None, metavar="N",
                   help="held-out validation samples (overrides tune.n_val)")
    p.add_argument("--seed", type=_int_at_least(0), default=None, metavar="S", help="seed of the ensembles (overrides tune.seed)")
    add_out(p, "tune")
    add_distributed(p)
    return p


def plot_tuning(result: dict, path) -> None:
    import warnings

    import matplotlib.pyplot as plt
    import numpy as np
    from matplotlib.figure import Figure
    from matplotlib.ticker import MaxNLocator

    from .._io import write_figure
    from .._plot import STYLE

    tr = result["_trajectories"]
    t = np.asarray(tr["t"])
    with plt.rc_context(STYLE), warnings.catch_warnings(), np.errstate(all="ignore"):
        warnings.simplefilter("ignore", RuntimeWarning)
        fig = Figure(figsize=(12.0, 3.6), constrained_layout=True)
        axes = fig.subplots(1, 3)
        ax = axes[0]
        loss = np.asarray(result["loss_per_step"], dtype=float)
        ax.plot(np.arange(loss.size), loss, "o-", ms=3, color="C0", label="training loss")
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        v0, v1 = result["validation"]["before"]["loss"], result["validation"]["after"]["loss"]
        ax.axhline(v0, color="0.5", ls=":", lw=1, label=f"validation before {v0:.4g}")
        ax.axhline(v1, color="C2", ls="--", lw=1, label=f"validation after {v1:.4g}")
        ax.set_xlabel("step")
        ax.set_ylabel("loss (normalized)")
        ax.set_title("(a) loss")
        ax.legend()
        ax = axes[1]
        mu0, mu1 = result["initial"]["mu"], result["tuned"]["mu"]
        ax.plot(t, np.rad2deg(tr["theta_before"]), color="0.4", lw=1.4, label=f"before (μ = {mu0:.3g})")
        ax.plot(t, np.rad2deg(tr["theta_after"]), color="C0", lw=1.6, label=f"tuned (μ = {mu1:.3g})")
        ax.axhline(np.rad2deg(tr["theta_cmd"]), color="0.4", lw=0.8, ls=":", label="command")
        ax.set_xlabel("time [s]")
        ax.set_ylabel("fin angle θ [deg]")
        ax.set_title("(b) nominal fin angle")
        ax.legend(loc="lower right")
        ax = axes[2]
        ax.plot(t, tr["u_before"], color="0.4", lw=1.4, label="before")
        ax.plot(t, tr["u_after"], color="C3", lw=1.6, label="tuned")
        ax.set_xlabel("time [s]")
        ax.set_ylabel("control voltage u [V]")
        ax.set_title("(c) nominal voltage")
        ax.legend(loc="lower right")
        write_figure(path, fig)


def write_outputs(result: dict, out) -> None:
    from .._io import write_json

    write_json(out / "tune.json", {k: v for k, v in result.items() if not k.startswith("_")})
    plot_tuning(result, out / "tuning.png")


def report(result: dict) -> str:
    v0, v1 = result["validation"]["before"], result["validation"]["after"]
    i, f, tm = result["initial"], result["tuned"], result["timing"]
    e = "ise_theta" if result["objective"] == "command" else "ise_ref"
    g = lambda d: "[" + ", ".join(f"{x:.3g}" for x in d["Gamma_diag"]) + "]"
    return "\n".join(
        [
            f"objective {result['objective']} (reference {result['reference']!r}); mu_max = {result['mu_max']:.5g} 1/s",
            f"mu {i['mu']:.5g} -> {f['mu']:.5g} 1/s; Gamma diag {g(i)} -> {g(f)}",
            f"validation loss {v0['loss']:.5g} -> {v1['loss']:.5g}; {e} mean {v0[e]['mean']:.4g} -> {v1[e]['mean']:.4g} rad^2 s; "
            f"peak |u| mean {v0['peak_voltage']['mean']:.4g} -> {v1['peak_voltage']['mean']:.4g} V",
            f"SPR over validation: {v1['spr']['n_spr_ok']}/{v1['n']} ok, min margin {v1['spr']['min_margin']:+.4g} 1/s",
            f"time per step {tm['step_s']:.3g} s vs forward ensemble {tm['forward_ensemble_s']:.3g} s "
            f"(gradient/forward {tm['gradient_forward_ratio']:.3g}); step traced {tm['step_traces']}x",
        ]
    )


def run(args) -> int:
    import sys

    start_distributed(args)  # before anything initializes a JAX backend
    from .._distributed import is_writer
    from .._io import load_scenario
    from .._scenario import Scenario
    from .._tune import Tuner, run_tuning, tune_config_from_dict

    if args.config:
        sc, extras = load_scenario(args.config, extra_tables=("tune", "uncertain"))
    else:
        sc, extras = Scenario.paper(), {}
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
    write_outputs(result, out)
    print(report(result))
    print(f"wrote {out / 'tune.json'} and {out / 'tuning.png'}")
    v1 = result["validation"]["after"]
    return 1 if v1["n_failed"] else 0
