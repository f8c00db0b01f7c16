"""Shared pieces of the benchmarks: the uncertain ensemble, timing, machine info, JSON.

The ensemble is the paper's 10-s case at α = −10° with four uncertain parameters, each
uniform: ζ ∈ [0.003, 0.008], p_a nominal ±20 %, m_a0 nominal ±20 %, E_b nominal ±5 %.
Only those four leaves are batched (`eqx.tree_at` on one nominal Scenario), so the
controller and the rest of the model stay unbatched under `vmap`.
"""

from __future__ import annotations

import json
import os
import platform
import resource
import statistics
import sys
import time
from pathlib import Path

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import jaxfin

RESULTS = Path(__file__).resolve().parent / "results"
ROOT = Path(__file__).resolve().parent.parent


# The same ensemble as the sweep's [uncertain] table (what `jaxfin sweep` draws from).
UNCERTAIN = {
    "zeta": {"dist": "uniform", "low": 0.003, "high": 0.008},
    "p_a": {"dist": "uniform", "rel_low": -0.2, "rel_high": 0.2},
    "m_a0": {"dist": "uniform", "rel_low": -0.2, "rel_high": 0.2},
    "E_b": {"dist": "uniform", "rel_low": -0.05, "rel_high": 0.05},
}


def nominal(**options) -> jaxfin.Scenario:
    return jaxfin.Scenario.paper(-10.0, **options)


def sample_params(n: int, seed: int = 0, scenario: jaxfin.Scenario | None = None) -> dict[str, np.ndarray]:
    """n samples of (zeta, p_a, m_a0, E_b), uniform in the benchmark ranges."""
    sc = nominal() if scenario is None else scenario
    rng = np.random.default_rng(seed)
    u = rng.uniform(size=(n, 4))
    p_a0, m_a00, E_b0 = float(sc.aero.p_a), float(sc.aero.m_a0), float(sc.beam.E_b)
    return dict(
        zeta=0.003 + 0.005 * u[:, 0],
        p_a=p_a0 * (0.8 + 0.4 * u[:, 1]),
        m_a0=m_a00 * (0.8 + 0.4 * u[:, 2]),
        E_b=E_b0 * (0.95 + 0.1 * u[:, 3]),
    )


def with_params(sc: jaxfin.Scenario, p) -> jaxfin.Scenario:
    """One sample's Scenario (works on tracers: use under vmap)."""
    return eqx.tree_at(
        lambda s: (s.beam.zeta, s.aero.p_a, s.aero.m_a0, s.beam.E_b),
        sc,
        (jnp.asarray(p["zeta"]), jnp.asarray(p["p_a"]), jnp.asarray(p["m_a0"]), jnp.asarray(p["E_b"])),
    )


def batched_simulate(sc: jaxfin.Scenario, outputs=("theta", "u")):
    """jit(vmap(simulate)) over the four uncertain parameters; returns the chosen fields."""

    def one(p):
        sol = jaxfin.simulate(with_params(sc, p))
        return {k: getattr(sol, k) for k in outputs} | dict(
            result=sol.result._value, num_steps=sol.num_steps, num_rejected=sol.num_rejected
        )

    return jax.jit(jax.vmap(one))


def batched_metrics(sc: jaxfin.Scenario, n_traj: int = 101):
    """jit(vmap(simulate_metrics)) over the four uncertain parameters, solver in forward mode
    (the per-sample unit of `jaxfin.sweep`, without its status bookkeeping)."""

    def one(p):
        r = jaxfin.simulate_metrics(jaxfin.forward_mode(with_params(sc, p)), n_traj)
        return dict(ise_theta=r.metrics.ise_theta, theta=r.theta, result=r.result._value, num_steps=r.num_steps,
                    num_rejected=r.num_rejected)

    return jax.jit(jax.vmap(one))


def block(x):
    return jax.tree.map(lambda a: a.block_until_ready() if hasattr(a, "block_until_ready") else a, x)


def time_call(fn, *args, repeats: int = 3, reduce=statistics.median):
    """(compile+first-call seconds, `reduce` (the median, or `min`) of `repeats` warm calls, last output)."""
    t0 = time.perf_counter()
    out = block(fn(*args))
    first = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = block(fn(*args))
        times.append(time.perf_counter() - t0)
    return first, reduce(times), out


def machine_info() -> dict:
    dev = jax.devices()[0]
    info = dict(
        platform=platform.platform(),
        processor=platform.processor() or platform.machine(),
        cpu_count=os.cpu_count(),
        python=sys.version.split()[0],
        jax=jax.__version__,
        diffrax=diffrax.__version__,
        equinox=eqx.__version__,
        numpy=np.__version__,
        device=f"{dev.platform}:{getattr(dev, 'device_kind', '')}",
        loadavg=os.getloadavg(),
    )
    try:
        import scipy

        info["scipy"] = scipy.__version__
    except ImportError:  # pragma: no cover
        pass
    return info


def peak_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def accuracy_ok(theta_err_deg, u_err, u_max):
    """The issue's standard: θ within 1e-4° and u within 1e-5·max|u| + 1e-3 V, every sample."""
    return bool(np.all(theta_err_deg <= 1e-4) and np.all(u_err <= 1e-5 * u_max + 1e-3))


def errors(theta, u, theta_ref, u_ref):
    """Per-sample max errors: θ [deg], u [V], and the reference's max|u| [V]."""
    th = np.degrees(np.max(np.abs(np.asarray(theta) - np.asarray(theta_ref)), axis=-1))
    du = np.max(np.abs(np.asarray(u) - np.asarray(u_ref)), axis=-1)
    umax = np.max(np.abs(np.asarray(u_ref)), axis=-1)
    return th, du, umax


def write_json(name: str, payload: dict, smoke: bool) -> Path:
    """benchmarks/results/<name>[_smoke].json (the folder: $JAXFIN_BENCHMARK_RESULTS if set)."""
    folder = Path(os.environ.get("JAXFIN_BENCHMARK_RESULTS", RESULTS))
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / (f"{name}_smoke.json" if smoke else f"{name}.json")
    payload = dict(benchmark=name, smoke=smoke, machine=machine_info(), **payload)
    path.write_text(json.dumps(payload, indent=2, default=float))
    return path


def print_table(rows: list[dict], cols: list[str]) -> None:
    def fmt(v):
        if isinstance(v, float):
            return f"{v:.4g}"
        return str(v)

    cells = [[fmt(r.get(c, "")) for c in cols] for r in rows]
    w = [max(len(c), *(len(x[i]) for x in cells)) for i, c in enumerate(cols)]
    print("  ".join(c.ljust(w[i]) for i, c in enumerate(cols)))
    for x in cells:
        print("  ".join(v.ljust(w[i]) for i, v in enumerate(x)))
