"""The co-design problem: design vector ↔ scenario, per-sample quantities (one online solve
each), the objective and constraint functions over an ensemble, and the augmented
Lagrangian (package doc)."""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._online import forward_mode, simulate_metrics
from .._params import get
from .._scenario import Scenario
from .._study.param_box import Box, BoxedParameter, apply_values, from_unit_box
from .config import CodesignConfig

# The per-sample quantities, columns of Q: the objective's value, peak |u| over the run [V],
# μ* [1/s], μ [1/s], ω_1 [rad/s], mass [kg], h_p [m], the static voltage that holds the final
# command [V] (`static_voltage`), and the μ* the SPR constraint uses [1/s]: the smaller of the
# sample's own and of the box points' at the design (`box_points_mu_star`, `with_box_points`).
Q_NAMES = ("objective", "peak_voltage", "mu_star", "mu", "omega1", "mass", "h_p", "u_static", "mu_star_spr")
_Q = {n: i for i, n in enumerate(Q_NAMES)}


class Constraint(NamedTuple):
    """One constraint over the ensemble: `value(Q, ok)` is the worst sample's value in
    `unit`; it holds when `value ≤ limit` (`sense` "<=") or `value ≥ limit` (">="). `scale`
    normalizes g = ±(value − limit)/scale for the augmented Lagrangian."""

    name: str
    unit: str
    sense: str
    limit: float
    scale: float
    doc: str


def constraints_of(cfg: CodesignConfig, base: Scenario, mu_star_ref: float) -> tuple[Constraint, ...]:
    """The active constraints: SPR always; the others when their limit is finite.
    `mu_star_ref` [1/s] (the initial design's mean μ*) scales the SPR margin."""
    out = [Constraint("spr_margin", "1/s", ">=", cfg.spr_margin_min, mu_star_ref,
                      "min over samples of μ*_i − μ (eq 28); SPR needs it ≥ the margin")]
    if cfg.u_max is not None:
        out.append(Constraint("peak_voltage", "V", "<=", cfg.u_max, cfg.u_max, "max over samples of peak |u|"))
    field_max = cfg.field_max if cfg.field_max is not None else float(base.beam.field_max)
    if np.isfinite(field_max):
        out.append(Constraint("field", "V/m", "<=", field_max, field_max,
                              "max over samples of max(peak |u| over the run, |static voltage of the command|) / h_p"))
    if cfg.mass_max is not None:
        out.append(Constraint("mass", "kg", "<=", cfg.mass_max, cfg.mass_max, "b·L·(ρ_b h_b + ρ_p h_p)"))
    if cfg.omega1_min is not None:
        out.append(Constraint("omega1", "rad/s", ">=", cfg.omega1_min, cfg.omega1_min, "min over samples of ω_1"))
    return tuple(out)


class DesignSpec(eqx.Module):
    """What fixes the compiled programs (static): the design's field paths and scales, the
    objective, and the constraints' names and senses. Bounds, limits and scales are array
    arguments (`Box`, `Limits`), so changing them never recompiles."""

    paths: tuple[str, ...] = eqx.field(static=True)
    scales: tuple[str, ...] = eqx.field(static=True)
    objective: str = eqx.field(static=True)
    statistic: str = eqx.field(static=True)
    quantile: float = eqx.field(static=True)
    direction: str = eqx.field(static=True)
    n_traj: int = eqx.field(static=True)
    constraints: tuple[tuple[str, str], ...] = eqx.field(static=True)  # (name, sense)

    def without_constraints(self) -> "DesignSpec":
        """The forward evaluation's spec (it computes no constraint): one compilation
        before and after the constraints are fixed."""
        return dataclasses.replace(self, constraints=())


def spec_of(dvars: tuple[BoxedParameter, ...], cfg: CodesignConfig, cons: tuple[Constraint, ...] = ()) -> DesignSpec:
    return DesignSpec(paths=tuple(v.path for v in dvars), scales=tuple(v.scale for v in dvars), objective=cfg.objective,
                statistic=cfg.statistic, quantile=cfg.quantile, direction=cfg.direction, n_traj=cfg.n_traj,
                constraints=tuple((c.name, c.sense) for c in cons))


def box_points_mu_star(z, points: Scenario, spec: DesignSpec, box: "Box"):
    """min_k μ*(design z, box point k) [1/s] (eq 28): `points` is a batch of K scenarios at
    points of the uncertainty box where the SPR constraint is imposed besides the samples
    (`Codesigner.update_box_points`, `jaxfin._study.spr_box`), one eigensolve each."""
    x = from_unit_box(z, spec, box)
    return jnp.min(eqx.filter_vmap(lambda s: jnp.min(apply_values(s, x, spec).modal().damping))(points))


def with_box_points(Q, mu_box, dQ=None, dmu_box=None):
    """Q (and its Jacobian dQ (n, n_q, d)) with the column `mu_star_spr` lowered to the box
    points' μ* `mu_box` (and its gradient (d,)) where that is smaller: the exact subgradient
    of the min."""
    i = _Q["mu_star_spr"]
    use = mu_box < Q[:, i]
    Q = Q.at[:, i].set(jnp.where(use, mu_box, Q[:, i]))
    if dQ is None:
        return Q
    return Q, dQ.at[:, i, :].set(jnp.where(use[:, None], dmu_box[None, :], dQ[:, i, :]))


class Limits(NamedTuple):
    limit: jax.Array  # (n_c,) each in its constraint's unit
    scale: jax.Array  # (n_c,) normalizer of g
    backoff: jax.Array  # () slack the training set must leave: the step enforces g + backoff ≤ 0


def limits_of(cons: tuple[Constraint, ...], backoff: float = 0.0) -> Limits:
    return Limits(limit=jnp.asarray([c.limit for c in cons], jnp.float64).reshape(-1),
                  scale=jnp.asarray([c.scale for c in cons], jnp.float64).reshape(-1),
                  backoff=jnp.asarray(backoff, jnp.float64))


def mass_of(sc: Scenario):
    """Mass of the composite beam b·L·(ρ_b h_b + ρ_p h_p) [kg] (the fin itself enters only
    through J_f)."""
    b = sc.beam
    return b.b * b.L * (b.rho_b * b.h_b + b.rho_p * b.h_p)


def static_voltage(sc: Scenario):
    """The voltage that holds the final command θ_cmd,f at rest [V]: with K_m q = B0 u +
    e*·m_a0/L (eqs 12, 16) and θ = q_tip/L, u = (θ_cmd,f·L − x_a,tip·m_a0/L) / x_u,tip where
    K_m x_u = B0 and K_m x_a = e*. Whatever the controller does, holding the command needs it
    (the run's horizon may end before the steady state)."""
    fe = sc.beam.assemble()
    e = jnp.zeros(fe.M.shape[0]).at[fe.tip].set(1.0)
    K_m = fe.K - (sc.aero.p_a / fe.L**2) * jnp.outer(e, e)
    x = jnp.linalg.solve(K_m, jnp.stack([fe.B0, e], axis=1))
    return (sc.controller.final_command * fe.L - x[fe.tip, 1] * sc.aero.m_a0 / fe.L) / x[fe.tip, 0]


def sample_quantities(z, sc: Scenario, spec: DesignSpec, box: Box):
    """One sample at the design z: the quantities Q (`Q_NAMES`), whether its solve
    succeeded with finite values, whether it is SPR-certifiable at all (stable, every
    c_{0i}b_{1i} > 0), and the coarse θ(t), u(t). One eigensolve and one online solve
    (`simulate_metrics`: peak |u| over the dense output, never a save grid)."""
    s = apply_values(sc, from_unit_box(z, spec, box), spec)
    plant = s.modal()
    run = simulate_metrics(forward_mode(s), spec.n_traj, plant=plant)
    m = run.metrics
    # μ* = min_i 2ζ_iω_i (eq 28): the min's derivative is the exact subgradient (the
    # arg-min mode's; the mean of tied modes' at a tie). ω_i = sqrt(ω_i²) from `eigh`.
    mu_star = jnp.min(plant.damping)
    omega1 = jnp.sqrt(jnp.clip(jnp.min(plant.omega_sq), 0.0))
    mass = mass_of(s)
    if spec.objective == "mass":
        obj = mass
    elif spec.objective == "omega1":
        obj = omega1
    elif spec.objective == "mu_star":
        obj = mu_star
    else:
        obj = getattr(m, spec.objective)
    q = jnp.stack([obj, m.peak_voltage, mu_star, s.controller.mu, omega1, mass, s.beam.h_p, static_voltage(s), mu_star])
    ok = run.ok & jnp.all(jnp.isfinite(q))
    certifiable = plant.stable & jnp.all(plant.c0 * plant.b1 > 0)
    return q, (ok, certifiable, run.theta, run.u)


def masked_quantile(v, ok, q: float):
    """numpy's linear-interpolation quantile of v over the samples where `ok` (traceable;
    the gradient reaches the two order statistics it interpolates)."""
    n = jnp.maximum(jnp.sum(ok), 1)
    order = jnp.argsort(jnp.where(ok, v, jnp.inf))
    vs = jnp.where(ok, v, 0.0)[order]
    k = q * (n - 1)
    lo = jnp.floor(k).astype(int)
    hi = jnp.minimum(lo + 1, n - 1)
    w = k - lo
    return (1.0 - w) * vs[lo] + w * vs[hi]


def objective_value(Q, ok, spec: DesignSpec):
    """The ensemble objective: mean or quantile of Q[:, 0] over the finished samples."""
    v = Q[:, 0]
    if spec.statistic == "mean":
        return jnp.sum(jnp.where(ok, v, 0.0)) / jnp.maximum(jnp.sum(ok), 1)
    return masked_quantile(v, ok, spec.quantile)


def _worst(v, ok, sense):
    """The worst finished sample's value: max for "<=", min for ">=" (exact subgradient)."""
    if sense == "<=":
        return jnp.max(jnp.where(ok, v, -jnp.inf))
    return jnp.min(jnp.where(ok, v, jnp.inf))


def constraint_value(Q, ok, name: str, sense: str):
    """The value of constraint `name` over the ensemble, in its unit (see `Constraint`)."""
    col = lambda n: jnp.where(ok, Q[:, _Q[n]], 1.0)
    if name == "spr_margin":  # at the samples and at the box points (`with_box_points`)
        v = col("mu_star_spr") - col("mu")
    elif name == "field":  # over the run and at the steady state the command needs
        v = jnp.maximum(col("peak_voltage"), jnp.abs(col("u_static"))) / col("h_p")
    else:
        v = col(name)
    return _worst(v, ok, sense)


def normalized(value, limit, scale, sense: str):
    """g ≤ 0 ⇔ the constraint holds (dimensionless)."""
    return (value - limit) / scale if sense == "<=" else (limit - value) / scale


class Terms(NamedTuple):
    objective: jax.Array  # () ensemble objective, user units
    values: jax.Array  # (n_c,) constraint values, their units
    g: jax.Array  # (n_c,) normalized violations plus the back-off (≤ 0: holds with the slack)
    lagrangian: jax.Array  # () augmented Lagrangian


def augmented_lagrangian(Q, ok, lam, rho, f0, spec: DesignSpec, lim: Limits) -> Terms:
    """L = σ·F/|F_0| + Σ_j [ (ρ/2)·max(0, g_j + λ_j/ρ)² − λ_j²/(2ρ) ] (Powell–Hestenes–
    Rockafellar form for inequalities g_j ≤ 0, here g_j = normalized violation + back-off;
    σ = ±1 by `direction`, F_0 the initial objective, so both parts are dimensionless)."""
    F = objective_value(Q, ok, spec)
    sign = 1.0 if spec.direction == "minimize" else -1.0
    vals = jnp.stack([constraint_value(Q, ok, n, s) for n, s in spec.constraints])  # SPR is always there
    g = jnp.stack([normalized(vals[j], lim.limit[j], lim.scale[j], s) for j, (_, s) in enumerate(spec.constraints)])
    g = g + lim.backoff  # the training set keeps a slack of `backoff` (CodesignConfig)
    pen = jnp.sum(0.5 * rho * jnp.maximum(0.0, g + lam / rho) ** 2 - lam**2 / (2.0 * rho))
    return Terms(objective=F, values=vals, g=g, lagrangian=sign * F / f0 + pen)
