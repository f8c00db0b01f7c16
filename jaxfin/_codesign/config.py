"""The `[design]` and `[codesign]` tables: `DesignVar`, `CodesignConfig`, their parsers and
the documented default setup on the paper's case (package doc)."""

from __future__ import annotations

import math

import equinox as eqx
import numpy as np

from .._metrics import METRIC_UNITS, SCALAR_METRICS
from .._params import BY_TOML, DESIGNABLE, get
from .._scenario import Scenario
from .._validate import check_field_unit, check_table, did_you_mean

# The objective: a scalar metric of a run (`jaxfin.Metrics`, computed online) or a
# structural quantity of the design (`mass` [kg], `omega1` [rad/s], `mu_star` [1/s]).
STRUCTURAL = ("mass", "omega1", "mu_star")
OBJECTIVES = tuple(k for k in SCALAR_METRICS if k != "settled") + STRUCTURAL
OBJECTIVE_UNITS = {**METRIC_UNITS, "mass": "kg", "omega1": "rad/s"}
DIRECTIONS = ("minimize", "maximize")
STATISTICS = ("mean", "quantile")
SCALES = ("auto", "linear", "log")
OPTIMIZERS = ("adam", "sgd", "adabelief", "nadam")


class DesignVar(eqx.Module):
    """One design variable of the `[design]` table.

    **Fields:** `key` (the registry's TOML key, e.g. `"beam.h_p"`), `path` (its field path in
    a `Scenario`), `unit`, `low`, `high` (the box, in the field's unit), `scale`
    (`"linear"`: x = low + (high − low)·z, `"log"`: x = low·(high/low)^z, z ∈ [0, 1]) and
    `init` (the starting value: the scenario's, or the table's `init`).
    """

    key: str = eqx.field(static=True)
    path: str = eqx.field(static=True)
    unit: str = eqx.field(static=True)
    low: float = eqx.field(static=True)
    high: float = eqx.field(static=True)
    scale: str = eqx.field(static=True)
    init: float = eqx.field(static=True)

    @property
    def name(self) -> str:
        return self.key.split(".")[-1]

    def to_unit(self, x: float) -> float:
        """The box coordinate z ∈ [0, 1] of a value x (concrete)."""
        if self.scale == "log":
            return math.log(x / self.low) / math.log(self.high / self.low)
        return (x - self.low) / (self.high - self.low)


def _resolve_key(key: str, entry, registry: dict = DESIGNABLE, where: str = "design", role: str = "designable",
                 why: str = "a material, aerodynamic or option parameter") -> str:
    """`h_p` or `beam.h_p` → `beam.h_p`; unknown keys or keys without the `role` in the
    `registry` (`DESIGNABLE`, `CALIBRATABLE`) are one-line errors naming the key, its value
    and the valid keys (with a did-you-mean)."""
    short = [k for k in BY_TOML if k.split(".")[-1] == key]
    full = key if key in BY_TOML else (short[0] if len(short) == 1 else None)
    valid = ", ".join(registry)
    if full is None:
        names = list(registry) + [k.split(".")[-1] for k in registry]
        raise ValueError(f"unknown key {key!r} in [{where}] (= {entry!r}){did_you_mean(key, names)}; {role} keys: {valid}")
    if full not in registry:
        raise ValueError(f"[{where}] {key} = {entry!r}: {full!r} is not {role} ({why}); {role} keys: {valid}")
    return full


def _number(where: str, v) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(float(v)):
        raise ValueError(f"{where} = {v!r}: must be a finite number")
    return float(v)


def parse_design(table: dict, base: Scenario, *, registry: dict = DESIGNABLE, where: str = "design",
                 role: str = "designable", why: str = "a material, aerodynamic or option parameter",
                 extra_keys: tuple[str, ...] = ()) -> tuple[DesignVar, ...]:
    """Validate a `[design]` table `{key: {low, high[, scale][, init]}}` against the registry
    (before anything is traced). **Raises:** `ValueError` naming the key, value and what is
    valid: an unknown or non-designable key, low ≥ high, bounds outside the registry's range,
    a start outside the box, a log scale with low ≤ 0.

    The calibration reads its `[calibrate.parameters]` table with the same rules
    (`registry=CALIBRATABLE`, `where`, `role`, `why` for the messages; `extra_keys`: the
    entries' further keys, e.g. `prior`, which the caller reads)."""
    if not isinstance(table, dict) or not table:
        raise ValueError(f"[{where}] is empty: name at least one {role} key, e.g. "
                         + ("h_p = { low = 1e-4, high = 1e-3 }" if where == "design" else
                            f"{next(iter(registry)).split('.')[-1]} = {{ low = ..., high = ... }}"))
    out, seen = [], set()
    optional = ("scale", "init", *extra_keys)
    allowed = {"low", "high", *optional}
    for key, entry in table.items():
        full = _resolve_key(key, entry, registry, where, role, why)
        if full in seen:
            raise ValueError(f"[{where}] names {full!r} twice")
        seen.add(full)
        p = registry[full]
        if not isinstance(entry, dict):
            raise ValueError(f"[{where}] {key} = {entry!r}: must be a table {{ low = ..., high = ... }}")
        extra = set(entry) - allowed
        if extra or "low" not in entry or "high" not in entry:
            raise ValueError(f"[{where}] {key} = {entry!r}: needs low and high (and optionally "
                             f"{', '.join(optional)}); unknown keys: {sorted(extra)}" if extra
                             else f"[{where}] {key} = {entry!r}: needs low and high")
        low, high = _number(f"{where}.{key}.low", entry["low"]), _number(f"{where}.{key}.high", entry["high"])
        if not low < high:
            raise ValueError(f"{where}.{key}: low = {low!r} must be < high = {high!r}")
        lo_ok = p.low is None or (low > p.low if p.low_open else low >= p.low)
        hi_ok = p.high is None or (high < p.high if p.high_open else high <= p.high)
        if not (lo_ok and hi_ok):
            raise ValueError(f"{where}.{key} = [{low!r}, {high!r}] is outside the valid range of {full}: {p.range_text()} {p.unit}")
        scale = entry.get("scale", "auto")
        if scale not in SCALES:
            raise ValueError(f"{where}.{key}.scale = {scale!r}: must be one of {', '.join(map(repr, SCALES))}")
        if scale == "auto":
            scale = "log" if low > 0 and high / low >= 10.0 else "linear"
        if scale == "log" and not low > 0:
            raise ValueError(f"{where}.{key}.scale = 'log' needs low > 0, got low = {low!r}")
        if "init" in entry:
            init = _number(f"{where}.{key}.init", entry["init"])
        else:
            v = np.asarray(get(base, p.path), dtype=float)
            if v.ndim == 2:  # a matrix gain: designed as a multiple of I
                if not np.allclose(v, v[0, 0] * np.eye(v.shape[0])):
                    raise ValueError(f"{where}.{key}: the scenario's {full} = {v.tolist()} is not a multiple of the identity; "
                                     f"give {where}.{key}.init (the gain is designed as a scalar times I)")
                v = v[0, 0]
            elif v.ndim == 1:  # a per-mode ζ: one value for every mode
                if not np.all(v == v[0]):
                    raise ValueError(f"{where}.{key}: the scenario's {full} = {v.tolist()} differs per mode; give "
                                     f"{where}.{key}.init (one value is set for every mode)")
                v = v[0]
            init = float(v)
        if not low <= init <= high:
            raise ValueError(f"{where}.{key}: the start {init!r} {p.unit} is outside [low, high] = [{low!r}, {high!r}]")
        out.append(DesignVar(key=full, path=p.path, unit=p.unit, low=low, high=high, scale=scale, init=init))
    return tuple(out)


class CodesignConfig(eqx.Module):
    """The `[codesign]` table (all static: it fixes the compiled step).

    **Fields:**
    - `objective`: a scalar run metric (`OBJECTIVES`: `jaxfin.Metrics`' fields, online) or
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
        for name, options in (("objective", OBJECTIVES), ("direction", DIRECTIONS), ("statistic", STATISTICS),
                              ("optimizer", OPTIMIZERS)):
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
