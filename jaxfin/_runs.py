"""Single runs and their files: what `jaxfin simulate`, `reproduce` and `compare` compute and
write (the CLI only parses, calls these and prints).

A `CaseRun` is one scenario solved on its save grid with its metrics and SPR certificate;
the writers lay the runs out as the commands' files (every file through `jaxfin._io`, every
figure from `jaxfin._plot`).
"""

from __future__ import annotations

import dataclasses
import math
import time
from pathlib import Path
from typing import Any

import numpy as np

from ._closed_loop import THETA_DIVERGED, U_DIVERGED, Solution
from ._io import check_keys, check_type, scenario_to_dict, write_csv, write_json, write_npz, write_scenario_toml
from ._metrics import metrics_to_dict
from ._modal import SPRCertificate, warn_if_unsafe
from ._online import no_derivatives, simulate_with_metrics
from ._plot.case import plot_case
from ._plot.compare import plot_compare
from ._progress import compile_notice
from ._scenario import Scenario
from ._solver.base import outcome_word
from ._solver.loop import H_FLOOR

TRAJECTORY_KEYS = ("t", "theta", "theta_dot", "u", "nu", "eta", "eta_dot", "x_m", "y_m", "y_tilde", "theta_ref")


@dataclasses.dataclass(frozen=True)
class CaseRun:
    """One scenario, solved.

    **Fields:** `scenario`; `solution` (a `jaxfin.Solution` on the save grid); `metrics`
    (`metrics_to_dict` of the online metrics, from the continuous solution: plain floats, NaN
    for a time never reached, θ(6 s) when T < 6 s included); `cert` (the SPR
    certificate of the scenario's plant and μ); `wall_s` [s] the solve's wall time; `peak_nu`
    (3,) max |ν̂ᵢ| over the continuous solution (the dense output, not the save grid).
    """

    scenario: Scenario
    solution: Solution
    metrics: dict
    cert: SPRCertificate
    wall_s: float
    peak_nu: np.ndarray  # (3,) max |ν̂ᵢ| of the continuous solution (NaN-free only when ok)

    @property
    def ok(self) -> bool:
        return bool(self.solution.ok)

    @property
    def diverged(self) -> bool:
        return bool(self.solution.diverged)

    def failure(self) -> str:
        """Why the run did not reach T, in words (`outcome_message`)."""
        return outcome_message(self.solution, self.scenario)


def divergence_record(sol, sc: Scenario) -> dict | None:
    """Where a diverged run crossed the bound (`ClosedLoop.diverged`): `t` [s], `theta` [rad]
    and `u_cmd` [V] of the first state beyond it, and `signal`, the one that crossed ("u_cmd"
    or "theta"); None for a run that did not diverge. `sol`: a `Solution` or `OnlineResult`."""
    if outcome_word(sol.result) != "diverged" or sol.y_stop is None:
        return None
    cl = sc.closed_loop()
    theta = float(cl.measure(sol.y_stop)[0])
    u_cmd = float(cl.signals(sol.t_stop, sol.y_stop).u_cmd)
    return {"t": float(sol.t_stop), "theta": theta, "u_cmd": u_cmd,
            "signal": "u_cmd" if abs(theta) <= THETA_DIVERGED else "theta",
            "bound": {"theta": THETA_DIVERGED, "u_cmd": U_DIVERGED}}


def outcome_message(sol, sc: Scenario) -> str:
    """One run's outcome in words: where it stopped, why, and what to do; every message counts
    the accepted and the rejected steps, and only a used-up budget advises raising max_steps.

    `sol`: a `Solution`, `OnlineResult` or `RawSolution` of `sc`."""
    word, T = outcome_word(sol.result), float(sc.options.T)
    n_acc, n_rej = int(sol.num_steps), int(sol.num_rejected)
    steps = f"{n_acc} accepted and {n_rej} rejected steps"
    t = math.nan if sol.t_stop is None else float(sol.t_stop)
    if word == "ok":
        return f"reached T = {T:g} s after {steps}"
    if word == "diverged":
        d = divergence_record(sol, sc)
        if d["signal"] == "theta":
            signal = f"|θ| = {abs(d['theta']):.3g} rad > {THETA_DIVERGED:g} rad"
        else:
            signal = f"|u_cmd| = {abs(d['u_cmd']):.3g} V > {U_DIVERGED:g} V"
        return (f"the closed loop diverged at t = {t:.6g} s of T = {T:g} s: {signal} (the divergence bound), after "
                f"{steps}. The loop is unstable; this is not a solver failure")
    if word == "step_size_collapsed":
        return (f"the step size collapsed at t = {t:.6g} s of T = {T:g} s after {steps}: no step above "
                f"{H_FLOOR * T:.2g} s met the tolerances, so a larger max_steps would not help; look for a "
                f"discontinuity or a very fast mode there, or cross-check with solver = \"kvaerno5\"")
    if word == "max_steps_reached":
        budget = int(sc.options.max_steps)
        advice = ("raise [simulation] max_steps" if n_rej <= n_acc else
                  "most attempts were rejected, so a larger max_steps is unlikely to help; look for a discontinuity "
                  "or a very fast mode there")
        return f"the step budget max_steps = {budget} was used up at t = {t:.6g} s of T = {T:g} s ({steps}); {advice}"
    return f"the solver failed ({word}: {sol.result}) at t = {t:.6g} s of T = {T:g} s after {steps}"


def run_case(sc: Scenario, *, warn: bool = True) -> CaseRun:
    """Solve `sc` without derivatives (the plain forward loop): the trajectory on the save grid
    and, from the same steps, the metrics of the continuous solution (`simulate_with_metrics`:
    a peak between two saved instants is not missed). Warn (once) when the SPR certificate
    fails or the plant is unstable."""
    cert = sc.spr()
    if warn:
        warn_if_unsafe(cert)
    t0 = time.perf_counter()
    with compile_notice("the closed loop"):  # the first run of a structure compiles (seconds to a minute)
        sol, online = simulate_with_metrics(no_derivatives(sc))
        sol.theta.block_until_ready()
    wall = time.perf_counter() - t0
    return CaseRun(scenario=sc, solution=sol, metrics=metrics_to_dict(online.metrics), cert=cert, wall_s=wall,
                   peak_nu=np.asarray(online.peak_nu))


def _certificate(cert: SPRCertificate) -> dict:
    return {"mu_star": float(cert.mu_star), "spr_margin": float(cert.margin), "spr_ok": bool(cert.ok)}


# ------------------------------------------------------------------ simulate


def trajectory_columns(sol: Solution) -> dict[str, np.ndarray]:
    """The arrays of trajectory.npz as one column each (`nu` → nu1..nu3, `eta` → eta1..eta2n,
    `eta_dot` → eta_dot1..), for trajectory.csv."""
    cols = {}
    for k in TRAJECTORY_KEYS:
        a = np.asarray(getattr(sol, k))
        if a.ndim == 1:
            cols[k] = a
        else:
            cols |= {f"{k}{i + 1}": a[:, i] for i in range(a.shape[1])}
    return cols


def write_simulate(out: Path, run: CaseRun, *, source: str | None, csv: bool = False) -> None:
    """`jaxfin simulate`'s files: trajectory.npz, metrics.json, scenario.toml, trajectory.png,
    and with `csv` trajectory.csv (the same arrays, one column each) (`source`: the config it
    came from, None for the paper defaults)."""
    sol, sc = run.solution, run.scenario
    write_npz(out / "trajectory.npz", {k: np.asarray(getattr(sol, k)) for k in TRAJECTORY_KEYS})
    if csv:
        write_csv(out / "trajectory.csv", trajectory_columns(sol))
    write_json(out / "metrics.json", {
        "metrics": run.metrics, "solver_ok": run.ok, "solver_result": sol.outcome, "num_steps": int(sol.num_steps),
        "num_rejected": int(sol.num_rejected), "t_stop": None if sol.t_stop is None else float(sol.t_stop), "divergence": divergence_record(sol, sc),
        **_certificate(run.cert), "scenario": scenario_to_dict(sc),
    })
    write_scenario_toml(out / "scenario.toml", sc, header=f"jaxfin simulate --config {out / 'scenario.toml'}\n"
                        f"The scenario simulated by `jaxfin simulate` from {source or 'the paper defaults'}.")
    status = "" if run.ok else (" (DIVERGED)" if run.diverged else " (SOLVER FAILED)")
    plot_case(sol, out / "trajectory.png", title=f"jaxfin simulate: {source or 'paper case'}{status}",
              reference=sc.controller.reference, mu=float(sc.controller.mu),
              modal=sc.modal())


# ------------------------------------------------------------------ reproduce

# What the paper reports (Section IV-A); docs/model.md §7 says what this model gives instead.
PAPER_REPORTED = {
    "convergence": "fin angle converges in less than 6 s",
    "voltage": {"-10": "around 1800 V", "+10": "just above 2000 V"},
    "modal_overshoot": "none",
}


def reproduce_case(out: Path, alpha_deg: float, *, T: float | None = None) -> tuple[CaseRun, dict]:
    """The paper's case at one angle of attack: solve it, draw `fig_alpha_<α>.png` in `out`,
    and return the run with its `summary.json` record."""
    sc = Scenario.paper(alpha_deg=alpha_deg, **({} if T is None else {"T": float(T)}))
    run = run_case(sc)
    fig = out / f"fig_alpha_{alpha_deg:+g}.png"
    cmd_deg = math.degrees(float(sc.controller.theta_cmd))
    plot_case(run.solution, fig, title=f"Adaptive control: fin angle command {cmd_deg:g}°, angle of attack {alpha_deg:+g}°",
              reference=sc.controller.reference, mu=float(sc.controller.mu), modal=sc.modal())
    m = run.metrics
    record = {
        "alpha_deg": alpha_deg,
        "theta_cmd_deg": cmd_deg,
        "theta_at_6s_deg": m["theta_6s_deg"],
        "theta_final_deg": m["theta_final_deg"],
        "settling_time_s": m["settling_time"],  # null: never within the 2 % band at T
        "settled": m["settled"],
        "peak_voltage_V": m["peak_voltage"],
        "final_voltage_V": m["final_voltage"],
        **_certificate(run.cert),
        "omega_rad_s": np.asarray(sc.modal().omega).tolist(),
        "solver_ok": run.ok,
        "num_steps": int(run.solution.num_steps),
        "wall_time_s": run.wall_s,
        "figure": fig.name,
        "metrics": m,
        "scenario": scenario_to_dict(sc),
    }
    return run, record


def write_reproduce(out: Path, records: list[dict]) -> None:
    """`jaxfin reproduce`'s summary.json: the cases and what the paper reports."""
    write_json(out / "summary.json", {"paper_reported": PAPER_REPORTED, "cases": records})


# ------------------------------------------------------------------ compare

# The [compare] table: key -> (type, default, help). Values for the modified laws' parameters.
COMPARE_KEYS = {
    "sigma": (float, 3e-8, "σ of the σ-modification"),
    "e_sigma": (float, 1e-5, "σ of the e-modification"),
    "proj_radius": (list, [500.0, 2.0e4, 2.0e4], "semi-axes of the projection ellipsoid (centre 0)"),
    "aw_gain": (float, 4.4e-4, "k_Δ of the augmented-error anti-windup"),
}


def compare_table(extra: dict) -> dict:
    """The validated `[compare]` table of a comparison file, defaults filled in."""
    t = dict(extra.get("compare", {}))
    check_keys("[compare]", t, COMPARE_KEYS)
    out = {}
    for k, (typ, default, _) in COMPARE_KEYS.items():
        v = t.get(k, default)
        check_type(f"compare.{k}", v, (int, float) if typ is float else typ)
        out[k] = v
    return out


def variants(sc: Scenario, params: dict) -> dict[str, Scenario]:
    """name -> scenario. The paper's law keeps the scenario's limits, lag, schedules, noise."""
    c0 = dataclasses.replace(sc.controller, modification="none", projection="none", anti_windup="none")
    laws = {
        "paper law (eq 38)": c0,
        f"σ-mod (σ={params['sigma']:g})": dataclasses.replace(c0, modification="sigma", sigma=params["sigma"]),
        f"e-mod (σ={params['e_sigma']:g})": dataclasses.replace(c0, modification="e", sigma=params["e_sigma"]),
        "projection (ellipsoid)": dataclasses.replace(c0, projection="ellipsoid", proj_radius=params["proj_radius"]),
        "σ-mod + anti-windup": dataclasses.replace(
            c0, modification="sigma", sigma=params["sigma"], anti_windup="augmented", aw_gain=params["aw_gain"]
        ),
    }
    return {name: dataclasses.replace(sc, controller=c) for name, c in laws.items()}


def law_record(run: CaseRun) -> dict[str, Any]:
    """One law's entry of compare.json."""
    nu = np.asarray(run.solution.nu)
    return {
        "metrics": run.metrics,
        "solver_ok": run.ok,
        "num_steps": int(run.solution.num_steps),
        "max_abs_nu": run.peak_nu.tolist(),  # of the continuous solution
        "nu_final": nu[-1].tolist(),
        "controller": scenario_to_dict(run.scenario)["controller"],
    }


def write_compare(out: Path, runs: dict[str, CaseRun], sc: Scenario, params: dict, *, title: str) -> None:
    """`jaxfin compare`'s files: compare.png (θ, u, ν̂ of every law) and compare.json."""
    plot_compare({name: r.solution for name, r in runs.items()}, out / "compare.png", title=title)
    write_json(out / "compare.json", {
        "laws": {name: law_record(r) for name, r in runs.items()}, "compare": params, "scenario": scenario_to_dict(sc),
    })
