"""`jaxfin modal`: section properties, modal frequencies and the SPR certificate."""

from __future__ import annotations

from ._common import add_config, print_table, read_scenario_part


def add_parser(sub):
    p = sub.add_parser(
        "modal",
        help="modal frequencies, c0*b1 and the SPR certificate of a scenario",
        description="Print EI, rhoA, c, the modal frequencies ω_i, c0_i*b1_i, μ* = min 2ζ_iω_i and the SPR verdict "
        "(docs/model.md §4-5). Without --config, the paper's case at α = −10°.",
    )
    add_config(p, required=False)
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    return p


def run(args) -> int:
    import json

    import numpy as np

    from .._modal import warn_if_unsafe

    sc = read_scenario_part(args.config)  # any file kind: its scenario part
    sec = sc.beam.section()
    modal = sc.modal()
    cert = sc.spr()
    warn_if_unsafe(cert)  # legal but dangerous: a warning with numbers, then the table
    data = {
        "EI_Nm2": float(sec.EI),
        "rhoA_kg_per_m": float(sec.rhoA),
        "c_Nm_per_V": float(sec.c),
        "omega_rad_s": np.asarray(modal.omega_sq).clip(0) ** 0.5,
        "omega_sq": np.asarray(modal.omega_sq),
        "zeta": np.asarray(modal.zeta),
        "c0b1": np.asarray(cert.c0b1),
        "mu": float(cert.mu),
        "mu_star": float(cert.mu_star),
        "spr_margin": float(cert.margin),
        "stable": bool(cert.stable),
        "spr_ok": bool(cert.ok),
    }
    if args.json:
        print(json.dumps({k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in data.items()}, indent=2))
        return 0
    print(f"EI = {data['EI_Nm2']:.6g} N·m², ρA = {data['rhoA_kg_per_m']:.6g} kg/m, c = {data['c_Nm_per_V']:.6g} N·m/V")
    rows = [
        [str(i + 1), f"{w:.6g}", f"{2 * z * w:.4g}", f"{cb:.4g}", "yes" if cb > 0 else "NO"]
        for i, (w, z, cb) in enumerate(zip(data["omega_rad_s"], data["zeta"], data["c0b1"]))
    ]
    print_table(rows, ["mode", "ω [rad/s]", "2ζω [1/s]", "c0·b1", "c0·b1 > 0"])
    verdict = "SPR holds" if data["spr_ok"] else "SPR VIOLATED"
    print(f"μ = {data['mu']:.4g}, μ* = {data['mu_star']:.6g}, margin μ* − μ = {data['spr_margin']:+.4g} 1/s: {verdict}")
    return 0
