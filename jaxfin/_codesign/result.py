"""What `run_codesign` returns: `CodesignRun` (the contents of `codesign.json`, typed) and
the nominal `CodesignTrajectories` drawn in `codesign.png`."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np


@dataclass(frozen=True)
class CodesignTrajectories:
    """The nominal scenario (no sampled parameter) at the initial and the optimized design,
    on the coarse grid of the online solve (θ from the dense output, u interpolated through
    each step's Lobatto nodes): panels (d)-(f) of `codesign.png`. Not written to JSON.

    **Fields:** `t` (n_traj,) [s]; `theta_initial`, `theta_final` [rad]; `u_initial`,
    `u_final` [V]; `h_p_initial`, `h_p_final` [m]; `u_static_initial`, `u_static_final` [V]
    (the static voltage that holds the command); `theta_cmd` [rad]; `field_max` [V/m] (inf: none).
    """

    t: np.ndarray
    theta_initial: np.ndarray
    theta_final: np.ndarray
    u_initial: np.ndarray
    u_final: np.ndarray
    h_p_initial: float
    h_p_final: float
    u_static_initial: float
    u_static_final: float
    theta_cmd: float
    field_max: float


@dataclass(frozen=True)
class CodesignRun:
    """The result of `run_codesign`; `to_dict()` is exactly `codesign.json`.

    **Fields:**
    - `config` (every `CodesignConfig` field), `design_vars` ({key: {low, high, scale, unit}}),
      `ensemble` (where `[uncertain]` came from), `uncertain` (its description).
    - `initial`, `design`: {key: value} at the start and the returned design: the best
      iterate on the training set that holds on the validation set, the initial design
      included (`selection.select`); `selection` {step, what, why}: which one and why.
    - `objective`: {name, statistic, direction, initial, final} on the training set, with
      `initial_val`, `final_val` on the validation set.
    - `constraints`: {name: {value, limit, unit, sense, satisfied}} of the returned design on
      the validation set (the certificate); `constraints_train`, `constraints_initial`
      (validation, at the start) alike.
    - `feasible`: every constraint holds on every validation sample, every sample solved and
      is SPR-certifiable, and (unless `certify = false`) the same under the certificate's tight
      Kvaerno5 re-simulation; `feasible_train` the same on the training set; `limiting`: the
      constraints active on the training set (within 2 % of the back-off boundary) or
      violated on the validation set (by either solver); `limiting_reasons` {name: why}
      (the training back-off binding, or a violation).
    - `holds_over` {constraint: over what its verdict holds}: SPR over the `[uncertain]` box
      (ζ at its lowest value, exactly; the other parameters by a search, `jaxfin._study.spr_box`) and
      the validation samples; the closed-loop constraints (field, peak voltage) over the
      validation samples only. `spr_box`: {design, initial}: the smallest μ* found over the
      box [1/s], where, `exact`, μ [1/s] and the margin μ* − μ [1/s].
    - `stop_reason` (why the optimizer stopped: converged, or the step cap) and `n_steps`.
    - `nominal` {initial, design}: the nominal scenario's (no sampled parameter) objective
      and quantities (peak_voltage [V], mu_star [1/s], mu [1/s], omega1 [rad/s], mass [kg],
      h_p [m], u_static [V]) by the optimizer's solver: what `jaxfin simulate --config
      DIR/design.toml` reproduces.
    - `failures`: per-set counts (and indices) of failed and uncertifiable samples.
    - `history`: one entry per step, at the design before that step's update: `design`,
      `objective`, `constraints` {name: value}, `max_violation` (normalized, back-off
      included: > 0 means the training set does not keep the slack), `moved` and `improved`
      (the stopping rule's measures over the last `patience` steps, `run.stationarity`), `lagrangian`,
      `multipliers`, `rho`, `learning_rate`, `n_failed`. `timing`: {step_s, first_step_incl_compile_s,
      total_s, step_traces}. `trajectories`: for the figure only; `scenario`: the base
      scenario at the returned design, its horizon the co-design's (`design.toml`; not in JSON).
    - `certificate` (`certificate.certify`; None with `certify = false`): solver, rtol, atol,
      `certified`, `beats_initial`, and for `design` and `initial` the tight run's objective
      and constraints {value, limit, unit, sense, satisfied, value_optimizer,
      relative_difference}, `feasible`, `failures`. `baseline` (`baseline.random_search`; None
      with `baseline = false`): budget, design, its training and validation objective,
      constraints, `feasible`, and the `comparison` with the optimizer's design.
    """

    config: dict[str, Any]
    design_vars: dict[str, dict]
    ensemble: str
    uncertain: dict[str, Any]
    initial: dict[str, float]
    design: dict[str, float]
    objective: dict[str, Any]
    constraints: dict[str, dict]
    constraints_train: dict[str, dict]
    constraints_initial: dict[str, dict]
    feasible: bool
    feasible_train: bool
    limiting: list[str]
    limiting_reasons: dict[str, str]
    holds_over: dict[str, str]
    spr_box: dict[str, dict]
    stop_reason: str
    n_steps: int
    nominal: dict[str, dict]
    failures: dict[str, Any]
    history: list[dict]
    timing: dict[str, float]
    trajectories: CodesignTrajectories
    scenario: Any = None
    certificate: dict | None = None
    baseline: dict | None = None
    selection: dict | None = None

    def to_dict(self) -> dict:
        """The contents of `codesign.json` (no trajectories)."""
        return {
            "config": self.config,
            "design_vars": self.design_vars,
            "ensemble": self.ensemble,
            "uncertain": self.uncertain,
            "initial": self.initial,
            "design": self.design,
            "objective": self.objective,
            "constraints": self.constraints,
            "constraints_train": self.constraints_train,
            "constraints_initial": self.constraints_initial,
            "feasible": self.feasible,
            "feasible_train": self.feasible_train,
            "limiting": self.limiting,
            "limiting_reasons": self.limiting_reasons,
            "holds_over": self.holds_over,
            "spr_box": self.spr_box,
            "stop_reason": self.stop_reason,
            "n_steps": self.n_steps,
            "nominal": self.nominal,
            "failures": self.failures,
            "history": self.history,
            "timing": self.timing,
            "certificate": self.certificate,
            "baseline": self.baseline,
            "selection": self.selection,
        }
