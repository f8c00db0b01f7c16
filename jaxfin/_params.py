"""The parameter registry: every scenario parameter declared once.

Each `Param` gives a parameter's Python field path in a `Scenario` (what the core's error
messages name), its TOML table and key (what a scenario file says), its unit, default, valid
range or choices, and its roles: `uncertain` (it can be drawn in a sweep's `[uncertain]`
table; the number is its fixed random-stream index, append-only), `tunable` (the tuner
can adapt it), `designable` (a structural or gain parameter that `jaxfin codesign` may
move, named in a `[design]` table) and `calibratable` (a physical parameter that `jaxfin
calibrate` may estimate from measurements, named in `[calibrate.parameters]`; every one is
also uncertain, so that the fitted distribution can be written as an `[uncertain]` table). Everything else is derived from this table:

- the range and choice checks of the modules' `__check_init__` (`check_fields`) and their
  defaults (`field`);
- the traceable validity of drawn samples (`valid`);
- the TOML schema, reader and writer (`jaxfin._io.scenario_file`), which also rewrites a core
  message's field path into the file's table and key (`toml_name`);
- the sweep's parameter list and its mapping into a scenario (`jaxfin._distributions`);
- the tuner's parameter list (`TUNABLE`), the co-design's (`DESIGNABLE`) and the
  calibration's (`CALIBRATABLE`).

Adding a parameter means one `Param` here and the physics that uses it. Units are SI
except where the TOML key says `_deg` (`scale` converts the file's value to the field's).
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import equinox as eqx
import jax.numpy as jnp

from ._validate import as_float, check_choice, check_int, check_range


class Param(NamedTuple):
    """One parameter's declaration.

    - `path`: the field path from a `Scenario`, e.g. `"controller.ref.A_m"`.
    - `toml`: `"table.key"` in a scenario file (None: not a file key).
    - `unit`: the field's unit; `doc`: one line.
    - `default`: the field's default (in the field's unit).
    - `kind`: the TOML value's type: "number", "int", "str", "list" (of numbers),
      "number|list", "pairs" (a [[t, v], ...] schedule).
    - `low`, `high`, `low_open`, `high_open`: the valid range (None: unbounded); every
      numeric value must also be finite unless `allow_inf`.
    - `choices`: the valid strings of a "str" parameter.
    - `uncertain`: its random-stream index when it can be uncertain in a sweep, else None.
    - `tunable`: the tuner can adapt it.
    - `designable`: a `[design]` table may optimize it (`jaxfin codesign`; a scalar: a
      matrix gain Γ is designed as Γ·I).
    - `calibratable`: a `[calibrate.parameters]` table may estimate it (`jaxfin calibrate`; a
      physical parameter with an `uncertain` index, never a controller gain or an option).
    - `scale`: field value = `scale` × file value (π/180 for the `_deg` keys).
    - `mm_hint`: for a length [m], the value at or above which it is most likely millimetres
      typed as metres (a plausibility warning that says so; None: no such check).
    - `unit_hint`: `(threshold, unit, factor)`: a value below `threshold` (in the field's unit)
      is most likely typed in `unit` = `factor` × the field's unit (E_b = 70 meant 70 GPa:
      `(1e6, "GPa", 1e9)`); a plausibility warning that says so (None: no such check).
    """

    path: str
    toml: str | None
    unit: str
    default: Any
    doc: str
    kind: str = "number"
    low: float | None = None
    high: float | None = None
    low_open: bool = True
    high_open: bool = True
    allow_inf: bool = False
    choices: tuple[str, ...] = ()
    uncertain: int | None = None
    tunable: bool = False
    scale: float = 1.0
    mm_hint: float | None = None
    designable: bool = False
    unit_hint: tuple[float, str, float] | None = None
    calibratable: bool = False

    @property
    def name(self) -> str:
        """The last component of the path (the field's name)."""
        return self.path.rsplit(".", 1)[-1]

    @property
    def owner(self) -> str:
        """The path of the module that holds the field ('' for the Scenario itself)."""
        return self.path.rpartition(".")[0]

    def range_text(self) -> str:
        lo = "(" if self.low_open else "["
        hi = ")" if self.high_open else "]"
        return f"{lo}{self.low if self.low is not None else '-inf'}, {self.high if self.high is not None else 'inf'}{hi}"


_DEG = math.pi / 180.0
_P = Param

PARAMS: tuple[Param, ...] = (
    # [beam] (docs/model.md §1): the paper's Section IV values.
    _P("beam.rho_b", "beam.rho_b", "kg/m³", 8300.0, "substrate density", low=0.0, uncertain=6,
       unit_hint=(100.0, "g/cm³", 1e3), calibratable=True),
    _P("beam.rho_p", "beam.rho_p", "kg/m³", 7500.0, "piezo density", low=0.0, uncertain=7,
       unit_hint=(100.0, "g/cm³", 1e3), calibratable=True),
    _P("beam.E_b", "beam.E_b", "Pa", 70e9, "substrate Young's modulus", low=0.0, uncertain=4,
       unit_hint=(1e6, "GPa", 1e9), calibratable=True),
    _P("beam.E_p", "beam.E_p", "Pa", 63e9, "piezo Young's modulus", low=0.0, uncertain=5,
       unit_hint=(1e6, "GPa", 1e9), calibratable=True),
    _P("beam.L", "beam.L", "m", 0.140, "beam length", low=0.0, uncertain=11, mm_hint=1.0, designable=True, calibratable=True),
    _P("beam.b", "beam.b", "m", 0.025, "beam width", low=0.0, uncertain=10, mm_hint=0.25, designable=True, calibratable=True),
    _P("beam.h_b", "beam.h_b", "m", 0.5e-3, "substrate thickness", low=0.0, uncertain=8, mm_hint=5e-3, designable=True, calibratable=True),
    _P("beam.h_p", "beam.h_p", "m", 0.127e-3, "piezo thickness", low=0.0, uncertain=9, mm_hint=1e-3, designable=True, calibratable=True),
    _P("beam.d31", "beam.d31", "m/V", 1.8e-10, "piezoelectric strain constant", low=0.0, uncertain=12, calibratable=True),
    _P("beam.J_f", "beam.J_f", "kg·m²", 2.0e-4, "fin inertia about the hinge (inferred, docs/model.md §1)",
       low=0.0, low_open=False, uncertain=13, designable=True, calibratable=True),
    _P("beam.zeta", "beam.zeta", "-", 0.005, "modal damping ratio, scalar or one per mode (eq 19)",
       kind="number|list", low=0.0, high=1.0, uncertain=0, calibratable=True),
    _P("beam.field_max", "beam.field_max", "V/m", math.inf,
       "piezo drive-field limit on peak(abs u)/h_p (inf: none; co-design, docs/model.md §1)", low=0.0, allow_inf=True),
    _P("beam.n_elements", "beam.n_elements", "-", 5, "number of finite elements (static)", kind="int", low=1, high=200),
    # [aero] (docs/model.md §3)
    _P("alpha_deg", "aero.alpha_deg", "deg", -10.0, "angle of attack α (the paper's case: −10°)", uncertain=3),
    _P("aero.m_a0", "aero.m_a0", "N·m", None, "moment at θ = 0 (default: the polynomial at α)", uncertain=2, calibratable=True),
    _P("aero.p_a", "aero.p_a", "N·m/rad", None, "moment slope in θ (default: the polynomial at α)", uncertain=1, calibratable=True),
    _P("aero_poly.p_coeffs", "aero.p_coeffs", "N·m/rad/deg^k", None, "p_a(α) polynomial, increasing powers", kind="list"),
    _P("aero_poly.m_coeffs", "aero.m_coeffs", "N·m/deg^k", None, "m_a0(α) polynomial, increasing powers", kind="list"),
    _P("maneuver", "aero.alpha_schedule_deg", "s, deg", None, "α(t) piecewise linear [[t_s, alpha_deg], ...]", kind="pairs"),
    # [controller] (docs/model.md §6; the options beyond the paper are off by default)
    _P("controller.mu", "controller.mu", "1/s", 0.5, "output weight μ of eq (26)", low=0.0, uncertain=14, tunable=True, designable=True),
    _P("controller.Gamma", "controller.Gamma", "-", 5e6, "adaptation gain Γ, scalar or 3×3", kind="number|list", tunable=True, designable=True),
    _P("controller.Gamma_p", "controller.Gamma_p", "-", 0.0, "proportional gain Γ_p ≥ 0, scalar or 3×3",
       kind="number|list", low=0.0, low_open=False, tunable=True, designable=True),
    _P("controller.nu0", "controller.nu0", "-", (-10.0, 0.0, 0.0), "ν̂(0)", kind="list", tunable=True),
    _P("controller.deadzone", "controller.deadzone", "rad/s", 0.0, "dead-zone δ of eq (41) (0: off)", low=0.0, low_open=False),
    _P("controller.deadzone_width", "controller.deadzone_width", "rad/s", 0.0, "dead-zone smoothing width (0: hard)",
       low=0.0, low_open=False),
    _P("controller.reference", "controller.reference", "", "paper", "reading of the reference output",
       kind="str", choices=("paper", "angle")),
    _P("controller.modification", "controller.modification", "", "none", "adaptive-law leakage",
       kind="str", choices=("none", "sigma", "e")),
    _P("controller.sigma", "controller.sigma", "", 0.0, "σ of the σ/e-modification", low=0.0, low_open=False),
    _P("controller.projection", "controller.projection", "", "none", "projection of ν̂",
       kind="str", choices=("none", "box", "ellipsoid")),
    _P("controller.proj_center", "controller.proj_center", "-", 0.0, "projection centre", kind="number|list"),
    _P("controller.proj_radius", "controller.proj_radius", "-", 1e6, "projection semi-axes", kind="number|list", low=0.0),
    _P("controller.proj_eps", "controller.proj_eps", "-", 0.1, "projection boundary layer ε_p", low=0.0),
    _P("controller.u_max", "controller.u_max", "V", math.inf, "voltage limit (inf: none)", low=0.0, allow_inf=True),
    _P("controller.anti_windup", "controller.anti_windup", "", "none", "anti-windup of the adaptation",
       kind="str", choices=("none", "augmented")),
    _P("controller.aw_gain", "controller.aw_gain", "rad/(s²·V)", 4.4e-4, "anti-windup filter gain k_Δ", low=0.0, low_open=False),
    _P("controller.amp_tau", "controller.amp_tau", "s", 1e-3, "amplifier time constant τ_a (file: 0 = no lag)", low=0.0),
    # [command] (eqs 20-21)
    _P("controller.theta_cmd", "command.theta_cmd_deg", "rad", math.radians(10.0), "commanded fin angle (file: deg)",
       scale=_DEG),
    _P("controller.ref.A_m", "command.A_m", "1/s", -6.0, "reference pole (Hurwitz: < 0)", high=0.0),
    _P("controller.ref.B_m", "command.B_m", "1/s", 6.0, "reference input gain"),
    _P("controller.ref.C_m", "command.C_m", "-", 1.0, "reference output gain"),
    _P("controller.cmd_values", "command.schedule_deg", "s, rad", (), "θ_cmd(t) piecewise linear [[t_s, deg], ...]",
       kind="pairs", scale=_DEG),
    # [simulation]
    _P("options.T", "simulation.T", "s", 10.0, "horizon", low=0.0),
    _P("options.n_save", "simulation.n_save", "-", 1001, "saved instants on [0, T]", kind="int", low=2),
    _P("options.rtol", "simulation.rtol", "-", None, "relative tolerance (default: the solver's)", low=0.0, high=1.0),
    _P("options.atol", "simulation.atol", "-", None, "absolute tolerance (default: the solver's)", low=0.0),
    _P("options.max_steps", "simulation.max_steps", "-", 100_000, "step budget", kind="int", low=1),
    _P("options.solver", "simulation.solver", "", "rosenbrock", "time integrator",
       kind="str", choices=("rosenbrock", "kvaerno5")),
    # [measurement] (the controller's Measurement)
    _P("controller.measurement.noise_theta", "measurement.noise_theta", "rad", 0.0, "θ noise std", low=0.0, low_open=False),
    _P("controller.measurement.noise_theta_dot", "measurement.noise_theta_dot", "rad/s", 0.0, "θ̇ noise std",
       low=0.0, low_open=False),
    _P("controller.measurement.seed", "measurement.noise_seed", "-", 0, "seed of the noise sequence", kind="int", low=0),
    _P("controller.measurement.dt", "measurement.noise_dt", "s", 1e-3, "noise sample spacing", low=0.0),
    _P("controller.measurement.delay", "measurement.delay", "s", 0.0, "measurement delay τ (Padé)", low=0.0, low_open=False),
    _P("controller.measurement.pade_order", "measurement.pade_order", "-", None,
       "order of the delay's Padé approximant (default: phase error ≤ 1° up to the plant's highest mode)",
       kind="int", low=1, high=32),  # 32: the roots of Q_n stay accurate (jaxfin._measurement)
)

BY_PATH: dict[str, Param] = {p.path: p for p in PARAMS}
BY_TOML: dict[str, Param] = {p.toml: p for p in PARAMS if p.toml is not None}
# The sweep's uncertain parameters by their `[uncertain]` name (the TOML key), in stream order.
UNCERTAIN: dict[str, Param] = {
    p.toml.split(".")[1]: p for p in sorted((p for p in PARAMS if p.uncertain is not None), key=lambda p: p.uncertain)
}
# The tuner's gains by name (`mu`, `Gamma`, `Gamma_p`, `nu0`).
TUNABLE: dict[str, Param] = {p.name: p for p in PARAMS if p.tunable}
# The co-design's variables by their TOML key (`beam.h_p`, `controller.mu`, ...).
DESIGNABLE: dict[str, Param] = {p.toml: p for p in PARAMS if p.designable}
# The calibration's parameters by their TOML key (`beam.E_b`, `aero.p_a`, ...).
CALIBRATABLE: dict[str, Param] = {p.toml: p for p in PARAMS if p.calibratable}
assert all(p.uncertain is not None for p in CALIBRATABLE.values())  # the posterior is an [uncertain] table
# The declarations of each module's fields, by the module's path (what `check_fields` walks).
_BY_OWNER: dict[str, tuple[Param, ...]] = {}
for _p in PARAMS:
    _BY_OWNER[_p.owner] = _BY_OWNER.get(_p.owner, ()) + (_p,)


def default(path: str) -> Any:
    """The declared default of the field at `path`."""
    return BY_PATH[path].default


def field(path: str, **kwargs):
    """`eqx.field` with the declared default (array leaves get the float64 converter;
    `static=True` for static fields)."""
    p = BY_PATH[path]
    if kwargs.get("static"):
        return eqx.field(default=p.default, **kwargs)
    kwargs.setdefault("converter", as_float)
    return eqx.field(default=p.default, **kwargs)


def check_fields(obj, owner: str) -> None:
    """Check every declared range and choice of the fields of `obj` mounted at `owner`
    (e.g. `"beam"`, `"controller.ref"`); the messages name the field path. Concrete values
    only (tracers pass: they were checked where they entered)."""
    for p in _BY_OWNER.get(owner, ()):
        if not hasattr(obj, p.name):
            continue
        v = getattr(obj, p.name)
        if v is None:
            continue
        if p.kind == "str":
            if isinstance(v, str):  # (options.solver holds the solver object itself)
                check_choice(p.path, v, p.choices)
        elif p.kind == "int":
            check_int(p.path, v, low=p.low, high=p.high)
        elif p.kind != "pairs" and not p.allow_inf:
            check_range(p.path, v, low=p.low, high=p.high, low_open=p.low_open, high_open=p.high_open)


def valid(params: dict[str, Any]):
    """True where every value of an `{uncertain name: value}` dict is finite and inside its
    declared range (traceable: for drawn samples inside `jit`/`vmap`)."""
    ok = jnp.asarray(True)
    for n, v in params.items():
        p = UNCERTAIN[n]
        good = jnp.isfinite(v)
        if p.low is not None:
            good &= (v > p.low) if p.low_open else (v >= p.low)
        if p.high is not None:
            good &= (v < p.high) if p.high_open else (v <= p.high)
        ok = ok & good
    return ok


def get(obj, path: str):
    """The value at the field path `path` of `obj` (None where a module on the way is None)."""
    for name in path.split("."):
        if obj is None:
            return None
        obj = getattr(obj, name)
    return obj
