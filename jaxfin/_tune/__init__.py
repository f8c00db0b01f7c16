"""Gradient-based tuning of the CGT gains μ and Γ (optionally ν̂(0), Γ_p) over an uncertain
ensemble, by differentiating through the ODE solve (optax).

The loss, for a batch of scenarios s_1..s_N (same distributions as the sweep):

    L(p) = mean_{i ok} [ w_e·E_i(p)/E_0 + w_u·U_i(p)/U_0 ] + w_spr·P(p)

- E_i: ∫(θ − θ_cmd)² dt (objective `"command"`) or ∫(θ − θ_ref)² dt (objective
  `"reference"`, the tracking error of the reference angle trajectory; the natural target of
  the `"angle"` reading, docs/model.md §6), up to the horizon T.
- U_i: ∫u² dt (`voltage = "ise_u"`) or the peak voltage max_t |u(t)| (`voltage = "peak"`).
  Every term is a property of the continuous solution, accumulated inside the time loop
  (`jaxfin.simulate_metrics`: Lobatto quadrature on each step, the maximum over each step's
  nodes), never of a save grid: a spike between two saved instants counts in full.
- E_0, U_0: the ensemble means at the initial parameters, so the weights are dimensionless.
- P: the SPR penalty (eqs 24-28, docs/model.md §5). With g_i = μ/(μ*_i(1 − margin)) − 1 it is
  τ·softplus(smoothmax_i(g_i)/τ) where smoothmax is τ·logsumexp(·/τ) ≥ max: a smooth hinge
  on the worst sample, so the condition is enforced for every sample, not on average.

Parameterization (raw, unconstrained → user units):
- μ = μ_max·sigmoid(a), μ_max = min_i μ*_i·(1 − margin) over the training ensemble (a fixed
  ensemble is then SPR by construction; with fresh samples the penalty covers new ones).
- Γ = diag(exp(l)) with l ∈ R³ (`gamma = "diagonal"`) or Γ = exp(l)·I (`"scalar"`), or fixed.
- ν̂(0) = ν̂(0)_init + nu0_scale·n (optional); Γ_p = exp(l_p)·I (optional, needs Γ_p > 0).

Failed samples: a sample whose solve did not succeed (diffrax `throw=False` result code) or
whose loss or per-sample gradient is not finite is dropped from the mean by a mask (its
gradient is zeroed with `where` on the gradient itself, so NaNs cannot leak) and counted
in `TuneStepInfo.n_failed`.

Devices and processes: with more than one device (`jax.devices()`: all local devices, and
after `jax.distributed.initialize` those of every process) the ensembles are padded to a
multiple of the device count (padding masked out) and sharded over a 1-D mesh. Each device
evaluates its own shard (one jitted dispatch per device, no collective inside the solve);
forward results are all-gathered; for a step each device sums its samples' masked losses
and gradients, then one `shard_map` `psum`s the sums and all-gathers the per-sample μ* for
the SPR penalty (`reduce_over_mesh`), so every process applies the same update, equal to
the one-device step up to rounding. (The solves stay outside `shard_map`: see
`reduce_over_mesh` for the equinox limitation; lineax ≤ 0.1.1 fails there too.)

Gradients use the solver's adjoint: `DiffraxSolver` defaults to diffrax's
`RecursiveCheckpointAdjoint` (discretise-then-optimise, exact gradients of the discrete
solve), which is what the finite-difference test checks.

Modules: `config` (`TuneConfig`, the `[tune]` parser, the default ensemble), `ensemble`
(batched scenarios, the sweep's sample stream), `params` (the parameterization), `loss`
(terms, penalty, masking, gradient, mesh reduction), `tuner` (`Tuner`), `run`
(`run_tuning`), `result` (`TuningRun`, what it returns) and `outputs` (the files of
`jaxfin tune`; imported only by the CLI, as it loads matplotlib).
"""

from .config import (
    GAMMA_MODES as GAMMA_MODES,
    TRACKING_OBJECTIVES as TRACKING_OBJECTIVES,
    VOLTAGE_TERMS as VOLTAGE_TERMS,
    TuneConfig as TuneConfig,
    tune_config_from_dict as tune_config_from_dict,
    with_tuning_options as with_tuning_options,
)
from .._study.optim import OPTIMIZERS as OPTIMIZERS
from .._study.scenarios import (
    CALIB_OFFSET as CALIB_OFFSET,
    DEFAULT_TUNING_UNCERTAIN as DEFAULT_TUNING_UNCERTAIN,
    VAL_OFFSET as VAL_OFFSET,
    batch_size as batch_size,
    index_batch as index_batch,
    sample_ensemble as sample_ensemble,
    stack_scenarios as stack_scenarios,
)
from .loss import (
    SampleTerms as SampleTerms,
    TuneStepInfo as TuneStepInfo,
    combine as combine,
    loss_and_grad as loss_and_grad,
    masked_mean as masked_mean,
    mu_star_and_certifiable as mu_star_and_certifiable,
    reduce_over_mesh as reduce_over_mesh,
    sample_terms as sample_terms,
    spr_penalty as spr_penalty,
    value_and_grad_forward as value_and_grad_forward,
)
from .params import (
    Constants as Constants,
    apply_gains as apply_gains,
    gains_to_user as gains_to_user,
    params_for_gains as params_for_gains,
    params_to_gains as params_to_gains,
)
from .result import TuneTiming as TuneTiming, TuneTrajectories as TuneTrajectories, TuningRun as TuningRun
from .run import run_tuning as run_tuning
from .tuner import EnsembleEval as EnsembleEval, Tuner as Tuner
