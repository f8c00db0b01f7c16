import os
import tempfile

os.environ.setdefault("MPLBACKEND", "Agg")
# One persistent compilation cache for the whole run: the xdist workers and every `python -m
# jaxfin` subprocess (kill/resume, multi-process tests) inherit it, so a program compiled once
# (the same sweep in several processes) is loaded, not compiled, the next time. The cached
# executable is the same code, so results are unchanged.
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", os.path.join(tempfile.gettempdir(), f"jaxfin-test-xla-cache-{os.getuid()}"))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")

import jaxfin  # noqa: E402,F401
