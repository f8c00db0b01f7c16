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
        "given); a goodness-of-fit test per signal and overall (chi^2 against its degrees of freedom at the given "
        "noise); a mesh check (a refit at n_elements + 1, the shift in standard errors). Writes calibrate.json, "
        "calibrate.png and posterior.toml (the robustness study's scenario at the estimate with the fitted "
        "correlated normal as [uncertain]: jaxfin sweep --config DIR/posterior.toml). Exits 1, without "
        "posterior.toml, when the fit fails its goodness-of-fit test (unless --accept-misfit), and exits 1 when it "
        "did not converge or a solve failed. docs/calibration.md.",
    )
    p.add_argument("--config", required=True, metavar="CAL.toml", help="calibration file (TOML): scenario tables + [calibrate]")
    p.add_argument("--n-starts", type=int_at_least(1), default=None, metavar="N", help="starts (overrides calibrate.n_starts)")
    p.add_argument("--profile", action="store_true", default=None,
                   help="also the profile likelihood of each identifiable parameter (refits with it held at ±1, 2, 3 "
                   "standard errors): says whether its quadratic 95 %% interval is trustworthy (calibrate.profile)")
    p.add_argument("--accept-misfit", action="store_true", default=None,
                   help="write posterior.toml and exit 0 even where the fit fails its goodness-of-fit test "
                   "(overrides calibrate.accept_misfit)")
    p.add_argument("--no-mesh-check", dest="mesh_check", action="store_false", default=None,
                   help="skip the mesh check (the refit at n_elements + 1; overrides calibrate.mesh_check)")
    add_out(p, "calibrate")
    return p


def _interval(run, n) -> str:
    ci = run.ci95[n]
    if n in run.at_bound:
        return "at its bound: its interval is not valid"
    if ci is None:
        return "not identifiable"
    return f"[{ci[0]:.6g}, {ci[1]:.6g}]"


def gof_lines(run) -> list[str]:
    """The goodness-of-fit lines of the report: one per channel, the overall test, the note."""
    g = run.goodness_of_fit
    if g is None:
        return []
    out = []
    for c in g["channels"] + [g["overall"]]:
        if not c["tested"]:
            what = "not tested (noise estimated)" if g["noise_estimated"] else "not tested (no degrees of freedom)"
        else:
            p = c["p_value"]
            what = (f"p = {p:.3g}" if p > 1e-300 else "p < 1e-300") + (", passes" if c["passed"] else ", FAILS")
        rms = "" if c["rms_sigma"] is None else f"RMS {c['rms_sigma']:.3g} σ, "
        out.append(f"fit {c['name']}: {rms}χ² {c['chi2']:.4g} on {c['dof']:.4g} dof ({what})")
    if g["note"]:
        out.append(f"note: {g['note']}")
    return out


def report(run) -> str:
    """The summary `jaxfin calibrate` prints."""
    lines = [f"cost ½‖r‖²: {run.cost['initial']:.6g} -> {run.cost['final']:.6g} over {run.n_residuals} residuals; "
             f"{'converged' if run.converged else 'NOT converged'} (best of {run.n_starts} starts: start {run.best_start})"]
    rows = []
    for n, x in run.estimate.items():
        u = run.units[n]
        se, ci = run.std_error[n], run.ci95[n]
        rows.append([n, f"{x:.6g}", u, "—" if se is None else f"{se:.3g}", _interval(run, n)])
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        print_table(rows, ["parameter", "estimate", "unit", "std error", "95 % interval"])
    lines.append(buf.getvalue().rstrip())
    lines.append("singular values of the scaled Jacobian: " + (", ".join(f"{s:.4g}" for s in run.singular_values)
                                                              or "none (every parameter is on a bound)")
                 + f" (threshold {run.identifiability_threshold:g})")
    for c in run.not_identifiable:
        lines.append(f"NOT IDENTIFIABLE: {c['text']}")
    for n in run.at_bound:
        v = run.parameters[n]
        side = "low" if abs(run.estimate[n] - v["low"]) <= abs(run.estimate[n] - v["high"]) else "high"
        lines.append(f"AT ITS BOUND: {n} = {run.estimate[n]:.6g} {run.units[n]} sits at {side} = {v[side]:.6g}: its interval "
                     "is not valid (the data push it beyond the box: widen it, or look for a misfit)")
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
    lines += gof_lines(run)
    mc = run.mesh_check
    if mc is not None:
        moved = ", ".join(f"{n} {v:+.2f}" for n, v in mc["shift_se"].items() if v is not None)
        lines.append(f"mesh check: refitted at n_elements = {mc['n_elements']} (from {mc['from_n']}), the estimate moves by "
                     f"{moved or 'nothing tested'} standard errors: "
                     + ("within 1, the mesh passes" if mc["passed"] else "MORE THAN 1: the intervals leave out the "
                        "discretization error; refine [beam] n_elements"))
    for h in run.unit_hints or []:
        lines.append(f"unit check: {h}")
    return "\n".join(lines)


def run(args) -> int:
    from .. import _interrupt
    from .._calibrate import read_calibration, run_calibration
    from .._calibrate.gof import misfit_line
    from .._calibrate.outputs import write_outputs

    # Ctrl-C: calibrate writes its files only at the end and has no --resume; say so.
    _interrupt.finished("interrupted: no result was written (calibrate writes its files at the end, and has no "
                        "--resume); rerun it, with --n-starts 1 or --no-mesh-check for a shorter run")
    cal = read_calibration(args.config, n_starts=args.n_starts, profile=args.profile, accept_misfit=args.accept_misfit,
                           mesh_check=args.mesh_check)
    out = out_dir(args, "calibrate")
    hook = sys.unraisablehook

    def quiet(u):  # a Ctrl-C swallowed in XLA's gc callback: recorded by the handler, no traceback
        if not (isinstance(u.exc_value, KeyboardInterrupt) and _interrupt.requested()):
            hook(u)

    sys.unraisablehook = quiet
    try:
        result = run_calibration(cal, log=lambda msg: print(msg, file=sys.stderr))
        _interrupt.check()
    finally:
        sys.unraisablehook = hook
    misfit = result.misfit
    accept = cal.config.accept_misfit
    paths = write_outputs(result, out, source=args.config, posterior=not misfit or accept)
    print(report(result))
    if misfit:
        print(misfit_line(result.goodness_of_fit) + ("; posterior.toml written anyway (--accept-misfit)" if accept else
              "; no posterior.toml written (--accept-misfit writes it)"))
    if not misfit or accept:
        print(f"wrote {', '.join(str(p) for p in paths)} (the calibrated robustness study: jaxfin sweep --config {paths[-1]})")
    else:
        print(f"wrote {', '.join(str(p) for p in paths)} (no posterior.toml: the fit fails its goodness-of-fit test)")
    return 0 if result.converged and (not misfit or accept) else 1
