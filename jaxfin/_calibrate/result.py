"""What `run_calibration` returns: `CalibrationRun`, whose `to_dict()` is `calibrate.json`."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class CalibrationRun:
    """The result of a calibration (docs/calibration.md).

    **Fields** (those of `calibrate.json`, units: each parameter's, `units`):
    - `parameters` {name: key, unit, low, high, scale, init, prior}; `estimate` {name: x̂};
      `std_error` {name: σ̂ or None}; `ci95` {name: [low, high] or None}: x̂ ± 1.96 σ̂ from
      the Gauss–Newton covariance; None where the parameter takes part in a combination that
      is not identifiable, or sits on its bound (then the quadratic interval means nothing).
    - `correlation` {name: {name: r or None}}, `covariance` (p × p, over the identifiable
      directions: the pseudo-inverse), `singular_values` of the weighted Jacobian scaled by
      |x̂| (largest first), `singular_vectors` (one unit vector per singular value, over the
      parameters in order), `identifiability_threshold`, `not_identifiable` (a list of
      {parameters, direction, singular_value, std_log, text}), `at_bound` (names).
    - `cost` {initial (at the initial values), final} = ½‖r‖² of the weighted residuals;
      `n_residuals`; `residual_rms` {signal: RMS of model − data in the signal's unit};
      `noise` {mode ("given"/"estimate"), sigma {signal: σ}, rounds}; `targets`
      {experiment: {metric: value, std, model, residual}}.
    - `converged`: no solve failed, and the best start's LM met its tolerances
      (`lm_converged`) or the fit is stationary along the identifiable directions: the
      Gauss–Newton step left along each is at most `gn_step` ≤ 0.01 of its standard error
      (along a non-identifiable direction the optimizer may wander without changing the fit).
      `failed_solve`, `n_starts`, `best_start`, `starts` (per start: start, estimate, cost,
      steps, converged), `experiments`, `timing`, `source`, `config`, `profile` (None
      unless asked for: {parameter: values, se_units, deviance, ci95, quadratic_ci95, agrees,
      lower_cost}, `run.profile_likelihood`).
    - `goodness_of_fit` (None where a solve failed): {channels [{name (a signal, "targets",
      "priors"), chi2, n, dof, rms_sigma, p_value, quantile, tested, passed}], overall,
      passed, noise_estimated, alpha, note} (`gof.goodness_of_fit`); `misfit`: the test
      failed. `unit_hints`: the signals whose data are far from the model's magnitude at the
      start (a unit mistake?). `mesh_check` (None: off, or not run after a misfit):
      {n_elements, from_n, estimate, shift_se {name: shift in standard errors}, max_shift_se,
      cost, steps, passed, failed_solve} (`run.mesh_check`). `notes`: the data reader's.
    - Not in JSON: `trajectories` (the model at the measurement times), `data`, `calibration`.
    """

    parameters: dict
    estimate: dict
    std_error: dict
    ci95: dict
    correlation: dict
    covariance: list
    singular_values: list
    singular_vectors: list
    identifiability_threshold: float
    not_identifiable: list
    at_bound: list
    cost: dict
    n_residuals: int
    residual_rms: dict
    noise: dict
    targets: dict
    converged: bool
    gn_step: float
    lm_converged: bool
    failed_solve: bool
    n_starts: int
    best_start: int
    starts: list
    units: dict
    experiments: list
    timing: dict
    source: str
    config: dict
    trajectories: Any = None
    data: Any = None
    calibration: Any = None
    profile: Any = None
    goodness_of_fit: Any = None
    unit_hints: Any = None
    mesh_check: Any = None
    notes: Any = None

    @property
    def misfit(self) -> bool:
        """The fit fails its goodness-of-fit test (`goodness_of_fit.passed` false)."""
        return self.goodness_of_fit is not None and not self.goodness_of_fit["passed"]

    def to_dict(self) -> dict:
        """The contents of `calibrate.json`."""
        keys = ("parameters", "estimate", "std_error", "ci95", "correlation", "covariance", "singular_values",
                "singular_vectors", "identifiability_threshold", "not_identifiable", "at_bound", "cost", "n_residuals",
                "residual_rms", "noise", "targets", "converged", "lm_converged", "gn_step", "failed_solve", "n_starts", "best_start", "starts",
                "units", "experiments", "timing", "source", "config", "profile", "goodness_of_fit", "misfit",
                "unit_hints", "mesh_check", "notes")
        return {k: getattr(self, k) for k in keys}
