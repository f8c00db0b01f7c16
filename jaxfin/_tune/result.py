"""What `run_tuning` returns: `TuningRun` (the contents of `tune.json`, typed) with its
`TuneTiming` and the nominal `TuneTrajectories` drawn in `tuning.png`."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np


@dataclass(frozen=True)
class TuneTiming:
    """Wall-clock cost of a tuning run.

    **Fields:**
    - `forward_ensemble_s` [s]: one forward evaluation of the training batch, measured as the
      step time is: after compilation, on the last step's batch at the last step's gains (the
      ODE's cost depends on the gains), median of 2 runs after a first that may compile.
    - `step_s` [s]: median step time over steps 2..K (NaN with one step: step 1 compiles).
    - `first_step_incl_compile_s` [s]: step 1, compilation included.
    - `gradient_forward_ratio`: `step_s / forward_ensemble_s` (NaN if the forward time is 0).
    - `n_samples`: training samples per step; `step_traces`: how often the step was traced.
    """

    forward_ensemble_s: float
    step_s: float
    first_step_incl_compile_s: float
    gradient_forward_ratio: float
    n_samples: int
    step_traces: int

    def to_dict(self) -> dict:
        """The `timing` table of `tune.json`."""
        return {
            "forward_ensemble_s": self.forward_ensemble_s,
            "step_s": self.step_s,
            "first_step_incl_compile_s": self.first_step_incl_compile_s,
            "gradient_forward_ratio": self.gradient_forward_ratio,
            "n_samples": self.n_samples,
            "step_traces": self.step_traces,
        }


@dataclass(frozen=True)
class TuneTrajectories:
    """The nominal scenario (no sampled parameter) at the initial and at the tuned gains, on
    the tuning save grid (`n_save` points, read from the dense output by the online observer):
    panels (b) and (c) of `tuning.png`. Not written to `tune.json`.

    **Fields:** `t` (n_save,) [s]; `theta_before`, `theta_after` (n_save,) [rad];
    `u_before`, `u_after` (n_save,) [V]; `theta_cmd` [rad] (the command).
    """

    t: np.ndarray
    theta_before: np.ndarray
    u_before: np.ndarray
    theta_after: np.ndarray
    u_after: np.ndarray
    theta_cmd: float


@dataclass(frozen=True)
class TuningRun:
    """The result of `run_tuning`. `to_dict()` is exactly what `jaxfin tune` writes to
    `tune.json` (read back by `jaxfin.load` as `TuneOutput`).

    **Fields:**
    - `config`: the `[tune]` settings used (every `TuneConfig` field).
    - `objective` (`"command"` or `"reference"`), `reference` (the controller's reading),
      `ensemble` (where the `[uncertain]` table came from), `uncertain` (its description).
    - `mu_max` [1/s]: the cap of the μ map, min μ*·(1 − margin) over the training and
      calibration samples and over the `[uncertain]` box (`spr_box`, the
      smallest μ* found there, `jaxfin._study.spr_box`: ζ at its lowest value, the other parameters
      by a search; `spr_over`: over what the cap makes SPR hold). `normalizers`: `E0` [rad²·s] and `U0` ([V²·s] or [V]).
    - `scenario_gains`, `initial`, `tuned`: gains in user units (`gains_to_user`: `mu`
      [1/s], `Gamma_diag`, `Gamma`, `nu0`, `Gamma_p_diag`) of the scenario, at the start and
      after tuning (the best iterate seen on a fixed training ensemble).
    - `loss_per_step`, `penalty_per_step` (the unweighted SPR penalty), `failed_per_step`
      (samples dropped by the mask), `gains_per_step`: one entry per step, at the parameters
      before that step's update. `final_train_loss`: the loss at `tuned` (NaN with `resample`).
    - `validation`: summaries of the held-out ensemble at `scenario_gains`, `before`,
      `after` (these two with `loss`) and `spr_relaxed_probe` (tuned Γ, μ = 2·μ_max; None
      when μ is not tuned): statistics of the loss terms and metrics, and SPR margins [1/s].
    - `timing`: `TuneTiming`. `trajectories`: `TuneTrajectories` (for the figure only).
    """

    config: dict[str, Any]
    objective: str
    reference: str
    ensemble: str
    uncertain: dict[str, Any]
    mu_max: float
    spr_box: dict[str, Any]
    spr_over: str
    normalizers: dict[str, float]
    scenario_gains: dict[str, Any]
    initial: dict[str, Any]
    tuned: dict[str, Any]
    loss_per_step: list[float]
    penalty_per_step: list[float]
    failed_per_step: list[int]
    gains_per_step: list[dict[str, Any]]
    final_train_loss: float
    validation: dict[str, dict[str, Any] | None]
    timing: TuneTiming
    trajectories: TuneTrajectories

    def to_dict(self) -> dict:
        """The contents of `tune.json`, keys in the file's order (no trajectories)."""
        return {
            "config": self.config,
            "objective": self.objective,
            "reference": self.reference,
            "ensemble": self.ensemble,
            "uncertain": self.uncertain,
            "mu_max": self.mu_max,
            "spr_box": self.spr_box,
            "spr_over": self.spr_over,
            "normalizers": self.normalizers,
            "scenario_gains": self.scenario_gains,
            "initial": self.initial,
            "tuned": self.tuned,
            "loss_per_step": self.loss_per_step,
            "penalty_per_step": self.penalty_per_step,
            "failed_per_step": self.failed_per_step,
            "gains_per_step": self.gains_per_step,
            "final_train_loss": self.final_train_loss,
            "validation": self.validation,
            "timing": self.timing.to_dict(),
        }
