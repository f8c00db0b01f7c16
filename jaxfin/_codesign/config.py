"""The `[design]` and `[codesign]` tables: `BoxedParameter`, `CodesignConfig`, their parsers and
the documented default setup on the paper's case (package doc)."""

from __future__ import annotations

import math

import equinox as eqx
from .._metrics import SCALAR_METRICS
from .._params import get
from .._validate import check_field_unit, check_table, did_you_mean

# The objective: a scalar metric of a run (`jaxfin.Metrics`, computed online) or a
# structural quantity of the design (`mass` [kg], `omega1` [rad/s], `mu_star` [1/s]).
STRUCTURAL = ("mass", "omega1", "mu_star")
DESIGN_OBJECTIVES = tuple(k for k in SCALAR_METRICS if k != "settled") + STRUCTURAL
DIRECTIONS = ("minimize", "maximize")
STATISTICS = ("mean", "quantile")
# The optimizers of the co-design step (a subset of `jaxfin._study.optim.OPTIMIZERS`).
DESIGN_OPTIMIZERS = ("adam", "sgd", "adabelief", "nadam")


class CodesignConfig(eqx.Module):
    """The `[codesign]` table (all static: it fixes the compiled step).

    **Fields:**
    - `objective`: a scalar run metric (`DESIGN_OBJECTIVES`: `jaxfin.Metrics`' fields, online) or
      `mass` [kg], `omega1` [rad/s], `mu_star` [1/s]; `direction`: `"minimize"`/`"maximize"`;
      `statistic`: `"mean"` over the ensemble or `"quantile"` (`quantile` q ∈ (0, 1), the
      linear-interpolation quantile of numpy).
    - Constraints (each on every sample): `spr_margin_min` m [1/s]: μ ≤ μ*_i − m (always on);
      `u_max` [V]: peak |u| ≤ u_max; `field_max` [V/m]: peak |u| / h_p ≤ field_max (None: the
      scenario's `beam.field_max`; inf: off); `mass_max` [kg]: b·L·(ρ_b h_b + ρ_p h_p) ≤
      mass_max; `omega1_min` [rad/s]: first natural frequency (aero-stiffened) ≥ omega1_min.
    - `backoff`: the training set must meet every constraint with this normalized slack,
      g_j ≤ −backoff (5 % of a limit; for SPR 5 % of μ*), so that the worst of a few
      training samples leaves room for the unseen validation ones; validation is checked
      against the limits themselves.
    - Augmented Lagrangian: `rho` (penalty on the normalized constraints), `rho_growth`
      (factor applied when the worst violation did not halve since the last dual update,
      capped at `rho_max`), `dual_every` (steps between multiplier updates).
    - `optimizer` (optax), `learning_rate` (in box coordinates z ∈ [0, 1]), decayed along a
      cosine to `lr_final`·`learning_rate` at the step cap (an array in the optimizer's
      state: no recompilation).
    - Stopping (`stop_reason` says which): at an iterate that meets every constraint on the
      training set with the back-off, when over the last `patience` steps the design moved at
      most `xtol` (box coordinates, max norm) and the best training-feasible objective improved
      by at most `ftol` (relative); else at the cap of `steps` steps.
    - `n_samples` (training), `n_val` (validation), `seed`.
    - `T` [s], `n_traj` (points of the coarse θ, u grid of the figure): None: `[simulation]`'s T.
    - `certify`: re-simulate the returned and the initial design on every validation sample
      with diffrax Kvaerno5 at tight tolerances (`jaxfin._scenario.TIGHT`) and report it
      (`certificate`; `feasible` needs it); `baseline`: a uniform random search in the box
      with the optimizer's number of closed-loop solves (`baseline`). False: skip (quick runs).
    """

    objective: str = eqx.field(default="ise_theta", static=True)
    direction: str = eqx.field(default="minimize", static=True)
    statistic: str = eqx.field(default="mean", static=True)
    quantile: float = eqx.field(default=0.9, static=True)
    spr_margin_min: float = eqx.field(default=0.0, static=True)
    u_max: float | None = eqx.field(default=None, static=True)
    field_max: float | None = eqx.field(default=None, static=True)
    mass_max: float | None = eqx.field(default=None, static=True)
    omega1_min: float | None = eqx.field(default=None, static=True)
    backoff: float = eqx.field(default=0.05, static=True)
    rho: float = eqx.field(default=10.0, static=True)
    rho_growth: float = eqx.field(default=2.0, static=True)
    rho_max: float = eqx.field(default=1e3, static=True)
    dual_every: int = eqx.field(default=10, static=True)
    optimizer: str = eqx.field(default="adam", static=True)
    learning_rate: float = eqx.field(default=0.05, static=True)
    lr_final: float = eqx.field(default=0.1, static=True)
    steps: int = eqx.field(default=300, static=True)
    xtol: float = eqx.field(default=0.02, static=True)
    ftol: float = eqx.field(default=1e-3, static=True)
    patience: int = eqx.field(default=20, static=True)
    n_samples: int = eqx.field(default=2, static=True)
    n_val: int = eqx.field(default=4, static=True)
    seed: int = eqx.field(default=0, static=True)
    T: float | None = eqx.field(default=None, static=True)
    n_traj: int = eqx.field(default=101, static=True)
    certify: bool = eqx.field(default=True, static=True)
    baseline: bool = eqx.field(default=True, static=True)

    def __check_init__(self):
        for name, options in (("objective", DESIGN_OBJECTIVES), ("direction", DIRECTIONS), ("statistic", STATISTICS),
                              ("optimizer", DESIGN_OPTIMIZERS)):
            v = getattr(self, name)
            if v not in options:
                raise ValueError(f"codesign.{name} = {v!r}{did_you_mean(str(v), options)}: must be one of {', '.join(map(repr, options))}")
        if not 0.0 < self.quantile < 1.0:
            raise ValueError(f"codesign.quantile = {self.quantile!r}: must be in (0, 1)")
        if not (self.spr_margin_min >= 0 and math.isfinite(self.spr_margin_min)):
            raise ValueError(f"codesign.spr_margin_min = {self.spr_margin_min!r}: must be a finite number ≥ 0 [1/s]")
        for name, unit in (("u_max", "V"), ("field_max", "V/m"), ("mass_max", "kg"), ("omega1_min", "rad/s")):
            v = getattr(self, name)
            if v is not None and not v > 0:
                raise ValueError(f"codesign.{name} = {v!r}: must be > 0 [{unit}] (leave it out: no limit)")
        for name in ("rho", "learning_rate", "rho_max", "xtol", "ftol"):
            v = getattr(self, name)
            if not (v > 0 and math.isfinite(v)):
                raise ValueError(f"codesign.{name} = {v!r}: must be a finite number > 0")
        if not 0.0 < self.lr_final <= 1.0:
            raise ValueError(f"codesign.lr_final = {self.lr_final!r}: must be in (0, 1] (a fraction of learning_rate)")
        if not 0.0 <= self.backoff < 1.0:
            raise ValueError(f"codesign.backoff = {self.backoff!r}: must be in [0, 1) (a fraction of each limit)")
        if not (self.rho_growth >= 1 and math.isfinite(self.rho_growth)):
            raise ValueError(f"codesign.rho_growth = {self.rho_growth!r}: must be a finite number ≥ 1")
        for name, low in (("steps", 1), ("n_samples", 1), ("n_val", 1), ("seed", 0), ("dual_every", 1), ("n_traj", 2),
                          ("patience", 1)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < low:
                raise ValueError(f"codesign.{name} = {v!r}: must be an integer ≥ {low}")
        if self.T is not None and not (self.T > 0 and math.isfinite(self.T)):
            raise ValueError(f"codesign.T = {self.T!r}: must be finite and > 0 [s]")


_KEYS = tuple(CodesignConfig.__dataclass_fields__)
_INT_KEYS = ("dual_every", "steps", "patience", "n_samples", "n_val", "seed", "n_traj")
_STR_KEYS = ("objective", "direction", "statistic", "optimizer")
_BOOL_KEYS = ("certify", "baseline")


def codesign_config_from_dict(table: dict, **overrides) -> CodesignConfig:
    """Validate a `[codesign]` table (unknown keys and wrong types are errors naming the key)."""
    data = dict(table)
    data.update({k: v for k, v in overrides.items() if v is not None})
    data = check_table("codesign", data, _KEYS, ints=_INT_KEYS, strs=_STR_KEYS, bools=_BOOL_KEYS)
    cfg = CodesignConfig(**data)
    check_field_unit("codesign.field_max", cfg.field_max)
    return cfg


# The default setup of `jaxfin codesign` without --config (README "Co-design"): the paper's
# case at a 3° command, whose design needs ≈ 3.1 kV/mm statically (α = −10°) on its 0.127-mm
# layer, under a 2 kV/mm limit; the piezo and substrate thicknesses and μ move together.
DEFAULT_DESIGN = {
    "h_p": {"low": 1.0e-4, "high": 1.0e-3},
    "h_b": {"low": 3.0e-4, "high": 8.0e-4},
    "mu": {"low": 0.05, "high": 2.0},
}
DEFAULT_CODESIGN = {"objective": "ise_theta", "field_max": 2.0e6, "spr_margin_min": 0.03, "T": 8.0, "steps": 150,
                    "n_samples": 4, "n_val": 8}
DEFAULT_THETA_CMD_DEG = 3.0
