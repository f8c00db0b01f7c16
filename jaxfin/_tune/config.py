"""The `[tune]` table: `TuneConfig`, its parser, the tuning horizon/solver of a scenario, the
default ensemble and the disjoint index ranges of the training, validation and calibration
draws."""

from __future__ import annotations

import math

import diffrax
import equinox as eqx

from .._scenario import Scenario, SimulationOptions
from .._solver import DiffraxSolver
from .._solver.rosenbrock import RosenbrockSolver
from .._study.optim import OPTIMIZERS
from .._validate import check_table

TRACKING_OBJECTIVES = ("command", "reference")
VOLTAGE_TERMS = ("ise_u", "peak")
GAMMA_MODES = ("diagonal", "scalar", "fixed")

# --------------------------------------------------------------------------- configuration


class TuneConfig(eqx.Module):
    """The `[tune]` table (all static: it fixes the compiled step).

    **Fields:**
    - `objective`: `"command"` (∫(θ−θ_cmd)²) or `"reference"` (∫(θ−θ_ref)²); None picks
      `"command"` for the `"paper"` reading and `"reference"` for `"angle"`.
    - `w_e`, `w_u`: weights of the tracking and voltage terms (each normalized by its
      initial ensemble mean). `voltage`: `"ise_u"` (∫u² dt) or `"peak"` (max |u| of the
      continuous solution, from the online observer).
    - `spr_margin`: relative margin m: μ < μ*·(1 − m). `w_spr`, `spr_tau`: penalty weight and
      smoothing (in units of the relative violation g).
    - `tune_mu`, `gamma` (`"diagonal"`/`"scalar"`/`"fixed"`), `tune_nu0`, `tune_gamma_p`;
      `mu_init` [1/s] (None: the scenario's μ, or 0.9·μ_max if that is not below μ_max);
      `nu0_scale` [V per unit raw]; `gamma_p_init` (used when the scenario's Γ_p is 0).
    - `optimizer` (optax name), `learning_rate`, `clip_norm` (global-norm clipping; 0: off).
    - `steps`, `n_samples` (training), `n_val` (validation), `seed`, `resample` (fresh
      training samples each step instead of a fixed ensemble), `n_calib`: size of an extra
      draw (disjoint indices, eigenvalues only: cheap) whose lowest μ* also bounds μ_max, so
      that held-out samples from a bounded distribution are SPR too (0: training only).
    - `T` [s], `n_save`: horizon and save grid for tuning (None: `[simulation]`'s).
    - `solver`: `"scenario"` (the scenario's solver), `"rosenbrock"` (jaxfin's structured
      RODAS4) or a diffrax solver class name (e.g. `"Tsit5"`: explicit, several times faster
      than Kvaerno5 for the coarse meshes used here). For a voltage term prefer
      `"rosenbrock"`: through an explicit solver in the stiff start-up transient the
      forward-mode derivative of the peak |u| was measured 150× off the finite differences
      (that of ∫u² 2 % off); RODAS4's matched them (README "Tuning").
    """

    objective: str | None = eqx.field(default=None, static=True)
    w_e: float = eqx.field(default=1.0, static=True)
    w_u: float = eqx.field(default=0.1, static=True)
    voltage: str = eqx.field(default="ise_u", static=True)
    spr_margin: float = eqx.field(default=0.02, static=True)
    w_spr: float = eqx.field(default=10.0, static=True)
    spr_tau: float = eqx.field(default=0.01, static=True)
    tune_mu: bool = eqx.field(default=True, static=True)
    gamma: str = eqx.field(default="diagonal", static=True)
    tune_nu0: bool = eqx.field(default=False, static=True)
    tune_gamma_p: bool = eqx.field(default=False, static=True)
    mu_init: float | None = eqx.field(default=None, static=True)
    nu0_scale: float = eqx.field(default=10.0, static=True)
    gamma_p_init: float = eqx.field(default=1e4, static=True)
    optimizer: str = eqx.field(default="adam", static=True)
    learning_rate: float = eqx.field(default=0.1, static=True)
    clip_norm: float = eqx.field(default=1.0, static=True)
    steps: int = eqx.field(default=20, static=True)
    n_samples: int = eqx.field(default=4, static=True)
    n_val: int = eqx.field(default=8, static=True)
    seed: int = eqx.field(default=0, static=True)
    resample: bool = eqx.field(default=False, static=True)
    n_calib: int = eqx.field(default=256, static=True)
    T: float | None = eqx.field(default=None, static=True)
    n_save: int | None = eqx.field(default=None, static=True)
    solver: str = eqx.field(default="scenario", static=True)

    def __check_init__(self):
        _choice("tune.objective", self.objective, TRACKING_OBJECTIVES + (None,))
        _choice("tune.voltage", self.voltage, VOLTAGE_TERMS)
        _choice("tune.gamma", self.gamma, GAMMA_MODES)
        _choice("tune.optimizer", self.optimizer, OPTIMIZERS)
        for name in ("w_e", "w_u", "w_spr", "clip_norm"):
            if not (getattr(self, name) >= 0 and math.isfinite(getattr(self, name))):
                raise ValueError(f"tune.{name} = {getattr(self, name)!r}: must be a finite number ≥ 0")
        for name in ("learning_rate", "spr_tau", "nu0_scale", "gamma_p_init"):
            if not (getattr(self, name) > 0 and math.isfinite(getattr(self, name))):
                raise ValueError(f"tune.{name} = {getattr(self, name)!r}: must be a finite number > 0")
        if not (0.0 <= self.spr_margin < 1.0):
            raise ValueError(f"tune.spr_margin = {self.spr_margin!r}: must be in [0, 1)")
        for name, low in (("steps", 1), ("n_samples", 1), ("n_val", 1), ("n_calib", 0)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < low:
                raise ValueError(f"tune.{name} = {v!r}: must be an integer ≥ {low}")
        if self.T is not None and not (self.T > 0 and math.isfinite(self.T)):
            raise ValueError(f"tune.T = {self.T!r}: must be finite and > 0 [s]")
        if self.n_save is not None and (isinstance(self.n_save, bool) or self.n_save < 2):
            raise ValueError(f"tune.n_save = {self.n_save!r}: must be an integer ≥ 2")
        if self.mu_init is not None and not (self.mu_init > 0):
            raise ValueError(f"tune.mu_init = {self.mu_init!r}: must be > 0 [1/s]")
        if not (self.tune_mu or self.gamma != "fixed" or self.tune_nu0 or self.tune_gamma_p):
            raise ValueError("[tune] tunes nothing: set tune_mu, gamma, tune_nu0 or tune_gamma_p")
        if self.solver not in ("scenario", "rosenbrock"):
            cls = getattr(diffrax, self.solver, None)
            if not (isinstance(cls, type) and issubclass(cls, diffrax.AbstractSolver)):
                raise ValueError(f"tune.solver = {self.solver!r}: must be 'scenario', 'rosenbrock' (jaxfin's structured RODAS4) or a diffrax solver name (e.g. 'Tsit5', 'Kvaerno5')")


def _choice(name, value, options):
    if value not in options:
        shown = ", ".join(repr(o) for o in options if o is not None)
        raise ValueError(f"{name} = {value!r}: must be one of {shown}")


_TUNE_KEYS = {f: (TuneConfig.__dataclass_fields__[f]) for f in TuneConfig.__dataclass_fields__}
_INT_KEYS = ("steps", "n_samples", "n_val", "seed", "n_save", "n_calib")
_BOOL_KEYS = ("tune_mu", "tune_nu0", "tune_gamma_p", "resample")
_STR_KEYS = ("objective", "voltage", "gamma", "optimizer", "solver")


def tune_config_from_dict(table: dict, **overrides) -> TuneConfig:
    """Validate a `[tune]` table (unknown keys and wrong types are errors naming the key)."""
    data = dict(table)
    data.update({k: v for k, v in overrides.items() if v is not None})
    data = check_table("tune", data, _TUNE_KEYS, ints=_INT_KEYS, strs=_STR_KEYS, bools=_BOOL_KEYS)
    return TuneConfig(**data)

def with_tuning_options(sc: Scenario, cfg: TuneConfig) -> Scenario:
    """The scenario with the tuning horizon, save grid and solver."""
    o = sc.options
    solver = o.solver
    if cfg.solver == "rosenbrock":
        solver = RosenbrockSolver()
    elif cfg.solver != "scenario":
        solver = DiffraxSolver(solver=getattr(diffrax, cfg.solver)())
    T = float(cfg.T) if cfg.T is not None else o.T
    n_save = cfg.n_save if cfg.n_save is not None else (o.n_save if cfg.T is None else max(2, int(round(100 * T)) + 1))
    opts = SimulationOptions(T=T, n_save=n_save, rtol=o.rtol, atol=o.atol, max_steps=o.max_steps, solver=solver)
    return eqx.tree_at(lambda s: s.options, sc, opts)


def _objective(cfg: TuneConfig, sc: Scenario) -> str:
    if cfg.objective is not None:
        return cfg.objective
    return "command" if sc.controller.reference == "paper" else "reference"

