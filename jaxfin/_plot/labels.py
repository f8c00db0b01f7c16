"""Numbers with units, as the figures print them in titles, legends and tick labels.

A parameter's unit is its declaration's (`jaxfin._params`, the registry); a metric's is
`jaxfin._metrics.METRIC_UNITS` (the units of `jaxfin.Metrics` and of the SPR certificate). Values of
the simple SI units get an SI prefix (`E_b = 59.5 GPa`, `h_p = 127 µm`); compound units
(`kg/m³`, `N·m/rad`) are printed as they are, with the number in `%.3g`.
"""

from __future__ import annotations

import math

from .._metrics import METRIC_UNITS
from .._params import BY_PATH, UNCERTAIN

# The units of a co-design objective: a scalar metric's, or a structural quantity's (mass,
# ω_1; μ* is a metric). Declared here, below the studies, so that the figures and the study share it.
OBJECTIVE_UNITS = {**METRIC_UNITS, "mass": "kg", "omega1": "rad/s"}


# The units that take an SI prefix; the prefixes, by power of 1000.
_PREFIXABLE = ("Pa", "m", "V", "s", "N·m", "m/V", "V/m")
_PREFIXES = {-4: "p", -3: "n", -2: "µ", -1: "m", 0: "", 1: "k", 2: "M", 3: "G", 4: "T"}


def _num(v: float, digits: int) -> str:
    """`v` rounded to `digits` significant digits, without an exponent below 10⁶."""
    return f"{float(f'{v:.{digits}g}'):g}"


def quantity(value: float, unit: str, digits: int = 3) -> str:
    """`value` in `unit` to `digits` significant digits, e.g. `quantity(5.95e10, "Pa") ==
    "59.5 GPa"`, `quantity(-9.2, "deg") == "-9.2°"`; NaN as "n/a"."""
    v = float(value)
    if not math.isfinite(v):
        return "n/a" if math.isnan(v) else f"{v} {unit}".rstrip()
    if unit == "deg":
        return f"{_num(v, digits)}°"
    if unit in ("", "-"):
        return f"{_num(v, digits)}"
    if unit == "%":
        return f"{_num(v, digits)} %"
    if unit in _PREFIXABLE and v != 0.0:
        scale, prefixed = si_unit(v, unit)
        return f"{_num(v / scale, digits)} {prefixed}"
    return f"{_num(v, digits)} {unit}"


def si_unit(value: float, unit: str) -> tuple[float, str]:
    """(scale, prefixed unit) for showing numbers of the size of `value` in `unit`:
    `si_unit(7e10, "Pa") == (1e9, "GPa")`; (1, unit) for a unit without prefixes, for 0 or
    a non-finite value."""
    v = float(value)
    if unit not in _PREFIXABLE or v == 0.0 or not math.isfinite(v):
        return 1.0, unit
    k = max(min(math.floor(math.log10(abs(v)) / 3), 4), -4)
    if unit == "m" and k > 0:  # km is not a fin length
        k = 0
    return 1000.0**k, f"{_PREFIXES[k]}{unit}"


def param_unit(name: str) -> str:
    """The unit of an uncertain parameter (its `[uncertain]` name) or of a field path."""
    p = UNCERTAIN.get(name) or BY_PATH.get(name)
    if p is None:
        raise KeyError(f"{name!r} is not a declared parameter (jaxfin._params)")
    return p.unit


def param_text(name: str, value: float, digits: int = 3) -> str:
    """`"E_b = 59.5 GPa"`: an uncertain parameter (or a field path) with its declared unit."""
    return f"{name} = {quantity(value, param_unit(name), digits)}"


def metric_text(name: str, value: float, digits: int = 3) -> str:
    """`"peak_voltage = 1.22 kV"`: a metric with its unit (`METRIC_UNITS`)."""
    return f"{name} = {quantity(value, METRIC_UNITS.get(name, '-'), digits)}"


def metric_label(name: str) -> str:
    """An axis label: `"peak_voltage [V]"` (`"[-]"` for a dimensionless metric)."""
    unit = METRIC_UNITS.get(name) or "-"
    return f"{name} [{'°' if unit == 'deg' else unit}]"
