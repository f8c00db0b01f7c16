"""`jaxfin.load(DIR)`: read any output directory back into a typed result (numpy arrays).

The kind of a directory is the `command` of its job marker (`.jaxfin-job.json`, written by
`jaxfin._io.prepare_out_dir`), or, for directories written before markers, guessed from
its files. JSON `null` is read back as NaN where a number is expected (a time never
reached, a non-finite value: see `jaxfin._io`). pandas is optional: `.to_pandas()` imports it
and raises an `ImportError` that says so when it is missing.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ._io import import_pandas as _pandas, read_job_marker
from ._metrics import METRIC_UNITS, SCALAR_METRICS
from ._params import UNCERTAIN
from ._runs import TRAJECTORY_KEYS
from ._sweep.stream import SweepView


def _num(v: Any) -> float:
    """A JSON number or null (→ NaN)."""
    return float("nan") if v is None else float(v)


def _metrics(d: dict) -> dict[str, Any]:
    out = {k: _num(d.get(k)) for k in SCALAR_METRICS if k != "settled"}
    out["settled"] = bool(d.get("settled", False))
    out["peak_modal"] = np.asarray([_num(v) for v in d.get("peak_modal", [])], dtype=float)
    return out


def _read_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise FileNotFoundError(f"{str(path)!r} is missing: the directory is not a complete jaxfin output") from None


@dataclass(frozen=True)
class SimulateOutput:
    """`jaxfin simulate`: `trajectory` {name: array} (see `jaxfin simulate --help`, SI),
    `metrics` {name: float, `settled`: bool, `peak_modal`: array}, `solver_ok`,
    `solver_result` (the outcome word: "ok", "diverged", "step_size_collapsed", "max_steps_reached"), `num_steps`, `mu_star`, `spr_margin`, `spr_ok`, `scenario` (dict)."""

    path: Path
    trajectory: dict[str, np.ndarray]
    metrics: dict[str, Any]
    solver_ok: bool
    solver_result: str
    num_steps: int
    mu_star: float
    spr_margin: float
    spr_ok: bool
    scenario: dict = field(repr=False)
    kind: str = "simulate"

    def to_pandas(self):
        """The trajectory, one row per saved instant, columns in the order of
        `jaxfin._runs.TRAJECTORY_KEYS` (`t` first; `nu_1..3`, `eta_1..`, `eta_dot_1..`)."""
        cols = {}
        for k, v in self.trajectory.items():
            if v.ndim == 1:
                cols[k] = v
            else:
                cols.update({f"{k}_{i + 1}": v[:, i] for i in range(v.shape[1])})
        return _pandas().DataFrame(cols)


@dataclass(frozen=True)
class CaseTable:
    """`jaxfin reproduce` and `jaxfin compare`: one row per case (α) or law.

    `names` (n,) the case labels; `columns` {name: (n,) array} (metrics and case facts,
    NaN for null); `metrics` [{...}] per row as in `SimulateOutput.metrics`; `raw` the JSON."""

    path: Path
    kind: str
    names: list[str]
    columns: dict[str, np.ndarray]
    metrics: list[dict]
    raw: dict = field(repr=False)

    def to_pandas(self):
        return _pandas().DataFrame(self.columns, index=self.names)


@dataclass(frozen=True)
class TuneOutput:
    """`jaxfin tune`: `loss_per_step` (K,), `initial` / `tuned` gains (μ, Γ as arrays),
    `validation` (the JSON's dict, null → NaN), `raw` the whole `tune.json`."""

    path: Path
    loss_per_step: np.ndarray
    initial: dict
    tuned: dict
    validation: dict
    raw: dict = field(repr=False)
    kind: str = "tune"

    def to_pandas(self):
        """One row per optimizer step: loss, penalty, failed samples, μ."""
        r = self.raw
        mu = [g.get("mu") for g in r.get("gains_per_step", [])]
        return _pandas().DataFrame(
            {
                "loss": self.loss_per_step,
                "penalty": np.asarray([_num(v) for v in r.get("penalty_per_step", [])], dtype=float),
                "failed": np.asarray(r.get("failed_per_step", []), dtype=int),
                "mu": np.asarray([_num(v) for v in mu], dtype=float),
            }
        )


def _nulls_to_nan(x):
    if isinstance(x, dict):
        return {k: _nulls_to_nan(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_nulls_to_nan(v) for v in x]
    return float("nan") if x is None else x


def _gains(d: dict) -> dict:
    return {k: (np.asarray(v, dtype=float) if isinstance(v, list) else v) for k, v in _nulls_to_nan(d).items()}


def _load_simulate(p: Path) -> SimulateOutput:
    data = _read_json(p / "metrics.json")
    with np.load(p / "trajectory.npz", allow_pickle=False) as z:
        # The archive sorts its names: back to the trajectory's own order (t first).
        order = [k for k in TRAJECTORY_KEYS if k in z.files] + [k for k in z.files if k not in TRAJECTORY_KEYS]
        traj = {k: z[k] for k in order}
    return SimulateOutput(
        path=p,
        trajectory=traj,
        metrics=_metrics(data["metrics"]),
        solver_ok=bool(data["solver_ok"]),
        solver_result=str(data["solver_result"]),
        num_steps=int(data["num_steps"]),
        mu_star=_num(data["mu_star"]),
        spr_margin=_num(data["spr_margin"]),
        spr_ok=bool(data["spr_ok"]),
        scenario=data["scenario"],
    )


def _table(p: Path, kind: str, names: list[str], rows: list[dict], metrics: list[dict], raw: dict) -> CaseTable:
    cols: dict[str, np.ndarray] = {}
    for key in rows[0] if rows else []:
        cols[key] = np.asarray([r[key] for r in rows])
    for key in (k for k in SCALAR_METRICS):
        cols[key] = np.asarray([m[key] for m in metrics])
    return CaseTable(path=p, kind=kind, names=names, columns=cols, metrics=metrics, raw=raw)


def _load_reproduce(p: Path) -> CaseTable:
    raw = _read_json(p / "summary.json")
    cases = raw["cases"]
    facts = ("alpha_deg", "mu_star", "spr_margin", "spr_ok", "solver_ok", "num_steps")
    rows = [{k: (_num(c[k]) if k not in ("spr_ok", "solver_ok") else bool(c[k])) for k in facts} for c in cases]
    return _table(p, "reproduce", [f"alpha {c['alpha_deg']:+g}" for c in cases], rows, [_metrics(c["metrics"]) for c in cases], raw)


def _load_compare(p: Path) -> CaseTable:
    raw = _read_json(p / "compare.json")
    laws = raw["laws"]
    rows = [{"solver_ok": bool(v["solver_ok"]), "num_steps": int(v["num_steps"])} for v in laws.values()]
    return _table(p, "compare", list(laws), rows, [_metrics(v["metrics"]) for v in laws.values()], raw)


def _load_tune(p: Path) -> TuneOutput:
    raw = _read_json(p / "tune.json")
    return TuneOutput(
        path=p,
        loss_per_step=np.asarray([_num(v) for v in raw["loss_per_step"]], dtype=float),
        initial=_gains(raw["initial"]),
        tuned=_gains(raw["tuned"]),
        validation=_nulls_to_nan(raw["validation"]),
        raw=raw,
    )


@dataclass
class StudyOutput:
    """A sensitivity, worst-case, co-design or calibration study as written (`sensitivity.json` /
    `worst_case.json` / `codesign.json` / a Pareto study's `pareto.json` / `calibrate.json`,
    nulls read as NaN). **Fields:** `kind` ("sensitivity", "worst-case", "codesign",
    "codesign-pareto" or "calibrate"), `data` (the JSON; a Pareto study's points are also in
    `point_K/codesign.json`, `jaxfin.load(DIR / "point_K")`)."""

    kind: str
    data: dict

    def to_pandas(self):
        """Co-design: one row per step (objective, max violation, constraints, design).

        Co-design Pareto study: one row per point, in solve order (the columns of
        `pareto.csv`): `index`, the swept limit (named by it), `objective_train`,
        `objective_val`, `feasible`, `feasible_train`, `limiting` (";"-joined), each
        constraint's validation value, the design.

        Sensitivity: one row per (metric, parameter): `S1`, its 95 % CI `S1_lo`, `S1_hi`,
        `ST`, `ST_lo`, `ST_hi`, `dgsm` and `st_bound` (the DGSM upper bound on ST).

        Calibration: one row per parameter: `unit`, `estimate`, `std_error`, `ci95_low`,
        `ci95_high` (NaN where not identifiable or on a bound), `identifiable`, `at_bound`,
        the box `low`, `high`, `init`.

        Worst case: one row per parameter: `unit`, `value` (the worst point), the box `low`,
        `high`, `at_bound` ("low"/"high" where the point is on the box's face, else "") and
        `mc_value` (the plain Monte Carlo's worst point); with the study's `metric`, `direction`, `metric_value` (the tight
        re-simulation), `metric_unit`, `status` and `spr_margin` [1/s] repeated on every row."""
        pd = _pandas()
        d = self.data
        if self.kind == "codesign":
            return pd.DataFrame([{"objective": e["objective"], "max_violation": e["max_violation"], **e["constraints"],
                                  **e["design"]} for e in d["history"]])
        if self.kind == "codesign-pareto":
            return pd.DataFrame([{"index": p["index"], d["limit"]: p["limit"], "objective_train": p["objective"]["train"],
                                  "objective_val": p["objective"]["val"], "feasible": p["feasible"],
                                  "feasible_train": p["feasible_train"], "limiting": ";".join(p["limiting"]),
                                  **{n: c["value"] for n, c in p["constraints"].items()}, **p["design"]}
                                 for p in d["points"]])
        if self.kind == "calibrate":
            bad = {n for c in d["not_identifiable"] for n in c["parameters"]}
            return pd.DataFrame([{"param": n, "unit": d["units"][n], "estimate": _num(x), "std_error": _num(d["std_error"][n]),
                                  "ci95_low": _num(d["ci95"][n][0] if isinstance(d["ci95"][n], list) else None),
                                  "ci95_high": _num(d["ci95"][n][1] if isinstance(d["ci95"][n], list) else None),
                                  "identifiable": n not in bad, "at_bound": n in d["at_bound"],
                                  "low": d["parameters"][n]["low"], "high": d["parameters"][n]["high"],
                                  "init": d["parameters"][n]["init"]} for n, x in d["estimate"].items()])
        if self.kind == "sensitivity":
            rows = []
            for m, per in d["indices"].items():
                for k, v in per.items():
                    ci = lambda name: [_num(c) for c in (v.get(name) or [None, None])]
                    (s1_lo, s1_hi), (st_lo, st_hi) = ci("S1_ci"), ci("ST_ci")
                    rows.append({"metric": m, "param": k, "S1": _num(v.get("S1")), "S1_lo": s1_lo, "S1_hi": s1_hi,
                                 "ST": _num(v.get("ST")), "ST_lo": st_lo, "ST_hi": st_hi, "dgsm": _num(v.get("dgsm")),
                                 "st_bound": _num(v.get("st_bound"))})
            return pd.DataFrame(rows)
        rows = []
        for k, v in d["params"].items():
            lo, hi = (_num(x) for x in d.get("box", {}).get(k, (None, None)))
            tol = 1e-9 * abs(hi - lo)
            face = "low" if abs(_num(v) - lo) <= tol else "high" if abs(_num(v) - hi) <= tol else ""
            rows.append({"param": k, "unit": UNCERTAIN[k].unit if k in UNCERTAIN else "", "value": _num(v), "low": lo,
                         "high": hi, "at_bound": face, "mc_value": _num(d.get("mc_params", {}).get(k)),
                         "metric": d["metric"], "direction": d["direction"], "metric_value": _num(d["value"]),
                         "metric_unit": METRIC_UNITS.get(d["metric"], ""), "status": d.get("status"),
                         "spr_margin": _num(d.get("spr_margin"))})
        return pd.DataFrame(rows)


def _load_study(p: Path, kind: str, name: str) -> StudyOutput:
    return StudyOutput(kind=kind, data=_nulls_to_nan(_read_json(p / name)))


def _load_sweep(p: Path) -> SweepView:
    """A lazy `SweepView` of a finished sweep directory: reads manifest.json, checks that
    the sweep finished (summary.json) and that every chunk file is there (a stat each); no
    chunk, table or trajectory is read until asked."""
    view = SweepView(p, manifest=_read_json(p / "manifest.json"))
    missing = view.store.missing()
    if missing or not (p / "summary.json").exists():
        what = f"{len(missing)} of its {view.store.n_chunks} chunks are missing" if missing else "it has no summary.json"
        raise ValueError(f"{str(p)!r} holds an unfinished sweep ({what}): finish it with `jaxfin sweep --resume --out {p}`")
    return view


_LOADERS = {
    "simulate": _load_simulate,
    "reproduce": _load_reproduce,
    "compare": _load_compare,
    "tune": _load_tune,
    "sweep": _load_sweep,
    "sensitivity": lambda p: _load_study(p, "sensitivity", "sensitivity.json"),
    "worst-case": lambda p: _load_study(p, "worst-case", "worst_case.json"),
    "codesign": lambda p: _load_study(p, "codesign", "codesign.json"),
    "calibrate": lambda p: _load_study(p, "calibrate", "calibrate.json"),
    "codesign --pareto": lambda p: _load_study(p, "codesign-pareto", "pareto.json"),  # the marker's command
}
# Directories without a marker: the file that identifies each kind.
_SIGNATURES = (("calibrate.json", "calibrate"), ("pareto.json", "codesign --pareto"), ("codesign.json", "codesign"), ("sensitivity.json", "sensitivity"), ("worst_case.json", "worst-case"), ("manifest.json", "sweep"), ("tune.json", "tune"), ("compare.json", "compare"),
               ("metrics.json", "simulate"), ("summary.json", "reproduce"))


def load(path: str | os.PathLike):
    """Read a jaxfin output directory (reproduce, simulate, compare, sweep, tune,
    sensitivity, worst-case, codesign, a codesign Pareto study or calibrate).

    **Returns:** `SimulateOutput`, `CaseTable` (reproduce, compare), `TuneOutput` or
    `jaxfin.SweepView` (a sweep, read lazily) or `StudyOutput`; each has `.to_pandas()` (pandas optional).

    **Raises:** `FileNotFoundError` / `NotADirectoryError` for the path, `ValueError` for a
    directory that is not a jaxfin output (or an unfinished sweep).
    """
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"output directory {str(p)!r} does not exist")
    if not p.is_dir():
        raise NotADirectoryError(f"{str(p)!r} is not a directory: give a jaxfin output directory")
    marker = read_job_marker(p)
    kind = marker.get("command") if marker else None
    if kind not in _LOADERS:
        kind = next((k for f, k in _SIGNATURES if (p / f).exists()), None)
    if kind is None:
        raise ValueError(f"{str(p)!r} is not a jaxfin output directory (no {', '.join(f for f, _ in _SIGNATURES)})")
    return _LOADERS[kind](p)


__all__ = ["load", "SimulateOutput", "CaseTable", "TuneOutput", "StudyOutput"]
