"""The report of one evaluated ensemble (objective, constraints, feasibility, failures): what
`codesign.json` says of a design on a sample set, with the same functions as the step. Used
for the training and validation reports, the Kvaerno5 certificate and the random search."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from .optimizer import Codesigner, Evaluation
from .problem import constraint_value, normalized, objective_value


def report(ev: Evaluation, designer: Codesigner) -> tuple[float, dict, bool, dict]:
    """Objective, constraints {name: {value, limit, unit, sense, satisfied}}, feasibility
    and failures of one evaluated ensemble (the same functions as the step)."""
    Q, ok, cert = jnp.asarray(ev.Q), jnp.asarray(ev.ok), np.asarray(ev.certifiable)
    Qm = jnp.where(ok[:, None], Q, 0.0)
    F = float(objective_value(Qm, ok, designer.spec))
    cons = {}
    for c in designer.constraints:
        v = float(constraint_value(Qm, ok, c.name, c.sense))
        gn = float(normalized(v, c.limit, c.scale, c.sense))
        sat = gn <= 0.0 and bool(np.all(np.asarray(ok)))
        if c.name == "spr_margin":
            sat = sat and bool(cert.all())
        cons[c.name] = {"value": v, "limit": c.limit, "unit": c.unit, "sense": c.sense, "satisfied": sat,
                        "normalized": gn, "scale": c.scale, "doc": c.doc}
    okn = np.asarray(ok)
    failures = {"n": int(okn.size), "n_failed": int((~okn).sum()), "failed_samples": np.flatnonzero(~okn).tolist(),
                "n_uncertifiable": int((~cert).sum()), "uncertifiable_samples": np.flatnonzero(~cert).tolist()}
    feasible = all(c["satisfied"] for c in cons.values()) and failures["n_failed"] == 0
    return F, cons, feasible, failures
