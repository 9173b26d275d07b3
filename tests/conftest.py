"""Shared test setup: CPU only, float32, a persistent compilation cache inside the checkout."""

import os
import pathlib

os.environ.setdefault("JAX_PLATFORMS", "cpu")
# CPU tests are compile-bound: LLVM's backend optimisation roughly doubles compile time for no
# change in results, so it is turned down (subprocesses that set their own XLA_FLAGS keep theirs).
if "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") +
                               " --xla_backend_optimization_level=0").strip()
_CACHE = pathlib.Path(__file__).resolve().parent.parent / ".jax_cache"
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(_CACHE))

import jax  # noqa: E402

jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
