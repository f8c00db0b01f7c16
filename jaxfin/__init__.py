"""jaxfin: a differentiable JAX simulator of a piezoelectric smart projectile fin under
CGT model reference adaptive control (Mani, Singh, Parimi, Yim, Trabia)."""

import jax as _jax

# float64 everywhere: the model spans 1e-10 m/V to 1e10 Pa and is stiff. This must run
# before any jaxfin array is created (module-level defaults below create arrays).
_jax.config.update("jax_enable_x64", True)

from ._aero import AeroPoint as AeroPoint, AeroPolynomial as AeroPolynomial
from ._beam import Beam as Beam, FEModel as FEModel, SectionProperties as SectionProperties
from ._closed_loop import ClosedLoop as ClosedLoop, Maneuver as Maneuver, Solution as Solution
from ._control import CGTController as CGTController, ReferenceModel as ReferenceModel
from ._measurement import Measurement as Measurement
from ._schedule import piecewise_linear as piecewise_linear
from ._metrics import Metrics as Metrics, compute_metrics as compute_metrics
from ._online import OnlineResult as OnlineResult, forward_mode as forward_mode, simulate_metrics as simulate_metrics
from ._ensemble_metrics import simulate_metrics_batch as simulate_metrics_batch
from ._modal import (
    ModalModel as ModalModel,
    SPRCertificate as SPRCertificate,
    modal_model as modal_model,
    spr_certificate as spr_certificate,
)
from ._state_space import StateSpace as StateSpace
from ._scenario import Scenario as Scenario, SimulationOptions as SimulationOptions, simulate as simulate
from ._solver import AbstractSolver as AbstractSolver, DiffraxSolver as DiffraxSolver
from ._solver import RosenbrockSolver as RosenbrockSolver, StructuredRodas4 as StructuredRodas4
from ._tune import TuneConfig as TuneConfig, Tuner as Tuner, TuningRun as TuningRun, run_tuning as run_tuning
from ._codesign import CodesignRun as CodesignRun, ParetoRun as ParetoRun, codesign as codesign, pareto as pareto
from ._calibrate import CalibrationRun as CalibrationRun, calibrate as calibrate
from ._validate import IgnoredTablesWarning as IgnoredTablesWarning, JaxfinWarning as JaxfinWarning
from ._distributions import (
    UncertainSpec as UncertainSpec,
    apply_parameters as apply_parameters,
    parse_uncertain as parse_uncertain,
    sample_parameters as sample_parameters,
)
from ._sweep import SweepResult as SweepResult, SweepView as SweepView, sweep as sweep
from ._io import read_scenario as load_scenario
from ._results import (
    CaseTable as CaseTable,
    SimulateOutput as SimulateOutput,
    TuneOutput as TuneOutput,
    load as load,
)
from ._sensitivity import SensitivityResult as SensitivityResult, sensitivity as sensitivity
from ._worst_case import WorstCaseResult as WorstCaseResult, worst_case as worst_case
from ._frequency import (
    EnsembleResponse as EnsembleResponse,
    FrozenLoop as FrozenLoop,
    Margins as Margins,
    ModeShapes as ModeShapes,
    PlantResponse as PlantResponse,
    ensemble_response as ensemble_response,
    frequency_grid as frequency_grid,
    frequency_response as frequency_response,
    frozen_loop as frozen_loop,
    mode_shapes as mode_shapes,
    plant_response as plant_response,
    stability_margins as stability_margins,
    write_state_space as write_state_space,
)

from ._version import __version__ as __version__
