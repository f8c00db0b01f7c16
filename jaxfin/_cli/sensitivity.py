"""`jaxfin sensitivity`: Sobol indices (Saltelli sampling) and DGSM of the fin's metrics."""

from __future__ import annotations

from ._common import DEFAULT_STUDY, add_config, add_horizon, add_out, load_cli_study, out_dir, print_table, with_horizon
from ._types import int_at_least

_DEFAULT = "mu_star,spr_margin,settling_time,peak_voltage,ise_theta"
# argparse wraps help text at spaces only: the list is shown with ", " so no name is split.
_DEFAULT_SHOWN = _DEFAULT.replace(",", ", ")


def add_parser(sub):
    p = sub.add_parser(
        "sensitivity",
        help="global sensitivity: Sobol S1/ST with bootstrap CIs and derivative-based measures",
        description="Which uncertain parameter causes the spread? Runs the Saltelli design (N·(d+2) runs) over the "
        "[uncertain] table of a sweep file (parameters independent), estimates first-order S1 (Saltelli 2010) and "
        "total-effect ST (Jansen) Sobol indices with bootstrap 95 % CIs, and the DGSM ν_i = E[(∂f/∂x_i)²] (gradients "
        "through the solve on the base samples) scaled by the parameter's variance, with the Sobol–Kucherenko upper "
        "bound on ST. Writes sensitivity.json and sensitivity.png to --out; finished runs are checkpointed under "
        "--out/runs, so a rerun of an interrupted study resumes. "
        f"Without --config: {DEFAULT_STUDY}.",
    )
    add_config(p, required=False, what="sweep")
    p.add_argument("--n-base", type=int_at_least(2), default=256, metavar="N", help="base samples N (default 256)")
    p.add_argument("--seed", type=int_at_least(0), default=0, metavar="S", help="random seed (default 0)")
    p.add_argument("--metrics", default=_DEFAULT, metavar="M1,M2", help=f"comma-separated metrics (default: {_DEFAULT_SHOWN})")
    p.add_argument("--n-boot", type=int_at_least(10), default=1000, metavar="B", help="bootstrap resamples (default 1000)")
    p.add_argument("--no-dgsm", action="store_true", help="skip the gradient runs (no DGSM)")
    p.add_argument("--batch-size", type=int_at_least(1), default=8, metavar="B", help="points vmapped per device (default 8)")
    add_horizon(p)
    add_out(p, "sensitivity")
    p.add_argument("--progress", choices=("auto", "always", "never"), default="auto", help="progress bars on stderr")
    return p


def run(args) -> int:
    from .._sensitivity import TABLE_HEADER, sensitivity, table_rows
    from .._study.inputs import check_metrics

    scenario, spec = load_cli_study(args.config)  # validate before any tracing
    scenario = with_horizon(scenario, args.T)  # --T: the horizon of every run
    metrics = check_metrics([m.strip() for m in args.metrics.split(",") if m.strip()])
    args.out = str(out_dir(args, "sensitivity"))
    r = sensitivity(scenario, spec, n_base=args.n_base, seed=args.seed, metrics=metrics, n_boot=args.n_boot,
                    gradients=not args.no_dgsm, batch_size=args.batch_size, out=args.out,
                    progress={"auto": None, "always": True, "never": False}[args.progress])
    counts = ", ".join(f"{k} {v}" for k, v in r.status_counts.items() if v)
    print(f"{r.n_runs} runs (N = {r.n_base}, d = {len(r.names)}) + {r.n_gradient_runs} gradient runs: {counts}")
    print_table(table_rows(r), TABLE_HEADER)
    dropped = {m: n for m, n in r.dropped.items() if n}
    if dropped:
        print("rows dropped (a run of the row failed): " + ", ".join(f"{m} {n}" for m, n in dropped.items()))
    print(f"wrote {args.out}/sensitivity.json, sensitivity.png")
    return 0
