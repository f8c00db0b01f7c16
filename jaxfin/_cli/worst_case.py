"""`jaxfin worst-case`: the worst point of the uncertainty box for one metric."""

from __future__ import annotations

from ._common import DEFAULT_STUDY, add_config, add_horizon, add_out, load_cli_study, out_dir, print_table, with_horizon
from .._params import UNCERTAIN
from ._types import int_at_least


def add_parser(sub):
    p = sub.add_parser(
        "worst-case",
        help="worst case of a metric over the uncertainty box (multi-start projected gradient ascent)",
        description="Find the point of the [uncertain] box (uniform: its bounds; truncnormal: its truncation; normal "
        "and lognormal: ±3σ in their own space) that maximizes (or, with --minimize, minimizes) --metric, by K "
        "vmapped starts of projected Adam ascent in box-normalized coordinates. The best point is re-simulated with "
        "a tight-tolerance solver (its status and SPR margin are reported) and compared with the best start and with "
        "a plain Monte Carlo over the box using as many runs. Writes worst_case.json and worst_case.png to --out. "
        "Default direction: smallest for mu_star, spr_margin, theta_*; largest otherwise. "
        f"Without --config: {DEFAULT_STUDY}.",
    )
    add_config(p, required=False, what="sweep")
    p.add_argument("--metric", default="spr_margin", metavar="M", help="metric (default spr_margin)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--minimize", action="store_true", help="find the smallest value")
    g.add_argument("--maximize", action="store_true", help="find the largest value")
    p.add_argument("--starts", type=int_at_least(1), default=8, metavar="K", help="starting points (default 8)")
    p.add_argument("--steps", type=int_at_least(0), default=30, metavar="S", help="ascent steps (default 30)")
    p.add_argument("--learning-rate", type=float, default=0.05, metavar="LR", help="Adam step in box units (default 0.05)")
    p.add_argument("--seed", type=int_at_least(0), default=0, metavar="S", help="random seed (default 0)")
    add_horizon(p)
    add_out(p, "worst-case")
    return p


def search_report(r, starts: int, unit: str) -> list[str]:
    """The lines `jaxfin worst-case` prints about a `WorstCaseResult`: each value with its
    unit, and which of two compared values is the worse (the one sought)."""
    j = r.to_json()
    u = f" {unit}" if unit else ""
    f = lambda v: "—" if v is None else f"{v:.6g}{u}"
    worse = "smaller" if r.direction == "min" else "larger"
    s = 1.0 if r.direction == "min" else -1.0
    gain = None if None in (j["value_search"], j["start_value"]) else s * (j["start_value"] - j["value_search"])
    if gain is None:
        vs = f"the best of the {starts} starting points: {f(j['start_value'])}"
    elif gain > 0:
        vs = (f"{worse} (worse) than the best of its {starts} starting points, {f(j['start_value'])}: the ascent "
              f"moved {gain:.3g}{u} further")
    else:
        vs = f"the best of its {starts} starting points (the ascent found nothing {worse})"
    mc = j["mc_best"]
    if r.found_by == "monte carlo":
        head = (f"{r.direction} {r.metric} = {f(j['value'])} (the worst point found, by the plain Monte Carlo: "
                f"{worse} than the search's {f(j['value_search'])}; re-simulated at tight tolerances)")
    else:
        head = f"{r.direction} {r.metric} = {f(j['value'])} (the worst point found, by the search; re-simulated at tight tolerances)"
    return [
        head,
        f"search: {f(j['value_search'])}, {vs}",
        "at " + ", ".join(f"{k} = {v:.6g}{' ' + UNCERTAIN[k].unit if UNCERTAIN[k].unit not in ('', '-') else ''}"
                          for k, v in r.params.items()) + f" (found by the {r.found_by})",
        f"status {r.status}, SPR margin {r.spr_margin:.6g} 1/s",
        f"plain Monte Carlo over the box, {r.n_evals} runs: {'smallest' if r.direction == 'min' else 'largest'} "
        f"value {f(mc)}"
        + (" (the search's is worse: it beats the Monte Carlo)" if r.beats_mc
           else f"  WARNING: {worse} than the search's, so the Monte Carlo's point is the one reported; "
           "raise --starts/--steps for the search to find it"),
    ]


def run(args) -> int:
    from .._metrics import METRIC_UNITS
    from .._study.box import uncertainty_box
    from .._study.inputs import check_metrics
    from .._worst_case import worst_case

    scenario, spec = load_cli_study(args.config)  # validate before any tracing
    scenario = with_horizon(scenario, args.T)  # --T: the horizon of every run
    (metric,) = check_metrics((args.metric,))
    lo, hi = uncertainty_box(spec)
    print_table([[n, f"{a:.6g}", f"{b:.6g}", UNCERTAIN[n].unit] for n, a, b in zip(spec.names, lo, hi)],
                ["param", "low", "high", "unit"])
    direction = "min" if args.minimize else "max" if args.maximize else None
    args.out = str(out_dir(args, "worst-case"))
    r = worst_case(scenario, spec, metric=metric, direction=direction, starts=args.starts, steps=args.steps,
                   seed=args.seed, learning_rate=args.learning_rate, out=args.out)
    print("\n".join(search_report(r, args.starts, METRIC_UNITS[metric])))
    print(f"wrote {args.out}/worst_case.json, worst_case.png")
    return 0 if r.status in ("ok", "spr_violated") else 1
