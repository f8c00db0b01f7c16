"""The study layer: what every study (`_sweep`, `_sensitivity`, `_worst_case`, `_tune`,
`_codesign`, `_calibrate`) stands on. It imports the model core (and `_io`), never a study.

- `status`: the per-sample `Status` codes.
- `evaluate`: `evaluate_params`, everything kept of one parameter point.
- `device`: `DeviceBatches`, pad / dispatch per device / gather.
- `chunks`: the resumable chunk format and the configuration hash.
- `points`: `run_points`, a per-point function over explicit parameter points.
- `gradients`: `FinValues`, `FinGradients`, `fin_gradients` (per-point functions).
- `inputs`: `load_study`, `load_sweep_config`, `check_metrics`, the resume key.
- `scenarios`: stacked scenarios, `valid_samples`, the tuning default ensemble and the
  validation / calibration offsets of the sample stream.
- `box`: the box of the uncertain parameters and the projected ascent over it.
- `spr_box`: μ* = min 2ζ_iω_i over that box (`search_mu_star`).
- `param_box`: the box of registry parameters a study varies (`DesignVar`, `parse_design`,
  `to_design`, `apply_design`), shared by the co-design and the calibration.
- `optim`: optax construction and forward-mode Jacobians.

`docs/architecture.md` draws the layers and the contract (`[tool.importlinter]` in
pyproject.toml) that keeps them.
"""
