"""Calibration: estimate physical parameters of the model from measured responses of a bench
fin, with their uncertainty and identifiability, and hand the fitted distribution to the
sweep. docs/calibration.md has the full description.

**Problem.** Parameters x (a `[calibrate.parameters]` table of registry keys with the
`calibratable` role, `jaxfin._params.CALIBRATABLE`, each with a box [low, high]) and
experiments e (scenario overrides, a CSV of θ / θ̇ / u at times t_k, scalar targets):

    minimize ½‖r(x)‖²,  r = [(y_s(t_k; x) − ỹ_{e,s,k})/σ_s ; (m_e(x) − value)/std ; (x − μ_prior)/σ_prior]

by Levenberg–Marquardt (optimistix) in unbounded coordinates w (x = box(sigmoid(w))), the
Jacobian by forward mode through the closed loop (`problem`), from `n_starts` starts (the
initial values, then Sobol points of the box: `quasi_random`); the best start is kept. With
`noise = "estimate"` the σ_s are the residual standard deviations per signal, iterated.

**Uncertainty.** At the optimum, the Gauss–Newton covariance (JᵀJ)⁻¹ of the weighted
residuals (σ absorbed in the weights), standard errors, 95 % intervals x̂ ± 1.96σ̂ and the
correlations; the singular values of J scaled by |x̂| (sensitivity to relative changes); a
direction whose singular value is below `identifiability` (default 1: a 100 % change of that
combination moves the cost by less than ½) is reported as not identifiable, by name, and
the intervals of its parameters are not given.

**Checks.** Before the fit, the data's magnitude against the model's at the start (a unit
hint: θ in degrees? u in kV?); after it, a goodness-of-fit test per signal and overall (χ² of
the weighted residuals against its degrees of freedom at the given noise: `gof`; a misfit
writes no posterior unless accepted); a parameter on its bound is held out of the analysis
and reported so; a mesh check (a refit from the estimate at n_elements + 1, the shift in
standard errors).

Modules: `config` (the calibration file), `data` (the bench CSV reader), `observe` (`SampleObserver`: the signals
at the measurement times from the dense output), `problem` (residuals, the compiled LM
solve), `quasi_random` (the starts), `gof` (the χ² test), `identifiability` (the covariance and the
named weak combinations), `run` (`run_calibration`, `calibrate`), `result`
(`CalibrationRun`), `outputs` (files; imported by the CLI only, as it draws).
"""

from .config import (
    Calibration as Calibration,
    CalibrateConfig as CalibrateConfig,
    Experiment as Experiment,
    parse_calibration as parse_calibration,
    read_calibration as read_calibration,
)
from .result import CalibrationRun as CalibrationRun
from .run import calibrate as calibrate, run_calibration as run_calibration
