"""Co-design on a 2-variable problem against a grid search with the independent reference
(issue 21, done-when: the optimum matches a dense grid search to 1 % in the objective and
the design).

Problem: the paper's fin (n_elements = 2, α = −10°, a 3° command, T = 3 s, one nominal
sample); design h_p ∈ [0.1, 1] mm (log) and μ ∈ [0.05, 2] 1/s; minimize ISE θ = ∫(θ − θ_cmd)² dt
subject to the SPR margin μ ≤ μ*(h_p) − 0.1 and the field max(peak |u|, |u_s|)/h_p ≤ 3 kV/mm.

Reference (tests/reference.py only: numpy FE, scipy eigensolution, static solve, Radau at
rtol 1e-8 with ISE θ and peak |u| from the dense solution):
  * a dense grid of the constraints over the box (eigen and static solves): the field is
    U-shaped in h_p, feasible on [h_lo, h_hi] strictly inside the box, whatever μ;
  * a grid of closed-loop solves over the feasible set: ISE θ falls with μ at every h_p and
    along the SPR boundary with h_p, and every grid point is feasible with the dynamic peak
    below the static voltage — so the grid's best point is the corner at h_hi;
  * refinement: that corner exactly (brentq on the field, the eigensolution for μ*), where
    both constraints are active, and a KKT certificate there (central differences of the
    ISE: both multipliers > 0; a vertex of two active constraints in 2-D is then a strict
    local minimum). Neither variable is at a box bound.
jaxfin's `codesign` (augmented Lagrangian, Adam, 200 steps, back-off 0) must land within 1 %
of that design and objective.

Cost: one compilation of the co-design step for this structure (1 sample, T = 3 s, n = 2)
and ~15 scipy solves (~0.3 s each).
"""

import math

import equinox as eqx
import numpy as np
import scipy.optimize

from jaxfin import Beam, Scenario
from jaxfin._codesign import Codesigner, codesign, codesign_config_from_dict, parse_param_box

from . import reference as ref

ALPHA, THETA_CMD_DEG, T, ZETA = -10.0, 3.0, 3.0, 0.005
E_MAX, MARGIN = 3.0e6, 0.1  # V/m, 1/s
H_LOW, H_HIGH, MU_LOW, MU_HIGH = 1.0e-4, 1.0e-3, 0.05, 2.0
DESIGN = {"h_p": {"low": H_LOW, "high": H_HIGH}, "mu": {"low": MU_LOW, "high": MU_HIGH}}
CODESIGN = {"objective": "ise_theta", "statistic": "mean", "n_samples": 1, "n_val": 1, "T": T, "n_traj": 2,
            "spr_margin_min": MARGIN, "field_max": E_MAX, "backoff": 0.0,
            # tuned for 1 %: a cosine from 0.05 to 5e-4 (the default lr_final 0.1 leaves the
            # iterates oscillating by ~0.005 in box coordinates, ~1 % of μ), multipliers every 10 steps.
            "steps": 200, "learning_rate": 0.05, "lr_final": 0.01, "dual_every": 10,
            # the optimum against the grid only: no Kvaerno5 certificate nor random search (each
            # would compile its own program for this structure)
            "certify": False, "baseline": False}
# One sample: ζ drawn within 1e-12 of the nominal (the sweep's stream needs a distribution).
UNCERTAIN = {"zeta": {"dist": "uniform", "rel_low": -1e-12, "rel_high": 1e-12}}
M_A0, P_A = ref.aero_default(ALPHA)


def _p(h_p):
    return ref.params(n_elements=2, h_p=float(h_p), zeta=ZETA)


def _mu_star(h_p):
    return ref.modal(_p(h_p), M_A0, P_A)["mu_star"]


def _static_field(h_p):
    return abs(ref.static_voltage(_p(h_p), M_A0, P_A, THETA_CMD_DEG)) / h_p


def _run(h_p, mu):
    r = ref.closed_loop_metrics(_p(h_p), M_A0, P_A, dict(mu=float(mu), theta_cmd_deg=THETA_CMD_DEG), T)
    assert r["success"]
    return r["ise_theta"], max(r["peak_voltage"], abs(ref.static_voltage(_p(h_p), M_A0, P_A, THETA_CMD_DEG))) / h_p


def _reference_optimum():
    # Constraints on a dense grid of the box (no closed loop needed): the field does not depend on μ.
    hs = np.geomspace(H_LOW, H_HIGH, 41)
    field = np.array([_static_field(h) for h in hs])
    assert field[0] > E_MAX and field[-1] > E_MAX and field.min() < E_MAX  # U-shaped: two roots inside the box
    k = int(np.argmin(field))
    h_lo = scipy.optimize.brentq(lambda h: _static_field(h) - E_MAX, hs[0], hs[k], xtol=1e-15, rtol=1e-14)
    h_hi = scipy.optimize.brentq(lambda h: _static_field(h) - E_MAX, hs[k], hs[-1], xtol=1e-15, rtol=1e-14)
    boundary = lambda h: _mu_star(h) - MARGIN  # μ on the SPR boundary
    assert MU_LOW < boundary(h_lo) < boundary(h_hi) < MU_HIGH
    # Closed-loop grid over the feasible set: 3 h_p in [h_lo, h_hi] × 3 μ up to the SPR boundary.
    grid = {}
    for h in h_lo * (h_hi / h_lo) ** np.array([0.1, 0.5, 0.9]):
        for f in (0.4, 0.7, 1.0):
            grid[(h, f)] = _run(h, f * boundary(h))
    hs3 = sorted({h for h, _ in grid})
    for h in hs3:
        ise = [grid[(h, f)][0] for f in (0.4, 0.7, 1.0)]
        assert ise[0] > ise[1] > ise[2], (h, ise)  # falls with μ: the SPR margin is active at the optimum
    along = [grid[(h, 1.0)][0] for h in hs3]
    assert along[0] > along[1] > along[2], along  # falls with h_p along the SPR boundary: the field pins h_p
    assert all(fld <= E_MAX for _, fld in grid.values())  # every grid point feasible (peak |u| included)
    best_grid = min(ise for ise, _ in grid.values())
    # Refinement: the corner (h_hi, μ*(h_hi) − m), both constraints active, and its KKT multipliers.
    h_opt, mu_opt = h_hi, boundary(h_hi)
    ise_opt, field_opt = _run(h_opt, mu_opt)
    np.testing.assert_allclose(field_opt, E_MAX, rtol=1e-9)  # the static voltage is the binding part
    assert ise_opt < best_grid
    dh, dmu = 1e-3 * h_opt, 1e-3 * mu_opt
    dF_dh = (_run(h_opt + dh, mu_opt)[0] - _run(h_opt - dh, mu_opt)[0]) / (2 * dh)
    dF_dmu = (_run(h_opt, mu_opt + dmu)[0] - _run(h_opt, mu_opt - dmu)[0]) / (2 * dmu)
    dmustar_dh = (_mu_star(h_opt + dh) - _mu_star(h_opt - dh)) / (2 * dh)
    dfield_dh = (_static_field(h_opt + dh) - _static_field(h_opt - dh)) / (2 * dh)
    # ∇F + λ_spr ∇(m − μ* + μ) + λ_field ∇(field − E_max) = 0 at the corner:
    lam_spr = -dF_dmu
    lam_field = (lam_spr * dmustar_dh - dF_dh) / dfield_dh
    assert lam_spr > 0 and lam_field > 0, (lam_spr, lam_field)
    return h_opt, mu_opt, ise_opt


def test_two_variable_codesign_matches_the_reference_grid_search():
    h_opt, mu_opt, ise_opt = _reference_optimum()
    # Interior in the box (neither variable at a bound): pinned by the two active constraints.
    assert 1.5 * H_LOW < h_opt < H_HIGH / 1.5 and MU_LOW + 0.2 < mu_opt < MU_HIGH - 0.2
    sc = Scenario.paper(theta_cmd_deg=THETA_CMD_DEG, alpha_deg=ALPHA)
    sc = eqx.tree_at(lambda s: s.beam, sc, Beam(n_elements=2, zeta=ZETA))
    batch = Codesigner(sc, parse_param_box(DESIGN, sc), codesign_config_from_dict(CODESIGN), UNCERTAIN).train_batch()
    np.testing.assert_allclose(np.asarray(batch.beam.zeta), ZETA, rtol=1e-11)  # the nominal sample
    assert float(batch.alpha_deg[0]) == ALPHA
    run = codesign(sc, DESIGN, CODESIGN, UNCERTAIN)
    h, mu = run.design["beam.h_p"], run.design["controller.mu"]
    info = (h, mu, run.objective["final"], h_opt, mu_opt, ise_opt)
    np.testing.assert_allclose(h, h_opt, rtol=0.01, err_msg=str(info))
    np.testing.assert_allclose(mu, mu_opt, rtol=0.01, err_msg=str(info))
    np.testing.assert_allclose(run.objective["final"], ise_opt, rtol=0.01, err_msg=str(info))
    # The returned design, re-evaluated by the reference: feasible, and its ISE within 1 %.
    ise_ref, field_ref = _run(h, mu)
    np.testing.assert_allclose(ise_ref, ise_opt, rtol=0.01)
    assert field_ref <= E_MAX * (1 + 1e-6) and _mu_star(h) - mu >= MARGIN - 1e-6
    assert run.feasible and set(run.limiting) == {"spr_margin", "field"}
    assert math.isclose(run.objective["initial"], _run(1.27e-4, 0.5)[0], rel_tol=1e-4)  # the paper's start
