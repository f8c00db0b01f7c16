"""Test-session settings: float64, strict rank promotion, and two ways of compiling each
program once per run of `pytest -n 2` instead of once per xdist worker.

- **A persistent compilation cache of this run only** (`JAX_COMPILATION_CACHE_DIR`, a fresh
  temporary folder made by the controlling process, removed when it exits; never carried
  between runs). The xdist workers and the subprocesses the tests start inherit it: a program
  that one process compiled (≥ 1 s to compile, JAX's default threshold) is loaded by the next
  one that needs it. Tests that set their own cache folder (tests/test_distributed.py,
  tests/test_reliability.py) keep theirs. A folder given in the environment is used as is.
- **Work units of shared programs** (`--dist loadgroup`, pyproject.toml): the tests of a
  module that use one of its module-scoped fixtures run on one worker (the fixture is
  computed once), and so do the cases of a parametrized test (they share compiled
  programs: their parameters are array values). An explicit `xdist_group` mark wins.
"""

import atexit
import os
import shutil
import tempfile

import pytest

os.environ.setdefault("MPLBACKEND", "Agg")
if "PYTEST_XDIST_WORKER" not in os.environ and "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    _cache = tempfile.mkdtemp(prefix="jaxfin-test-xla-cache-")
    atexit.register(shutil.rmtree, _cache, ignore_errors=True)
    os.environ["JAX_COMPILATION_CACHE_DIR"] = _cache

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")

import jaxfin  # noqa: E402,F401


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
