"""`jaxfin worst-case`: the worst point of the uncertainty box for one metric."""

from __future__ import annotations

from ._common import add_config, add_out, out_dir, print_table
from .sweep import _int_at_least


def add_parser(sub):
    p = sub.add_parser(
        "worst-case",
        help="worst case of a metric over the uncertainty box (multi-start projected gradient ascent)",
        description="Find the point of the [uncertain] box (uniform: its bounds; truncnormal: its truncation; normal "
        "and lognormal: ±3σ in their own space) that maximizes (or, with --minimize, minimizes) --metric, by K "
        "vmapped starts of projected Adam ascent in box-normalized coordinates. The best point is re-simulated with "
        "a tight-tolerance solver (its status and SPR margin are reported) and compared with the best start and with "
        "a plain Monte Carlo over the box using as many runs. Writes worst_case.json and worst_case.png to --out. "
        "Default direction: smallest for mu_star, spr_margin, theta_*; largest otherwise.",
    )
    add_config(p, what="sweep")
    p.add_argument("--metric", default="spr_margin", metavar="M", help="metric (default spr_margin)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--minimize", action="store_true", help="find the smallest value")
    g.add_argument("--maximize", action="store_true", help="find the largest value")
    p.add_argument("--starts", type=_int_at_least(1), default=8, metavar="K", help="starting points (default 8)")
    p.add_argument("--steps", type=_int_at_least(0), default=30, metavar="S", help="ascent steps (default 30)")
    p.add_argument("--learning-rate", type=float, default=0.05, metavar="LR", help="Adam step in box units (default 0.05)")
    p.add_argument("--seed", type=_int_at_least(0), default=0, metavar="S", help="random seed (default 0)")
    add_out(p, "worst-case")
    return p


def run(args) -> int:
    from .._sensitivity import check_metrics
    from .._sweep import load_sweep_config
    from .._worst_case import uncertainty_box, worst_case

    scenario, spec = load_sweep_config(args.config)  # validate before any tracing
    (metric,) = check_metrics((args.metric,))
    lo, hi = uncertainty_box(spec)
    print_table([[n, f"{a:.6g}", f"{b:.6g}"] for n, a, b in zip(spec.names, lo, hi)], ["param", "low", "high"])
    direction = "min" if args.minimize else "max" if args.maximize else None
    args.out = str(out_dir(args, "worst-case"))
    r = worst_case(scenario, spec, metric=metric, direction=direction, starts=args.starts, steps=args.steps,
                   seed=args.seed, learning_rate=args.learning_rate, out=args.out)
    j = r.to_json()
    f = lambda v: "—" if v is None else f"{v:.6g}"
    print(f"{r.direction} {metric} = {f(j['value'])} (tight re-simulation; search {f(j['value_search'])}, "
          f"best of the {args.starts} starts {f(j['start_value'])})")
    print("at " + ", ".join(f"{k} = {v:.6g}" for k, v in r.params.items()))
    print(f"status {r.status}, SPR margin {r.spr_margin:.6g} 1/s")
    print(f"plain Monte Carlo over the box, {r.n_evals} runs: best {f(j['mc_best'])}"
          + ("" if r.beats_mc else "  WARNING: better than the search; raise --starts/--steps"))
    print(f"wrote {args.out}/worst_case.json, worst_case.png")
    return 0 if r.status in ("ok", "spr_violated") else 1
