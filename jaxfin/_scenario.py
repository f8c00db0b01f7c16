"""A scenario: every parameter of one run, and the one-way pipeline that simulates it.

parameters → beam (`Beam.assemble`) → modal model (`modal_model`) → closed loop
(`ClosedLoop`) → solution (`simulate`) → metrics (`compute_metrics`).
"""

from __future__ import annotations

import dataclasses
import inspect
import math

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._aero import AeroPoint, AeroPolynomial
from ._beam import Beam
from ._closed_loop import ClosedLoop, Maneuver, Solution, make_solution
from ._control import CGTController
from ._modal import ModalModel, SPRCertificate, modal_model, spr_certificate
from ._params import check_fields, default, field
from ._solver import AbstractSolver, DiffraxSolver, RosenbrockSolver
from ._state_space import StateSpace


class SimulationOptions(eqx.Module):
    """How to integrate (all static: they fix shapes and compiled code).

    **Fields:**
    - `T`: horizon [s] (paper: 10).
    - `n_save`: number of saved instants on the uniform grid [0, T] (≥ 2).
    - `rtol`, `atol`: step-size controller tolerances (atol in the mixed state units);
      None (default): the solver's own defaults, chosen to meet the accuracy standard.
    - `max_steps`: step budget; exhausting it is a per-solve result code, not an exception.
    - `solver`: the time integrator (the seam of `jaxfin/_solver`).
    """

    T: float = field("options.T", static=True)
    n_save: int = field("options.n_save", static=True)
    rtol: float | None = field("options.rtol", static=True)
    atol: float | None = field("options.atol", static=True)
    max_steps: int = field("options.max_steps", static=True)
    solver: AbstractSolver = eqx.field(default_factory=RosenbrockSolver)

    def __check_init__(self):
        check_fields(self, "options")  # the declared ranges (_params)

    @property
    def tolerances(self) -> tuple[float, float]:
        """(rtol, atol): the values given here, else the solver's own defaults (each solver
        knows what meets the accuracy standard for its method)."""
        rtol = self.solver.rtol if self.rtol is None else self.rtol
        atol = self.solver.atol if self.atol is None else self.atol
        return rtol, atol

    @property
    def ts(self) -> np.ndarray:
        """The save grid, uniform on [0, T] (concrete numpy: solvers size their work by it)."""
        return np.linspace(0.0, self.T, self.n_save)


# The certificates' re-simulation (`jaxfin worst-case`, `jaxfin codesign`): an independent
# solver (diffrax Kvaerno5, not the default RODAS4) at tight tolerances. Converged: on the
# co-design example's validation samples it agrees with rtol 1e-10 / atol 1e-12 to 7e-11
# relative in ISE θ and in peak |u| (the default RODAS4 to 1e-7).
TIGHT = {"rtol": 1e-8, "atol": 1e-10}


def tight_options(options: SimulationOptions) -> SimulationOptions:
    """`options` (same T, save grid and step budget) with the certificates' solver:
    `DiffraxSolver()` (Kvaerno5) at the `TIGHT` tolerances."""
    return SimulationOptions(T=options.T, n_save=options.n_save, max_steps=options.max_steps, solver=DiffraxSolver(),
                             **TIGHT)


class Scenario(eqx.Module):
    """One simulation: structure, aerodynamics, controller, command and options.

    Defaults reproduce the paper's Section IV case at α = −10°. `aero` is the aerodynamic
    point actually simulated; `Scenario.paper(alpha_deg)` and the scenario files derive it
    from `aero_poly` at `alpha_deg` unless m_a0 / p_a are given directly.

    **Fields:** `beam`, `alpha_deg` [deg], `aero_poly`, `aero`, `controller`, `options`,
    `maneuver` (a `Maneuver` α(t), simulated in the modal basis of `alpha_deg`; None: constant α).
    """

    beam: Beam = eqx.field(default_factory=Beam)
    alpha_deg: Float[Array, ""] = field("alpha_deg")
    # Factories, not instances: a default instance would create jax arrays when the module
    # is imported, which initializes the backend before `jax.distributed.initialize` can run.
    aero_poly: AeroPolynomial = eqx.field(default_factory=AeroPolynomial)
    aero: AeroPoint = eqx.field(default_factory=lambda: AeroPolynomial()(default("alpha_deg")))
    controller: CGTController = eqx.field(default_factory=CGTController)
    options: SimulationOptions = eqx.field(default_factory=SimulationOptions)
    maneuver: Maneuver | None = None

    def __check_init__(self):
        check_fields(self, "")

    @classmethod
    def paper(cls, alpha_deg: float | None = None, theta_cmd_deg: float | None = None, **options) -> "Scenario":
        """The paper's case (Section IV-A) at one angle of attack (default −10°) and command
        (default 10°)."""
        poly = AeroPolynomial()
        alpha = default("alpha_deg") if alpha_deg is None else alpha_deg
        ctrl = CGTController() if theta_cmd_deg is None else CGTController(theta_cmd=math.radians(theta_cmd_deg))
        return cls(alpha_deg=alpha, aero_poly=poly, aero=poly(alpha), controller=ctrl, options=SimulationOptions(**options))

    def replace(self, **options) -> "Scenario":
        """This scenario with some of its static simulation options changed, validated like
        the file's [simulation] table: `T` [s], `n_save`, `rtol`, `atol`, `max_steps`,
        `solver`. (`eqx.tree_at` cannot change them: a static field is not a leaf.) A
        measurement model's noise is redrawn for a new horizon `T` (the same seed: the same
        noise up to the shorter of the two horizons).

        ```python
        short = Scenario.paper().replace(T=2.0, n_save=401)
        ```
        """
        names = [f.name for f in dataclasses.fields(SimulationOptions)]
        for k, v in options.items():
            if k not in names:
                raise TypeError(f"Scenario.replace({k}=...) is invalid: the static options are {', '.join(names)} "
                                "(change array parameters with eqx.tree_at)")
            if k == "solver":
                if not isinstance(v, AbstractSolver):
                    raise TypeError(f"options.solver = {v!r} is invalid: must be a jaxfin solver (an AbstractSolver, "
                                    "e.g. RosenbrockSolver() or DiffraxSolver())")
            elif not (v is None and k in ("rtol", "atol")) and (isinstance(v, bool) or not isinstance(v, (int, float, np.number))):
                raise TypeError(f"options.{k} = {v!r} is invalid: must be a number"
                                + (" or None (the solver's default)" if k in ("rtol", "atol") else ""))
            if k in ("n_save", "max_steps") and float(v).is_integer():
                options[k] = int(v)  # a fraction stays as given: the range check names it
            elif k not in ("solver", "n_save", "max_steps") and v is not None:
                options[k] = float(v)
        sc = dataclasses.replace(self, options=dataclasses.replace(self.options, **options))  # checked (__check_init__)
        m = sc.controller.measurement
        if m is not None and m.horizon != sc.options.T:
            # The noise sequence is drawn for the horizon (`Measurement`): rebuild it from its own
            # settings (the constructor's arguments that are fields, read back from the module; the
            # Padé order is a field already resolved, so an argument that only chooses it is not).
            kw = {n: getattr(m, n) for n in inspect.signature(type(m).__init__).parameters
                  if n not in ("self", "horizon") and n in {f.name for f in dataclasses.fields(m)}}
            m = type(m)(**kw, horizon=sc.options.T)
            sc = dataclasses.replace(sc, controller=dataclasses.replace(sc.controller, measurement=m))
        return sc

    def modal(self) -> ModalModel:
        """beam → FE → modal model (eqs 12-19)."""
        return modal_model(self.beam.assemble(), self.aero, self.beam.zeta)

    def spr(self) -> SPRCertificate:
        return spr_certificate(self.modal(), self.controller.mu)

    def state_space(self) -> StateSpace:
        """The plant as a linear system with the controller's μ (`ModalModel.state_space`,
        docs/model.md §11): `self.modal().state_space(self.controller.mu)`."""
        return self.modal().state_space(self.controller.mu)

    def closed_loop(self, plant: ModalModel | None = None) -> ClosedLoop:
        """The closed loop; `plant` is this scenario's `modal()` when already computed."""
        plant = self.modal() if plant is None else plant
        if self.maneuver is None:
            return ClosedLoop(plant=plant, controller=self.controller)
        # The maneuver's Δm_a0, Δp_a are taken from the modal basis of `alpha_deg` (also when a
        # sweep changed it) in this scenario's polynomial (see `Maneuver`).
        return ClosedLoop(plant=plant, controller=self.controller, maneuver=self.maneuver, alpha_deg=self.alpha_deg,
                          aero_poly=self.aero_poly)


@eqx.filter_jit
def simulate(scenario: Scenario) -> Solution:
    """Simulate one scenario on its save grid. Pure and jittable; `vmap` it for batches.

    Numerical failure does not raise: see `Solution.result` / `Solution.ok`.
    """
    cl = scenario.closed_loop()
    opts = scenario.options
    ts = opts.ts
    rtol, atol = opts.tolerances
    raw = opts.solver.solve(cl, cl.init(), ts, rtol=rtol, atol=atol, max_steps=opts.max_steps)
    return make_solution(cl, jnp.asarray(ts), raw.ys, raw.result, raw.num_steps, raw.num_rejected, raw.t_stop, raw.y_stop)
