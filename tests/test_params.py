"""The parameter registry (`jaxfin/_params.py`) is what the code enforces.

Each declared range is checked through the path users take (a scenario file): the value
just outside the range is refused with a message naming the file's key, and a closed bound
itself is accepted. The declared defaults are the defaults of the built objects, every
uncertain parameter lands at its declared field, and `docs/parameters.md` is the registry's.
"""

from __future__ import annotations

import math
import warnings

import jax.numpy as jnp
import numpy as np
import pytest

import jaxfin
from jaxfin._distributions import apply_parameters, parameters_valid
from jaxfin._io import scenario_from_dict
from jaxfin._params import BY_PATH, PARAMS, UNCERTAIN, get
from scripts import parameters_table

RANGED = [p for p in PARAMS if (p.low is not None or p.high is not None) and p.kind != "pairs"]
# amp_tau = 0 in a file means "no amplifier lag" (a documented file convention, not a range).
OUTSIDE = [(p, "low") for p in RANGED if p.low is not None and p.path != "controller.amp_tau"]
OUTSIDE += [(p, "high") for p in RANGED if p.high is not None]


def _outside(p, side):
    if p.kind == "int":
        return int(p.low) - 1 if side == "low" else int(p.high) + 1
    if side == "low":
        return p.low if p.low_open else p.low - 1e-9 * max(1.0, abs(p.low))
    return p.high if p.high_open else p.high + 1e-9 * max(1.0, abs(p.high))


def _file(p, value) -> dict:
    table, key = p.toml.split(".")
    return {table: {key: value}}


@pytest.mark.parametrize("p, side", OUTSIDE, ids=[f"{p.toml}-{s}" for p, s in OUTSIDE])
def test_value_outside_the_declared_range_is_refused_by_its_key(p, side):
    value = _outside(p, side)
    with pytest.raises(ValueError) as e:
        scenario_from_dict(_file(p, value), source="case.toml")
    msg = str(e.value)
    assert msg.startswith(f"{p.toml} = ") and msg.endswith("(in case.toml)"), msg


@pytest.mark.parametrize("p", [p for p in RANGED if p.low is not None and not p.low_open], ids=lambda p: p.toml)
def test_closed_bound_itself_is_accepted(p):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        sc = scenario_from_dict(_file(p, int(p.low) if p.kind == "int" else p.low))[0]
    assert np.all(np.asarray(get(sc, p.path), dtype=float) == p.low)


@pytest.mark.parametrize("p", [p for p in PARAMS if p.choices], ids=lambda p: p.toml)
def test_choice_outside_the_declared_ones_is_refused(p):
    with pytest.raises(ValueError, match=rf"^{p.toml} = 'nope' is invalid: must be one of"):
        scenario_from_dict(_file(p, "nope"), source="case.toml")


# The paper's case (Section IV; docs/model.md §1, §3, §6), written here from the paper, not
# from the registry: a default scenario must be it. J_f is not in the paper (the inferred value).
PAPER = {
    "beam.rho_b": 8300.0, "beam.rho_p": 7500.0, "beam.E_b": 70e9, "beam.E_p": 63e9, "beam.L": 0.140,
    "beam.b": 0.025, "beam.h_b": 0.5e-3, "beam.h_p": 0.127e-3, "beam.d31": 1.8e-10, "beam.J_f": 2.0e-4,
    "beam.zeta": 0.005, "beam.n_elements": 5, "alpha_deg": -10.0, "aero.m_a0": -0.005, "aero.p_a": 0.0263,
    "controller.mu": 0.5, "controller.Gamma": 5e6 * np.eye(3), "controller.Gamma_p": np.zeros((3, 3)),
    "controller.nu0": [-10.0, 0.0, 0.0], "controller.theta_cmd": math.radians(10.0), "controller.ref.A_m": -6.0,
    "controller.ref.B_m": 6.0, "controller.ref.C_m": 1.0, "options.T": 10.0,
}
# Everything beyond the paper is off by default (so that the defaults are the paper's law exactly).
OFF = {
    "controller.deadzone": 0.0, "controller.modification": "none", "controller.projection": "none",
    "controller.u_max": math.inf, "controller.anti_windup": "none", "controller.amp_lag": False,
    "controller.measurement": None, "controller.cmd_values": [], "maneuver": None,
}


@pytest.mark.parametrize("path", list(PAPER) + list(OFF))
def test_default_scenario_is_the_papers_case(path):
    want = {**PAPER, **OFF}[path]
    got = get(jaxfin.Scenario(), path)
    if want is None or isinstance(want, (str, bool)):
        assert got == want
    else:  # the aerodynamic point: the polynomial through the CFD points, evaluated at −10°
        np.testing.assert_allclose(np.asarray(got, dtype=float), np.asarray(want, dtype=float), rtol=1e-12, atol=1e-15)


def test_every_declared_default_is_in_force():
    """The registry's defaults (in its units) are what a default scenario and measurement hold."""
    sc, meas = jaxfin.Scenario(), jaxfin.Measurement()
    for p in PARAMS:
        if p.default is None or p.path == "options.solver":
            continue
        got = getattr(meas, p.name) if p.path.startswith("controller.measurement.") else get(sc, p.path)
        want = np.asarray(p.default, dtype=float) if not isinstance(p.default, str) else p.default
        if isinstance(want, str):
            assert got == want, p.path
        else:  # a scalar gain is stored as Γ·I₃, a scalar vector entry broadcast
            want = want * np.eye(3) if np.shape(got) == (3, 3) and want.ndim == 0 else np.broadcast_to(want, np.shape(got))
            np.testing.assert_array_equal(want, np.asarray(got, dtype=float), err_msg=p.path)
    assert jaxfin._io.solver_name(sc.options.solver) == BY_PATH["options.solver"].default


@pytest.mark.parametrize("name", list(UNCERTAIN))
def test_uncertain_parameter_lands_at_its_field(name):
    p = UNCERTAIN[name]
    sc = jaxfin.Scenario()
    x0 = float(np.asarray(get(sc, p.path)).reshape(-1)[0])
    new = x0 * 1.01 + 1e-3
    out = apply_parameters(sc, {name: jnp.asarray(new)})
    assert float(np.asarray(get(out, p.path)).reshape(-1)[0]) == pytest.approx(new, rel=1e-15)
    if name == "alpha_deg":  # the aerodynamic point follows α through the polynomial
        point = sc.aero_poly(new)
        assert float(out.aero.p_a) == pytest.approx(float(point.p_a), rel=1e-15)


@pytest.mark.parametrize("name", list(UNCERTAIN))
def test_traceable_validity_matches_the_file_check(name):
    """`parameters_valid` (for drawn samples, inside jit) refuses what the file check refuses."""
    p = UNCERTAIN[name]
    bad = [_outside(p, s) for s in ("low", "high") if (p.low if s == "low" else p.high) is not None]
    for v in bad + [math.nan, math.inf]:
        assert not bool(parameters_valid({name: jnp.asarray(float(v))})), (name, v)
    assert bool(parameters_valid({name: jnp.asarray(float(np.asarray(get(jaxfin.Scenario(), p.path)).reshape(-1)[0]))}))


def test_parameters_doc_is_generated_from_the_registry():
    assert parameters_table.DOC.read_text() == parameters_table.render(), "run python -m scripts.parameters_table"


def test_every_file_key_is_declared_once():
    keys = [p.toml for p in PARAMS]
    paths = [p.path for p in PARAMS]
    assert len(set(keys)) == len(keys) and len(set(paths)) == len(paths)
    assert sorted(jaxfin._io.SCHEMA) == sorted({k.split(".")[0] for k in keys})
