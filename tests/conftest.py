"""Test-session settings: float64, strict rank promotion, and the scheduling of `pytest -n 2`,
so that a program is compiled (and a module fixture computed) once per run, not once per
xdist worker.

- **A persistent compilation cache of this run only** (a fresh temporary folder made by the
  controlling process and removed when it exits, never carried between runs; its path passes
  to the xdist workers as `JAXFIN_TEST_XLA_CACHE`): a program that one worker compiled (≥ 1 s
  to compile, JAX's default threshold) is loaded by the other when it needs it. The
  subprocesses the tests start do not use it (JAX's cache key leaves out
  `--xla_force_host_platform_device_count`: it may not tell one process with two devices from
  two processes with one each, and tests/test_distributed.py runs both side by side); those that share programs have caches of their own (tests/test_distributed.py,
  tests/test_reliability.py).
- **Work units of shared programs** (`--dist loadgroup`, pyproject.toml): the tests of a
  module that use one of its module-scoped fixtures run on one worker (the fixture is
  computed once), and so do the cases of a parametrized test (cases that differ in array
  values only share compiled programs). An explicit `xdist_group` mark wins.
- **Long tests first**: xdist hands out the work units with most tests first, then the single
  tests in collection order; the single tests of `LONG_FIRST` (the longest of a profile, tens
  of seconds each) are moved to the front of that order, so that no long test starts last
  while the other worker runs out of work. The list only orders; it selects nothing.
"""

import atexit
import os
import shutil
import tempfile

import pytest

os.environ.setdefault("MPLBACKEND", "Agg")
if "PYTEST_XDIST_WORKER" not in os.environ:  # the controlling process (or the only one)
    os.environ["JAXFIN_TEST_XLA_CACHE"] = tempfile.mkdtemp(prefix="jaxfin-test-xla-cache-")
    atexit.register(shutil.rmtree, os.environ["JAXFIN_TEST_XLA_CACHE"], ignore_errors=True)

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")
if os.environ.get("JAXFIN_TEST_XLA_CACHE"):  # absent in a worker on another machine (--tx ssh=…)
    jax.config.update("jax_compilation_cache_dir", os.environ["JAXFIN_TEST_XLA_CACHE"])

import jaxfin  # noqa: E402,F401


# Node-id prefixes of the longest single tests (≥ 20 s each in `pytest -n 2 --durations`).
LONG_FIRST = (
    "tests/test_distributed.py::test_tuning_across_processes",
    "tests/test_distributed.py::test_sweep_across_processes",
    "tests/test_solver.py::test_gradient_matches_finite_differences_under_vmap",
    "tests/test_closed_loop.py::test_gradient_of_metric_matches_finite_differences",
    "tests/test_tune.py::test_tuning_end_to_end",
    "tests/test_modifications.py::test_sigma_and_e_modification_keep_nu_bounded",
    "tests/test_worst_case.py::test_fin_worst_mu_star_vs_grid",
)


def _shares_a_module_fixture(item) -> bool:
    info = getattr(item, "_fixtureinfo", None)
    if info is None:
        return False
    return any(defs and defs[-1].scope == "module" for defs in info.name2fixturedefs.values())


def pytest_collection_modifyitems(config, items):
    for item in items:
        if item.get_closest_marker("xdist_group") is not None:
            continue
        path = item.nodeid.split("::")[0]
        if _shares_a_module_fixture(item):
            item.add_marker(pytest.mark.xdist_group(f"{path}:module-fixtures"))
        elif getattr(item, "callspec", None) is not None:
            item.add_marker(pytest.mark.xdist_group(f"{path}::{item.originalname}"))
    # Stable: the rest keep their order (a work unit's tests stay together).
    items.sort(key=lambda item: item.get_closest_marker("xdist_group") is not None or not item.nodeid.startswith(LONG_FIRST))
