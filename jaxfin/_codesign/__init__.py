"""Structure–control co-design by gradient: the beam's and piezo layer's dimensions and the
CGT gains optimized together over an uncertain ensemble, under SPR, voltage, electric-field
(and optional mass / first-frequency) limits. docs/codesign.md has the full description.

**Problem.** Design variables x (a `[design]` table of registry keys with `designable` role,
`jaxfin._params.DESIGNABLE`, each with a box [low, high]) are mapped from box coordinates
z ∈ [0, 1]^d (linear, or logarithmic for ranges of a decade or more). For a training
ensemble s_1..s_N (the sweep's `[uncertain]` stream; validation from disjoint indices, as
the tuner does):

    minimize (or maximize)  F(x) = mean_i f(x, s_i)  or  quantile_q f(x, s_i)
    subject to              c_j(x) = worst_i c_j(x, s_i)  within its limit, for each j:
      spr_margin  min_i (μ*_i − μ) ≥ m           μ*_i = min_k 2ζ_kω_k (eq 28), always on
      peak_voltage max_i peak|u|_i ≤ u_max        [V]
      field        max_i max(peak|u|_i, |u_s,i|) / h_p,i ≤ E_max [V/m], u_s the static
                   voltage that holds the command (`problem.static_voltage`; E_max:
                   [codesign] field_max, else the registry's beam.field_max; inf: off)
      mass         b·L·(ρ_b h_b + ρ_p h_p) ≤ mass_max [kg];  omega1  min_i ω_1,i ≥ omega1_min

f is any scalar metric of a run (`jaxfin.Metrics`, from `simulate_metrics`: the online
path, whose peak |u| is the maximum over the dense output's Lobatto nodes, never a save
grid) or a structural quantity (mass, ω_1, μ*). Each constraint is normalized,
g_j = ±(c_j − limit)/scale ≤ 0 (scale: the limit; for SPR the initial mean μ*).

**Method: augmented Lagrangian (Powell–Hestenes–Rockafellar) with projected optax steps.**

    L(z; λ, ρ) = ±F/|F_0| + Σ_j [ (ρ/2)·max(0, g_j + λ_j/ρ)² − λ_j²/(2ρ) ]

with g_j shifted by the `backoff` slack (the training set must keep 5 % of each limit, so
that unseen samples have room). One optax step (Adam by default, cosine-decayed learning
rate) on L per iteration, projected back onto the box; every
`dual_every` steps λ_j ← max(0, λ_j + ρ g_j), and ρ ← min(ρ·rho_growth, rho_max) when the
worst violation did not halve since the last multiplier update. The returned design is the
best training-feasible iterate (else the least violating one); it is then re-evaluated on
the validation set and, with the initial design, re-simulated there by diffrax Kvaerno5 at
tight tolerances (`certificate`); `feasible` needs both. A uniform random search with the
optimizer's number of closed-loop solves is reported beside it (`baseline`).

**Derivatives.** Forward mode, as the tuner: for each sample one `jax.jvp` per design
variable, batched with `vmap`, through the FE assembly, the Cholesky-reduced `eigh`, the
closed loop and the online metrics (`RosenbrockSolver` forward mode); the ensemble
statistics (mean, quantile, worst-sample max/min) are then differentiated in reverse mode
with respect to the per-sample quantities and contracted with the sample Jacobians. The
max over samples, the min over modes in μ* and the max over nodes in peak |u| use their
exact subgradients (the arg-max's derivative; JAX splits it equally at exact ties).
The eigenproblem is `jaxfin._modal.eigh`, jax's derivative where eigenvalues are distinct
and a finite one (the degenerate-perturbation choice) at a repeated eigenvalue; a beam
clamped at one end with a tip inertia has simple eigenvalues (a Sturm–Liouville problem):
over the designable ranges the smallest relative gap of ω_i² is 0.40 (docs/codesign.md), so
modes do not cross here, and `tests/test_eigh.py` makes two modes of a synthetic FE model
cross to check the guard.

**Failures.** A sample whose solve fails or whose values/derivatives are not finite is
masked out of the step (`where` on values and tangents) and counted per step; at the end,
failed or SPR-uncertifiable validation samples are listed and make `feasible` false.

Modules: `config` (`BoxedParameter`, `CodesignConfig`, parsers, defaults), `problem`
(design ↔ scenario, per-sample quantities, objective, constraints, the Lagrangian),
`optimizer` (`Codesigner`: the compiled step and evaluations), `report` (objective,
constraints and feasibility of an evaluated ensemble), `certificate` (the tight Kvaerno5
re-simulation), `baseline` (the random search), `run` (`run_codesign`, `codesign`),
`result` (`CodesignRun`), `pareto` (the Pareto study over one limit,
warm-started from the tightest limit to the loosest: `ParetoConfig`, `run_pareto`,
`pareto`, `ParetoRun`), `outputs` and `pareto_outputs` (files of `jaxfin codesign` and of
its `--pareto` study; imported only by the CLI, as they load matplotlib).
"""

from .config import (
    DEFAULT_CODESIGN as DEFAULT_CODESIGN,
    DEFAULT_DESIGN as DEFAULT_DESIGN,
    DEFAULT_THETA_CMD_DEG as DEFAULT_THETA_CMD_DEG,
    DESIGN_OBJECTIVES as DESIGN_OBJECTIVES,
    CodesignConfig as CodesignConfig,
    codesign_config_from_dict as codesign_config_from_dict,
)
from .._study.param_box import (
    BoxedParameter as BoxedParameter,
    apply_values as apply_values,
    from_unit_box as from_unit_box,
    parse_param_box as parse_param_box,
)
from .optimizer import TRACES as TRACES, Codesigner as Codesigner, Evaluation as Evaluation, DesignStepInfo as DesignStepInfo
from .problem import (
    Q_NAMES as Q_NAMES,
    Constraint as Constraint,
    augmented_lagrangian as augmented_lagrangian,
    constraint_value as constraint_value,
    masked_quantile as masked_quantile,
    mass_of as mass_of,
    objective_value as objective_value,
    DesignSpec as DesignSpec,
    sample_quantities as sample_quantities,
)
from .result import CodesignRun as CodesignRun, CodesignTrajectories as CodesignTrajectories
from .run import codesign as codesign, run_codesign as run_codesign
from .pareto import (
    LIMITS as LIMITS,
    ParetoConfig as ParetoConfig,
    ParetoPoint as ParetoPoint,
    ParetoRun as ParetoRun,
    pareto_config_from_dict as pareto_config_from_dict,
    parse_pareto_flag as parse_pareto_flag,
    run_pareto as run_pareto,
)
# The function shadows the submodule as an attribute: `from jaxfin._codesign.pareto import …` still reaches
# the module (sys.modules["jaxfin._codesign.pareto"]).
from .pareto import pareto as pareto
