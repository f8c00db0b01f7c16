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
    - `initial`, `design`: {key: value} at the start and the returned design (the best
      training-feasible iterate, else the least violating one).
    - `objective`: {name, statistic, direction, initial, final} on the training set, with
      `initial_val`, `final_val` on the validation set.
    - `constraints`: {name: {value, limit, unit, sense, satisfied}} of the returned design on
      the validation set (the certificate); `constraints_train`, `constraints_initial`
      (validation, at the start) alike.
    - `feasible`: every constraint holds on every validation sample, every sample solved and
      is SPR-certifiable, and (unless `certify = false`) the same under the certificate's tight
      Kvaerno5 re-simulation; `feasible_train` the same on the training set; `limiting`: the
      constraints active on the training set (within 2 % of the back-off boundary) or
      violated on the validation set (by either solver).
    - `failures`: per-set counts (and indices) of failed and uncertifiable samples.
    - `history`: one entry per step, at the design before that step's update: `design`,
      `objective`, `constraints` {name: value}, `max_violation` (normalized, back-off
      included: > 0 means the training set does not keep the slack), `lagrangian`,
      `multipliers`, `rho`, `learning_rate`, `n_failed`. `timing`: {step_s, first_step_incl_compile_s,
      total_s, step_traces}. `trajectories`: for the figure only.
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
    failures: dict[str, Any]
    history: list[dict]
    timing: dict[str, float]
    trajectories: CodesignTrajectories
    certificate: dict | None = None
    baseline: dict | None = None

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
            "failures": self.failures,
            "history": self.history,
            "timing": self.timing,
            "certificate": self.certificate,
            "baseline": self.baseline,
        }
