"""The command line's persistent compilation cache (`jaxfin._cli._common.setup_compilation_cache`)
and the compile notice that says whether it served a run (`jaxfin._progress.compile_notice`).
The test session itself keeps the cache off (tests/conftest.py); the end-to-end test below
opts in for its own subprocesses only, with a temporary directory."""

import io
import os
import subprocess
import sys
from pathlib import Path

import jax
import pytest

from jaxfin._cli import build_parser
from jaxfin._cli._common import cache_dir, cache_disabled, setup_compilation_cache
from jaxfin._progress import CompileStats, compile_notice, compile_summary

ROOT = Path(__file__).resolve().parents[1]


def _simulate(cache: Path, out: Path) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k not in ("JAXFIN_NO_CACHE", "JAX_COMPILATION_CACHE_DIR")}
    env.update(JAXFIN_CACHE_DIR=str(cache), PYTHONPATH=str(ROOT) + os.pathsep + env.get("PYTHONPATH", ""),
               JAX_PLATFORMS="cpu", MPLBACKEND="Agg")
    return subprocess.run([sys.executable, "-m", "jaxfin", "simulate", "--T", "1", "--out", str(out), "--force"],
                          env=env, capture_output=True, text=True, timeout=600, cwd=ROOT)


def test_a_second_simulate_is_served_by_the_cache(tmp_path):
    """Two `jaxfin simulate` runs with one cache directory: the first compiles and stores
    its programs, the second reports that the cache served the closed loop."""
    cache = tmp_path / "cache"
    first = _simulate(cache, tmp_path / "a")
    assert first.returncode == 0, first.stderr
    assert "jaxfin: compiled the closed loop in" in first.stderr
    assert f"stored in the compilation cache {cache}" in first.stderr, first.stderr
    assert any(cache.iterdir())
    second = _simulate(cache, tmp_path / "b")
    assert second.returncode == 0, second.stderr
    assert "jaxfin: the closed loop: loaded from the compilation cache in" in second.stderr, second.stderr
    assert "compiled the closed loop" not in second.stderr
    # The same numbers either way.
    assert first.stdout.split("; wrote")[0] == second.stdout.split("; wrote")[0]


def test_cache_directory_and_switches(monkeypatch, tmp_path):
    for k in ("JAXFIN_CACHE_DIR", "XDG_CACHE_HOME", "JAXFIN_NO_CACHE"):
        monkeypatch.delenv(k, raising=False)
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert cache_dir() == tmp_path / "home" / ".cache" / "jaxfin"
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert cache_dir() == tmp_path / "xdg" / "jaxfin"
    monkeypatch.setenv("JAXFIN_CACHE_DIR", str(tmp_path / "mine"))
    assert cache_dir() == tmp_path / "mine"
    assert not cache_disabled()
    for off in ("1", "true", "yes"):
        monkeypatch.setenv("JAXFIN_NO_CACHE", off)
        assert cache_disabled()
    for on in ("", "0", "no", "false"):
        monkeypatch.setenv("JAXFIN_NO_CACHE", on)
        assert not cache_disabled()
    assert cache_disabled(no_cache=True)
    # Off: nothing made, JAX's configuration untouched.
    before = jax.config.jax_compilation_cache_dir
    assert setup_compilation_cache(no_cache=True) is None
    assert jax.config.jax_compilation_cache_dir == before and not (tmp_path / "mine").exists()
    # --no-cache before or after the subcommand.
    p = build_parser()
    assert p.parse_args(["--no-cache", "simulate"]).no_cache and p.parse_args(["simulate", "--no-cache"]).no_cache
    assert not p.parse_args(["simulate"]).no_cache


def test_compile_notice_reports_a_cache_hit_from_jax_events():
    """The notice's verdict comes from jax.monitoring's events recorded inside the block
    (here recorded by hand, as jax's compiler records them), not from timing."""
    buf = io.StringIO()
    with compile_notice("a cached program", after_s=60.0, stream=buf):
        jax.monitoring.record_event("/jax/compilation_cache/cache_hits")
        jax.monitoring.record_event_duration_secs("/jax/core/compile/backend_compile_duration", 0.25)
        jax.monitoring.record_event_duration_secs("/jax/compilation_cache/compile_time_saved_sec", 12.0)
    assert buf.getvalue() == ("jaxfin: a cached program: loaded from the compilation cache in 0.2 s (1 program, "
                              "12 s of compilation saved; tracing included)\n")
    quiet = io.StringIO()
    with compile_notice("a quick program", after_s=60.0, stream=quiet):
        jax.monitoring.record_event_duration_secs("/jax/core/compile/backend_compile_duration", 0.5)
    assert quiet.getvalue() == ""  # compiled, but quickly: nothing to say


@pytest.mark.parametrize("st, cache, expected", [
    (CompileStats(trace_s=2.0, lower_s=1.0, backend_s=12.0, writes=3), "/c",
     "jaxfin: compiled X in 15.0 s (stored in the compilation cache /c for the next run)"),
    (CompileStats(backend_s=12.0, writes=3, hits=2), "/c",
     "jaxfin: compiled X in 12.0 s (2 programs from the compilation cache, stored in the compilation cache /c for the next run)"),
    (CompileStats(backend_s=12.0), None, "jaxfin: compiled X in 12.0 s (the compilation cache is off)"),
])
def test_compile_summary_wording(st, cache, expected):
    assert compile_summary("X", st, cache) == expected
