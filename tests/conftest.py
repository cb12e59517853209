import atexit
import gc
import os
import shutil
import tempfile

# A persistent compilation cache for this test process (each xdist worker has its own, so no
# two processes write one file at once): many tests fit the same model at the same shapes, and
# jax recompiles a fresh MCMC object's sweep each time (~25 s each on CI's 2 cores; from the
# cache ~1 s). Set before jax is imported, so subprocesses that tests start inherit it.
_JAX_CACHE = tempfile.mkdtemp(prefix="jax-test-cache-")
atexit.register(shutil.rmtree, _JAX_CACHE, ignore_errors=True)
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", _JAX_CACHE)
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")
# The suite's programs are compiled far more often than they run long (tiny problems), so the
# tests compile without LLVM's optimisation passes: the default tier took 761 s instead of
# 1030 s on 2 cores (total test time 1380 s against 1865 s), a few long-running tests a few
# percent longer. XLA:CPU does not reassociate floating point at either level (no fast-math):
# 12 whole sweeps and 12 split-merge runs in four configurations hash the same at both, so
# the tests check the numbers users get; `make reproduce` and the benchmarks compile at the
# default level. A level already in XLA_FLAGS wins.
if "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "")
                               + " --xla_backend_optimization_level=0").strip()

import jax  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
jax.config.update("jax_persistent_cache_min_compile_time_secs",
                  float(os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"]))


@pytest.fixture
def x64():
    """Run one test in float64 (`jax.enable_x64` context) without flipping the global flag."""
    with jax.enable_x64(True):
        yield


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_code():
    """Drop every compiled executable after each test module.

    Each XLA:CPU executable holds its own memory mappings, and jax's caches keep them all
    alive, so one process running the whole suite grows past the kernel's limit
    (vm.max_map_count, 65530 by default) and the next compilation segfaults inside LLVM.
    """
    yield
    jax.clear_caches()
    gc.collect()
