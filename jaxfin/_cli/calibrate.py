"""`jaxfin calibrate`: fit calibratable parameters to measured responses → calibrate.json,
calibrate.png, posterior.toml."""

from __future__ import annotations

import contextlib
import io
import sys

from ._common import add_out, out_dir, print_table
from ._types import int_at_least


def add_parser(sub):
    p = sub.add_parser(
        "calibrate",
        help="fit the model's physical parameters to measured responses (weighted least squares)",
        description="Calibration: estimate the [calibrate.parameters] (calibratable registry keys, each with low and "
        "high, optionally a normal prior) from the [[calibrate.experiment]] tests: CSV data files (t [s] and any of "
        "theta [rad] or theta_deg, theta_dot [rad/s], u [V]; paths relative to the config's folder) and/or scalar "
        "targets (a metric's value and std), each test with its scenario overrides as bare keys (alpha_deg, "
        "theta_cmd_deg, schedule_deg, ...). Weighted nonlinear least squares by Levenberg-Marquardt (optimistix) in "
        "bounded coordinates, with forward-mode Jacobians through the closed loop (the model read from the dense "
        "output at the measurement times); n_starts starts (the initial values, then Sobol points of the box), the "
        "best kept; [calibrate] noise = { theta = ..., u = ... } (a std per signal) or \"estimate\". Reports the "
        "Gauss-Newton covariance, standard errors, 95 % intervals, correlations, the singular values of the "
        "scaled Jacobian and the parameter combinations that the data cannot identify (their intervals are not "
        "given). Writes calibrate.json, calibrate.png and posterior.toml (the scenario at the estimate with the "
        "fitted correlated normal as [uncertain]: jaxfin sweep --config DIR/posterior.toml). Exits 1 when the fit "
        "did not converge or a solve failed. docs/calibration.md.",
    )
    p.add_argument("--config", required=True, metavar="CAL.toml", help="calibration file (TOML): scenario tables + [calibrate]")
    p.add_argument("--n-starts", type=int_at_least(1), default=None, metavar="N", help="starts (overrides calibrate.n_starts)")
    p.add_argument("--profile", action="store_true", default=None,
                   help="also the profile likelihood of each identifiable parameter (refits with it held at ±1, 2, 3 "
                   "standard errors): says whether its quadratic 95 %% interval is trustworthy (calibrate.profile)")
    add_out(p, "calibrate")
    return p


def report(run) -> str:
    """The summary `jaxfin calibrate` prints."""
    lines = [f"cost ½‖r‖²: {run.cost['initial']:.6g} -> {run.cost['final']:.6g} over {run.n_residuals} residuals; "
             f"{'converged' if run.converged else 'NOT converged'} (best of {run.n_starts} starts: start {run.best_start})"]
    rows = []
    for n, x in run.estimate.items():
        u = run.units[n]
        se, ci = run.std_error[n], run.ci95[n]
        rows.append([n, f"{x:.6g}", u, "—" if se is None else f"{se:.3g}",
                     "not identifiable" if ci is None and n not in run.at_bound else
                     ("on its bound" if ci is None else f"[{ci[0]:.6g}, {ci[1]:.6g}]")])
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        print_table(rows, ["parameter", "estimate", "unit", "std error", "95 % interval"])
    lines.append(buf.getvalue().rstrip())
    lines.append("singular values of the scaled Jacobian: " + ", ".join(f"{s:.4g}" for s in run.singular_values)
                 + f" (threshold {run.identifiability_threshold:g})")
    for c in run.not_identifiable:
        lines.append(f"NOT IDENTIFIABLE: {c['text']}")
    for n, pr in (run.profile or {}).items():
        lo, hi = pr["ci95"]
        f = lambda e, side: f"{e:.6g}" if e is not None else f"beyond {pr['values'][0 if side < 0 else -1]:.6g}"
        lines.append(f"profile {n}: 95 % interval [{f(lo, -1)}, {f(hi, 1)}] {run.units[n]} vs quadratic "
                     f"[{pr['quadratic_ci95'][0]:.6g}, {pr['quadratic_ci95'][1]:.6g}]: "
                     + ("the quadratic interval holds" if pr["agrees"] else "the quadratic interval is NOT trustworthy")
                     + ("; a lower cost was found on the profile: the fit is not at its optimum" if pr["lower_cost"] else ""))
    for s, v in run.residual_rms.items():
        lines.append(f"residual RMS {s}: {v:.4g} (noise σ {run.noise['sigma'].get(s, float('nan')):.4g}, {run.noise['mode']})")
    for e, per in run.targets.items():
        for m, v in per.items():
            lines.append(f"target {e} {m}: {v['value']:.6g} ± {v['std']:.3g}, model {v['model']:.6g} "
                         f"({v['residual']:+.2f} std)")
    return "\n".join(lines)


def run(args) -> int:
    from .._calibrate import read_calibration, run_calibration
    from .._calibrate.outputs import write_outputs

    cal = read_calibration(args.config, n_starts=args.n_starts, profile=args.profile)
    out = out_dir(args, "calibrate")
    result = run_calibration(cal, log=lambda msg: print(msg, file=sys.stderr))
    paths = write_outputs(result, out, source=args.config)
    print(report(result))
    print(f"wrote {', '.join(str(p) for p in paths)} (the calibrated robustness study: jaxfin sweep --config {paths[-1]})")
    return 0 if result.converged else 1
