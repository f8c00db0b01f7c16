"""Test-session settings: float64, strict rank promotion, and the scheduling of `pytest -n 2`,
so that a program is compiled (and a module fixture computed) once per run, not once per
xdist worker.

- **No persistent compilation cache**: JAX's cache write (`put_executable_and_time`) crashed an
  xdist worker with a segmentation fault in two full runs of this suite (the CI run of
  2026-12-22 and one on 2026-12-23), both times while serialising a large executable; the
  workers compile what they need. `JAXFIN_TEST_XLA_CACHE_ON=1` turns it on again (for a
  local experiment). The command line's own cache (on by default, `jaxfin._cli._common.
  setup_compilation_cache`) is off too, in this process and in the `jaxfin` subprocesses the
  tests start (`JAXFIN_NO_CACHE=1` in the environment; a test that checks the cache removes it
  from its subprocess's environment and gives it a temporary `JAXFIN_CACHE_DIR`).
- **Compile accounting** (`JAXFIN_TEST_COMPILE_LOG=FILE`): each test's XLA compile seconds
  and count are appended to FILE (one JSON line per test), to find what the suite's time
  goes to (it is compile-bound).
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
import json
import os
import shutil
import tempfile

import pytest

os.environ.setdefault("MPLBACKEND", "Agg")
os.environ["JAXFIN_NO_CACHE"] = "1"
if os.environ.get("JAXFIN_TEST_XLA_CACHE_ON") and "PYTEST_XDIST_WORKER" not in os.environ:
    os.environ["JAXFIN_TEST_XLA_CACHE"] = tempfile.mkdtemp(prefix="jaxfin-test-xla-cache-")
    atexit.register(shutil.rmtree, os.environ["JAXFIN_TEST_XLA_CACHE"], ignore_errors=True)

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")
if os.environ.get("JAXFIN_TEST_XLA_CACHE"):  # absent in a worker on another machine (--tx ssh=…)
    jax.config.update("jax_compilation_cache_dir", os.environ["JAXFIN_TEST_XLA_CACHE"])

if os.environ.get("JAXFIN_TEST_COMPILE_LOG"):
    _compiles = []
    jax.monitoring.register_event_duration_secs_listener(
        lambda event, secs, **kw: _compiles.append(secs) if event == "/jax/core/compile/backend_compile_duration" else None)

    @pytest.hookimpl(hookwrapper=True)
    def pytest_runtest_protocol(item, nextitem):
        _compiles.clear()
        yield
        with open(os.environ["JAXFIN_TEST_COMPILE_LOG"], "a") as f:
            f.write(json.dumps({"test": item.nodeid, "compile_s": round(sum(_compiles), 2), "n": len(_compiles),
                                "n_over_1s": sum(c > 1.0 for c in _compiles)}) + "\n")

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
