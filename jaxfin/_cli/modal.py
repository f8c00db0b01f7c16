"""`jaxfin modal`: section properties, the modes (rad/s and Hz), the SPR certificate, and the
plant in the frequency domain (`--bode`, `--shapes`, `--loop`, state-space files)."""

from __future__ import annotations

from ._common import add_config, add_horizon, print_table, read_scenario_part
from ._types import nonneg_int, positive_int

DEFAULT_OUT = "jaxfin-out/modal"


def _gains(text: str) -> list[float]:
    import argparse

    try:
        v = [float(x) for x in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"--nu {text!r} is invalid: give three numbers NU1,NU2,NU3") from None
    if len(v) != 3:
        raise argparse.ArgumentTypeError(f"--nu {text!r} is invalid: give three numbers NU1,NU2,NU3 (got {len(v)})")
    return v


def add_parser(sub):
    p = sub.add_parser(
        "modal",
        help="modes (rad/s and Hz), c0*b1, the SPR certificate; Bode/SPR/mode-shape figures, loop margins, state space",
        description="Print EI, rhoA, c, each mode's frequency (rad/s and Hz), damping, c0_i*b1_i and SPR terms, "
        "μ* = min 2ζ_iω_i and the SPR verdict (docs/model.md §4-5). --bode, --shapes and --mat write figures and "
        "data (docs/model.md §11) into --out with modal.json and state_space.npz; --loop prints the gain and "
        "phase margins of the frozen controller. Without --config, the paper's case at α = −10°.",
    )
    add_config(p, required=False)
    p.add_argument("--json", action="store_true", help="print JSON (the content of modal.json) instead of a table")
    p.add_argument("--bode", action="store_true",
                   help="write bode.png (|G|, ∠G of θ/u and y/u), spr.png (Re{G_y(jω)}, shaded where SPR fails) and "
                   "frequency_response.csv/.npz")
    p.add_argument("--shapes", action="store_true", help="write mode_shapes.png and mode_shapes.npz (from the FE eigenvectors)")
    p.add_argument("--mat", action="store_true", help="also write state_space.mat (MATLAB level-5 MAT-file)")
    p.add_argument("--n-samples", type=positive_int, default=None, metavar="N",
                   help="with --bode and a sweep file: bands over the first N samples of its [uncertain] table "
                   "(the samples `jaxfin sweep` draws with the same --seed)")
    p.add_argument("--seed", type=nonneg_int, default=0, metavar="S", help="the sweep's seed for --n-samples (default 0)")
    p.add_argument("--loop", action="store_true",
                   help="gain and phase margins of the loop with the controller's gains frozen at the end of a run "
                   "(or at --nu); a linear diagnostic of a nonlinear adaptive loop")
    p.add_argument("--nu", type=_gains, default=None, metavar="NU1,NU2,NU3",
                   help="the frozen gains for --loop (default: ν̂ at the end of a simulated run)")
    add_horizon(p)
    p.add_argument("--out", default=None, metavar="DIR",
                   help=f"output directory for --bode/--shapes/--mat (default: {DEFAULT_OUT}); a non-empty directory "
                   "that another job made is refused unless --force")
    p.add_argument("--force", action="store_true", help="write into --out even if another job's files are there")
    return p


def _modal_data(sc, modal, cert) -> dict:
    import numpy as np

    sec = sc.beam.section()
    omega = np.asarray(modal.omega)
    damping = np.asarray(modal.damping)
    c0b1 = np.asarray(cert.c0b1)
    mu = float(cert.mu)
    return {
        "EI_Nm2": float(sec.EI),
        "rhoA_kg_per_m": float(sec.rhoA),
        "c_Nm_per_V": float(sec.c),
        "omega_rad_s": omega,
        "frequency_hz": np.asarray(modal.frequency_hz),
        "omega_sq": np.asarray(modal.omega_sq),
        "zeta": np.asarray(modal.zeta),
        "damping_2zeta_omega": damping,
        "c0b1": c0b1,
        # Each mode's SPR term (eqs 24-28): its own margin 2ζ_iω_i − μ, and its share
        # c0_i·b1_i·(2ζ_iω_i − μ) of lim ω²·Re{G_y(jω)} (docs/model.md §11).
        "spr_term_margin": damping - mu,
        "spr_contribution": c0b1 * (damping - mu),
        "mu": mu,
        "mu_star": float(cert.mu_star),
        "spr_margin": float(cert.margin),
        "stable": bool(cert.stable),
        "spr_ok": bool(cert.ok),
    }


def _loop(args, sc, modal):
    """(the `loop` record of modal.json, the `FrozenLoop`, its `Margins`)."""
    import numpy as np

    from .._frequency import frozen_loop
    from .._runs import run_case
    from ._common import with_horizon

    if args.nu is not None:
        nu, source = np.asarray(args.nu, dtype=float), "--nu"
    else:
        run = run_case(with_horizon(sc, args.T), warn=False)
        if not run.ok:
            raise ValueError(f"--loop: the run to take the gains from failed ({run.failure()}): give the gains with --nu")
        nu, source = np.asarray(run.solution.nu[-1]), f"the end of a run (T = {float(run.scenario.options.T):g} s)"
    fl = frozen_loop(modal, sc.controller, nu)
    m = fl.margins()
    rec = {"nu_hat": nu, "gains_from": source, "loop_gain_k": float(fl.gain), **_margin_fields(m),
           "amplifier_lag_s": float(fl.amp_tau), "measurement_delay_s": float(fl.delay),
           "included": list(fl.included), "left_out": list(fl.left_out),
           "caveat": "the adaptive loop is nonlinear and time-varying: these are the margins of the linear loop "
           "with the gains frozen, not a guarantee for the adaptive one"}
    if float(fl.delay) > 0:
        rec["without_delay"] = _margin_fields(fl.margins(delay=False))
    return rec, fl, m


def _margin_fields(m) -> dict:
    """The margins as modal.json writes them: an infinite margin (no crossover) is null, as is
    the crossover frequency it would sit at (README, Files and JSON)."""
    import numpy as np

    return {"gain_margin": m.gm, "gain_margin_db": 20 * np.log10(m.gm) if np.isfinite(m.gm) else m.gm,
            "phase_margin_deg": m.pm, "phase_crossover_rad_s": m.wcg, "gain_crossover_rad_s": m.wcp}


def _margin_text(lp: dict) -> str:
    gm = "inf (L never crosses the negative real axis)" if lp["gain_margin"] == float("inf") else \
        f"{lp['gain_margin']:.4g} ({lp['gain_margin_db']:.3g} dB) at {lp['phase_crossover_rad_s']:.5g} rad/s"
    pm = "inf (|L| never crosses 1)" if lp["phase_margin_deg"] == float("inf") else \
        f"{lp['phase_margin_deg']:.4g}° at {lp['gain_crossover_rad_s']:.5g} rad/s"
    return f"gain margin {gm}, phase margin {pm}"


def _write(args, out, sc, modal, cert, data, loop) -> list[str]:
    """The files of --bode/--shapes/--mat/--loop (`loop`: (FrozenLoop, Margins) or None);
    returns their names."""
    import sys

    import jax.numpy as jnp
    import numpy as np

    from .._frequency import (ensemble_response, frequency_grid, magnitude_phase, mode_shapes, plant_response,
                              write_state_space)
    from .._io import write_csv, write_json, write_npz
    from .._plot.frequency import plot_bode, plot_loop, plot_mode_shapes, plot_spr
    from .._distributions import parse_uncertain
    from .._io.scenario_file import read_toml

    written = []
    ss = sc.state_space()
    write_state_space(out / "state_space.npz", ss)
    written.append("state_space.npz")
    if args.mat:
        write_state_space(out / "state_space.mat", ss)
        written.append("state_space.mat")
    src = args.config or "paper case"
    if args.bode:
        ens = None
        if args.n_samples:
            data_toml = read_toml(args.config)
            if "uncertain" not in data_toml:
                raise ValueError(f"--n-samples: {args.config} has no [uncertain] table to draw the samples from "
                                 "(give a sweep file, or drop --n-samples)")
            spec = parse_uncertain(data_toml["uncertain"], sc, source=str(args.config))
            print(f"modal --bode: bands over the first {args.n_samples} samples of the [uncertain] table of "
                  f"{args.config} (seed {args.seed}, as `jaxfin sweep` draws them)", file=sys.stderr)
            nominal, ens = ensemble_response(sc, spec, n_samples=args.n_samples, seed=args.seed)
        else:
            nominal = plant_response(modal, jnp.asarray(cert.mu), frequency_grid(modal))
        w = np.asarray(nominal.w)
        mag_t, ph_t = magnitude_phase(nominal.theta_u)
        mag_y, ph_y = magnitude_phase(nominal.y_u)
        write_csv(out / "frequency_response.csv", {
            "omega_rad_s": w, "frequency_hz": w / (2 * np.pi), "abs_theta_u_rad_per_V": mag_t, "phase_theta_u_deg": ph_t,
            "abs_y_u": mag_y, "phase_y_u_deg": ph_y, "re_y_u": np.asarray(nominal.y_u).real,
            "spr_violated": np.asarray(nominal.spr_violated),
        })
        arrays = {"omega_rad_s": w, "theta_u": np.asarray(nominal.theta_u), "y_u": np.asarray(nominal.y_u)}
        if ens is not None:
            arrays |= {"samples_theta_u": np.asarray(ens.response.theta_u), "samples_y_u": np.asarray(ens.response.y_u),
                       "samples_index": ens.index, "samples_mu_star": np.asarray(ens.response.mu_star),
                       "samples_spr_ok": np.asarray(ens.response.spr_ok)}
            data["ensemble"] = {"n_drawn": ens.n_drawn, "n_left_out": ens.n_invalid, "seed": args.seed,
                                "n_spr_certificate_fails": int(np.sum(~np.asarray(ens.response.spr_ok))),
                                "n_re_y_nonpositive": int(np.sum(np.any(np.asarray(ens.response.spr_violated), axis=1)))}
        write_npz(out / "frequency_response.npz", arrays)
        kind = f"{np.asarray(ens.index).size} samples of {src}" if ens is not None else src
        plot_bode(out / "bode.png", nominal, ens, title=f"jaxfin modal --bode: {kind}")
        plot_spr(out / "spr.png", nominal, ens, title=f"jaxfin modal --bode: {kind}")
        written += ["bode.png", "spr.png", "frequency_response.csv", "frequency_response.npz"]
    if args.shapes:
        shapes = mode_shapes(sc.beam.assemble(), modal)
        write_npz(out / "mode_shapes.npz", {k: np.asarray(getattr(shapes, k)) for k in
                                           ("x", "w", "tip_rotation", "fin_angle", "frequency_hz")})
        plot_mode_shapes(out / "mode_shapes.png", shapes, title=f"jaxfin modal --shapes: {src}")
        written += ["mode_shapes.png", "mode_shapes.npz"]
    if loop is not None:
        fl, m = loop
        w = frequency_grid(modal)
        write_state_space(out / "loop_state_space.npz", fl.loop)
        plot_loop(out / "loop.png", w, fl.response(w), m, title=f"jaxfin modal --loop: {src}",
                  delay=float(fl.delay) > 0, lag=float(fl.amp_tau) > 0)
        written += ["loop.png", "loop_state_space.npz"]
    write_json(out / "modal.json", data)
    return ["modal.json", *written]


def run(args) -> int:
    import json
    from pathlib import Path

    from .._io import prepare_out_dir, to_jsonable
    from .._modal import warn_if_unsafe

    if args.n_samples and not (args.bode and args.config):
        raise ValueError("--n-samples needs --bode and a sweep file (--config with an [uncertain] table)")
    if args.nu is not None and not args.loop:
        raise ValueError("--nu is the gains of --loop: add --loop")
    if args.T is not None and (not args.loop or args.nu is not None):
        raise ValueError(f"--T {args.T:g} is the horizon of --loop's run (the gains at its end): "
                         "add --loop, or drop --T (--nu gives the gains without a run)")
    # Any file kind: its scenario part; --n-samples reads the [uncertain] table itself (and says so).
    sc = read_scenario_part(args.config, uses=("uncertain",) if args.n_samples else ())
    modal = sc.modal()
    cert = sc.spr()
    warn_if_unsafe(cert)  # legal but dangerous: a warning with numbers, then the table
    data = _modal_data(sc, modal, cert)
    loop = None
    if args.loop:
        data["loop"], *loop = _loop(args, sc, modal)
    written = []
    if args.bode or args.shapes or args.mat or args.out:  # with --loop: loop.png too
        out = prepare_out_dir(Path(args.out or DEFAULT_OUT), command="modal", config=args.config, force=args.force)
        written = _write(args, out, sc, modal, cert, data, loop)
    if args.json:
        print(json.dumps(to_jsonable(data), indent=2))
        return 0
    print(f"EI = {data['EI_Nm2']:.6g} N·m², ρA = {data['rhoA_kg_per_m']:.6g} kg/m, c = {data['c_Nm_per_V']:.6g} N·m/V")
    rows = [
        [str(i + 1), f"{w:.6g}", f"{f:.5g}", f"{z:.4g}", f"{d:.4g}", f"{cb:.4g}", f"{tm:+.4g}", f"{sc_:.3g}"]
        for i, (w, f, z, d, cb, tm, sc_) in enumerate(zip(
            data["omega_rad_s"], data["frequency_hz"], data["zeta"], data["damping_2zeta_omega"], data["c0b1"],
            data["spr_term_margin"], data["spr_contribution"]))
    ]
    print_table(rows, ["mode", "ω [rad/s]", "f [Hz]", "ζ", "2ζω [1/s]", "c0·b1", "2ζω − μ [1/s]", "c0·b1·(2ζω − μ)"])
    verdict = "SPR holds" if data["spr_ok"] else "SPR VIOLATED"
    print(f"μ = {data['mu']:.4g}, μ* = {data['mu_star']:.6g}, margin μ* − μ = {data['spr_margin']:+.4g} 1/s: {verdict}")
    if args.loop:
        lp = data["loop"]
        print(f"frozen loop (ν̂ = {', '.join(f'{x:.5g}' for x in lp['nu_hat'])} from {lp['gains_from']}): "
              f"k = {lp['loop_gain_k']:.5g} V·s/rad, {_margin_text(lp)}")
        print(f"the loop includes: {'; '.join(lp['included']) or 'no amplifier lag and no measurement delay (none modelled)'}"
              f"; left out: {', '.join(lp['left_out'])}")
        if "without_delay" in lp:
            print(f"without the measurement delay: {_margin_text(lp['without_delay'])}")
        print(f"note: {lp['caveat']}")
    if written:
        print(f"wrote {', '.join(written)} in {out}")
    return 0
