"""Study inputs: a sweep file or a Scenario plus an `[uncertain]` table (`load_study`,
`load_sweep_config`), the metrics a study may name (`check_metrics`) and the resume key."""

from __future__ import annotations

import os

from .._distributions import UncertainSpec, parse_uncertain
from .._io import read_scenario_tables
from .._metrics import SCALAR_METRICS
from .._scenario import Scenario
from .._validate import did_you_mean
from .chunks import config_hash

DEFAULT_METRICS = ("mu_star", "spr_margin", "settling_time", "peak_voltage", "ise_theta")
METRIC_NAMES = (*SCALAR_METRICS, "mu_star", "spr_margin")


def check_metrics(metrics) -> tuple[str, ...]:
    metrics = (metrics,) if isinstance(metrics, str) else tuple(metrics)
    if not metrics:
        raise ValueError("metrics is empty: give at least one of " + ", ".join(METRIC_NAMES))
    for m in metrics:
        if m not in METRIC_NAMES:
            raise ValueError(f"metric {m!r} is invalid{did_you_mean(str(m), METRIC_NAMES)}: must be one of {', '.join(METRIC_NAMES)}")
    return metrics


def load_study(config, uncertain) -> tuple[Scenario, UncertainSpec]:
    """(scenario, spec) from a sweep file path or a Scenario plus an `[uncertain]` table."""
    if isinstance(config, Scenario):
        if uncertain is None:
            raise TypeError("with a Scenario, give the uncertain table as `uncertain=`")
        return config, uncertain if isinstance(uncertain, UncertainSpec) else parse_uncertain(uncertain, config)
    if isinstance(config, (str, os.PathLike)):
        scenario, spec = load_sweep_config(config)
        if uncertain is not None:
            spec = uncertain if isinstance(uncertain, UncertainSpec) else parse_uncertain(uncertain, scenario)
        return scenario, spec
    raise TypeError(f"config = {config!r} is invalid: must be a sweep TOML path or a jaxfin.Scenario")


def run_key(scenario, spec, fn, *, seed, n, batch_size) -> str:
    """What the chunks of a study depend on (for `points.run_points`' resume)."""
    return config_hash(scenario, spec, seed=seed, n_samples=n, batch_size=batch_size, n_traj=2)[0] + repr(fn)



def load_sweep_config(path: str | os.PathLike) -> tuple[Scenario, UncertainSpec]:
    """Read a sweep file (a scenario TOML plus an `[uncertain]` table) and validate both."""
    scenario, extras = read_scenario_tables(path, extra_tables=("uncertain",))
    if "uncertain" not in extras:
        raise ValueError(f"sweep file {str(path)!r} has no [uncertain] table: add one, e.g. zeta = {{ dist = \"uniform\", low = 0.003, high = 0.008 }}")
    return scenario, parse_uncertain(extras["uncertain"], scenario, source=str(path))
