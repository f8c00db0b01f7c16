"""Monte Carlo robustness sweeps: batched, chunked, sharded across devices, resumable.

**The batched path.** Per sample: draw the uncertain parameters (`_distributions`), map
them into the scenario with `eqx.tree_at`, then FE assembly → modal model → SPR
certificate → closed-loop solve (`throw=False`) → metrics. That function is `vmap`ped over
a *microbatch* of `batch_size` samples per device, and every device runs that same
compiled program on its own microbatch (`_Engine`). Each device runs its own solver loop;
there are no collectives in the time loop. Only the metrics and coarse θ(t), u(t) (on `n_traj` points)
leave the device.

**Status per sample** (`STATUS`, column `status`; precedence top to bottom):
- `invalid_sample`: a drawn value is outside its parameter's valid range (e.g. E_b ≤ 0).
- `unstable_plant`: some modal ω² ≤ 0 (p_a overwhelms the stiffness).
- `solver_failed`: the solver returned a failure code (e.g. max_steps exhausted).
- `nonfinite`: the solve "succeeded" but a metric or the trajectory is not finite.
- `spr_violated`: the run is fine but the SPR certificate fails (μ ≥ μ*, or some
  c₀ᵢb₁ᵢ ≤ 0): the adaptive law's stability proof does not cover it.
- `ok`.
Invalid and unstable samples are not integrated as drawn: the nominal scenario is
integrated in their place (so one diverging lane cannot stall its microbatch) and their
metrics are NaN. The metrics of `solver_failed` / `nonfinite` samples are NaN too. The
summary statistics skip all of them, so no NaN reaches a percentile.

**Chunks, files and resume.** Samples are processed in chunks of `chunk_size` (the unit
of checkpointing and of host memory). With `out=DIR`, each finished chunk is written to
`DIR/chunks/chunk_<k>.bin` atomically (temporary file, fsync, rename) with a SHA-256 of
its payload in the header. `DIR/manifest.json` records the config hash (scenario,
`[uncertain]`, seed, N, batch size, coarse grid, jaxfin version), the seed, N and the
chunk size. `resume=True` verifies every chunk (checksum, config hash, index range),
keeps the good ones and recomputes missing, partial or corrupt ones; it refuses a
directory made by a different config. A non-empty `DIR` needs `resume=True` or
`force=True` (which deletes the previous sweep's files there, nothing else).

**Determinism.** Sample i's parameters depend only on (seed, i). Its computation runs in
a microbatch of exactly `batch_size` lanes whatever the chunk size and device count, and a
lane's result does not depend on its neighbours, so the final files — `samples.csv`,
`summary.json`, `envelope.png`, `histograms.png`, `trajectories.npz` — are byte-identical
for any chunk size, any number of devices and any interruption/resume (same machine type,
same `batch_size`; a different `batch_size` changes results only by rounding). They hold
no timestamps. `manifest.json` and `chunks/` describe how the run was made.

**Devices and hosts.** All of `jax.devices()` are used (or `devices=`). On one host with
CPUs only, `XLA_FLAGS=--xla_force_host_platform_device_count=K` splits the CPU into K
devices (one solver loop per core). Across processes or hosts, join them first with
`jaxfin._distributed.initialize` (the CLI's `--distributed` or `--coordinator-address`,
`--num-processes`, `--process-id`) and run the same sweep in every process: every process
computes the microbatch slices of its own devices, results are all-gathered, and only process
0 writes to `out` (it broadcasts the chunk size and the finished chunks of a resume to the
others). A lost process makes the others raise `jaxfin._distributed.ProcessLostError` at
their next collective.

**Memory.** Host memory is about (2·n_traj + 30)·8 bytes per sample for the final tables
(≈ 1.9 kB with the default 101-point grid), device memory one microbatch.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import math
import os
import time
import zipfile
from pathlib import Path
from typing import Any, Callable, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from . import _distributed as _dist
from ._distributions import (
    UncertainSpec,
    _draw_one,
    apply_parameters,
    nominal_parameters,
    parameters_valid,
    parse_uncertain,
)
from ._version import __version__
from ._io import JOB_MARKER, json_bytes, read_job_marker, write_json
from ._metrics import NOT_REACHED_NAN, SCALAR_METRICS
from ._modal import spr_certificate
from ._online import forward_mode, simulate_metrics
from ._scenario import Scenario
from ._validate import check_int, warn

STATUS = ("ok", "spr_violated", "solver_failed", "nonfinite", "unstable_plant", "invalid_sample")
OK, SPR_VIOLATED, SOLVER_FAILED, NONFINITE, UNSTABLE, INVALID = range(len(STATUS))
PERCENTILES = (1, 5, 50, 95, 99)
HIST_METRICS = ("settling_time", "peak_voltage", "ise_theta")
# Samples vmapped per device: large enough that the per-sample cost has flattened out
# (benchmarks/README.md), small enough that a microbatch is a few MiB.
DEFAULT_BATCH_SIZE = 64
FORMAT = "jaxfin-sweep/1"
_MAGIC = b"JAXFIN-CHUNK 1 "
FINAL_FILES = ("samples.csv", "summary.json", "envelope.png", "histograms.png", "trajectories.npz")


# ---------------------------------------------------------------------------------------
# The batched computation.


def evaluate_params(scenario: Scenario, params: dict, n_traj: int) -> dict:
    """Everything kept of one parameter point (the per-sample unit of every ensemble).

    `params` maps uncertain-parameter names (`_distributions.PARAMETERS`) to scalars; the
    point is checked (`parameters_valid`), mapped into `scenario`, certified (SPR) and, when
    runnable, integrated; otherwise the nominal scenario is integrated in its place and the
    metrics are NaN. Jittable and vmappable; used by `sweep` and by the sensitivity and
    worst-case studies. **Returns** a dict: `params`, `metrics` {name: scalar},
    `mu_star`, `spr_margin`, `spr_ok`, `status` (int8, `STATUS`), `num_steps`, and the
    coarse `theta`, `u` on `n_traj` points.
    """
    names = tuple(params)
    nominal = nominal_parameters(scenario, names)
    valid = parameters_valid(params)
    plant = apply_parameters(scenario, params).modal()
    cert = spr_certificate(plant, apply_parameters(scenario, params).controller.mu)
    runnable = valid & cert.stable
    # Integrate the nominal plant in place of an invalid/unstable one: a diverging lane would
    # otherwise hold its whole microbatch until max_steps. The nominal plant does not depend
    # on the sample (one eigensolve per batch); the drawn one is reused (one per sample).
    safe = {n: jnp.where(runnable, params[n], nominal[n]) for n in names}
    nominal_plant = apply_parameters(scenario, nominal).modal()
    plant = jax.tree.map(lambda a, b: jnp.where(runnable, a, b), plant, nominal_plant)
    run = simulate_metrics(forward_mode(apply_parameters(scenario, safe)), n_traj, plant=plant)
    metrics = {k: jnp.asarray(getattr(run.metrics, k), dtype=jnp.float64) for k in SCALAR_METRICS}
    theta_c, u_c = run.theta, run.u
    # NaN settling/rise times mean "never reached" (`Metrics`), not a numerical failure.
    finite = jnp.all(jnp.stack([jnp.isfinite(v) for k, v in metrics.items() if k not in NOT_REACHED_NAN]))
    finite &= jnp.all(jnp.isfinite(theta_c)) & jnp.all(jnp.isfinite(u_c))
    status = jnp.where(
        ~valid,
        INVALID,
        jnp.where(
            ~cert.stable,
            UNSTABLE,
            jnp.where(~run.ok, SOLVER_FAILED, jnp.where(~finite, NONFINITE, jnp.where(cert.ok, OK, SPR_VIOLATED))),
        ),
    ).astype(jnp.int8)
    good = status <= SPR_VIOLATED
    nan = jnp.asarray(jnp.nan, dtype=jnp.float64)
    return {
        "params": params,
        "metrics": {k: jnp.where(good, v, nan) for k, v in metrics.items()},
        "mu_star": cert.mu_star,
        "spr_margin": cert.margin,
        "spr_ok": cert.ok,
        "status": status,
        "num_steps": jnp.asarray(run.num_steps, dtype=jnp.int64),
        "theta": jnp.where(good, theta_c, nan),
        "u": jnp.where(good, u_c, nan),
    }


def _one_sample(scenario: Scenario, spec: UncertainSpec, key, n_traj: int, index) -> dict:
    """Sample `index` of the sweep (`index < 0`: the nominal scenario), evaluated."""
    nominal = nominal_parameters(scenario, spec.names)
    drawn = _draw_one(spec, key, jnp.maximum(index, 0))
    is_nominal = index < 0
    params = {n: jnp.where(is_nominal, nominal[n], drawn[n]) for n in spec.names}
    return evaluate_params(scenario, params, n_traj)


@eqx.filter_jit
def _run_on_one_device(scenario, spec, seed, indices, n_traj):
    """One microbatch of `batch_size` samples on one device: jit(vmap(_one_sample))."""
    key = jax.random.key(seed)
    return jax.vmap(lambda i: _one_sample(scenario, spec, key, n_traj, i))(indices)


class _Engine:
    """Runs lists of sample indices through the compiled microbatch, padding with the nominal.

    Every device runs the *same* single-device program on its own slice of `batch_size`
    lanes (one `jit` dispatch per device, all dispatched before any result is fetched, so the
    devices run concurrently). No SPMD program is built: XLA:CPU's code generation for a
    partitioned program can differ in the last bit (FMA contraction), and the results must not
    depend on the device count.
    """

    def __init__(self, scenario, spec, seed, n_traj, batch_size, devices):
        self.scenario, self.spec, self.n_traj = scenario, spec, n_traj
        self.seed = jnp.asarray(seed, dtype=jnp.int64)
        self.devices = devices
        self.batch_size = batch_size
        self.width = batch_size * len(devices)
        # Only to gather the per-device outputs of several processes (`_dist.stack_over_mesh`).
        self.sharding = NamedSharding(Mesh(np.asarray(devices), ("s",)), P("s"))
        self._placed: dict = {}

    def _dispatch(self, part):
        outs, local = [], []
        for j, d in enumerate(self.devices):
            if d.process_index != jax.process_index():
                continue  # another process computes that slice
            local.append(d)
            if d not in self._placed:
                dyn, static = eqx.partition(self.scenario, eqx.is_array)
                self._placed[d] = (eqx.combine(jax.device_put(dyn, d), static), jax.device_put(self.seed, d))
            sc, seed = self._placed[d]
            sl = jax.device_put(part[j * self.batch_size : (j + 1) * self.batch_size], d)
            outs.append(_run_on_one_device(sc, self.spec, seed, sl, self.n_traj))
        if len(local) < len(self.devices):  # multi-process: one global (device, lane) array
            return [_Stacked(_dist.stack_over_mesh(outs, local, self.sharding))]
        return outs

    def run(self, indices: np.ndarray) -> dict:
        n = indices.shape[0]
        n_pad = -(-n // self.width) * self.width
        idx = np.concatenate([indices, np.full(n_pad - n, -1, dtype=np.int64)]).astype(np.int64)
        outs = []
        for s in range(0, n_pad, self.width):  # dispatch all, then fetch (async dispatch)
            outs.extend(self._dispatch(idx[s : s + self.width]))
        outs = [
            jax.tree.map(lambda x: x.reshape(-1, *x.shape[2:]), _to_host(o.tree)) if isinstance(o, _Stacked) else _to_host(o)
            for o in outs
        ]
        flat = jax.tree.map(lambda *xs: np.concatenate(xs)[:n], *outs)
        return _flatten(flat)


class _Stacked(NamedTuple):
    """Per-device microbatch outputs of all processes as one tree with a leading device axis."""

    tree: Any


def _to_host(tree):
    """The whole microbatch output on every process (an all-gather across processes)."""
    return _dist.gather(tree)


def _flatten(out: dict) -> dict[str, np.ndarray]:
    flat = {f"p:{k}": v for k, v in out["params"].items()}
    flat.update({f"m:{k}": v for k, v in out["metrics"].items()})
    flat.update({k: out[k] for k in ("mu_star", "spr_margin", "spr_ok", "status", "num_steps", "theta", "u")})
    return flat


# ---------------------------------------------------------------------------------------
# Results.


class SweepResult(eqx.Module):
    """The sweep table as numpy arrays (one row per sample, sorted by index).

    **Fields:**
    - `index` (N,) sample indices 0 … N−1.
    - `params`: `{name: (N,)}` sampled values in the parameters' units (SI; `alpha_deg` deg).
    - `metrics`: `{name: (N,)}` every scalar metric of `jaxfin.Metrics` (NaN unless the
      status is `ok` or `spr_violated`).
    - `mu_star`, `spr_margin` (N,) [1/s] (NaN for `invalid_sample` rows: no meaningful
      certificate); `spr_ok` (N,) bool.
    - `status` (N,) int8 codes into `STATUS`; `status_names` gives the words.
    - `num_steps` (N,) accepted solver steps.
    - `t` (n_traj,) [s]; `theta` (N, n_traj) [rad]; `u` (N, n_traj) [V]: coarse trajectories.
    - `nominal`: the same quantities for the nominal scenario (scalars / (n_traj,) arrays).
    - `config_hash`, `seed`.
    """

    index: np.ndarray
    params: dict
    metrics: dict
    mu_star: np.ndarray
    spr_margin: np.ndarray
    spr_ok: np.ndarray
    status: np.ndarray
    num_steps: np.ndarray
    t: np.ndarray
    theta: np.ndarray
    u: np.ndarray
    nominal: dict
    config_hash: str = eqx.field(static=True)
    seed: int = eqx.field(static=True)

    @property
    def n_samples(self) -> int:
        return int(self.index.shape[0])

    @property
    def status_names(self) -> np.ndarray:
        return np.asarray(STATUS)[self.status]

    def table(self) -> dict[str, np.ndarray]:
        """The columns of `samples.csv`, in order."""
        cols = {"index": self.index}
        cols.update(self.params)
        cols.update(self.metrics)
        cols.update(num_steps=self.num_steps, mu_star=self.mu_star, spr_margin=self.spr_margin, spr_ok=self.spr_ok)
        cols["status"] = self.status_names
        return cols

    def summary(self) -> dict:
        """Counts per status and statistics over the `ok` samples (see `summary.json`)."""
        return _summary(self)

    def to_pandas(self):
        """The `samples.csv` table as a `pandas.DataFrame` (needs pandas, an optional extra)."""
        from ._results import _pandas

        return _pandas().DataFrame(self.table())


def _stats(x: np.ndarray) -> dict:
    x = np.asarray(x, dtype=np.float64)
    x = x[np.isfinite(x)]
    out: dict[str, Any] = {"n": int(x.size)}
    keys = ["mean", "std", "min", "max"] + [f"p{q}" for q in PERCENTILES]
    if x.size == 0:
        return {**out, **{k: None for k in keys}}
    q = np.percentile(x, PERCENTILES)
    vals = [x.mean(), x.std(), x.min(), x.max(), *q]
    return {**out, **{k: float(v) for k, v in zip(keys, vals)}}


def _metric_stats(name: str, x: np.ndarray) -> dict:
    """`_stats` of one metric over the selected samples; for the metrics that are NaN when
    never reached (settling, rise: `NOT_REACHED_NAN`) the statistics are over the samples
    that reach it, and `n_not_reached` counts the others apart."""
    out = _stats(x)
    if name in NOT_REACHED_NAN:
        out["n_not_reached"] = int(np.sum(np.isnan(np.asarray(x, dtype=np.float64))))
    return out


def _summary(r: SweepResult) -> dict:
    ok = r.status == OK
    finished = r.status <= SPR_VIOLATED
    counts = {name: int(np.sum(r.status == i)) for i, name in enumerate(STATUS)}
    n = max(r.n_samples, 1)
    # An invalid sample (a drawn value outside its range) has no meaningful certificate: it
    # is never counted as SPR-violated. Unstable plants are (the certificate fails).
    drawn_ok = r.status != INVALID
    n_drawn_ok = int(np.sum(drawn_ok))
    return {
        "format": FORMAT,
        "config_hash": r.config_hash,
        "seed": r.seed,
        "n_samples": r.n_samples,
        "status_counts": counts,
        "status_fractions": {k: v / n for k, v in counts.items()},
        "n_valid_samples": n_drawn_ok,
        # Over the valid samples (every status but invalid_sample); 0 when there are none.
        "spr_violated_fraction": float(np.sum(~r.spr_ok & drawn_ok)) / max(n_drawn_ok, 1),
        "spr_violated_fraction_of_stable": float(np.sum(~r.spr_ok & (r.status < UNSTABLE)))
        / max(int(np.sum(r.status < UNSTABLE)), 1),
        "metrics": {k: _metric_stats(k, v[ok]) for k, v in r.metrics.items()},
        "metrics_incl_spr_violated": {k: _metric_stats(k, v[finished]) for k, v in r.metrics.items()},
        "mu_star": _stats(r.mu_star[r.status < UNSTABLE]),
        "spr_margin": _stats(r.spr_margin[r.status < UNSTABLE]),
        "parameters": {k: _stats(v) for k, v in r.params.items()},
        "nominal": {
            "params": {k: _json_float(v) for k, v in r.nominal["params"].items()},
            "metrics": {k: _json_float(v) for k, v in r.nominal["metrics"].items()},
            "mu_star": _json_float(r.nominal["mu_star"]),
            "spr_margin": _json_float(r.nominal["spr_margin"]),
            "spr_ok": bool(r.nominal["spr_ok"]),
            "status": STATUS[int(r.nominal["status"])],
        },
    }


def _json_float(v) -> float | None:
    v = float(v)
    return v if math.isfinite(v) else None


# ---------------------------------------------------------------------------------------
# Files.


def _npz_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    """A deterministic .npz (sorted names, fixed zip timestamps, no pickles)."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_STORED) as zf:
        for name in sorted(arrays):
            info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.create_system = 3
            info.external_attr = 0o644 << 16
            b = io.BytesIO()
            np.lib.format.write_array(b, np.ascontiguousarray(arrays[name]), allow_pickle=False)
            zf.writestr(info, b.getvalue())
    return buf.getvalue()


def _atomic_write(path: Path, data: bytes) -> None:
    from ._io import atomic_write_bytes

    atomic_write_bytes(path, data)
    # Make the rename itself durable.
    try:
        fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
    except OSError:
        pass


def _chunk_path(out: Path, k: int) -> Path:
    return out / "chunks" / f"chunk_{k:06d}.bin"


def _write_chunk(path: Path, arrays: dict[str, np.ndarray], config_hash: str) -> None:
    payload = _npz_bytes({**arrays, "config_hash": np.asarray(config_hash)})
    _atomic_write(path, _MAGIC + hashlib.sha256(payload).hexdigest().encode() + b"\n" + payload)


def _read_chunk(path: Path, config_hash: str, expected_index: np.ndarray) -> dict[str, np.ndarray] | None:
    """The chunk's arrays if the file is complete, uncorrupted and belongs to this config."""
    try:
        data = path.read_bytes()
    except OSError:
        return None
    head, sep, payload = data.partition(b"\n")
    if not sep or not head.startswith(_MAGIC) or hashlib.sha256(payload).hexdigest().encode() != head[len(_MAGIC) :]:
        return None
    try:
        with np.load(io.BytesIO(payload), allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except Exception:  # a valid checksum over a broken archive: treat as corrupt
        return None
    stored = np.asarray(arrays.pop("config_hash", np.asarray(""))).reshape(-1)
    if stored.size != 1 or str(stored[0]) != config_hash:
        return None
    if not np.array_equal(arrays.get("index"), expected_index):
        return None
    return arrays


def _fmt(v) -> str:
    if isinstance(v, (np.bool_, bool)):
        return "True" if v else "False"
    if isinstance(v, (np.integer, int)):
        return str(int(v))
    if isinstance(v, (np.floating, float)):
        return repr(float(v))
    return str(v)


def _csv_bytes(r: SweepResult) -> bytes:
    cols = r.table()
    names = list(cols)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(names)
    arrays = [cols[k] for k in names]
    for i in range(r.n_samples):
        w.writerow([_fmt(a[i]) for a in arrays])
    return buf.getvalue().encode()


def _png_bytes(fig) -> bytes:
    import warnings

    buf = io.BytesIO()
    with warnings.catch_warnings():  # degenerate (all-NaN) panels: the summary reports them
        warnings.simplefilter("ignore", RuntimeWarning)
        fig.savefig(buf, format="png", metadata={"Software": None})
    return buf.getvalue()


def plot_envelope(r: SweepResult, title: str = "") -> bytes:
    """θ(t) and u(t) percentile bands over the finished samples, the nominal on top (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ._plot import STYLE

    sel = r.status <= SPR_VIOLATED
    t = r.t
    with plt.rc_context(STYLE):
        fig, axes = plt.subplots(1, 2, figsize=(10.0, 4.0), constrained_layout=True)
        for ax, data, nom, scale, label in (
            (axes[0], r.theta, r.nominal["theta"], 180.0 / math.pi, "fin angle θ [deg]"),
            (axes[1], r.u, r.nominal["u"], 1.0, "control voltage u [V]"),
        ):
            d = data[sel] * scale
            if d.shape[0]:
                q = np.percentile(d, [1, 5, 25, 50, 75, 95, 99], axis=0)
                ax.fill_between(t, q[0], q[6], color="C0", alpha=0.15, lw=0, label="1–99 %")
                ax.fill_between(t, q[1], q[5], color="C0", alpha=0.25, lw=0, label="5–95 %")
                ax.fill_between(t, q[2], q[4], color="C0", alpha=0.4, lw=0, label="25–75 %")
                ax.plot(t, q[3], color="C0", lw=1.2, label="median")
            ax.plot(t, np.asarray(nom) * scale, color="k", lw=1.4, ls="--", label="nominal")
            ax.set_xlabel("time [s]")
            ax.set_ylabel(label)
            ax.legend(loc="best")
        axes[0].set_title(f"fin angle: {int(sel.sum())} of {r.n_samples} samples finished")
        axes[1].set_title("control input")
        if title:
            fig.suptitle(title)
        data = _png_bytes(fig)
        plt.close(fig)
    return data


def plot_histograms(r: SweepResult, title: str = "") -> bytes:
    """Histograms of settling time, peak voltage and ISE; SPR-violating samples stacked in red (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import MaxNLocator

    from ._plot import STYLE

    sel = r.status <= SPR_VIOLATED
    labels = {"settling_time": "settling time [s]", "peak_voltage": "peak |u| [V]", "ise_theta": "ISE ∫(θ−θ_cmd)² dt [rad²·s]"}
    with plt.rc_context(STYLE):
        fig, axes = plt.subplots(1, len(HIST_METRICS), figsize=(12.0, 3.8), constrained_layout=True)
        for ax, k in zip(axes, HIST_METRICS):
            x = r.metrics[k]
            fin = sel & np.isfinite(x)  # settling/rise: NaN when never reached (counted in the title)
            a, b = x[fin & r.spr_ok], x[fin & ~r.spr_ok]
            both = np.concatenate([a, b])
            if both.size:
                lo, hi = float(both.min()), float(both.max())
                edges = np.linspace(lo, hi if hi > lo else lo + 1.0, 41)
                ax.hist([a, b], bins=edges, stacked=True, color=["C0", "C3"],
                        label=[f"SPR ok ({a.size})", f"SPR violated ({b.size})"])
            nom = float(r.nominal["metrics"][k])
            if math.isfinite(nom):
                ax.axvline(nom, color="k", ls="--", lw=1.2, label="nominal")
            ax.set_xlabel(labels.get(k, k))
            ax.set_ylabel("samples")
            ax.yaxis.set_major_locator(MaxNLocator(integer=True))
            if k in NOT_REACHED_NAN:
                n_nr = int(np.sum(sel & np.isnan(x)))
                if n_nr:
                    ax.set_title(f"{n_nr} finished sample(s) never reach it within T (not shown)", fontsize=8)
            if ax.get_legend_handles_labels()[0]:
                ax.legend(loc="best")
        n_bad = int(np.sum(~sel))
        fig.suptitle((title + ": " if title else "") + f"{int(sel.sum())} finished samples ({n_bad} excluded: unstable/failed/invalid)")
        data = _png_bytes(fig)
        plt.close(fig)
    return data


def _trajectories_bytes(r: SweepResult) -> bytes:
    return _npz_bytes(
        {
            "index": r.index,
            "t": r.t,
            "theta": r.theta,
            "u": r.u,
            "status": r.status,
            "nominal_theta": np.asarray(r.nominal["theta"]),
            "nominal_u": np.asarray(r.nominal["u"]),
        }
    )


def write_outputs(r: SweepResult, out: str | os.PathLike, *, save_trajectories: bool = False, title: str = "") -> None:
    """Write samples.csv, summary.json, envelope.png, histograms.png (and trajectories.npz)."""
    out = Path(out)
    _atomic_write(out / "samples.csv", _csv_bytes(r))
    summary = json.dumps(r.summary(), indent=2, sort_keys=True, allow_nan=False) + "\n"
    _atomic_write(out / "summary.json", summary.encode())
    _atomic_write(out / "envelope.png", plot_envelope(r, title))
    _atomic_write(out / "histograms.png", plot_histograms(r, title))
    if save_trajectories:
        _atomic_write(out / "trajectories.npz", _trajectories_bytes(r))


# ---------------------------------------------------------------------------------------
# Configuration.


def _config_hash(scenario: Scenario, spec: UncertainSpec, *, seed, n_samples, batch_size, n_traj) -> tuple[str, dict]:
    from ._io import scenario_to_dict, to_jsonable

    h = hashlib.sha256()
    for leaf in jax.tree.leaves(eqx.filter(scenario, eqx.is_array)):
        a = np.asarray(leaf)
        h.update(f"{a.dtype.str}{a.shape}".encode())
        h.update(np.ascontiguousarray(a).tobytes())
    try:
        scen = to_jsonable(scenario_to_dict(scenario))
    except Exception:  # the dict form is informative only; the leaves above are hashed
        scen = None
    solver = scenario.options.solver
    config = {
        "format": FORMAT,
        "jaxfin": __version__,
        "scenario": scen,
        "scenario_leaves_sha256": h.hexdigest(),
        "solver": type(solver).__name__ + ":" + type(getattr(solver, "solver", solver)).__name__,
        "uncertain": spec.describe(),
        "seed": seed,
        "n_samples": n_samples,
        "batch_size": batch_size,
        "n_traj": n_traj,
        "metrics": list(SCALAR_METRICS),
    }
    text = json.dumps(config, sort_keys=True, allow_nan=True)
    return hashlib.sha256(text.encode()).hexdigest(), config


def _version() -> str:
    return __version__


def _config_difference(old: dict, new: dict) -> str:
    """Which settings differ between two manifests' `config` dicts, in words."""
    diffs = []
    for key in ("seed", "n_samples", "batch_size", "n_traj", "solver", "jaxfin", "metrics"):
        if old.get(key) != new.get(key):
            diffs.append(f"{key} {old.get(key)!r} → {new.get(key)!r}")
    if old.get("uncertain") != new.get("uncertain"):
        a, b = old.get("uncertain") or {}, new.get("uncertain") or {}
        names = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k)) if isinstance(a, dict) and isinstance(b, dict) else []
        diffs.append("[uncertain] " + (", ".join(names) if names else "table"))
    sa, sb = old.get("scenario") or {}, new.get("scenario") or {}
    keys = sorted(
        f"{t}.{k}"
        for t in set(sa) | set(sb)
        for k in set(sa.get(t) or {}) | set(sb.get(t) or {})
        if (sa.get(t) or {}).get(k) != (sb.get(t) or {}).get(k)
    )
    if keys:
        diffs.append("scenario " + ", ".join(keys[:6]) + (" …" if len(keys) > 6 else ""))
    elif old.get("scenario_leaves_sha256") != new.get("scenario_leaves_sha256"):
        diffs.append("scenario (an array value)")
    return "; ".join(diffs) if diffs else "the configuration hash differs (another jaxfin version?)"


# The ensemble of `jaxfin sweep` without --config (the paper's scenario; the same table as
# examples/sweep_paper.toml): modal damping 0.3 … 0.8 %, the CFD moment slope and offset
# ±10 % (1σ), the substrate modulus ±5 % (1σ, truncated at ±15 %).
DEFAULT_UNCERTAIN = {
    "zeta": {"dist": "uniform", "low": 0.003, "high": 0.008},
    "p_a": {"dist": "normal", "rel_std": 0.10},
    "m_a0": {"dist": "normal", "rel_std": 0.10},
    "E_b": {"dist": "truncnormal", "rel_std": 0.05, "rel_low": -0.15, "rel_high": 0.15},
}


def load_sweep_config(path: str | os.PathLike) -> tuple[Scenario, UncertainSpec]:
    """Read a sweep file (a scenario TOML plus an `[uncertain]` table) and validate both."""
    from ._io import load_scenario

    scenario, extras = load_scenario(path, extra_tables=("uncertain",))
    if "uncertain" not in extras:
        raise ValueError(f"sweep file {str(path)!r} has no [uncertain] table: add one, e.g. zeta = {{ dist = \"uniform\", low = 0.003, high = 0.008 }}")
    return scenario, parse_uncertain(extras["uncertain"], scenario, source=str(path))


def _remove_stale_temporaries(out: Path) -> None:
    """Temporary files of writes that a kill interrupted (never renamed into place)."""
    ours = (*FINAL_FILES, "manifest.json")
    for folder, names in ((out, ours), (out / "chunks", None)):
        if not folder.is_dir():
            continue
        for p in folder.iterdir():
            n = p.name
            if n.startswith(".") and n.endswith(".tmp") and (
                names is None and n.startswith(".chunk_") or names is not None and any(n.startswith(f".{f}.") for f in names)
            ):
                try:
                    p.unlink()
                except OSError:
                    pass


def _read_manifest(out: Path) -> dict | None:
    """The manifest of the sweep in `out`, or None (read-only)."""
    try:
        return json.loads((out / "manifest.json").read_text())
    except (OSError, ValueError):
        return None


def _prepare_out(out: Path, *, resume: bool, force: bool) -> dict | None:
    """Check the output directory's state. Returns the old manifest when resuming."""
    if resume and force:
        raise ValueError("--resume and --force exclude each other: resume keeps the finished chunks, force deletes them")
    if out.exists() and not out.is_dir():
        raise NotADirectoryError(f"output path {str(out)!r} exists and is not a directory")
    entries = [p for p in out.iterdir() if p.name != JOB_MARKER] if out.exists() else []
    manifest_path = out / "manifest.json"
    if resume:
        if not manifest_path.exists():
            # A kill before the manifest's rename leaves only an empty chunks/ (and temporaries):
            # nothing finished, so resuming is starting afresh.
            _remove_stale_temporaries(out)
            chunks_dir = out / "chunks"
            entries = [p for p in entries if p.exists() and not (p == chunks_dir and p.is_dir() and not any(p.iterdir()))]
            if entries:
                raise FileExistsError(
                    f"output directory {str(out)!r} holds no sweep manifest, so there is nothing to resume; "
                    "use --force to overwrite it or choose another --out"
                )
            return None
        _remove_stale_temporaries(out)
        try:
            return json.loads(manifest_path.read_text())
        except (OSError, ValueError) as e:
            raise ValueError(f"cannot resume: {str(manifest_path)!r} is unreadable ({e}); use --force to start over") from None
    if entries and not force:
        made = read_job_marker(out)
        if made and made.get("command") != "sweep":
            held = f"it holds the outputs of `jaxfin {made.get('command')}`; choose another --out, or "
        elif not manifest_path.exists():
            held = "it holds files that are not a sweep's; choose another --out, or "
        else:
            held = ""
        raise FileExistsError(
            f"output directory {str(out)!r} is not empty: {held}pass --resume to continue the sweep in it "
            "or --force to overwrite it"
        )
    _remove_stale_temporaries(out)
    if force:
        # Delete only what a sweep writes there.
        chunks = out / "chunks"
        if chunks.is_dir():
            for p in chunks.iterdir():
                if p.name.startswith("chunk_") or p.name.startswith(".chunk_"):
                    p.unlink()
        for name in (*FINAL_FILES, "manifest.json"):
            if (out / name).exists():
                (out / name).unlink()
    return None


def _chunk_indices(k: int, chunk_size: int, n_samples: int) -> np.ndarray:
    """The indices chunk k holds (chunk 0 also the nominal scenario, index −1)."""
    idx = np.arange(k * chunk_size, min((k + 1) * chunk_size, n_samples), dtype=np.int64)
    return np.concatenate([[-1], idx]) if k == 0 else idx


def _open_out(out: Path | None, old: dict | None, *, chunk_size, n_samples, config_hash, config_dict, seed, batch_size,
              n_traj, job_config):
    """Process 0's side of the output directory (`old`: the manifest being resumed, from
    `_prepare_out`): check it, write the marker and manifest of a new sweep, read the finished
    chunks of a resumed one. **Returns** `(chunk_size, {k: arrays} of the good finished
    chunks, number of corrupt/partial chunk files to recompute)`."""
    if out is None:
        return (256 if chunk_size is None else chunk_size), {}, 0
    if old is not None:
        if old.get("config_hash") != config_hash:
            diff = _config_difference(old.get("config") or {}, config_dict)
            made = read_job_marker(out)
            by = f" (it was made by `jaxfin sweep --config {made['config']}`)" if made and made.get("config") else ""
            raise ValueError(
                f"cannot resume in {str(out)!r}: it holds a sweep of a different configuration{by}: {diff}; "
                "use --force to overwrite it or choose another --out"
            )
        chunk_size = int(old["chunk_size"])
    from ._io import ensure_writable_dir

    ensure_writable_dir(out)
    ensure_writable_dir(out / "chunks")
    chunk_size = 256 if chunk_size is None else chunk_size
    n_chunks = -(-n_samples // chunk_size)
    if old is None:
        manifest = {
            "format": FORMAT,
            "config_hash": config_hash,
            "seed": seed,
            "n_samples": n_samples,
            "chunk_size": chunk_size,
            "n_chunks": n_chunks,
            "batch_size": batch_size,
            "n_traj": n_traj,
            "config": config_dict,
        }
        write_json(out / JOB_MARKER, {"command": "sweep", "config": job_config, "jaxfin": _version()})
        _atomic_write(out / "manifest.json", json_bytes(manifest, sort_keys=True))
        return chunk_size, {}, 0
    reused, n_bad = {}, 0
    for k in range(n_chunks):
        path = _chunk_path(out, k)
        arrays = _read_chunk(path, config_hash, _chunk_indices(k, chunk_size, n_samples))
        if arrays is not None:
            reused[k] = arrays
        elif path.exists():
            n_bad += 1
    return chunk_size, reused, n_bad


def _share_plan(chunk_size, reused: dict, n_recomputed: int, error: BaseException | None, config_hash: str):
    """Process 0's plan (or its error) on every process: `(chunk_size, reused, n_recomputed,
    error message or None)`. A process whose sweep differs from process 0's gets an error."""
    data = None
    if _dist.is_writer():
        plan = {"chunk_size": chunk_size, "reused": sorted(reused), "recomputed": n_recomputed,
                "config_hash": config_hash, "error": None if error is None else " ".join(str(error).split())}
        arrays = {f"{k}/{name}": v for k, a in reused.items() for name, v in a.items()}
        data = _npz_bytes({"plan": np.asarray(json.dumps(plan)), **arrays})
    with np.load(io.BytesIO(_dist.broadcast_bytes(data)), allow_pickle=False) as z:
        plan = json.loads(str(z["plan"].reshape(-1)[0]))
        out: dict[int, dict] = {k: {} for k in plan["reused"]}
        for key in z.files:
            if key != "plan":
                k, name = key.split("/", 1)
                out[int(k)][name] = z[key]
    if plan["error"] is None and plan["config_hash"] != config_hash:
        raise ValueError(
            f"process {jax.process_index()} runs a different sweep than process 0 (config hash {config_hash[:12]}… ≠ "
            f"{plan['config_hash'][:12]}…): start every process with the same command and files"
        )
    return plan["chunk_size"], out, plan["recomputed"], plan["error"]


# ---------------------------------------------------------------------------------------
# The API.


def sweep(
    config: str | os.PathLike | Scenario,
    uncertain: dict | UncertainSpec | None = None,
    *,
    n_samples: int | None = None,
    seed: int | None = None,
    chunk_size: int | None = None,
    batch_size: int | None = None,
    n_traj: int | None = None,
    out: str | os.PathLike | None = None,
    resume: bool = False,
    force: bool = False,
    save_trajectories: bool = False,
    devices=None,
    progress: bool | None = None,
    on_chunk: Callable[[int, int], None] | None = None,
    title: str = "",
    job_config: str | os.PathLike | None = None,
) -> SweepResult:
    """Run a Monte Carlo sweep and return the table as numpy arrays.

    **Arguments:**
    - `config`: a sweep TOML file (scenario tables + `[uncertain]`), or a `Scenario`.
    - `uncertain`: the `[uncertain]` table as a dict (or a parsed `UncertainSpec`); required
      with a `Scenario`, and overrides the file's table when given with a path.
    - `n_samples`: N ≥ 1 samples, indices 0 … N−1 (< 2³²); required unless resuming.
    - `seed`: the one seed all samples derive from (integer ≥ 0; default 0).
    - `chunk_size`: samples per checkpointed chunk (default 256).
    - `batch_size`: samples vmapped together per device (default `DEFAULT_BATCH_SIZE`; part of
      the config).
    - `n_traj`: points of the coarse θ(t), u(t) grid kept per sample (≥ 2; default 101).
    On resume every one of these five left out (None) is taken from the manifest, and one
    given must equal the manifest's (else a `ValueError` naming it).
    - `out`: a directory to write chunks and the final files to; `None` keeps all in memory.
    - `resume`, `force`: see the module docs. `save_trajectories`: also write trajectories.npz.
    - `devices`: the devices to shard over (default `jax.devices()`).
    - `progress`: draw a progress bar on stderr (default: when stderr is a terminal).
    - `on_chunk(k, n_done)`: called after chunk k is finished (and written).
    - `job_config`: the config path recorded in the job marker (default: `config` if a path).

    **Returns:** a `SweepResult`.

    **Raises:** `ValueError` / `TypeError` for bad inputs (before any compilation);
    `FileExistsError` for a non-empty `out` without `resume`/`force`; `ValueError` when
    `resume` meets a different config.
    """
    from ._progress import Progress

    if isinstance(config, Scenario):
        if uncertain is None:
            raise TypeError("sweep(scenario, uncertain): with a Scenario, give the uncertain table as `uncertain=`")
        scenario = config
        spec = uncertain if isinstance(uncertain, UncertainSpec) else parse_uncertain(uncertain, scenario)
    elif isinstance(config, (str, os.PathLike)):
        if uncertain is None:
            scenario, spec = load_sweep_config(config)
        else:
            from ._io import load_scenario

            scenario, _ = load_scenario(config, extra_tables=("uncertain",))
            spec = uncertain if isinstance(uncertain, UncertainSpec) else parse_uncertain(uncertain, scenario)
    else:
        raise TypeError(f"config = {config!r} is invalid: must be a sweep TOML path or a jaxfin.Scenario")
    if job_config is None and isinstance(config, (str, os.PathLike)):
        job_config = config
    job_config = str(Path(job_config).resolve()) if job_config is not None else None
    for name, v in (("resume", resume), ("force", force), ("save_trajectories", save_trajectories)):
        if not isinstance(v, bool):
            raise TypeError(f"{name} = {v!r} is invalid: must be True or False")
    # Bad values are errors before anything in `out` is touched.
    for name, v, low, high in (("n_samples", n_samples, 1, 2**32 - 1), ("seed", seed, 0, 2**63 - 1),
                               ("batch_size", batch_size, 1, 1 << 20), ("n_traj", n_traj, 2, 100_000),
                               ("chunk_size", chunk_size, 1, None)):
        if v is not None:
            check_int(name, v, low=low, high=high)
    out_path = Path(out) if out is not None else None
    writer = _dist.is_writer()
    old = None
    if out_path is not None and (writer or resume):
        # Only process 0 checks and cleans the directory; the others (resuming) read its
        # manifest for the settings left out.
        old = _prepare_out(out_path, resume=resume, force=force) if writer else _read_manifest(out_path)
    # The fixed settings of a sweep: on resume, each one left out is the manifest's, and
    # each one given must equal it.
    given = {"n_samples": n_samples, "seed": seed, "batch_size": batch_size, "n_traj": n_traj, "chunk_size": chunk_size}
    if old is not None:
        for name, v in given.items():
            if name not in old:
                continue
            if v is None:
                given[name] = old[name]
            elif v != old[name]:
                flag = "--" + name.replace("_", "-")
                raise ValueError(
                    f"cannot resume in {str(out_path)!r}: {name} = {v} differs from the {old[name]} this sweep was "
                    f"started with; leave {flag} out (resume takes it from the manifest) or give {old[name]}"
                )
    defaults = {"seed": 0, "batch_size": DEFAULT_BATCH_SIZE, "n_traj": 101}
    for name, v in defaults.items():
        if given[name] is None:
            given[name] = v
    if given["n_samples"] is None:
        raise TypeError("n_samples is required (except on resume, which takes it from the manifest)")
    n_samples, seed, batch_size, n_traj, chunk_size = (given[k] for k in ("n_samples", "seed", "batch_size", "n_traj", "chunk_size"))
    check_int("n_samples", n_samples, low=1, high=2**32 - 1)
    check_int("seed", seed, low=0, high=2**63 - 1)
    check_int("batch_size", batch_size, low=1, high=1 << 20)
    check_int("n_traj", n_traj, low=2, high=100_000)
    if chunk_size is not None:
        check_int("chunk_size", chunk_size, low=1)
    devices = list(jax.devices() if devices is None else devices)
    if not devices:
        raise ValueError("devices is empty: give at least one jax device")
    config_hash, config_dict = _config_hash(
        scenario, spec, seed=seed, n_samples=n_samples, batch_size=batch_size, n_traj=n_traj
    )
    nominal_cert = scenario.spr()
    if not bool(nominal_cert.stable):
        warn("the nominal plant is unstable: unstable samples will be integrated at full cost (no stable stand-in)")

    reused: dict[int, dict] = {}
    n_recomputed = 0
    error = None
    if writer:
        try:
            chunk_size, reused, n_recomputed = _open_out(
                out_path, old, chunk_size=chunk_size, n_samples=n_samples, config_hash=config_hash,
                config_dict=config_dict, seed=seed, batch_size=batch_size, n_traj=n_traj, job_config=job_config,
            )
        except (ValueError, TypeError, OSError) as e:
            if not _dist.is_multiprocess():
                raise
            error = e
    if _dist.is_multiprocess():
        chunk_size, reused, n_recomputed, message = _share_plan(chunk_size, reused, n_recomputed, error, config_hash)
        if error is not None:
            raise error
        if message is not None:
            raise ValueError(f"process 0 stopped the sweep: {message}")
    n_chunks = -(-n_samples // chunk_size)

    engine = _Engine(scenario, spec, seed, n_traj, batch_size, devices)
    chunks: list[dict] = []
    nominal_row = None
    n_reused = n_skipped = 0
    t_start = time.perf_counter()
    bar = Progress(n_samples, label="sweep", unit="samples", enabled=progress if writer else False)
    with bar:
        for k in range(n_chunks):
            expected = _chunk_indices(k, chunk_size, n_samples)
            idx = expected[expected >= 0]
            arrays = reused.get(k)
            if arrays is not None:
                n_reused += 1
                n_skipped += idx.size
                bar.skip(idx.size)
            else:
                try:
                    arrays = {"index": expected, **engine.run(expected)}
                except _dist.ProcessLostError as e:
                    kept = f"the finished chunks are kept in {str(out_path)!r}: " if out_path is not None else ""
                    raise _dist.ProcessLostError(f"{e}; {kept}rerun every process with --resume") from None
                if out_path is not None and writer:
                    _write_chunk(_chunk_path(out_path, k), arrays, config_hash)
                bar.update(idx.size)
            if k == 0:
                nominal_row = {name: v[0] for name, v in arrays.items()}
                arrays = {name: v[1:] for name, v in arrays.items()}
            chunks.append(arrays)
            if on_chunk is not None:
                on_chunk(k, int(idx[-1]) + 1)
    elapsed = time.perf_counter() - t_start
    table = {name: np.concatenate([c[name] for c in chunks]) for name in chunks[0]}
    t = np.linspace(0.0, float(scenario.options.T), n_traj)
    split = lambda row, prefix: {name[2:]: row[name] for name in row if name.startswith(prefix)}
    result = SweepResult(
        index=table["index"],
        params={n: table[f"p:{n}"] for n in spec.names},
        metrics={k: table[f"m:{k}"] for k in SCALAR_METRICS},
        mu_star=np.where(table["status"] == INVALID, np.nan, table["mu_star"]),
        spr_margin=np.where(table["status"] == INVALID, np.nan, table["spr_margin"]),
        spr_ok=table["spr_ok"].astype(bool),
        status=table["status"].astype(np.int8),
        num_steps=table["num_steps"],
        t=t,
        theta=table["theta"],
        u=table["u"],
        nominal={
            "params": {n: nominal_row[f"p:{n}"] for n in spec.names},
            "metrics": split(nominal_row, "m:"),
            **{k: nominal_row[k] for k in ("mu_star", "spr_margin", "spr_ok", "status", "theta", "u")},
        },
        config_hash=config_hash,
        seed=seed,
    )
    if out_path is not None and writer:
        write_outputs(result, out_path, save_trajectories=save_trajectories, title=title)
    _LAST_RUN.clear()
    _LAST_RUN.update(
        elapsed_s=elapsed, samples_computed=n_samples - n_skipped, chunks_reused=n_reused, chunks_recomputed=n_recomputed,
        n_devices=len(devices),
    )
    return result


# Timing and resume statistics of the last `sweep` call in this process (for the CLI).
_LAST_RUN: dict[str, Any] = {}
