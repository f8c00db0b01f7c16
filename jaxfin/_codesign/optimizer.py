"""`Codesigner`: the compiled step (forward-mode derivatives of every sample, the augmented
Lagrangian, a projected optax update) and the forward ensemble evaluation (package doc).

The two programs are module-level `eqx.filter_jit` functions of a static `DesignSpec` and array
arguments (design, bounds, limits, multipliers, ensemble), so every `Codesigner` with the
same structure (design keys and scales, objective, constraint names, optimizer, ensemble
size, mesh, horizon) shares one compilation of each: a new box, new limits, a new start or
a new ensemble never recompile."""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from .._study import spr_box as _spr_box
from .._distributions import apply_parameters, parse_uncertain
from .._study.spr_box import BoxMuStar, search_mu_star
from .._scenario import Scenario, SimulationOptions
from .._study.scenarios import DEFAULT_TUNING_UNCERTAIN, VAL_OFFSET, stack_scenarios, valid_samples
from .._study.optim import make_optimizer, value_and_jacfwd
from .._study.param_box import Box, BoxedParameter, apply_values, box_of, from_unit_box
from .config import CodesignConfig
from .problem import (
    Constraint,
    Limits,
    DesignSpec,
    Terms,
    augmented_lagrangian,
    box_points_mu_star,
    constraints_of,
    limits_of,
    sample_quantities,
    spec_of,
    with_box_points,
)

N_BOX_POINTS = 2  # box points of the SPR constraint in the step (the last two searches' answers)

# Traces of the step and of the forward evaluation (a Python side effect runs only while
# tracing): a test asserts that nothing recompiles between steps or between runs.
TRACES = {"step": 0, "forward": 0, "candidates": 0}


class Evaluation(NamedTuple):
    """Per-sample results of an ensemble at one design (leading axis: samples)."""

    Q: jax.Array  # (n, len(Q_NAMES)) see problem.Q_NAMES
    ok: jax.Array  # (n,) solve succeeded, values finite
    certifiable: jax.Array  # (n,) stable and every c0i·b1i > 0
    theta: jax.Array  # (n, n_traj) [rad]
    u: jax.Array  # (n, n_traj) [V]


class DesignStepInfo(NamedTuple):
    terms: Terms  # at the design before the update
    grad: jax.Array  # (d,) ∂L/∂z
    Q: jax.Array  # (n, n_q) per-sample quantities (failed samples: 0)
    dQ: jax.Array  # (n, n_q, d) their derivatives w.r.t. z (failed samples: 0)
    ok: jax.Array  # (n,)
    n_failed: jax.Array  # () training samples dropped by the mask
    n_uncertifiable: jax.Array  # ()


@eqx.filter_jit
def _step(z, opt_state, lam, rho, f0, batch, spr: Scenario, box: Box, lim: Limits, spec: DesignSpec, optimizer):
    TRACES["step"] += 1

    def one(sc):
        q, dq, aux = value_and_jacfwd(lambda zz: sample_quantities(zz, sc, spec, box), z)  # (n_q,), (d, n_q)
        return q, dq.T, aux

    Q, dQ, (ok, cert, _, _) = eqx.filter_vmap(one)(batch)
    # The SPR constraint at the box points too (one eigensolve per point, its d tangents).
    mu_box, dmu_box, _ = value_and_jacfwd(lambda zz: (box_points_mu_star(zz, spr, spec, box), None), z)
    Q, dQ = with_box_points(Q, mu_box, dQ, dmu_box)
    ok = ok & jnp.all(jnp.isfinite(dQ), axis=(1, 2))
    Q = jnp.where(ok[:, None], Q, 0.0)  # `where` on the values: a failed sample's NaN cannot leak
    dQ = jnp.where(ok[:, None, None], dQ, 0.0)
    lagrangian = lambda QQ: augmented_lagrangian(QQ, ok, lam, rho, f0, spec, lim)
    terms = lagrangian(Q)
    dL_dQ = jax.grad(lambda QQ: lagrangian(QQ).lagrangian)(Q)
    grad = jnp.einsum("nq,nqd->d", dL_dQ, dQ)  # chain rule through the ensemble statistics
    updates, opt_state = optimizer.update(grad, opt_state, z)
    z_new = jnp.clip(optax.apply_updates(z, updates), 0.0, 1.0)  # projection onto the box
    info = DesignStepInfo(terms=terms, grad=grad, Q=Q, dQ=dQ, ok=ok, n_failed=jnp.sum(~ok), n_uncertifiable=jnp.sum(~cert))
    return z_new, opt_state, info


@eqx.filter_jit
def _forward(z, batch, spr: Scenario, box: Box, spec: DesignSpec) -> Evaluation:
    TRACES["forward"] += 1
    Q, (ok, cert, theta, u) = eqx.filter_vmap(lambda sc: sample_quantities(z, sc, spec, box))(batch)
    Q = with_box_points(Q, box_points_mu_star(z, spr, spec, box))
    return Evaluation(Q=Q, ok=ok, certifiable=cert, theta=theta, u=u)


class CandidateTerms(NamedTuple):
    """The training terms of a batch of designs (leading axis: designs), as the step's."""

    objective: jax.Array  # (m,) ensemble objective, user units
    values: jax.Array  # (m, n_c) constraint values, their units
    g: jax.Array  # (m, n_c) normalized violations plus the back-off (≤ 0: holds with the slack)
    n_failed: jax.Array  # (m,) samples whose solve failed or was not finite


@eqx.filter_jit
def _forward_candidates(Z, batch, spr: Scenario, box: Box, lim: Limits, spec: DesignSpec) -> CandidateTerms:
    """The objective and constraints of m designs Z (m, d) over one ensemble: one forward solve
    per (design, sample), every pair in one batched program (vmap over designs of vmap over
    samples)."""
    TRACES["candidates"] += 1
    zeros = jnp.zeros(len(spec.constraints))

    def one(z):
        Q, (ok, _, _, _) = eqx.filter_vmap(lambda sc: sample_quantities(z, sc, spec, box))(batch)
        Q = jnp.where(ok[:, None], with_box_points(Q, box_points_mu_star(z, spr, spec, box)), 0.0)
        t = augmented_lagrangian(Q, ok, zeros, 1.0, 1.0, spec, lim)  # only its objective, values and g
        return CandidateTerms(objective=t.objective, values=t.values, g=t.g, n_failed=jnp.sum(~ok))

    return jax.vmap(one)(Z)


def init_optimizer(name: str, learning_rate: float, z):
    state = make_optimizer(name).init(z)
    state.hyperparams["learning_rate"] = jnp.asarray(learning_rate, dtype=jnp.float64)
    return state


class Codesigner:
    """The problem of one base scenario, `[design]` and `[codesign]`: its ensembles,
    constraints and the calls into the compiled step and evaluation (module doc).

    **Raises:** `ValueError` before tracing for a scenario solver without online metrics
    and for an `[uncertain]` key that `[design]` also names.
    """

    def __init__(self, base: Scenario, dvars: tuple[BoxedParameter, ...], cfg: CodesignConfig, uncertain: dict | None = None):
        if not base.options.solver.supports_observers:
            raise ValueError("simulation.solver = 'kvaerno5' has no online metrics: jaxfin codesign needs the "
                             "'rosenbrock' solver (peak |u| over the dense output, forward-mode derivatives)")
        o = base.options
        T = float(cfg.T) if cfg.T is not None else o.T
        opts = SimulationOptions(T=T, n_save=o.n_save, rtol=o.rtol, atol=o.atol, max_steps=o.max_steps, solver=o.solver)
        self.cfg, self.dvars = cfg, dvars
        self.base = eqx.tree_at(lambda s: s.options, base, opts)
        design_names = {v.name for v in dvars}
        if uncertain is None:
            table = {k: v for k, v in DEFAULT_TUNING_UNCERTAIN.items() if k not in design_names}
            self.sample_source = "default [uncertain] of jaxfin._tune (without the designed keys)"
        else:
            clash = sorted(design_names & set(uncertain))
            if clash:
                raise ValueError(f"[uncertain] samples {', '.join(clash)}, which [design] optimizes: remove one of them")
            table, self.sample_source = uncertain, "[uncertain] of the config"
        self.spec_table = parse_uncertain(table, self.base, source="[uncertain]")
        self.optimizer = make_optimizer(cfg.optimizer)
        self.box = box_of(dvars)
        self.constraints: tuple[Constraint, ...] = ()
        self.spec = spec_of(dvars, cfg)
        # The SPR constraint's box points (`update_box_points`): until the first search, the
        # nominal point with ζ at its lowest (`jaxfin._study.spr_box`).
        lo, _ = _spr_box.spr_box(self.spec_table)
        nominal = np.where(np.isin(np.asarray(self.spec_table.names), _spr_box.MONOTONE_LOW), lo,
                           np.asarray(self.spec_table.nominal, dtype=float))
        self.box_points = np.tile(nominal, (N_BOX_POINTS, 1))
        self._spr = None

    def update_box_points(self, z, *, starts: int = _spr_box.STARTS, steps: int = _spr_box.STEPS) -> BoxMuStar:
        """Search the box for the smallest μ* at the design z (`jaxfin._study.spr_box`, its last
        points as extra starts) and put the answer first among the SPR constraint's box
        points (the oldest drops out). Changes no compiled structure."""
        s = apply_values(self.base, from_unit_box(jnp.asarray(z, dtype=jnp.float64), self.spec, self.box), self.spec)
        r = search_mu_star(s, self.spec_table, starts=starts, steps=steps, seed=self.cfg.seed, extra_points=self.box_points)
        x = np.asarray([r.params[n] for n in self.spec_table.names])
        self.box_points = np.concatenate([x[None, :], self.box_points[:-1]])
        self._spr = None
        return r

    @property
    def spr(self) -> Scenario:
        """The box points as a batch of scenarios (`problem.box_points_mu_star`): the same
        structure for any `[uncertain]` table (strong float64 leaves), so one compilation."""
        if self._spr is None:
            names = self.spec_table.names
            pts = [apply_parameters(self.base, {n: p[i] for i, n in enumerate(names)}) for p in self.box_points]
            dyn, static = eqx.partition(stack_scenarios(pts), eqx.is_array)
            self._spr = eqx.combine(jax.tree.map(lambda a: jnp.array(a, dtype=a.dtype), dyn), static)
        return self._spr

    # -- ensembles (the sweep's sample stream: training from index 0, validation far away)
    def samples(self, start: int, n: int) -> Scenario:
        """`n` valid samples of the stream from index `start` on (invalid draws skipped)."""
        return valid_samples(self.base, self.spec_table, self.cfg.seed, start, n)

    def train_batch(self) -> Scenario:
        return self.samples(0, self.cfg.n_samples)

    def val_batch(self) -> Scenario:
        return self.samples(VAL_OFFSET, self.cfg.n_val)

    def z0(self) -> jax.Array:
        return jnp.asarray([v.to_unit(v.init) for v in self.dvars], dtype=jnp.float64)

    def set_constraints(self, mu_star_ref: float) -> None:
        """Fix the constraints: their names and senses enter the compiled step, their
        limits and scales are arrays (`Limits`)."""
        self.constraints = constraints_of(self.cfg, self.base, mu_star_ref)
        self.spec = spec_of(self.dvars, self.cfg, self.constraints)
        self.limits = limits_of(self.constraints, self.cfg.backoff)

    def init_optimizer(self, z):
        return init_optimizer(self.cfg.optimizer, self.cfg.learning_rate, z)

    def step(self, z, opt_state, lam, rho, f0, batch):
        f64 = lambda x: jnp.asarray(x, dtype=jnp.float64)
        return _step(f64(z), opt_state, f64(lam), f64(rho), f64(f0), batch, self.spr, self.box, self.limits, self.spec,
                     self.optimizer)

    def forward(self, z, batch) -> Evaluation:
        return _forward(jnp.asarray(z, dtype=jnp.float64), batch, self.spr, self.box, self.spec.without_constraints())

    def evaluate_candidates(self, Z, batch, chunk: int) -> CandidateTerms:
        """`CandidateTerms` of the designs Z (m, d) on `batch` (after `set_constraints`), in
        chunks of `chunk` designs (the padded last chunk repeats its final design): one
        compilation for any m."""
        Z = np.asarray(Z, dtype=np.float64)
        m = Z.shape[0]
        outs = []
        for start in range(0, m, chunk):
            idx = np.minimum(np.arange(start, start + chunk), m - 1)
            outs.append(_forward_candidates(jnp.asarray(Z[idx]), batch, self.spr, self.box, self.limits, self.spec))
        return jax.tree.map(lambda *xs: np.concatenate([np.asarray(x) for x in xs])[:m], *outs)

    def evaluate(self, z, batch, chunk: int) -> Evaluation:
        """Forward evaluation in chunks of `chunk` samples (the padded last chunk repeats
        its final sample), so any ensemble size reuses one compilation."""
        dyn, static = eqx.partition(batch, eqx.is_array)
        n = int(jnp.shape(batch.alpha_deg)[0])
        outs = []
        for start in range(0, n, chunk):
            idx = jnp.asarray(np.minimum(np.arange(start, start + chunk), n - 1))
            outs.append(self.forward(z, eqx.combine(jax.tree.map(lambda x: x[idx], dyn), static)))
        return jax.tree.map(lambda *xs: np.concatenate([np.asarray(x) for x in xs])[:n], *outs)
