"""The sweep table (`SweepResult`), how a run went (`RunStats`) and the summary statistics."""

from __future__ import annotations

from typing import Any, NamedTuple

import equinox as eqx
import numpy as np

from .._io import json_float
from .._metrics import NOT_REACHED_NAN, SCALAR_METRICS
from .._io import import_pandas as _pandas
from .._study.status import INVALID, OK, SPR_VIOLATED, STATUS, UNSTABLE
from .store import FORMAT

PERCENTILES = (1, 5, 50, 95, 99)
# The percentiles of the θ(t), u(t) envelope (envelope.png), per time point.
ENVELOPE_PERCENTILES = (1, 5, 25, 50, 75, 95, 99)
# The yes/no columns of the samples table: True/False in every file (`settled` is empty in
# samples.csv, null in samples.parquet and <NA> in pandas for a sample without metrics).
FLAG_COLUMNS = ("settled", "spr_ok")


class RunStats(NamedTuple):
    """How one `sweep` call went (timing and resume; never written to a file).

    - `elapsed_s`: wall time of the chunk loop [s], compilation included.
    - `samples_computed`: samples computed by this call (not read from finished chunks).
    - `chunks_reused`: finished chunks read back on resume.
    - `chunks_recomputed`: corrupt or partial chunk files found on resume (recomputed).
    - `n_devices`: devices the samples were spread over.
    - `first_microbatch_s`: wall time of the first microbatch [s] (compilation and one run).
    - `samples_per_s`: the progress bar's rate (`jaxfin._progress.Progress.rate`): the samples
      after the first computed chunk (compilation, the nominal's extra microbatch) over the
      wall time since it, the chunks' writing included; all devices; NaN with a single chunk.
    """

    elapsed_s: float
    samples_computed: int
    chunks_reused: int
    chunks_recomputed: int
    n_devices: int
    first_microbatch_s: float = float("nan")
    samples_per_s: float = float("nan")


class SweepRows:
    """What a sweep's rows give, the same in memory (`SweepResult`) and on disk
    (`jaxfin._sweep.stream.SweepView`, its columns read lazily) and for one chunk's rows
    (`_ChunkRows`): each needs a `status` (N,) int8 column (`STATUS` codes)."""

    @property
    def finished(self) -> np.ndarray:
        """(N,) bool: the rows that ran to the end (`ok` or `spr_violated`): the ones with metrics."""
        return self.status <= SPR_VIOLATED

    @property
    def status_names(self) -> np.ndarray:
        return np.asarray(STATUS)[self.status]

    def table(self) -> dict[str, np.ndarray]:
        """The columns of the samples table, in order (`settled` 1.0/0.0/NaN, `spr_ok` bool;
        all rows in memory)."""
        return table_columns(self)


class SweepResult(SweepRows, eqx.Module):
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
    - `run_stats`: a `RunStats` of the `sweep` call that made it (None when read back with
      `jaxfin.load`); not part of any file.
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
    run_stats: RunStats | None = eqx.field(static=True, default=None)

    @property
    def n_samples(self) -> int:
        return int(self.index.shape[0])

    def summary(self) -> dict:
        """Counts per status and statistics over the `ok` samples (see `summary.json`)."""
        return _summary(self)

    def envelope(self) -> dict[str, np.ndarray]:
        """The `ENVELOPE_PERCENTILES` of θ [rad] and u [V] over the finished samples, per
        time point: {"theta": (7, n_traj), "u": (7, n_traj)}."""
        sel = self.finished
        return {"theta": _envelope_quantiles(self.theta[sel]), "u": _envelope_quantiles(self.u[sel])}

    def to_pandas(self, columns: list[str] | None = None):
        """The `samples.csv` table as a `pandas.DataFrame` (needs pandas, an optional extra);
        the flags (`FLAG_COLUMNS`) as pandas' nullable "boolean"."""
        return table_frame(table_columns(self, columns))


def table_columns(r, columns: list[str] | None = None) -> dict[str, np.ndarray]:
    """The samples table of a `SweepResult` (or `SweepView`, or one chunk), in column order:
    index, the parameters, every metric, num_steps, mu_star, spr_margin, spr_ok, status
    (words); only `columns` (in that order) if given."""
    names = ["index", *r.params, *r.metrics, "num_steps", "mu_star", "spr_margin", "spr_ok", "status"]
    if columns is not None:
        unknown = [c for c in columns if c not in names]
        if unknown:
            raise ValueError(f"columns = {unknown!r}: not in the samples table (its columns: {', '.join(names)})")
        names = [c for c in names if c in columns]
    get = {"index": lambda: r.index, "num_steps": lambda: r.num_steps, "mu_star": lambda: r.mu_star,
           "spr_margin": lambda: r.spr_margin, "spr_ok": lambda: r.spr_ok, "status": lambda: r.status_names}
    return {n: get[n]() if n in get else (r.params[n] if n in r.params else r.metrics[n]) for n in names}


def flag_cells(v: np.ndarray) -> np.ndarray:
    """A flag column as the words of samples.csv: "True", "False", "" (no value: NaN)."""
    v = np.asarray(v, dtype=np.float64)
    return np.where(np.isnan(v), "", np.where(v == 1.0, "True", "False"))


def table_frame(cols: dict[str, np.ndarray]):
    """A `pandas.DataFrame` of `table_columns`, the flags as nullable "boolean"."""
    pd = _pandas()
    out = {}
    for k, v in cols.items():
        if k in FLAG_COLUMNS:
            v = np.asarray(v, dtype=np.float64)
            v = pd.array(np.where(np.isnan(v), False, v == 1.0), dtype="boolean")
            v[np.isnan(np.asarray(cols[k], dtype=np.float64))] = pd.NA
        out[k] = v
    return pd.DataFrame(out)


def _envelope_quantiles(d: np.ndarray, overwrite: bool = False) -> np.ndarray:
    """`ENVELOPE_PERCENTILES` over the rows of d (n, m) per column: (7, m); NaN without rows.
    `overwrite`: partition d in place (no copy; the same values)."""
    if d.shape[0] == 0:
        return np.full((len(ENVELOPE_PERCENTILES), d.shape[1]), np.nan)
    return np.percentile(d, ENVELOPE_PERCENTILES, axis=0, overwrite_input=overwrite)


def _from_chunks(chunks: list[dict], *, names, t, config_hash: str, seed: int, run_stats: RunStats | None = None) -> SweepResult:
    """The `SweepResult` of a sweep's chunks in order (chunk 0's first row: the nominal);
    `names`: the uncertain parameters, in the order of the table's columns."""
    nominal_row = {name: v[0] for name, v in chunks[0].items()}
    chunks = [{name: v[1:] for name, v in chunks[0].items()}, *chunks[1:]]
    table = {name: np.concatenate([c[name] for c in chunks]) for name in chunks[0]}
    split = lambda row, prefix: {name[2:]: row[name] for name in row if name.startswith(prefix)}
    status = table["status"].astype(np.int8)
    return SweepResult(
        index=table["index"],
        params={n: table[f"p:{n}"] for n in names},
        metrics={k: table[f"m:{k}"] for k in SCALAR_METRICS},
        mu_star=np.where(status == INVALID, np.nan, table["mu_star"]),
        spr_margin=np.where(status == INVALID, np.nan, table["spr_margin"]),
        spr_ok=table["spr_ok"].astype(bool),
        status=status,
        num_steps=table["num_steps"],
        t=t,
        theta=table["theta"],
        u=table["u"],
        nominal={
            "params": {n: nominal_row[f"p:{n}"] for n in names},
            "metrics": split(nominal_row, "m:"),
            **{k: nominal_row[k] for k in ("mu_star", "spr_margin", "spr_ok", "status", "theta", "u")},
        },
        config_hash=config_hash,
        seed=seed,
        run_stats=run_stats,
    )


# ---------------------------------------------------------------------------------------
# Summary statistics (`summary.json`).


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
    finished = r.finished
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
            "params": {k: json_float(v) for k, v in r.nominal["params"].items()},
            "metrics": {k: json_float(v) for k, v in r.nominal["metrics"].items()},
            "mu_star": json_float(r.nominal["mu_star"]),
            "spr_margin": json_float(r.nominal["spr_margin"]),
            "spr_ok": bool(r.nominal["spr_ok"]),
            "status": STATUS[int(r.nominal["status"])],
        },
    }
